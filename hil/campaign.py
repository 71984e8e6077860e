"""``hil campaign SCENARIO --faults all``: every catalogue fault in turn, one short run each.

Each fault of :func:`hil.faults.catalogue` (or those named) is added to the scenario on its
first sail, on from ``start_s`` for ``fault_s``; a run without faults comes first as the
reference. From each run folder the campaign reads the flight software's mode changes
(``mode`` events, from its FSW_Estimates frames), the bus frame counts and the telemetry,
and writes one row per fault to ``campaign.csv`` and ``campaign.md``:

- *detected*: the mode left the one it had when the fault began, or the flight software
  raised a health flag (FSW_Health: ``health`` events; flightsw.health) that it had not
  raised then, before the run ended — whichever came first;
- *detection_s*: how long after the fault began (simulated seconds);
- *health*: the flags raised (a fault that is tolerated is told there, with no mode change);
- *recovered*: detected, and back in the mode it had before, with the health flags it had
  before, by the end of the run;
- *frames_lost*: frames of the reference run missing from this one, counted per CAN id on
  the sail's bus (the candump log): for each id, how many fewer this run has, summed (which
  ids in *lost_by_id*, ``ID:count``, hex); plus the frames that went on the wire but that a
  ``drop`` fault hid from every receiver (the arbiter's count);
- *frames_added*: the same the other way (duplicates, babble, retransmissions, a flight
  software's extra commands), so that frames a fault adds do not hide those it takes away;
- *ticks_lost*: world frames missing from ``telemetry.csv`` (target: 0 whatever the fault).
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any

from hil import ConfigError
from hil.faults import CatalogueEntry, catalogue
from hil.launcher import Run
from hil.scenario import Scenario, load, validate

NS = 1_000_000_000
# The time after a fault the flight software may need to show it has recovered: its
# slowest flag, TIME_SKEW, clears once ten beacons agree again and the 3-s hold has passed
# (flightsw.health). Recovery is judged at the run's end.
RECOVERY_ROOM_S = 13.0


@dataclass
class Row:
    """One fault's outcome."""

    fault: str
    kind: str
    outcome: str
    detected: bool
    detection_s: float | None
    mode_before: str
    mode_during: str
    health: str
    recovered: bool | None
    frames_lost: int
    frames_added: int
    lost_by_id: str
    ticks_lost: int
    missed_deadlines: int
    wall_s: float


def _strip_none(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _strip_none(x) for k, x in v.items() if x is not None}
    if isinstance(v, list):
        return [_strip_none(x) for x in v]
    return v


def with_fault(sc: Scenario, table: dict[str, Any] | None) -> Scenario:
    """The scenario with its declared faults replaced by ``table`` (none: no fault)."""
    doc = _strip_none(sc.data)
    doc["fault"] = [table] if table else []
    out = validate(doc, sc.source)
    out.overrides = list(sc.overrides)
    return out


def frames_by_id(log: Path) -> Counter[int]:
    """Data and remote frames per CAN id in a candump log (error frames and lines that are
    not candump lines left out; no log, none)."""
    from hil.recording import RecordingError, parse_candump_line

    counts: Counter[int] = Counter()
    if not log.exists():
        return counts
    with log.open() as fh:
        for line in fh:
            try:
                parsed = parse_candump_line(line)
            except RecordingError:
                continue
            if parsed is not None and not parsed[2].is_error_frame:
                counts[parsed[2].arbitration_id] += 1
    return counts


def compare_frames(ref: Counter[int], run: Counter[int]) -> tuple[int, int, str]:
    """(frames lost, frames added, the lost per id as ``"240:6 704:6"``) of ``run`` against
    ``ref``, id by id."""
    lost = {i: ref[i] - run[i] for i in sorted(ref) if ref[i] > run[i]}
    added = sum(run[i] - ref[i] for i in run if run[i] > ref[i])
    return sum(lost.values()), added, " ".join(f"{i:03X}:{n}" for i, n in lost.items())


