"""Soak figures of a run: is memory flat, and was any tick lost?

``python -m hil.soak RUN_DIR [--json]`` reads the run's ``memory.csv`` (resident and shared
memory of every process, sampled by the launcher every few wall seconds), ``telemetry.csv``
and ``summary.json``, and prints per process its private memory (resident less shared) at
the start, at the end and at most,
and its growth in KiB per simulated hour, fitted (least squares) over the run's second half
so that start-up and warm-up (caches filling, the first images) do not count. A process is
*flat* when that growth would add less than ``FLAT_SHARE`` of its memory over a simulated
month; *growing* when it would add more and it added at least ``STEP_KIB`` over the fitted
half; else it cannot tell (``?``): a short soak sees one step of the allocator (a few
hundred KiB, once) as a trend, and a month's soak tells it from a leak. Then each
process's private memory at a few sim times spread over the run: its memory over time.
Ticks: telemetry must have one row per body per frame, every frame
(read line by line: a simulated month of it is gigabytes).

Run a soak with ``hil run scenarios/soak.toml`` (4 sails, a simulated month; shorten it
with ``--set run.duration_s=…``), then this on its folder — or on the folder of a soak
still going (or killed), to see its figures so far, the share of its duration done and the
wall time the rest takes at its rate so far.
"""

from __future__ import annotations

import argparse
import bisect
import csv
import json
import math
import sys
import tomllib
from array import array
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

MONTH_S = 30 * 86_400
FLAT_SHARE = 0.10  # growth over a month below this share of the memory: flat
# Less fitted growth than this over the second half does not tell a leak: a 6-hour soak saw
# the arbiter's private memory flat for hours, then one step of 252 KiB, read as 40 % a month.
STEP_KIB = 1024
HOUR_S = 3600.0
OVER_TIME_POINTS = 7  # columns of the memory-over-time table


@dataclass(frozen=True)
class MemoryTrend:
    """One process's resident memory over a run (KiB; growth per simulated hour)."""

    process: str
    samples: int
    first_kib: int
    last_kib: int
    max_kib: int
    growth_kib_per_h: float
    month_growth_share: float  # the fitted growth over a month, as a share of last_kib
    flat: bool
    late_growth_kib: float = 0.0  # the fitted growth over the second half
    verdict: str = "flat"  # flat, growing, or "too short to tell"


def _fit_slope(xs: list[float], ys: list[float]) -> float:
    n = len(xs)
    if n < 2:
        return 0.0
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    if sxx == 0.0:
        return 0.0
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx


def memory_trends(rows: list[dict[str, str]]) -> list[MemoryTrend]:
    """Trends from ``memory.csv`` rows (wall_s, sim_time_ns, process, rss_kib and, if
    there, shmem_kib) of each process's private memory: resident less shared. Shared memory
    is zenoh's shared-memory pool, a fixed-size segment (16 MiB) that a process maps once
    and that counts in its resident memory as its pages are touched: a soak saw the
    arbiter's resident memory step up by exactly that, once, 7.5 simulated hours in."""
    by: dict[str, list[tuple[float, int]]] = defaultdict(list)
    for r in rows:
        private = int(r["rss_kib"]) - int(r.get("shmem_kib") or 0)
        by[r["process"]].append((int(r["sim_time_ns"]) / 1e9, private))
    out = []
    for name, pts in sorted(by.items()):
        pts.sort()
        t_end = pts[-1][0]
        late = [(t, k) for t, k in pts if t >= t_end / 2] or pts
        slope_s = _fit_slope([t for t, _ in late], [float(k) for _, k in late])
        last = pts[-1][1]
        share = slope_s * MONTH_S / last if last else math.inf
        grown = slope_s * (late[-1][0] - late[0][0])
        verdict = ("flat" if share < FLAT_SHARE else "growing" if grown >= STEP_KIB
                   else "too short to tell")
        out.append(MemoryTrend(name, len(pts), pts[0][1], last, max(k for _, k in pts),
                               round(slope_s * HOUR_S, 3), round(share, 4),
                               share < FLAT_SHARE, round(grown, 1), verdict))
    return out


