"""Flight software of a user's own, as the README tells it: ``[sail.fsw] command`` in a
scenario, a JSON config appended, the bus opened the python-can way, the ICD implemented from
its text. ``examples/own_fsw.py`` is that program; here the bench runs it and the devices'
own answers on the bus say whether it got the ICD right.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType

import cantools
import pytest

from hil.pytest_plugin import Bench

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "own_fsw.py"
SINGLE = str(ROOT / "scenarios" / "single-sail.toml")
SECONDS = 30


def _example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("own_fsw", EXAMPLE)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_examples_e2e_matches_the_icds_worked_examples() -> None:
    own = _example()
    assert own.crc8(b"123456789") == 0x4B and own.crc8(b"") == 0x00
    # ICD.md: ACT_TurnCmd, CW, 1.00°, Counter 5 → 17 25 64 00; CLK_TimeSync → 6d 13 80 51 01 00.
    assert own.frame_crc(0x0B0, bytes.fromhex("00256400")) == 0x17
    assert own.frame_crc(0x010, bytes.fromhex("001380510100")) == 0x6D


@pytest.mark.system
def test_a_users_own_flight_software_keeps_the_devices_operational(hil_bench) -> None:  # type: ignore[no-untyped-def]
    bench: Bench = hil_bench(
        SINGLE, f"run.duration_s={SECONDS}", "sail.0.theta_deg=-20",  # the sun in view
        f'sail.0.fsw.command=["{sys.executable}", "{EXAMPLE}"]')
    assert bench.wait_done() == 0
    out = bench.run.out
    # The bench started the user's command with the config appended, and stopped it.
    lines = (out / "logs" / "sail0-fsw.log").read_text().splitlines()
    counted = json.loads(lines[-1])
    # One of each cyclic frame per second, none refused or lost by the ICD's rules.
    cyclic = ("CLK_TimeSync", "CLK_TimeFollowUp", "SUN_SunAngles", "SUN_SunIrradiance",
              "ACT_Status", "ACT_Heartbeat", "CLK_Heartbeat", "SUN_Heartbeat", "SUN_Status")
    assert {k: counted["seen"].get(k) for k in cyclic} == dict.fromkeys(cyclic, SECONDS)
    assert counted["seen"]["sun records"] == SECONDS
    assert counted["refused"] == 0 and counted["lost"] == 0

    # The devices' verdict, from the bus log: every command accepted (the actuator checks
    # Crc and Counter), no device ever left OPERATIONAL (no FSW_Heartbeat for 3 s: SAFE).
    db = cantools.database.load_file(str(ROOT / "devices" / "ants_sail.dbc"))
    assert isinstance(db, cantools.database.can.Database)
    frames: dict[str, list[Mapping[str, object]]] = {}
    for line in (out / "can" / "sail0.log").read_text().splitlines():
        ident, data = line.split()[2].split("#")
        m = db.get_message_by_frame_id(int(ident, 16))
        signals = m.decode(bytes.fromhex(data))
        assert isinstance(signals, dict)
        frames.setdefault(m.name, []).append(signals)
    assert len(frames["ACT_TurnCmd"]) == len(frames["FSW_Heartbeat"]) == SECONDS
    assert {str(f["Turn"]) for f in frames["ACT_TurnCmd"]} == {"NONE"}
    # An ACT_Status acknowledges the command of the cycle before its own; the first has none.
    acks = frames["ACT_Status"]
    assert str(acks[0]["AckResult"]) == "NONE"
    assert [(f["AckCounter"], str(f["AckResult"])) for f in acks[1:]] == [
        (k % 16, "ACCEPTED") for k in range(SECONDS - 1)]
    for hb in ("ACT_Heartbeat", "SUN_Heartbeat", "CLK_Heartbeat"):
        assert {str(f["State"]) for f in frames[hb]} == {"OPERATIONAL"}, hb

    # And the world agrees: the attitude was held, every second, with the sun in view.
    with (out / "telemetry.csv").open() as f:
        rows = [row for row in csv.DictReader(f) if row["body"] == "sail0"]
    assert [int(r["sim_time_ns"]) for r in rows] == [k * 10**9 for k in range(SECONDS)]
    assert {float(r["theta_deg"]) for r in rows} == {-20.0}
    assert {r["sun_visible"] for r in rows} == {"1"}


def _hil_run(out: Path, command: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil", "run", SINGLE, "--out", str(out), "--no-report",
         "--set", "run.duration_s=5", "--set", f"sail.0.fsw.command={json.dumps(command)}"],
        capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


def test_a_command_that_is_not_a_program_is_refused_before_anything_starts(
        tmp_path: Path) -> None:
    r = _hil_run(tmp_path / "run", ["pythn", str(EXAMPLE)])
    assert r.returncode == 2, r.stderr
    assert "sail[0].fsw.command: pythn" in r.stderr  # the field, as other errors name it
    assert "'pythn' is not a program on PATH nor an executable file" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "run").exists()


@pytest.mark.system
def test_a_program_that_cannot_be_started_fails_the_run_and_stops_the_rest(
        tmp_path: Path) -> None:
    bad = tmp_path / "bad_fsw.py"  # executable, but its interpreter is missing: exec fails
    bad.write_text("#!/nonexistent/python\n")
    bad.chmod(0o755)
    out = tmp_path / "run"
    r = _hil_run(out, [str(bad)])
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "process sail0-fsw (fsw) could not be started" in r.stderr
    assert "the interpreter on its #! line, /nonexistent/python, is not there" in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "failed" and "could not be started" in summary["failure"]
    started = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    pids = {e["pid"] for e in started if e["event"] == "process_start"}
    assert pids and pids == {e["pid"] for e in started if e["event"] == "process_exit"}
    for pid in pids:  # every process it started is gone (reaped: not even a zombie)
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
