"""The whole bench with every process real: hil run, the pytest plugin, the run folder.

Marked ``system``: each test starts an arbiter, a world, devices and flight software and
reaps them all, pass or fail.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import can
import pytest

from hil.pytest_plugin import Bench

pytestmark = pytest.mark.system
ROOT = Path(__file__).resolve().parent.parent
SINGLE = str(ROOT / "scenarios" / "single-sail.toml")
DEMO = str(ROOT / "scenarios" / "demo.toml")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it is gone for our purposes once reaped by its parent.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def test_flight_software_holds_theta_and_the_run_folder_is_complete(hil_bench) -> None:  # type: ignore[no-untyped-def]
    bench: Bench = hil_bench(SINGLE, "run.duration_s=160")
    # Found and held by the flight software's own measurement: −35.3° within half a step.
    t = bench.await_telemetry(lambda t: abs(t.body("sail0").theta_deg + 35.3) <= 0.26,
                              within_sim_s=150)
    assert t.body("sail0").sun_visible
    frames = bench.assert_can("sail0", 0x0B0, within_sim_s=5, count=3)
    assert all(m.dlc == 4 for m in frames)
    assert bench.run.arbiter is not None
    # Lockstep: every process of the run under SCHED_BATCH (no preemption on wake-up).
    assert {os.sched_getscheduler(p) for p in [bench.run.arbiter.pid, *(
        c.popen.pid for c in bench.run.children)]} == {os.SCHED_BATCH}
    assert bench.wait_done() == 0
    out = bench.run.out
    summary = json.loads((out / "summary.json").read_text())
    for key in ("sim_seconds", "wall_seconds", "realtime_factor", "processes", "buses",
                "missed_deadlines", "faults_fired", "estimate_errors"):
        assert key in summary
    assert summary["outcome"] == "finished" and summary["sim_seconds"] == 160.0
    assert summary["missed_deadlines"] == 0
    assert all(p["exit_code"] == 0 for p in summary["processes"])
    # Every process said what it refused; a clean run refused nothing.
    assert summary["malformed_payloads"] == 0
    assert all(p.get("malformed_payloads") == 0 for p in summary["processes"]
               if p["role"] in ("world", "device"))
    assert summary["buses"]["sail0"]["frames"] == 160 * 13  # the ICD's 13 frames a second
    # The clock and the actuator took the world's 160 ticks from their bus, not zenoh.
    assert summary["buses"]["sail0"]["ticks_relayed"] == 160
    # The actuator waits for a frame's end only until the frame's command comes: the
    # arbiter sent it the TIME events of the frames without one (before the flight
    # software's first command), not one a frame.
    act = summary["buses"]["sail0"]["nodes"]["actuator"]
    assert act["time_events"] <= 5, act
    errs = summary["estimate_errors"]["sail0"]
    assert errs["theta_deg"]["rms"] < 0.01 and errs["sun_distance_au"]["rms"] < 5e-3
    rows = (out / "telemetry.csv").read_text().splitlines()
    assert len(rows) == 1 + 160 * 2  # one row per body per tick
    # The candump log reads back with python-can and decodes with the DBC.
    log = list(can.LogReader(str(out / "can" / "sail0.log")))
    assert len(log) == 160 * 13
    dec = subprocess.run([sys.executable, "-m", "cantools", "decode",
                          str(ROOT / "devices" / "ants_sail.dbc")],
                         input=(out / "can" / "sail0.log").read_text(), capture_output=True,
                         text=True, timeout=60, check=True)
    assert "ACT_TurnCmd" in dec.stdout and "SUN_SunAngles" in dec.stdout
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    assert {e["event"] for e in events} >= {"process_start", "run_start", "process_exit"}
    # Resident memory of every process, sampled as it ran (the soak's figure).
    mem = list(csv.DictReader((out / "memory.csv").open()))
    names = {p["name"] for p in summary["processes"]} | {"arbiter", "launcher"}
    assert {r["process"] for r in mem} == names
    assert all(int(r["rss_kib"]) > 1000 for r in mem)
    assert set(summary["memory"]) == names
    assert all(m["first_kib"] <= m["max_kib"] >= m["last_kib"] for m in summary["memory"].values())


def test_real_time_mode_paces_the_world_and_dates_bus_frames_in_sim_time(hil_bench) -> None:  # type: ignore[no-untyped-def]
    bench: Bench = hil_bench(SINGLE, "run.duration_s=150", "run.time_mode=realtime",
                             "run.realtime_factor=20", "outputs.mcap=true")
    bench.await_telemetry(lambda t: t.sim_time_s >= 1, within_sim_s=30)  # every process up
    assert bench.run.arbiter is not None
    assert {os.sched_getscheduler(p) for p in [bench.run.arbiter.pid, *(
        c.popen.pid for c in bench.run.children)]} == {os.SCHED_OTHER}, "real time: default"
    assert bench.wait_done() == 0
    out = bench.run.out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "finished" and summary["sim_seconds"] == 150.0
    assert 15.0 <= summary["realtime_factor"] <= 20.5, "paced at 20x the wall clock"
    rows = (out / "telemetry.csv").read_text().splitlines()
    assert len(rows) == 1 + 150 * 2  # one row per body per tick
    # The buses run on the wall clock. Dated in sim time by the world's ticks, the flight
    # software's estimates meet the truth of their own frame: one matched to the frame
    # before or after would be off by a whole step (0.5°) wherever the sail turned, about
    # one frame in three while it holds θ.
    errs = summary["estimate_errors"]["sail0"]
    assert errs["theta_deg"] is not None and errs["theta_deg"]["n"] >= 10
    assert errs["theta_deg"]["max_abs"] < 0.01
    assert errs["sun_distance_au"]["rms"] < 5e-3
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    modes = [e["sim_time_ns"] for e in events if e["event"] == "mode"]
    assert modes and modes == sorted(modes) and 0 <= modes[0] and modes[-1] <= 150 * 10**9
    # The bus log is in sim seconds too (the run folder's promise), not the bus's wall
    # clock: beacon k goes out on the world's tick k, a few wall milliseconds after it.
    stamps = [(float(line.split()[0].strip("()")), line.split()[2].split("#")[0])
              for line in (out / "can" / "sail0.log").read_text().splitlines()]
    beacons = [t for t, ident in stamps if ident == "010"]
    assert len(beacons) == 150
    assert all(k <= t < k + 0.5 for k, t in enumerate(beacons)), beacons[:3]
    assert [t for t, _ in stamps] == sorted(t for t, _ in stamps)
    # And so are the MCAP's CAN log times; each message keeps its bus time.
    from hil.recording import iter_messages

    mcap = [(t_ns, f["timestamp_ns"]) for _, t_ns, f in iter_messages(
        out / "run.mcap", ["/can/sail0"]) if f["arbitration_id"] == 0x010]
    # (dated as they are written: one whose tick had not reached the recorder yet sits at
    # the end of the frame before, so within a frame of the candump log's, which waits)
    assert len(mcap) == 150
    assert all(abs(t_ns / 1e9 - b) < 1.0 for (t_ns, _), b in zip(mcap, beacons, strict=True))
    assert [b for _, b in mcap] == sorted(b for _, b in mcap)  # the bus times, rising


def test_real_time_devices_keep_the_icds_timing_so_the_flight_software_holds(hil_bench) -> None:  # type: ignore[no-untyped-def]
    # In real time a device sends each frame at the wall-clock instant of its sim time, so
    # on the bus each second goes as in the ICD, and as in lockstep: the clock's sync and
    # its follow-up, then the sun record 10 ms after the tick, then one turn command. Sent
    # as soon as made instead, the record raced the beacon: the flight software stepped
    # twice in some seconds, saw TIME_SKEW, and fell from HOLD to SEARCH and SAFE.
    # At 2x the sun record is due 5 ms of wall time after the tick, the follow-up about
    # 1 ms after the beacon here: room for a busy machine.
    bench: Bench = hil_bench(SINGLE, "run.duration_s=70", "run.time_mode=realtime",
                             "run.realtime_factor=2")
    assert bench.wait_done() == 0
    out = bench.run.out
    ids = [int(line.split()[2].split("#")[0], 16)
           for line in (out / "can" / "sail0.log").read_text().splitlines()]
    seconds: list[list[int]] = []  # the frames after each sync, up to the next
    for frame_id in ids:
        if frame_id == 0x010:
            seconds.append([])
        elif seconds:
            seconds[-1].append(frame_id)
    seconds = seconds[1:-1]  # whole seconds only
    assert len(seconds) >= 65

    def icd_order(s: list[int]) -> bool:
        return (0x011 in s and 0x240 in s and 0x0B0 in s
                and s.index(0x011) < s.index(0x240) < s.index(0x0B0))

    in_order = sum(icd_order(s) for s in seconds)
    one_turn = sum(s.count(0x0B0) == 1 for s in seconds)
    assert in_order >= 0.95 * len(seconds), f"{in_order} of {len(seconds)} seconds in order"
    assert one_turn >= 0.95 * len(seconds), f"{one_turn} of {len(seconds)} with one turn"
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    modes = [e["mode_name"] for e in events if e["event"] == "mode"]
    assert [m for m in modes if m != "BOOT"] == ["SEARCH", "HOLD"], modes
    skews = [e for e in events if e["event"] == "health" and "TIME_SKEW" in e["flag_names"]]
    assert not skews


def test_same_scenario_and_seed_give_byte_identical_outputs(tmp_path: Path) -> None:
    # Twice as the bench runs by default (every bus node on its local link), and once with
    # every node's frames on zenoh: how frames travel changes nothing on the wire.
    outs = []
    for i, transport in enumerate(("auto", "auto", "zenoh")):
        out = tmp_path / f"run{i}"
        subprocess.run([sys.executable, "-m", "hil", "run", DEMO, "--no-report", "--set",
                        "run.duration_s=25", "--out", str(out)], check=True, timeout=240,
                       stdin=subprocess.DEVNULL, capture_output=True,
                       env={**os.environ, "HIL_VCAN_TRANSPORT": transport})
        outs.append(out)
    for name in ("telemetry.csv", "can/slow.log", "can/fast.log"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name
        assert (outs[0] / name).read_bytes() == (outs[2] / name).read_bytes(), (
            f"{name}: zenoh transport")


def test_a_killed_process_is_reported_and_nothing_is_left_behind(hil_bench) -> None:  # type: ignore[no-untyped-def]
    bench: Bench = hil_bench(SINGLE, "run.duration_s=600")
    bench.await_telemetry(lambda t: t.sim_time_s >= 5, within_sim_s=30)
    fsw = next(c for c in bench.run.children if c.proc.role == "fsw")
    os.kill(fsw.popen.pid, signal.SIGKILL)
    assert bench.wait_done() == 1
    s = bench.run.summary
    assert s["outcome"] == "failed"
    assert "sail0-fsw" in s["failure"] and "code -9" in s["failure"]
    # the summary's sim time is as far as the truth went, not behind the death's
    died_at = float(s["failure"].split("at sim time ")[1].split(" s")[0])
    assert s["sim_seconds"] >= died_at
    pids = [c.popen.pid for c in bench.run.children]
    assert bench.run.arbiter is not None
    assert not any(_alive(p) for p in [*pids, bench.run.arbiter.pid])


def test_candump_from_a_run_folder_watches_the_live_bus(hil_bench) -> None:  # type: ignore[no-untyped-def]
    bench: Bench = hil_bench(SINGLE, "run.duration_s=100000")
    bench.await_telemetry(lambda t: t.sim_time_s >= 5, within_sim_s=30)
    cmd = [sys.executable, "-m", "hil.cli", "candump", "sail0", "--from", str(bench.run.out)]
    r = subprocess.run([*cmd, "-n", "26"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    ids = [ln.split()[2].split("#")[0] for ln in r.stdout.splitlines()]
    # 26 frames in a row of the ICD's 13 a second: each of the 13 ids twice.
    assert len(ids) == 26 and len(set(ids)) == 13
    assert all(ids.count(i) == 2 for i in ids)
    bench.stop()
    bench.wait_done()
    r = subprocess.run([*cmd, "-n", "1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "that run has ended" in r.stderr


@pytest.mark.parametrize(("to_group", "when", "sig"), [
    (False, "run_start", signal.SIGINT), (True, "run_start", signal.SIGINT),
    (True, "process_start", signal.SIGINT), (False, "run_start", signal.SIGTERM)],
    ids=["launcher", "terminal", "terminal-while-starting", "sigterm"])
def test_ctrl_c_stops_the_run_cleanly(tmp_path: Path, to_group: bool, when: str,
                                      sig: signal.Signals) -> None:
    # "terminal": a Ctrl-C on a terminal reaches the whole foreground process group, the
    # children with the launcher; a child that stopped for it is no process death.
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hil", "run", SINGLE, "--no-report", "--set",
                             "run.duration_s=100000", "--out", str(out)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=to_group)
    try:
        # Wait for the first frames of truth (a signal in the file system, not a sleep).
        events = out / "events.jsonl"
        deadline_lines = 0
        while deadline_lines == 0:
            if proc.poll() is not None:
                pytest.fail(f"hil run ended early: {proc.stderr.read() if proc.stderr else ''}")
            if events.exists() and f'"{when}"' in events.read_text():
                deadline_lines = 1
            else:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=0.2)  # wakes at once if it exits
        if to_group:
            os.killpg(proc.pid, sig)  # its own session: only what this test started
        else:
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "interrupted"
    if when == "process_start":  # the first device is up, the others are still coming
        assert summary["failure"] == "stopped by the user while starting"
    else:  # which signal it was, in words
        assert summary["failure"] == ("stopped by the user (SIGTERM)" if sig == signal.SIGTERM
                                      else "stopped by the user (Ctrl-C)")
    assert not any(_alive(p["pid"]) for p in summary["processes"])
    assert "stopped by the user" in err


@pytest.mark.parametrize(
    ("text", "fragment"),
    [("[[sail]]\nname='a'\nr_au=-2\n", "sail[0].r_au: got -2"),
     ("[run]\nduration_s='x'\n", "run.duration_s")],
)
def test_a_bad_scenario_exits_2_with_the_field(tmp_path: Path, text: str, fragment: str) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    r = subprocess.run([sys.executable, "-m", "hil", "run", str(bad), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=60,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 2
    assert fragment in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()