def memory_over_time(rows: list[dict[str, str]], points: int = OVER_TIME_POINTS
                     ) -> dict[str, object]:
    """Each process's private memory (KiB, as :func:`memory_trends`) at ``points`` sim
    times evenly spread over the run, from its first sample to its last: the latest sample
    at or before each. ``{"sim_s": [...], "private_kib": {process: [...]}}``."""
    by: dict[str, list[tuple[float, int]]] = defaultdict(list)
    for r in rows:
        by[r["process"]].append((int(r["sim_time_ns"]) / 1e9,
                                 int(r["rss_kib"]) - int(r.get("shmem_kib") or 0)))
    if not by:
        return {"sim_s": [], "private_kib": {}}
    t0 = min(min(t for t, _ in pts) for pts in by.values())
    t1 = max(max(t for t, _ in pts) for pts in by.values())
    n = max(1, points)
    times = [t0 + (t1 - t0) * i / max(1, n - 1) for i in range(n)]
    out: dict[str, list[int | None]] = {}
    for name, pts in sorted(by.items()):
        pts.sort()
        ts = [t for t, _ in pts]
        out[name] = [pts[i - 1][1] if (i := bisect.bisect_right(ts, t)) else None
                     for t in times]
    return {"sim_s": [round(t, 3) for t in times], "private_kib": out}


def _run_setting(run_dir: Path, name: str) -> float | None:
    """A number of the ``[run]`` table of the scenario as run; None if it is not there."""
    try:
        with (run_dir / "scenario.toml").open("rb") as fh:
            return float(tomllib.load(fh).get("run", {})[name])
    except (OSError, tomllib.TOMLDecodeError, KeyError, TypeError, ValueError):
        return None


def _frame_ns(run_dir: Path) -> int:
    """The run's frame length (ns), from the scenario as run (1 s if it is not there)."""
    frame_ms = _run_setting(run_dir, "frame_ms")
    return round((1000.0 if frame_ms is None else frame_ms) * 1_000_000)


def _rows_per_frame(run_dir: Path, frame_ns: int) -> array[int]:
    """Rows of ``telemetry.csv`` per frame, by frame index (sim_time_ns // frame_ns), up
    to the last frame with a row; a last line without its newline (a run still writing,
    or killed mid-line) is left out. Read line by line: a month's telemetry is gigabytes.
    """
    counts = array("I")
    with (run_dir / "telemetry.csv").open() as fh:
        header = fh.readline().rstrip("\n").split(",")
        if "sim_time_ns" not in header:
            raise ValueError(f"{run_dir / 'telemetry.csv'}: no sim_time_ns column")
        col = header.index("sim_time_ns")
        for line in fh:
            if not line.endswith("\n"):
                break
            k = int(line.split(",", col + 1)[col]) // frame_ns
            if k >= len(counts):
                counts.frombytes(bytes(counts.itemsize * (k + 1 - len(counts))))  # zeros
            counts[k] += 1
    return counts


