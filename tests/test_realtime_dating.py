"""Real time: the bench dates the buses' frames (wall clock) in sim time by the world's ticks.

Unit tests of the launcher's dating with hand-made ticks, estimates and truths: a tick is
dated by when the world sent it (its attachment), and an estimate that reaches the bench
before the tick of its frame waits for it.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import can
import pytest

from devices.icd import load_database
from envsim.wire import tick_sent_at, tick_sent_at_of
from hil.launcher import Events, Run
from hil.scenario import load

ROOT = Path(__file__).resolve().parent.parent
SINGLE = ROOT / "scenarios" / "single-sail.toml"
SEC = 1_000_000_000
AU_M = 1.495978707e11
T0 = 7 * SEC  # CLOCK_MONOTONIC when the world sent tick 0 (any value)
WALL_FRAME = SEC // 20  # a 1-s frame at 20× the wall clock


@pytest.fixture
def run(tmp_path: Path) -> Iterator[Run]:
    run = Run(load(SINGLE, ["run.time_mode=realtime", "run.realtime_factor=20"]),
              tmp_path / "run")
    db = load_database()
    run._fsw_estimates = db.get_message_by_name("FSW_Estimates")
    run._fsw_ranging = db.get_message_by_name("FSW_Ranging")
    run._au_m = AU_M
    run.out.mkdir(parents=True)
    run.events = Events(run.out / "events.jsonl")
    run._rt_origin_ns = 0  # bus time 0 is CLOCK_MONOTONIC 0
    for k in range(4):  # the sail turns half a degree a frame: frame k's θ is 10 + k/2
        run.truth_by_time[k * SEC] = SimpleNamespace(
            sim_time_ns=k * SEC, bodies=[SimpleNamespace(name="sail0", theta_deg=10 + k / 2,
                                                         pos_m=(2 * AU_M, 0.0, 0.0))])
    yield run
    run.events.close()


def _estimate(run: Run, theta_deg: float, mono_ns: int) -> can.Message:
    data = run._fsw_estimates.encode({
        "Crc": 0, "Counter": 0, "Mode": 1, "ThetaEst_deg": theta_deg, "SunDistEst_AU": 2.0,
        "LastTurn": 0, "ThetaValid": 1, "DistValid": 1, "Behaviour": 0})
    return can.Message(arbitration_id=run._fsw_estimates.frame_id, data=data,
                       is_extended_id=False, timestamp=mono_ns / 1e9)


def _theta_errors(run: Run) -> tuple[int, float]:
    st = run.theta_errors["sail0"].summary()
    assert st is not None
    return int(st["n"]), float(st["max_abs"])


def test_a_tick_carries_when_the_world_sent_it() -> None:
    assert tick_sent_at_of(tick_sent_at(123_456_789_012)) == 123_456_789_012
    assert tick_sent_at_of(None) is None, "a lockstep tick carries none"
    assert tick_sent_at_of(b"\x00" * 7) is None


def test_an_estimate_that_reaches_the_bench_before_its_frames_tick_waits_for_it(
        run: Run) -> None:
    run._date_tick(0, T0)
    # Frame 1's estimate, on the bus 3 ms after the world sent tick 1, reaches the bench
    # before the tick does (the tick's receiver was busy): it waits.
    run._on_estimates("sail0", _estimate(run, 10.5, T0 + WALL_FRAME + 3_000_000))
    assert "sail0" not in run.theta_errors
    # Tick 1 comes, dated by its sending: the estimate is still after the last tick.
    run._date_tick(SEC, T0 + WALL_FRAME)
    assert "sail0" not in run.theta_errors
    # An estimate of frame 0 that was on the bus before tick 1 is dated at once.
    run._on_estimates("sail0", _estimate(run, 10.0, T0 + WALL_FRAME - 1_000_000))
    assert _theta_errors(run) == (1, 0.0)
    # Tick 2 dates the one that waited into frame 1, against frame 1's truth (10.5°, where
    # frame 0's would be 10.0° and frame 2's 11.0°).
    run._date_tick(2 * SEC, T0 + 2 * WALL_FRAME)
    n, worst = _theta_errors(run)
    assert n == 2 and worst < 1e-9


def test_the_estimates_after_the_last_tick_are_dated_in_its_frame_at_the_end(
        run: Run) -> None:
    run._date_tick(0, T0)
    run._date_tick(3 * SEC, T0 + 3 * WALL_FRAME)  # the last tick of the run
    run._on_estimates("sail0", _estimate(run, 11.5, T0 + 3 * WALL_FRAME + 2_000_000))
    assert "sail0" not in run.theta_errors
    run._date_the_rest()
    n, worst = _theta_errors(run)
    assert n == 1 and worst < 1e-9


def test_a_tick_without_its_sending_time_is_dated_when_it_reached_the_bench(
        run: Run) -> None:
    run._date_tick(0, None)
    assert len(run._tick_mono) == 1 and run._tick_mono[0] > 0


def test_bus_log_frames_are_dated_by_the_ticks_even_where_the_world_fell_behind(
        run: Run) -> None:
    written: list[str] = []
    run.recorder = SimpleNamespace(  # type: ignore[assignment]
        can_lines=lambda channel, lines: written.extend(lines))
    ms = 1_000_000

    def frame(mono_ns: int) -> list[tuple[int, int, bytes, int, int]]:
        return [(mono_ns, 0x010, b"\x00" * 6, 6, 0)]  # bus time = CLOCK_MONOTONIC here

    run._date_tick(0, T0)
    run._write_can("sail0", frame(T0 + 1 * ms))  # after the last tick we have: it waits
    assert written == []
    # The world sends tick 1 40 ms late (it fell behind); a frame 20 ms after tick 1 was
    # due is still in frame 0: the end of it, not 0.4 s into frame 1 as the schedule says.
    run._write_can("sail0", frame(T0 + WALL_FRAME + 20 * ms))
    run._date_tick(SEC, T0 + WALL_FRAME + 40 * ms)
    run._write_can("sail0", frame(T0 + WALL_FRAME + 41 * ms))  # frame 1's: it waits
    assert [line.split()[0] for line in written] == ["(0.020000)", "(0.999999)"]
    run._flush_can_pending()  # the end: what waits is dated by the last tick
    assert [line.split()[0] for line in written] == ["(0.020000)", "(0.999999)", "(1.020000)"]
