"""Faults on a real bench: detection and recovery in sim time, a killed process restarted,
no tick lost, and a launcher killed with SIGKILL leaving readable files and no process.

One shared run (module fixture) carries an injected sun-sensor death (20 … 30 s) and a
declared kill of the sun-sensor process (33 s, restarted at 38 s).

The detection bound, from the DBC's cycle times: the sun record (SUN_SunAngles,
GenMsgCycleTime 1000 ms) is *failed* for the flight software once its last good record is
more than 3 cycles old (flightsw.drivers.judge), and with the sensor silent it steps on the
clock beacon (CLK_TimeSync, 1000 ms). The last record before a death at t₀ left at
t₀ − 1 s + 10 ms, so SAFE comes at the latest 3 cycles + 1 beacon period after t₀: 4 s.
A killed process dies between two frames (the bench holds the world before frame t₀ until
the signal is sent): its last record is the same, whatever the wall clock did.
"""

from __future__ import annotations

import csv
import json
import os
import select
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from flightsw.behaviours import Mode
from hil.launcher import Run
from hil.pytest_plugin import Bench
from hil.scenario import load

pytestmark = pytest.mark.system
DETECTION_BOUND_S = 3 * 1.0 + 1.0
NS = 1_000_000_000
SCENARIO = """
[run]
name = "faults"
duration_s = {duration}
seed = 3
deadline_ms = 1500
[[ball]]
name = "ball"
[[sail]]
name = "sail0"
theta_deg = -35.3
clock_offset_s = 1000.0
clock_drift_ppm = 20.0
[sail.fsw]
behaviour = "hold-theta"
theta_deg = -35.3
[outputs]
report = false
"""
KILL = """
[[fault]]
kind = "kill"
sail = "sail0"
process = "sunsensor"
restart = true
start_s = 33
end_s = 38
"""


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bench]:
    d = tmp_path_factory.mktemp("faults")
    (d / "faults.toml").write_text(SCENARIO.format(duration=45) + KILL)
    b = Bench(Run(load(d / "faults.toml"), d / "run"))
    b.inject({"kind": "dead", "sail": "sail0"}, at=20.0, until=30.0)
    try:
        yield b
    finally:
        b.stop()
        b.run.stop_all()


def test_sun_sensor_death_is_detected_within_the_bound(bench: Bench) -> None:
    fired = bench.await_event("fault_fired", within_sim_s=40.0, after_s=0.0, kind="dead")
    assert fired["sim_time_ns"] == 20_000_000_000 and fired["target"] == "sail0/sunsensor"
    assert bench.assert_mode("sail0", Mode.HOLD, after_s=15.0, within_sim_s=5.0) < 20.0
    t_safe = bench.assert_mode("sail0", Mode.SAFE, after_s=20.0,
                               within_sim_s=DETECTION_BOUND_S + 0.5)
    assert 1.0 < t_safe - 20.0 <= DETECTION_BOUND_S


def test_it_recovers_when_the_fault_clears(bench: Bench) -> None:
    cleared = bench.await_event("fault_cleared", within_sim_s=40.0, after_s=0.0, kind="dead")
    assert cleared["sim_time_ns"] == 30_000_000_000
    # the first record after the fault (exposure at 30 s, +10 ms latency) is fresh again
    t_hold = bench.assert_mode("sail0", Mode.HOLD, after_s=30.0, within_sim_s=2.0)
    assert 30.0 < t_hold <= 31.1


def test_a_killed_sensor_is_restarted_and_the_gap_recorded(bench: Bench) -> None:
    killed = bench.await_event("process_killed", within_sim_s=45.0, after_s=0.0)
    assert killed["name"] == "sail0-sunsensor" and killed["sim_time_ns"] == 33_000_000_000
    t_safe = bench.assert_mode("sail0", Mode.SAFE, after_s=33.0,
                               within_sim_s=DETECTION_BOUND_S + 0.5)
    assert 1.0 < t_safe - 33.0 <= DETECTION_BOUND_S
    r = bench.await_event("process_restart", within_sim_s=45.0, after_s=0.0)
    # restart due at 38 s; the world waited before frame 39 s until it was up
    assert r["up"] and r["old_exit_code"] == -signal.SIGKILL
    assert (r["down_since_ns"], r["sim_time_ns"], r["gap_ns"]) == (33 * 10**9, 39 * 10**9,
                                                                   6 * 10**9)
    t_back = bench.assert_mode("sail0", Mode.HOLD, after_s=39.0, within_sim_s=2.0)
    assert t_back <= 40.1


