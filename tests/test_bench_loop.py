"""The loop benchmark's scenarios (``python -m hil.bench loop --devices basic|all``), one
short run of it with every device on, every process real, and its zenoh round-trip
reference."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import pytest

from hil.bench import (
    LOOP_DEVICES,
    _cpu_by_stage,
    _loop_scenario,
    local_round_trip_us,
    loop_figures,
    zenoh_round_trip_us,
)
from hil.scenario import DEVICE_KINDS, load

AU_M = 149_597_870_000.0


def _load(tmp_path: Path, text: str):  # type: ignore[no-untyped-def]
    path = tmp_path / "loop.toml"
    path.write_text(text)
    return load(path)


def test_basic_sails_carry_the_bench_issues_three_devices(tmp_path: Path) -> None:
    sc = _load(tmp_path, _loop_scenario(4, 60.0))
    assert [s["name"] for s in sc.sails] == ["s0", "s1", "s2", "s3"]
    for s in sc.sails:
        assert sorted(s["devices"]) == ["actuator", "clock", "sunsensor"]
        assert s["fsw"]["theta_deg"] == -35.3
        assert not s["fsw"]["firefly"] and not s["fsw"]["stereo_track"]


def test_all_devices_sails_carry_every_device_and_use_them(tmp_path: Path) -> None:
    sc = _load(tmp_path, _loop_scenario(3, 30.0, "all"))
    assert sc.data["run"]["duration_s"] == 30.0
    for i, s in enumerate(sc.sails):
        assert sorted(s["devices"]) == sorted(DEVICE_KINDS)
        assert s["fsw"]["firefly"] and s["fsw"]["stereo_track"]
        assert s["fsw"]["firefly_hello_s"] == 30.0
        # 1 km apart along the orbit, the first 1 km ahead of the ball
        along_m = math.radians(s["phase_deg"]) * AU_M
        assert along_m == pytest.approx(1000.0 * (i + 1), rel=1e-9)


def test_an_unknown_device_set_is_refused() -> None:
    with pytest.raises(ValueError, match="devices: got 'some'; expected one of basic, all"):
        _loop_scenario(1, 10.0, "some")


def test_every_device_kind_has_a_label_in_the_cpu_table() -> None:
    cpu = {f"s0-{kind}": 1.0 for kind in DEVICE_KINDS}
    labels = _cpu_by_stage({**cpu, "s0-fsw": 1.0, "world": 1.0, "arbiter": 1.0})
    assert len(labels) == len(DEVICE_KINDS) + 3
    assert all(" " in label for label in labels)  # described, never a bare process kind
    assert set(LOOP_DEVICES["all"]) == set(DEVICE_KINDS)


@pytest.mark.system
def test_the_all_devices_loop_runs_every_device_process(tmp_path: Path) -> None:
    r = loop_figures(1, 5.0, tmp_path, devices="all")
    assert r["status"] == 0
    assert r["sim_seconds"] == 5.0
    assert r["missed_deadlines"] == 0
    assert r["devices"] == list(LOOP_DEVICES["all"])
    assert r["target"] is None  # the sensor issue's target is for 10 sails
    assert r["in_process"] is None  # the in-process bench has no stereo rig or shutters
    for label in ("device: LED array", "device: stereo camera rig", "device: shutter bank",
                  "device: sun sensor", "device: attitude actuator", "device: sail clock"):
        assert r["cpu_ms_per_frame"][label] > 0.0, label
        # every device wakes at least once a frame: the world's tick or its images
        assert r["scheduled_in_per_sail_frame"][label] >= 1.0, label
        assert r["cpu_wait_ms_per_frame"][label] >= 0.0, label
    assert r["realtime_factor"] > 0.0


def test_the_scheduler_counts_a_process_s_wake_ups_and_its_cpu() -> None:
    import threading

    from hil.launcher import process_schedstat

    before = process_schedstat(os.getpid())
    assert before is not None
    woke, done = threading.Event(), threading.Event()

    def waker() -> None:  # sleeps and wakes 50 times, then lives on until measured
        for _ in range(50):
            done.wait(0.001)
        woke.set()
        done.wait()

    t = threading.Thread(target=waker)
    t.start()
    woke.wait()
    after = process_schedstat(os.getpid())  # (a thread that has ended no longer counts)
    done.set()
    t.join()
    assert after is not None
    cpu, wait, slices = (a - b for a, b in zip(after, before, strict=True))
    assert cpu > 0.0 and wait >= 0.0
    assert slices >= 50, "each wake-up puts the thread on a CPU once"
    assert process_schedstat(2**22 + 7) is None  # no such process


@pytest.mark.system
@pytest.mark.parametrize("measure", [zenoh_round_trip_us, local_round_trip_us],
                         ids=["zenoh", "local-link"])
def test_the_round_trip_reference_measures_every_ping(measure: Any) -> None:
    rtt = measure(200)
    assert rtt["n"] == 200
    # a round trip between two processes takes some µs, and never less than nothing
    assert 1.0 < rtt["p50_us"] <= rtt["p99_us"] < 5e6


def _figures(sails: int, rate: float, target: float | None) -> dict[str, object]:
    return {"sails": sails, "devices": list(LOOP_DEVICES["all"]), "realtime_factor": rate,
            "wall_ms_per_frame": 1e3 / rate, "missed_deadlines": 0, "target": target,
            "cpu_cores_used": 1.9, "others_busy": 0.01,
            "cpu_ms_per_frame": {"world (physics, rendering, truth)": 50.0,
                                 "device: stereo camera rig": 80.0}}


def test_the_render_benchmark_judges_the_all_devices_loop_by_its_target() -> None:
    from envsim.bench import _loop_report

    text = _loop_report(_figures(10, 3.5, 100.0))
    assert "3.5× real time" in text and "(target ≥ 100×: NOT met)" in text
    assert text.index("stereo camera rig") < text.index("world")  # the costliest first
    assert "(target ≥ 100×: met)" in _loop_report(_figures(10, 120.0, 100.0))
    assert "target" not in _loop_report(_figures(2, 8.0, None))


def test_the_render_benchmark_refuses_an_empty_loop(capsys: pytest.CaptureFixture[str]) -> None:
    from envsim.bench import main

    with pytest.raises(SystemExit) as exc:
        main(["render", "--loop-sails", "0"])
    assert exc.value.code == 2
    assert "--loop-sails must be ≥ 1" in capsys.readouterr().err


@pytest.mark.parametrize(("args", "said"), [
    (["loop", "--sails", "0"], "--sails: expected a value > 0, got 0"),
    (["loop", "--sails", "1,x"], "--sails: expected an integer, got 'x'"),
    (["loop", "--duration", "-5"], "--duration: expected a value > 0, got -5"),
    (["can", "--nodes", "0"], "--nodes: expected a value > 0, got 0"),
    (["can", "--loads", "0.5,half"], "--loads: expected a number, got 'half'"),
])
def test_the_benchmarks_refuse_bad_arguments_before_starting_anything(
        args: list[str], said: str, capsys: pytest.CaptureFixture[str]) -> None:
    from hil.bench import main

    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2
    assert said in capsys.readouterr().err
