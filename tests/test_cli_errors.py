"""The ``hil`` command line refuses a bad option, value, path or configuration with status 2
and one line saying what is wrong and what is expected, never a traceback.

Each case runs ``python -m hil`` as a user types it; none of them gets as far as starting
a process of the bench (the errors come before), so nothing here needs reaping but the
``hil`` process itself, which ``subprocess.run`` waits for (its timeout kills it).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SINGLE = str(ROOT / "scenarios" / "single-sail.toml")
GUARD_S = 120.0  # turns a hang into a failure


def hil(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """``python -m hil ARGS`` to completion, its output as text."""
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=ROOT, env=env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=GUARD_S)


def assert_usage_error(out: subprocess.CompletedProcess[str], *words: str) -> str:
    """Status 2, no traceback, and the last line of stderr holding ``words``; that line."""
    assert out.returncode == 2, (out.returncode, out.stderr)
    assert "Traceback" not in out.stderr, out.stderr
    last = out.stderr.strip().splitlines()[-1]
    for w in words:
        assert w in last, (w, out.stderr)
    return last


def test_a_misspelt_option_gets_the_subcommands_usage_not_the_top_levels() -> None:
    out = hil("run", SINGLE, "--sett", "run.duration_s=30")
    assert_usage_error(out, "hil run: error: unrecognized arguments: --sett run.duration_s=30")
    assert out.stderr.startswith("usage: hil run "), out.stderr
    out = hil("replay", "nowhere", "--bogus")
    assert_usage_error(out, "hil replay: error: unrecognized arguments: --bogus")
    assert out.stderr.startswith("usage: hil replay "), out.stderr
    # before any subcommand it is the top level's
    out = hil("--bogus")
    assert_usage_error(out, "hil: error: unrecognized arguments: --bogus")


# -- output folders -----------------------------------------------------------------------

DEMO = str(ROOT / "scenarios" / "demo.toml")
RUN = ["run", SINGLE, "--set", "run.duration_s=5", "--no-report"]
RENDER = ["render", DEMO, "--sail", "0", "--device", "sunsensor", "--at", "60"]


def test_an_out_that_is_a_file_is_refused_before_anything_starts(tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("mine\n")
    for argv in (RUN, RENDER):
        assert_usage_error(hil(*argv, "--out", str(afile)),
                           f"--out {afile}: is a file, not a folder")
    assert afile.read_text() == "mine\n"


def test_an_out_that_cannot_be_created_gives_the_systems_reason(tmp_path: Path) -> None:
    under_a_file = tmp_path / "afile" / "x"
    under_a_file.parent.write_text("")
    for argv in (RUN, RENDER):
        assert_usage_error(hil(*argv, "--out", str(under_a_file)),
                           f"--out {under_a_file}: cannot create the folder: Not a directory")
        # /proc takes no new folders (mkdir says ENOENT there)
        assert_usage_error(hil(*argv, "--out", "/proc/x"),
                           "--out /proc/x: cannot create the folder: No such file or directory")


# -- bus tools: candump, cansend, bridge --------------------------------------------------


def no_bus_settings(tmp_path: Path) -> dict[str, str]:
    """The environment without any hil bus setting: no CAN_CONFIG, no $ANTS_HIL_*, and a
    home with no python-can config file."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("CAN_CONFIG", "CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE")
           and not k.startswith("ANTS_HIL_")}
    env["HOME"] = str(tmp_path)
    return env


def test_a_bad_candump_filter_is_a_usage_error() -> None:
    for bad in ("123", "xyz:7FF"):
        assert_usage_error(hil("candump", "sail0", "--port", "7447", "--filter", bad),
                           f"hil candump: error: --filter {bad!r}: expected hex ID:MASK")
    assert_usage_error(hil("candump", "sail0", "--port", "7447", "-l", "/proc/x/dump.log"),
                       "--log /proc/x/dump.log: cannot write it: No such file or directory")


def test_a_bad_bridge_target_is_a_usage_error() -> None:
    bridge = ("bridge", "sail0", "--port", "7447")
    assert_usage_error(hil(*bridge, "--to", "vcan0"),
                       "--to 'vcan0': expected INTERFACE:CHANNEL, e.g. socketcan:vcan0")
    last = assert_usage_error(hil(*bridge, "--to", "nosuch:x"),
                              "--to 'nosuch:x': no python-can interface 'nosuch'")
    assert "socketcan" in last and "virtual" in last  # what it could have been
    assert_usage_error(hil(*bridge, "--to", "udp_multicast:x"), "sends off this machine")


def test_a_bridge_to_socketcan_that_is_not_there_says_so_in_one_line() -> None:
    import socket

    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:  # as on the machines this is developed on
        expected = "SocketCAN is not available on this kernel"
    else:
        expected = "no CAN interface 'hilnosuch0' on this machine"
    out = hil("bridge", "sail0", "--port", "7447", "--to", "socketcan:hilnosuch0")
    last = assert_usage_error(out, "hil bridge: error: --to socketcan:hilnosuch0: ", expected)
    assert out.stderr.strip() == last, "one line, python-can's own log line left out"


def test_cansend_with_no_bus_configured_is_a_usage_error(tmp_path: Path) -> None:
    out = hil("cansend", "sail0", "123#DEADBEEF", env=no_bus_settings(tmp_path))
    assert_usage_error(out, "hil cansend: error: no bus to join: give --endpoint "
                            "tcp/127.0.0.1:PORT", "CAN_CONFIG")


def test_an_endpoint_off_loopback_is_refused_before_anything_connects(tmp_path: Path) -> None:
    env = no_bus_settings(tmp_path)
    for argv, bad in [
        (["cansend", "sail0", "--endpoint", "tcp/10.0.0.1:7447", "123#DEADBEEF"],
         "tcp/10.0.0.1:7447"),
        (["candump", "sail0", "--endpoint", "udp/127.0.0.1:7447"], "udp/127.0.0.1:7447"),
        (["bridge", "sail0", "--endpoint", "tcp/0.0.0.0:7447", "--to", "virtual:x"],
         "tcp/0.0.0.0:7447"),
    ]:
        assert_usage_error(hil(*argv, env=env), f"endpoint {bad!r} is not allowed",
                           "tcp/127.0.0.1:<port>")
    # the same rule for an endpoint from CAN_CONFIG
    env["CAN_CONFIG"] = '{"interface": "hil", "endpoint": "tcp/192.168.1.2:7447"}'
    assert_usage_error(hil("cansend", "sail0", "123#00", env=env),
                       "endpoint 'tcp/192.168.1.2:7447' is not allowed")
    env.pop("CAN_CONFIG")
    assert_usage_error(hil("cansend", "sail0", "--port", "0", "123#00", env=env),
                       "argument --port: expected a TCP port 1 … 65535, got '0'")


def test_a_bad_faults_file_for_canbus_is_named(tmp_path: Path) -> None:
    assert_usage_error(hil("canbus", "sail0", "--faults", str(tmp_path / "none.json")),
                       "--faults", "none.json: cannot read it")
    (tmp_path / "bad.json").write_text("{")
    assert_usage_error(hil("canbus", "sail0", "--faults", str(tmp_path / "bad.json")),
                       "bad.json: not valid JSON")
    (tmp_path / "nobus.json").write_text('[{"kind": "drop"}]')
    assert_usage_error(hil("canbus", "sail0", "--faults", str(tmp_path / "nobus.json")),
                       "nobus.json: table 0 lacks 'bus'")