def test_no_tick_lost_and_the_faults_counted(bench: Bench) -> None:
    assert bench.wait_done() == 0
    out = bench.run.out
    rows = list(csv.DictReader((out / "telemetry.csv").open()))
    per_tick = Counter(int(r["sim_time_ns"]) for r in rows)
    assert sorted(per_tick) == [k * 10**9 for k in range(45)]
    assert set(per_tick.values()) == {2}  # sail and ball, every tick
    s = json.loads((out / "summary.json").read_text())
    assert s["faults"]["declared"] == 1 and s["faults"]["injected"] == 1
    assert s["faults"]["fired"] == 2 and s["faults"]["cleared"] == 2
    assert s["faults_fired"] == 2 and s["bus_fault_actions"] == 0  # no bus fault among them
    assert s["process_restarts"] == 1 and s["outcome"] == "finished"
    events = [json.loads(line) for line in (out / "events.jsonl").open()]
    kinds = [e["event"] for e in events]
    assert kinds.count("fault_fired") == 2 and kinds.count("fault_cleared") == 2
    assert kinds.count("run_end") == 1 and events[-1]["event"] == "run_end"
    assert (events[-1]["outcome"], events[-1]["sim_time_ns"]) == ("finished", 45 * 10**9)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][:1] != "Z"
    except OSError:
        return False


