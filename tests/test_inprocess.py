"""The whole bench in one process: world + device logic + wire model + flight software.

Checks behaviour against truth: the flight software finds the sun, holds θ with its own
measurement, the sail falls behind the ball as the paper's Fig. 4, and the run is
deterministic.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from devices.icd import dbc_path
from flightsw.behaviours import Mode
from flightsw.icd import Codec
from hil.inprocess import InProcessBench
from hil.scenario import load

SCENARIO = "scenarios/single-sail.toml"


@pytest.fixture(scope="module")
def bench() -> InProcessBench:
    b = InProcessBench(load(SCENARIO, ["run.duration_s=300"]))
    b.fsw[0].keep_steps = 400
    b.run()
    return b


def _along_track_m(truth, a: int, b: int) -> float:  # type: ignore[no-untyped-def]
    pa, pb = np.array(truth.bodies[a].pos_m), np.array(truth.bodies[b].pos_m)
    phase = math.atan2(pa[1], pa[0]) - math.atan2(pb[1], pb[0])
    return phase * float(np.linalg.norm(pb))


def test_flight_software_finds_the_sun_and_holds_theta(bench: InProcessBench) -> None:
    sail = [t.bodies[0] for t in bench.truths]
    # Edge-on at the start; the sun enters the sensor's ±60° after (90 − 60) / 0.5 steps.
    assert sail[0].theta_deg == 90.0 and not sail[0].sun_visible
    first_seen = next(i for i, s in enumerate(sail) if s.sun_visible)
    assert 55 <= first_seen <= 70
    # Then it servos to −35.3° within half a step (0.5°) and stays there.
    settled = [s.theta_deg for s in sail[150:]]
    assert all(abs(th + 35.3) <= 0.25 + 1e-9 for th in settled), settled[:5]
    assert bench.fsw[0].mode is Mode.HOLD


def test_estimates_match_truth(bench: InProcessBench) -> None:
    steps = [s for s in bench.fsw[0].steps if s.sun is not None and s.sun.valid]
    assert len(steps) > 100
    truth_by_sail_s = {}
    for t in bench.truths:
        truth_by_sail_s[t.sim_time_ns] = t.bodies[0]
    sail_ns = bench.devices[0]["clock"].clock.sail_ns
    errs = []
    for st in steps[-100:]:
        # The record's exposure time is sail time; map it back to the frame's truth.
        sim_ns = next(t for t in truth_by_sail_s if sail_ns(t) == st.sun.exposure_ns)
        errs.append(st.sun.theta_deg - truth_by_sail_s[sim_ns].theta_deg)
    assert abs(np.mean(errs)) < 0.01 and np.std(errs) < 0.02
    assert steps[-1].sun.sun_distance_au == pytest.approx(1.0, abs=2e-3)


def test_sail_falls_behind_the_ball(bench: InProcessBench) -> None:
    last = bench.truths[-1]
    assert last.bodies[1].name == "ball"
    assert _along_track_m(last, 0, 1) < -1.0
    assert last.bodies[0].lift_m_s2 < 0.0


def test_bus_traffic_per_second_is_the_icds(bench: InProcessBench) -> None:
    log = bench.buses[0].log
    ids = [m.arbitration_id for m in log if 100.0 <= m.timestamp < 200.0]
    # Per second: beacon pair, sun record, turn command, estimates, health, 4 heartbeats,
    # 2 status.
    assert len(ids) == 100 * 13
    assert bench.fsw[0].codec.e2e_errors == 0 and bench.fsw[0].codec.lost_frames == 0


def test_same_scenario_same_seed_same_bits() -> None:
    runs = []
    for _ in range(2):
        b = InProcessBench(load(SCENARIO, ["run.duration_s=40"]))
        b.run()
        runs.append(([t.pack() for t in b.truths],
                     [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in b.buses[0].log]))
    assert runs[0] == runs[1]


def test_the_optical_link_in_process_matches_photometry() -> None:
    """The optical-link scenario without processes: the leader's beacon seen by the
    follower's sun sensor, 10 flash frames a second, 4 W/sr over 1 km."""
    sc = load("scenarios/optical-link.toml", ["run.duration_s=4"])
    b = InProcessBench(sc)
    b.run()
    codec = Codec(dbc_path())
    follower = next(bus for bus in b.buses if bus.name == "follower")
    heads = [codec.decode(m) for m in follower.log if m.arbitration_id == 0x242]
    flashes = [codec.decode(m) for m in follower.log if m.arbitration_id == 0x243]
    assert len(heads) >= 30 and all(h.ok and h.signals["FlashCount"] == 1 for h in heads)
    assert all(f.ok for f in flashes) and len(flashes) == len(heads)
    for f in flashes:
        assert f.signals["Irradiance_dBWm2"] == pytest.approx(10 * math.log10(4e-6), abs=0.1)


