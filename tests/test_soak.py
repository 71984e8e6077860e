"""hil.soak: memory trends and lost ticks, on run folders written by hand."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from hil.soak import FLAT_SHARE, MONTH_S, analyse, main, memory_trends


def _run_dir(tmp: Path, leak_kib_per_h: float, drop_tick: int | None = None) -> Path:
    d = tmp / "run"
    d.mkdir()
    rows = ["wall_s,sim_time_ns,process,rss_kib"]
    for k in range(0, 49):  # every half hour for a simulated day
        t_s = k * 1800
        warm = 20_000 if k > 0 else 5_000  # a start-up jump the fit must not count
        rows.append(f"{k},{t_s * 10**9},world,{warm + round(leak_kib_per_h * t_s / 3600)}")
        rows.append(f"{k},{t_s * 10**9},sail0-fsw,30000")
    (d / "memory.csv").write_text("\n".join(rows) + "\n")
    tele = ["sim_time_ns,body"]
    for k in range(10):
        for body in ("sail0", "ball"):
            if not (k == drop_tick and body == "ball"):
                tele.append(f"{k * 10**9},{body}")
    (d / "telemetry.csv").write_text("\n".join(tele) + "\n")
    (d / "summary.json").write_text(json.dumps({"outcome": "finished", "sim_seconds": 10.0,
                                                "realtime_factor": 50.0, "frames": 10}))
    return d


def test_a_flat_run_is_flat_and_the_start_up_jump_does_not_count(tmp_path: Path) -> None:
    a = analyse(_run_dir(tmp_path, 0.0))
    assert a["all_flat"] and a["ticks_lost"] == 0 and a["frames"] == 10
    world = next(m for m in a["memory"] if m["process"] == "world")  # type: ignore[attr-defined]
    assert world["first_kib"] == 5000 and world["last_kib"] == 20000
    assert world["growth_kib_per_h"] == 0.0
    assert main([str(tmp_path / "run")]) == 0


def test_a_leak_is_measured_and_a_lost_tick_counted(tmp_path: Path) -> None:
    # 10 % of 20 MiB over a month is flat's limit; leak three times that
    leak = 3 * FLAT_SHARE * 20_000 / (MONTH_S / 3600)
    a = analyse(_run_dir(tmp_path, leak, drop_tick=4))
    world = next(m for m in a["memory"] if m["process"] == "world")  # type: ignore[attr-defined]
    assert abs(world["growth_kib_per_h"] - leak) < 0.01 * leak and not world["flat"]
    assert a["ticks_lost"] == 1 and not a["all_flat"]
    assert main([str(tmp_path / "run")]) == 1


@pytest.mark.parametrize(("leak_kib_per_h", "verdict", "status"), [
    (100.0, "growing", 1),  # 1.2 MiB over the fitted 12 h
    (3 * FLAT_SHARE * 20_000 / (MONTH_S / 3600), "too short to tell", 0),  # 100 KiB
])
def test_a_day_tells_a_leak_only_past_one_allocator_step(
        tmp_path: Path, leak_kib_per_h: float, verdict: str, status: int) -> None:
    a = analyse(_run_dir(tmp_path, leak_kib_per_h))
    world = next(m for m in a["memory"] if m["process"] == "world")  # type: ignore[attr-defined]
    assert not world["flat"] and world["verdict"] == verdict
    assert a["growing"] == (["world"] if status else [])
    assert main([str(tmp_path / "run")]) == status


def test_one_step_late_in_a_short_soak_is_not_called_a_leak(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # what a 6-hour soak of scenarios/soak.toml showed: the arbiter flat for hours, then
    # one step of 252 KiB at 5 h (a least-squares slope of 120 KiB/h: 40 % a month)
    d = tmp_path / "run"
    d.mkdir()
    rows = ["wall_s,sim_time_ns,process,rss_kib,shmem_kib"]
    for k in range(73):
        t_s = k * 300
        rows.append(f"{k},{t_s * 10**9},arbiter,{212_924 + (252 if t_s >= 18_000 else 0)},0")
    (d / "memory.csv").write_text("\n".join(rows) + "\n")
    (d / "telemetry.csv").write_text("sim_time_ns,body\n0,sail0\n1000000000,sail0\n")
    (d / "summary.json").write_text(json.dumps({"outcome": "finished", "sim_seconds": 2.0,
                                                "realtime_factor": 50.0, "frames": 2}))
    (t,) = analyse(d)["memory"]  # type: ignore[misc]
    assert not t["flat"] and t["month_growth_share"] > FLAT_SHARE
    assert t["verdict"] == "too short to tell" and t["late_growth_kib"] < 1024
    assert main([str(d)]) == 0
    out = capsys.readouterr().out
    assert "arbiter: grew" in out and "a longer soak tells" in out


def test_trends_fit_the_second_half_only() -> None:
    rows = [{"sim_time_ns": str(t * 10**9), "process": "p", "rss_kib": str(k)}
            for t, k in [(0, 100), (10, 900), (20, 1000), (30, 1000), (40, 1000)]]
    (t,) = memory_trends(rows)
    assert t.growth_kib_per_h == 0.0 and t.max_kib == 1000 and t.samples == 5


def test_not_a_run_folder_exits_2(tmp_path: Path) -> None:
    assert main([str(tmp_path)]) == 2


def test_a_shared_memory_segment_mapped_late_is_not_growth() -> None:
    # zenoh's shared-memory pool (16 MiB), touched once late in a run: resident memory
    # steps up by it, private memory (resident less shared) does not.
    rows = []
    for k in range(0, 49):
        t_s = k * 1800
        shmem = 16_384 if k >= 40 else 24
        rows.append({"sim_time_ns": str(t_s * 10**9), "process": "arbiter",
                     "rss_kib": str(160_000 + shmem), "shmem_kib": str(shmem)})
    (trend,) = memory_trends(rows)
    assert trend.flat and trend.growth_kib_per_h == 0.0
    assert trend.first_kib == trend.last_kib == 160_000
    without = [{k: v for k, v in r.items() if k != "shmem_kib"} for r in rows]
    assert not memory_trends(without)[0].flat  # as resident memory, it would look like a leak


def test_a_run_still_going_is_read_up_to_its_last_whole_frame(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _run_dir(tmp_path, 0.0)
    (d / "summary.json").unlink()  # running, or killed: no summary yet
    (d / "scenario.toml").write_text("[run]\nframe_ms = 1000\nduration_s = 172800.0\n")
    with (d / "telemetry.csv").open("a") as fh:
        fh.write(f"{10 * 10**9},sail0\n")  # frame 10: its ball row not yet written
        fh.write(f"{11 * 10**9},sa")  # and a line cut short
    a = analyse(d)
    assert a["frames"] == 10 and a["ticks_lost"] == 0
    assert str(a["outcome"]).startswith("no summary.json yet")
    assert a["sim_seconds"] == 24 * 3600.0  # the last memory sample's sim time
    assert a["realtime_factor"] == 24 * 3600.0 / 48  # … over its wall time
    # half of its two days done in 48 wall s: the rest takes 48 s more at that rate
    assert a["duration_s"] == 172800.0 and a["wall_left_s"] == 48.0
    assert main([str(d)]) == 0
    assert "50.0 % of its 172,800 sim s; if it is still going, the rest takes 48 s" in (
        capsys.readouterr().out)


def test_a_run_still_going_is_as_far_as_its_telemetry_not_its_last_memory_sample(
        tmp_path: Path) -> None:
    # memory.csv is sampled every 5 s of wall time: early in a run (or in a short one) its
    # last sample is far behind the telemetry, and the rate and time left with it.
    d = tmp_path / "run"
    d.mkdir()
    (d / "memory.csv").write_text("wall_s,sim_time_ns,process,rss_kib\n"
                                  "0.0,0,world,1000\n1.0,1000000000,world,1000\n")
    (d / "telemetry.csv").write_text("sim_time_ns,body\n" + "".join(
        f"{k * 10**9},sail0\n{k * 10**9},ball\n" for k in range(10)))
    (d / "scenario.toml").write_text("[run]\nframe_ms = 1000\nduration_s = 20.0\n")
    (d / "events.jsonl").write_text(json.dumps({"event": "run_start", "sim_time_ns": 0,
                                                "wall_time": 1000.0}) + "\n")
    os.utime(d / "telemetry.csv", (1005.0, 1005.0))  # its last write, 5 s after the start
    a = analyse(d)
    assert (a["frames"], a["ticks_lost"], a["sim_seconds"]) == (10, 0, 10.0)
    assert a["realtime_factor"] == 2.0 and a["wall_left_s"] == 5.0


def test_a_finished_run_has_no_time_left(tmp_path: Path) -> None:
    d = _run_dir(tmp_path, 0.0)
    (d / "scenario.toml").write_text("[run]\nduration_s = 10.0\n")
    a = analyse(d)
    assert a["duration_s"] == 10.0 and a["wall_left_s"] is None


def test_a_killed_run_with_a_frame_missing_counts_it(tmp_path: Path) -> None:
    d = _run_dir(tmp_path, 0.0)
    (d / "summary.json").unlink()
    lines = (d / "telemetry.csv").read_text().splitlines(keepends=True)
    (d / "telemetry.csv").write_text("".join(ln for ln in lines
                                             if not ln.startswith(f"{3 * 10**9},")))
    a = analyse(d)  # no scenario.toml: frames of 1 s
    assert a["frames"] == 10 and a["ticks_lost"] == 1
    assert main([str(d)]) == 1


def test_an_interrupted_run_whose_telemetry_passed_its_summary_loses_nothing(
        tmp_path: Path) -> None:
    d = _run_dir(tmp_path, 0.0)
    # Ctrl-C: the summary counts the frames of the world's last status (7); telemetry has 10
    (d / "summary.json").write_text(json.dumps({"outcome": "interrupted", "sim_seconds": 7.0,
                                                "realtime_factor": 50.0, "frames": 7}))
    a = analyse(d)
    assert a["frames"] == 10 and a["ticks_lost"] == 0
    assert main([str(d)]) == 0


def test_memory_over_time_is_each_process_at_evenly_spread_sim_times(tmp_path: Path) -> None:
    from hil.soak import memory_over_time

    leak = 100.0  # KiB per sim hour, over a simulated day
    a = analyse(_run_dir(tmp_path, leak))
    over = a["memory_over_time"]
    assert over["sim_s"] == [k * 4 * 3600.0 for k in range(7)]  # type: ignore[index]
    world = over["private_kib"]["world"]  # type: ignore[index]
    assert world[0] == 5_000  # the start-up sample
    assert world[1:] == [20_000 + round(leak * k * 4) for k in range(1, 7)]
    # A process first sampled late has no figure before that
    rows = [{"sim_time_ns": str(t * 10**9), "process": p, "rss_kib": "10"}
            for t, p in [(0, "a"), (50, "a"), (100, "a"), (60, "late"), (100, "late")]]
    assert memory_over_time(rows, 3)["private_kib"] == {"a": [10, 10, 10],
                                                        "late": [None, None, 10]}
    assert memory_over_time([]) == {"sim_s": [], "private_kib": {}}


def test_telemetry_without_its_time_column_is_refused(tmp_path: Path) -> None:
    d = _run_dir(tmp_path, 0.0)
    (d / "telemetry.csv").write_text("body,x_m\nsail0,1.0\n")
    assert main([str(d)]) == 2