def test_sigkill_of_the_launcher_leaves_readable_files_and_no_process(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(SCENARIO.format(duration=100000))
    out = tmp_path / "run"
    launcher = subprocess.Popen([sys.executable, "-m", "hil", "run", str(tmp_path / "s.toml"),
                                 "--out", str(out), "--no-report"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
    pids: list[int] = []
    try:
        tele = out / "telemetry.csv"
        guard = time.monotonic() + 60.0
        rows = 0
        while rows < 60:  # 30 ticks of two bodies on file: the run is well under way
            assert time.monotonic() < guard, "the run did not get going in 60 s"
            with pytest.raises(subprocess.TimeoutExpired):
                launcher.wait(timeout=0.05)  # waits on the launcher (it must not exit)
            rows = tele.read_text().count("\n") - 1 if tele.exists() else 0
        os.killpg(launcher.pid, signal.SIGKILL)  # its own group: the launcher alone
        launcher.wait()
        events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
        pids = [e["pid"] for e in events if e["event"] in ("process_start", "arbiter_ready")]
        assert len(pids) == 6
        # every child had PR_SET_PDEATHSIG: the kernel kills them with the launcher
        for p in pids:  # a pidfd is readable once its process has gone
            try:
                fd = os.pidfd_open(p)
            except ProcessLookupError:
                continue
            try:
                select.select([fd], [], [], 10.0)
            finally:
                os.close(fd)
        assert not [p for p in pids if _alive(p)]
        lines = (out / "telemetry.csv").read_text().splitlines()
        body = lines[1:] if (out / "telemetry.csv").read_text().endswith("\n") else lines[1:-1]
        ticks = Counter(int(line.split(",")[0]) for line in body)
        assert len(ticks) >= 30 and sorted(ticks) == [k * 10**9 for k in range(len(ticks))]
        assert set(ticks.values()) == {2}
        assert events[-1]["event"] in ("run_start", "mode")  # no end: it was killed
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
            launcher.wait()
        for p in pids:  # only the PIDs this test's launcher started
            if _alive(p):
                os.kill(p, signal.SIGKILL)


FRAME_END = """
[run]
name = "frame-end"
duration_s = 20
seed = 5
deadline_ms = 1500
[[ball]]
name = "ball"
[[sail]]
name = "sail0"
theta_deg = 30.0
[sail.fsw]
behaviour = "hold-theta"
theta_deg = -35.3
[outputs]
report = false
[[fault]]
kind = "kill"
sail = "sail0"
process = "fsw"
restart = true
start_s = 5
end_s = 8
[[fault]]
kind = "stuck_dominant"
bus = "sail0"
start_s = 13
end_s = 16
"""


def test_a_frame_without_a_command_is_none_at_its_end_not_at_a_deadline(tmp_path: Path) -> None:
    """No flight software (killed 5 … 9 s) and no bus (stuck dominant 13 … 16 s): no turning
    command reaches the actuator, and it says NONE when the bus has delivered the frame to
    its end. The world never waits for its wall-clock deadline, and the sail does not turn.
    Run twice: the same bits, the backlog of commands after the bus fault included.
    """
    (tmp_path / "s.toml").write_text(FRAME_END)
    outs = []
    for i in range(2):
        b = Bench(Run(load(tmp_path / "s.toml"), tmp_path / f"run{i}"))
        try:
            assert b.wait_done() == 0
        finally:
            b.stop()
            b.run.stop_all()
        outs.append(tmp_path / f"run{i}")
    out = outs[0]
    s = json.loads((out / "summary.json").read_text())
    assert s["outcome"] == "finished" and s["missed_deadlines"] == 0
    rows = [r for r in csv.DictReader((out / "telemetry.csv").open()) if r["body"] == "sail0"]
    turning = {int(r["sim_time_ns"]) // 10**9: int(r["turning"]) for r in rows}
    assert sorted(turning) == list(range(20))  # a row every tick
    assert all(turning[k] for k in range(5))  # turning towards −35.3° before the faults
    # killed at 5 s, up again at 9 s (the world waited before frame 9 s): no command
    assert [turning[k] for k in range(5, 9)] == [0] * 4
    assert [turning[k] for k in range(13, 16)] == [0] * 3  # every node bus-off
    assert any(turning[k] for k in range(16, 20))  # and turning again once it clears
    for name in ("telemetry.csv", "can/sail0.log"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name


PAUSES = """
[run]
name = "pauses"
duration_s = 18
seed = 5
deadline_ms = 1000
[[ball]]
name = "ball"
[[sail]]
name = "sail0"
theta_deg = -30.0
[sail.fsw]
behaviour = "hold-theta"
theta_deg = -35.3
[outputs]
report = false
[[fault]]
kind = "pause"
sail = "sail0"
process = "sunsensor"
start_s = 4
end_s = 8
[[fault]]
kind = "pause"
sail = "sail0"
process = "actuator"
start_s = 11
end_s = 13
"""


def _run_to_the_end(tmp_path: Path, text: str
                    ) -> tuple[Path, dict[str, Any], list[dict[str, Any]]]:
    """Run scenario ``text`` to its end (status 0), every process reaped whatever
    happens; its run folder, summary and events."""
    (tmp_path / "s.toml").write_text(text)
    out = tmp_path / "run"
    b = Bench(Run(load(tmp_path / "s.toml"), out))
    try:
        assert b.wait_done() == 0
    finally:
        b.stop()
        b.run.stop_all()
    summary = json.loads((out / "summary.json").read_text())
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    return out, summary, events


def test_a_stopped_device_holds_up_only_the_answers_the_world_waits_for(
        tmp_path: Path) -> None:
    """SIGSTOP on the sun sensor (4 … 8 s): the bench tells its bus's arbiter, which goes
    on without the stopped node's answers and past its last promise, so no frame waits out
    the world's deadline. SIGSTOP on the actuator (11 … 13 s): the world waits for its
    turnings, which cannot come, so those frames miss their deadline; each miss is an
    event at its frame's sim time, and the world's log says what it waited for."""
    out, s, events = _run_to_the_end(tmp_path, PAUSES)
    assert [e["name"] for e in events if e["event"] == "process_paused"] == [
        "sail0-sunsensor", "sail0-actuator"]
    missed = [e for e in events if e["event"] == "deadline_missed"]
    assert s["missed_deadlines"] == sum(e["missed"] for e in missed) >= 1
    assert all(11 * NS <= e["sim_time_ns"] <= 13 * NS for e in missed), missed
    assert "missed waiting for sail0 actuator" in (out / "logs" / "world.log").read_text()
    rows = [r for r in csv.DictReader((out / "telemetry.csv").open()) if r["body"] == "sail0"]
    assert len(rows) == 18, "a row every tick"
    # the sun record stopped while the sensor was: the flight software saw it
    modes = [(e["sim_time_ns"], e["mode_name"]) for e in events if e["event"] == "mode"]
    assert any(4 * NS < t <= 9 * NS and m != "HOLD" for t, m in modes), modes


def test_a_device_stopped_past_zenohs_lease_comes_back_on_its_bus(tmp_path: Path) -> None:
    """The actuator stopped for three frames with the world's default deadline (5 s of wall
    time each): 15 s, past zenoh's 10-s lease, so the router drops its session and its
    liveliness token goes. Its local link stays open, so the arbiter keeps it on the bus
    (``tokens_lapsed``); before, it detached it, took its frames as from an unknown node,
    and every later frame missed its deadline until the run's end."""
    text = PAUSES.replace("deadline_ms = 1000\n", "").split("[[fault]]")[0] + """
[[fault]]
kind = "pause"
sail = "sail0"
process = "actuator"
start_s = 8
end_s = 11
"""
    out, s, events = _run_to_the_end(tmp_path, text)
    bus = s["buses"]["sail0"]
    assert bus["tokens_lapsed"] >= 1, "the pause did not outlast zenoh's lease"
    assert bus["nodes"]["actuator"]["rejected"] == {}
    missed = [e["sim_time_ns"] for e in events if e["event"] == "deadline_missed"]
    assert missed and all(8 * NS <= t <= 11 * NS for t in missed), missed
    rows = [r for r in csv.DictReader((out / "telemetry.csv").open()) if r["body"] == "sail0"]
    assert len(rows) == 18, "a row every tick"


def test_a_process_that_dies_while_starting_fails_the_run_even_in_the_restart_list(
        tmp_path: Path) -> None:
    """A sail's ``restart`` list brings back a process that dies during the run. One that
    dies before the run's first frame would only die again: the run fails at once, naming
    it and its exit code (before, it waited 120 s and said only that the sail was not up)."""
    (tmp_path / "s.toml").write_text(
        "[run]\nduration_s = 5\n[outputs]\nreport = false\n[[sail]]\nname = 'sail0'\n"
        "restart = ['fsw']\n[sail.fsw]\n"
        f"command = [{sys.executable!r}, '-c', 'import sys; sys.exit(3)']\n")
    out = tmp_path / "run"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "hil", "run", str(tmp_path / "s.toml"),
                           "--out", str(out)], capture_output=True, text=True, timeout=100)
    assert proc.returncode == 1, proc.stderr
    assert time.monotonic() - t0 < 60
    failure = json.loads((out / "summary.json").read_text())["failure"]
    assert "sail0-fsw" in failure and "code 3" in failure, failure