def test_command_line_runs_a_scenario_and_refuses_a_bad_one(
        capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from hil.inprocess import main

    assert main([SCENARIO, "--set", "run.duration_s=20", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sim_seconds"] == 20.0 and out["group"] is None  # one sail: no swarm
    assert set(out["modes"]) == set(out["link"]) == {"sail0"}
    assert out["link"]["sail0"]["decoded"] == 0  # no firefly link on this scenario
    assert main([SCENARIO, "--set", "run.duration_s=-1"]) == 2
    assert "run.duration_s: got -1" in capsys.readouterr().err


def test_the_back_head_sees_a_beacon_behind_the_sail() -> None:
    """The leader 1 km behind the follower (edge-on, its sensor looking ahead along t̂):
    the front head sees nothing; with ``back_flash`` the back head (x = −e1, y = e2,
    z = −e3) sees the beacon on its axis at 4 W/sr over 1 km, on SUN_BackFlash…; without
    it there is no back record at all."""
    over = ["run.duration_s=4", "sail.1.phase_deg=-3.8300e-7"]
    codec = Codec(dbc_path())
    for back in (True, False):
        b = InProcessBench(load("scenarios/optical-link.toml",
                                [*over, f"sail.0.sunsensor.back_flash={str(back).lower()}"]))
        b.run()
        log = next(bus for bus in b.buses if bus.name == "follower").log
        front = [codec.decode(m) for m in log if m.arbitration_id == 0x242]
        assert len(front) >= 30 and all(h.signals["FlashCount"] == 0 for h in front)
        heads = [codec.decode(m) for m in log if m.arbitration_id == 0x244]
        flashes = [codec.decode(m) for m in log if m.arbitration_id == 0x245]
        if not back:
            assert not heads and not flashes
            continue
        assert len(heads) == len(front) and all(h.ok and h.signals["FlashCount"] == 1
                                                for h in heads)
        assert all(f.ok for f in flashes) and len(flashes) == len(heads)
        for f in flashes:
            assert f.signals["Irradiance_dBWm2"] == pytest.approx(10 * math.log10(4e-6),
                                                                  abs=0.1)
            assert abs(f.signals["Alpha_deg"]) < 0.1 and abs(f.signals["Beta_deg"]) < 0.1
        fsw = b.fsw[0]
        assert fsw.back_flashes.records == len(heads) and fsw.back_flashes.dropped == 0


def test_firefly_link_at_20_hz_loses_no_frame_and_halves_the_symbol() -> None:
    """scenarios/firefly.toml's three sails with flash frames at 20 Hz: every record the
    sensors send reaches each decoder in order (none dropped as late), the senders'
    symbols measure 150 ms in the receivers' clocks (to their clocks' drift), and every
    sail decodes both others' hellos."""
    b = InProcessBench(load("scenarios/firefly.toml",
                            ["run.duration_s=120", "sail.*.fsw.firefly_frame_rate_hz=20"]))
    b.run()
    for i, fsw in enumerate(b.fsw):
        ff = fsw.firefly
        assert ff is not None
        records = b.devices[i]["sunsensor"].flash_records
        assert records >= 20 * 110
        assert ff.decoder.counters.frames == fsw.flashes.records >= records - 1
        heard = {r.msg.src for _, r in fsw.link_rx}
        assert heard == {1, 2, 3} - {i + 1}, (i, heard)
        for _, r in fsw.link_rx:
            assert r.symbol_ns == pytest.approx(150e6, rel=200e-6)


@pytest.mark.system
def test_the_real_bench_carries_the_same_frames_one_quantum_per_answer_later(
        tmp_path: Path) -> None:
    # The same scenario on the real bench (every process, zenoh, the arbiter's lockstep):
    # every frame the same and in the same order as in process. Only the time of answers
    # differs: in process a node answers the instant a frame ends, on the bench its answer
    # enters the wire at the next lockstep quantum (bus.lockstep_quantum_us), once per link
    # of a chain (beacon → follow-up → the flight software's heartbeat: two).
    overrides = ["run.duration_s=40", "sail.0.theta_deg=-20"]
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "hil", "run", SCENARIO, "--no-report",
                           "--out", str(out), *(f"--set={o}" for o in overrides)],
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    sc = load(SCENARIO, overrides)
    b = InProcessBench(sc)
    b.run()
    here = [m for m in b.buses[0].log if not m.is_error_frame]
    there = list(can.LogReader(str(out / "can" / "sail0.log")))
    assert [(m.arbitration_id, bytes(m.data)) for m in here] == \
           [(m.arbitration_id, bytes(m.data)) for m in there]
    quantum_ns = int(sc.data["bus"]["lockstep_quantum_us"]) * 1000
    late = [round(t.timestamp * 1e9) - round(h.timestamp * 1e9)
            for h, t in zip(here, there, strict=True)]
    assert min(late) >= 0 and max(late) <= 2 * quantum_ns
    assert sum(x > 0 for x in late) > len(late) // 4  # the answers: the difference is real