def _run_start_wall(run_dir: Path) -> float | None:
    """The wall-clock time (epoch s) of the run's ``run_start`` event; None without one."""
    try:
        with (run_dir / "events.jsonl").open() as fh:
            for line in fh:
                if '"run_start"' in line:
                    return float(json.loads(line)["wall_time"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return None


def ticks_lost(run_dir: Path, summary: dict[str, object] | None = None) -> tuple[int, int]:
    """(frames expected, frames with a row for every body missing) from telemetry.

    The frames expected are those from 0 to the last frame written, or the summary's count
    if that is more. With no ``summary`` (a run still going, or killed before its end) the
    last frame does not count while its rows are still coming."""
    rows = _rows_per_frame(run_dir, _frame_ns(run_dir))
    bodies = max(rows, default=0)
    if summary is None and rows and rows[-1] < bodies:
        rows.pop()
    written = len(rows)  # frames 0 … last
    # An interrupted run's summary counts the frames of the world's last status, which
    # the telemetry of its last few frames may pass: expect whichever is more.
    frames = max(written, int(str(summary.get("frames") or 0))) if summary else written
    full = rows.count(bodies) if bodies else 0
    return frames, frames - full


def analyse(run_dir: Path) -> dict[str, object]:
    """The soak figures of a run folder — a finished one, or one still going or killed
    (no ``summary.json`` yet: the figures of what is written so far)."""
    path = run_dir / "memory.csv"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no memory.csv; is {run_dir} a run folder of "
                                "hil run (made since memory sampling exists)?")
    with path.open() as fh:
        samples = list(csv.DictReader(fh))
    trends = memory_trends(samples)
    over_time = memory_over_time(samples)
    summary_path = run_dir / "summary.json"
    summary: dict[str, object] | None = None
    if summary_path.exists():
        summary = json.loads(summary_path.read_text())
    frames, lost = ticks_lost(run_dir, summary)
    duration_s = _run_setting(run_dir, "duration_s")
    wall_left_s: float | None = None
    if summary is None:
        # As far as the telemetry's whole frames go, over the wall time from the run's
        # start to the telemetry's last write (memory.csv, sampled every 5 s of wall time,
        # lags behind it); memory.csv's last sample where the run never logged its start.
        sim = frames * _frame_ns(run_dir) / 1e9
        started = _run_start_wall(run_dir)
        if started is not None:
            wall = (run_dir / "telemetry.csv").stat().st_mtime - started
        else:
            last = samples[-1] if samples else {}
            wall = float(last.get("wall_s") or 0.0)
            sim = int(last.get("sim_time_ns") or 0) / 1e9
        rate = sim / wall if wall > 0 else None
        summary = {"outcome": "no summary.json yet (running, or killed before its end)",
                   "sim_seconds": sim, "realtime_factor": rate}
        if duration_s is not None and rate:
            # if it is still going: the wall time the rest takes at its rate so far
            wall_left_s = max(0.0, duration_s - sim) / rate
    return {"run": str(run_dir), "outcome": summary.get("outcome"),
            "sim_seconds": summary.get("sim_seconds"),
            "duration_s": duration_s, "wall_left_s": wall_left_s,
            "realtime_factor": summary.get("realtime_factor"),
            "frames": frames, "ticks_lost": lost,
            "memory": [asdict(t) for t in trends],
            "memory_over_time": over_time,
            "all_flat": all(t.flat for t in trends),
            "growing": [t.process for t in trends if t.verdict == "growing"],
            "undecided": [t.process for t in trends if t.verdict == "too short to tell"]}


def _wall(seconds: float) -> str:
    """A wall-clock span as hours and minutes (or seconds when short)."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    h, m = divmod(round(seconds / 60), 60)
    return f"{h} h {m:02d} min" if h else f"{m} min"


def _print_over_time(over: dict[str, Any]) -> None:
    times = over["sim_s"]
    if not times:
        return
    days = times[-1] >= 2 * 86_400
    unit, div = ("day", 86_400.0) if days else ("h", HOUR_S)
    print(f"\nprivate MiB over the run (at sim {unit})")
    print(f"{'process':<22}" + "".join(f"{t / div:>9.1f}" for t in times))
    for name, kib in over["private_kib"].items():
        print(f"{name:<22}" + "".join(f"{'-' if k is None else f'{k / 1024:.1f}':>9}"
                                     for k in kib))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = p.parse_args(argv)
    try:
        a = analyse(args.run_dir)
    except (OSError, ValueError, KeyError) as exc:
        print(f"hil.soak: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(a, indent=1))
        return 0
    print(f"{a['run']}: {a['outcome']}, {a['sim_seconds']} sim s at "
          f"{float(str(a['realtime_factor'] or 0)):.1f}x; frames {a['frames']}, "
          f"ticks lost {a['ticks_lost']}")
    if a["wall_left_s"] is not None and a["duration_s"]:
        done = float(str(a["sim_seconds"])) / float(str(a["duration_s"]))
        print(f"  {100 * done:.1f} % of its {float(str(a['duration_s'])):,.0f} sim s; if it is "
              f"still going, the rest takes {_wall(float(str(a['wall_left_s'])))} at this rate")
    print(f"{'process':<22} {'samples':>7} {'first MiB':>9} {'last MiB':>9} {'max MiB':>8} "
          f"{'KiB/sim h':>10} {'month %':>8}  flat")
    for m in a["memory"]:  # type: ignore[attr-defined]
        print(f"{m['process']:<22} {m['samples']:>7} {m['first_kib'] / 1024:>9.1f} "
              f"{m['last_kib'] / 1024:>9.1f} {m['max_kib'] / 1024:>8.1f} "
              f"{m['growth_kib_per_h']:>10.1f} {100 * m['month_growth_share']:>8.2f}  "
              f"{ {'flat': 'yes', 'growing': 'NO'}.get(m['verdict'], '?')}")
    for m in a["memory"]:  # type: ignore[attr-defined]
        if m["verdict"] == "too short to tell":
            print(f"  ? {m['process']}: grew {m['late_growth_kib']:.0f} KiB over the run's "
                  f"second half, under {STEP_KIB} KiB: too little to tell a leak from one "
                  "step of the allocator; a longer soak tells")
    _print_over_time(a["memory_over_time"])  # type: ignore[arg-type]
    return 1 if a["growing"] or a["ticks_lost"] else 0


if __name__ == "__main__":
    from envsim.cli import pipe_safe

    sys.exit(pipe_safe(main))