def _analyse(run_dir: Path, sail: str, start_s: float, frame_ns: int, duration_s: float
             ) -> dict[str, Any]:
    modes: list[tuple[float, str]] = []
    health: list[tuple[float, int, list[str]]] = []
    for line in (run_dir / "events.jsonl").read_text().splitlines():
        try:
            ev = json.loads(line)
        except json.JSONDecodeError:
            continue
        if ev.get("sail") != sail:
            continue
        if ev.get("event") == "mode":
            modes.append((ev["sim_time_ns"] / NS, ev["mode_name"]))
        elif ev.get("event") == "health":
            health.append((ev["sim_time_ns"] / NS, int(ev["flags"]), list(ev["flag_names"])))
    before = [m for t, m in modes if t < start_s]
    mode_before = before[-1] if before else "BOOT"
    after = [(t, m) for t, m in modes if t >= start_s]
    change = next(((t, m) for t, m in after if m != mode_before), None)
    final = modes[-1][1] if modes else "BOOT"
    flags_before = next((f for t, f, _ in reversed(health) if t < start_s), 0)
    raised = [(t, f, names) for t, f, names in health if t >= start_s and f & ~flags_before]
    names = sorted({n for _, _, ns in raised for n in ns})
    flags_final = health[-1][1] if health else 0
    times = [t for t, _, _ in raised[:1]] + ([change[0]] if change is not None else [])
    first = min(times, default=None)
    detected = first is not None
    recovered = None if not detected else (
        (change is None or final == mode_before) and (not raised or flags_final == flags_before))
    ticks: set[str] = set()
    tele = run_dir / "telemetry.csv"
    if tele.exists():
        with tele.open() as fh:
            ticks = {r["sim_time_ns"] for r in csv.DictReader(fh)}
    summary = json.loads((run_dir / "summary.json").read_text())
    expected = -(-round(duration_s * NS) // frame_ns)
    return {"mode_before": mode_before, "detected": detected,
            "detection_s": None if first is None else round(first - start_s, 3),
            "mode_during": change[1] if change else mode_before,
            "health": ", ".join(names), "recovered": recovered,
            "frames": frames_by_id(run_dir / "can" / f"{sail}.log"),
            "dropped": int(summary["buses"].get(sail, {}).get("frames_dropped") or 0),
            "ticks_lost": expected - len(ticks), "outcome": summary["outcome"],
            "missed_deadlines": int(summary.get("missed_deadlines") or 0)}


def check_timing(start_s: float, fault_s: float, duration_s: float) -> None:
    """Refuse a fault window that a run cannot have: each run lasts ``duration_s``, the fault
    is on from ``start_s`` for ``fault_s`` and must end before the run does, so that the
    run's end can tell whether the sail recovered.

    :raises ConfigError: naming the ``hil campaign`` option that is wrong.
    """
    for opt, v in (("--start-s", start_s), ("--fault-s", fault_s),
                   ("--duration-s", duration_s)):
        if not math.isfinite(v):
            raise ConfigError(f"{opt} {v}: expected a number of seconds of sim time")
    if duration_s <= 0:
        raise ConfigError(f"--duration-s {duration_s:g}: expected the length of each run, "
                          "> 0 s")
    if start_s < 0:
        raise ConfigError(f"--start-s {start_s:g}: expected the fault's start, ≥ 0 s of sim "
                          "time")
    if fault_s <= 0:
        raise ConfigError(f"--fault-s {fault_s:g}: expected the fault's length, > 0 s")
    if start_s + fault_s >= duration_s:
        raise ConfigError(
            f"--start-s {start_s:g} + --fault-s {fault_s:g} = {start_s + fault_s:g} s: the "
            f"fault must end before the run does (--duration-s {duration_s:g}), with time "
            "after it to see the sail recover; give a longer --duration-s or an earlier or "
            "shorter fault")


def run_campaign(scenario: str | Path, out: Path, *, faults: str = "all",
                 overrides: list[str] | None = None, start_s: float = 15.0,
                 fault_s: float = 10.0, duration_s: float = 40.0,
                 progress: IO[str] | None = None) -> list[Row]:
    """Run the campaign; write ``campaign.csv`` and ``campaign.md`` in ``out``.

    :raises ConfigError: for timings no run can have (naming ``--start-s``, ``--fault-s``,
        ``--duration-s``) or an unknown fault, before any run starts.
    """
    check_timing(start_s, fault_s, duration_s)
    log = progress if progress is not None else sys.stderr
    base = load(scenario, [*(overrides or []), f"run.duration_s={duration_s}"])
    sail = base.sails[0]
    entries = catalogue(sail["name"], list(sail["devices"]))
    if faults != "all":
        names = [n.strip() for n in faults.split(",") if n.strip()]
        known = {e.name: e for e in entries}
        unknown = [n for n in names if n not in known]
        if unknown:
            raise ConfigError(f"unknown fault {unknown[0]!r}; expected 'all' or names from: "
                              f"{', '.join(known)}")
        entries = [known[n] for n in names]
    out.mkdir(parents=True, exist_ok=True)
    frame_ns = int(base.data["run"]["frame_ms"]) * 1_000_000
    t0 = time.monotonic()
    log.write(f"hil campaign: reference run, then {len(entries)} faults on {sail['name']} "
              f"({start_s:g} … {start_s + fault_s:g} s of {duration_s:g} s)\n")
    ref_dir = out / "reference"
    try:
        _execute(Run(with_fault(base, None), ref_dir, progress=_Quiet()))
    except KeyboardInterrupt:
        log.write("hil campaign: interrupted during the reference run; no fault was run\n")
        raise
    ref = _analyse(ref_dir, sail["name"], start_s, frame_ns, duration_s)
    if ref["mode_before"] in ("SEARCH", "BOOT", "WAIT", "EDGE_ON"):
        log.write(f"hil campaign: warning: without faults {sail['name']} is in "
                  f"{ref['mode_before']} when the faults begin: a sun sensor that does not "
                  "see the sun, or a sail that does not turn, hides the faults of its values "
                  "and turnings (start it facing the sun: --set sail.0.theta_deg=-20)\n")
    rows: list[Row] = []
    for i, e in enumerate(entries, 1):
        try:
            rows.append(_one(base, e, out, sail["name"], start_s, fault_s, duration_s,
                             frame_ns, ref))
        except KeyboardInterrupt:
            write_tables(out, rows)
            log.write(f"hil campaign: interrupted during {e.name!r}; the {len(rows)} of "
                      f"{len(entries)} faults done are in {out / 'campaign.md'}\n")
            raise
        write_tables(out, rows)  # after every fault: a campaign cut short keeps its rows
        r = rows[-1]
        how = ", ".join(x for x in (r.mode_during if r.mode_during != r.mode_before else "",
                                    r.health) if x)
        det = f"detected after {r.detection_s:.3f} s ({how})" if r.detected \
            else "not detected"
        rec = {True: "recovered", False: "NOT recovered", None: ""}[r.recovered]
        room = duration_s - start_s - fault_s
        if r.recovered is False and room < RECOVERY_ROOM_S:
            rec += (f" by the run's end, {room:g} s after the fault (some faults take "
                    f"{RECOVERY_ROOM_S:g} s to clear: a longer --duration-s may see it)")
        log.write(f"[{i:2d}/{len(entries)}] {e.name:<18} {r.outcome:<8} {det}; "
                  f"{rec + '; ' if rec else ''}"
                  f"frames lost {r.frames_lost} (added {r.frames_added}), "
                  f"ticks lost {r.ticks_lost} "
                  f"({r.wall_s:.1f} s)\n")
        log.flush()
    write_tables(out, rows)
    log.write(f"hil campaign: {len(rows)} faults in {time.monotonic() - t0:.0f} s wall; "
              f"{out / 'campaign.md'}\n")
    return rows


def _one(base: Scenario, e: CatalogueEntry, out: Path, sail: str, start_s: float,
         fault_s: float, duration_s: float, frame_ns: int, ref: dict[str, Any]) -> Row:
    table = {**e.table, "start_s": start_s, "end_s": start_s + fault_s}
    sc = with_fault(base, table)
    run_dir = out / e.name
    w0 = time.monotonic()
    _execute(Run(sc, run_dir, progress=_Quiet()))
    a = _analyse(run_dir, sail, start_s, frame_ns, duration_s)
    lost, added, by_id = compare_frames(ref["frames"], a["frames"])
    return Row(e.name, e.table["kind"], a["outcome"], a["detected"], a["detection_s"],
               a["mode_before"], a["mode_during"], a["health"], a["recovered"],
               lost + a["dropped"], added, by_id, a["ticks_lost"], a["missed_deadlines"],
               round(time.monotonic() - w0, 1))


def _execute(run: Run) -> None:
    """Run one short run; a Ctrl-C (or SIGTERM) during it, which the run takes as its own
    stop, stops the campaign too (KeyboardInterrupt), not just that run."""
    run.execute()
    if run.stop_requested.is_set():
        raise KeyboardInterrupt


def write_tables(out: Path, rows: list[Row]) -> None:
    """``campaign.csv`` and ``campaign.md``, each written whole to a temporary file and
    renamed, so a reader (or a kill) never sees half a table."""
    cols = list(Row.__dataclass_fields__)
    tmp = out / "campaign.csv.tmp"
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow(asdict(r))
    tmp.replace(out / "campaign.csv")
    lines = ["| fault | detected | detection (sim s) | mode | health | recovered | "
             "frames lost | frames added | ticks lost | run |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r.fault} | {'yes' if r.detected else 'no'} | "
            f"{'' if r.detection_s is None else f'{r.detection_s:.3f}'} | "
            f"{r.mode_before} → {r.mode_during} | {r.health or '—'} | "
            f"{'—' if r.recovered is None else ('yes' if r.recovered else 'no')} | "
            f"{r.frames_lost} | {r.frames_added} | {r.ticks_lost} | {r.outcome} |")
    tmp = out / "campaign.md.tmp"
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(out / "campaign.md")


class _Quiet:
    """A progress stream that is not a terminal (no bar per run)."""

    def isatty(self) -> bool:
        return False

    def write(self, s: str) -> int:
        return len(s)

    def flush(self) -> None:
        pass
