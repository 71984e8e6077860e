"""``hil report RUN_DIR``: the plots of a run folder and one page that shows them.

:func:`build_report` reads what ``hil run`` wrote (``scenario.toml``, ``telemetry.csv``,
``can/<sail>.log``, ``events.jsonl``, ``summary.json``) and writes ``RUN_DIR/report/``
(PNG plots, the animation) and ``RUN_DIR/report.html``: a self-contained page, the plots
embedded as base64 data URIs, the animation beside it under ``report/`` by relative path.
Nothing on the page reaches the network.

What each plot reads:

- the truth: ``telemetry.csv``, one row per body per frame (positions m, velocities m/s,
  normal in the local frame (ŝ, t̂, ĥ), θ deg, drag and lift m/s², the turning 0..4);
- the flight software's own estimates: its ``FSW_Estimates`` frames (0x410) in the candump
  logs, decoded with the DBC, each matched to the truth of the frame it was sent in;
- ranges: the stereo rig's ``STR_Angles`` (h = B / (tan a + tan b)) and the sun sensor's
  ``SUN_Flash`` records (r = sqrt(I / E)), against the truth distance;
- bus load: every logged frame's exact bit count (``hil.vcan.bits``) at the scenario's bit
  rates, per second of bus time, beside the arbiter's own figure from ``summary.json``;
- faults: the scenario's ``[[fault]]`` windows, the arbiter's fault log, and as detection
  and recovery marks the devices' EMCY frames, the flight software's SAFE mode and its
  FSW_Health flags, error frames and process deaths (``events.jsonl``).

Errors: a missing or unreadable input raises :class:`ReportError`, whose message names the
file and what is wrong with it (``hil report`` exits 2 on it).
"""

from __future__ import annotations

import base64
import csv
import html
import json
import math
import sys
import time
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from hil import HilError

__all__ = ["CanFrame", "ReportError", "RunData", "build_report", "load_run"]

NS_PER_S = 1_000_000_000
TURN_NAMES = ("NONE", "CC", "CW", "UP", "DOWN")
ID_FSW_ESTIMATES = 0x410
ID_FSW_HEALTH = 0x414
ID_LED_CMD = 0x0D0
ID_SUN_FLASH = 0x243
ID_SUN_BACK_FLASH = 0x245  # the sun sensor's back head, where it has one
ID_STR_ANGLES = 0x262
ID_STR_BOARD = 0x0E1
EMCY_IDS = range(0x042, 0x048)
FSW_MODE_SAFE = 6

REQUIRED_TELEMETRY = ("sim_time_ns", "body", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s",
                      "vz_m_s", "n_s", "n_t", "n_h", "theta_deg", "turning")


class ReportError(HilError):
    """A run folder that cannot be reported on; the message names the file and the fault."""


@dataclass(frozen=True)
class CanFrame:
    """One frame of a candump log: bus time (ns) and what was on the wire."""

    t_ns: int
    arbitration_id: int
    data: bytes
    dlc: int
    is_extended: bool = False
    is_remote: bool = False
    is_fd: bool = False
    bitrate_switch: bool = False
    error_state_indicator: bool = False
    is_error: bool = False


@dataclass
class RunData:
    """Everything a report reads from one run folder, parsed and checked."""

    run_dir: Path
    scenario: dict[str, Any]
    summary: dict[str, Any]
    #: per body: column name → array over that body's rows (time order)
    bodies: dict[str, dict[str, np.ndarray]]
    ticks_ns: np.ndarray
    group_columns: list[str]
    events: list[dict[str, Any]]
    #: per bus: its frames; a bus without a log is absent
    frames: dict[str, list[CanFrame]]
    notes: list[str] = field(default_factory=list)

    @property
    def sail_names(self) -> list[str]:
        return [s["name"] for s in self.scenario.get("sail", [])]

    @property
    def ball_names(self) -> list[str]:
        return [b["name"] for b in self.scenario.get("ball", [])]

    @property
    def frame_ns(self) -> int:
        return int(self.scenario.get("run", {}).get("frame_ms", 1000)) * 1_000_000

    def sail(self, name: str) -> dict[str, Any]:
        return next(s for s in self.scenario.get("sail", []) if s["name"] == name)


# -- reading the run folder ----------------------------------------------------------------


def _read_text(path: Path) -> str:
    if not path.is_file():
        raise ReportError(f"{path}: missing; is {path.parent} a run folder written by `hil run`?")
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: cannot be read ({exc})") from None


def _load_scenario(path: Path) -> dict[str, Any]:
    try:
        sc = tomllib.loads(_read_text(path))
    except tomllib.TOMLDecodeError as exc:
        raise ReportError(f"{path}: not valid TOML ({exc})") from None
    if not isinstance(sc.get("run"), dict) or not isinstance(sc.get("sail", []), list):
        raise ReportError(f"{path}: expected a [run] table and [[sail]] tables")
    for kind in ("sail", "ball"):
        for i, b in enumerate(sc.get(kind, [])):
            if not isinstance(b, dict) or not isinstance(b.get("name"), str):
                raise ReportError(f"{path}: {kind}[{i}] has no name")
    return sc


def _load_summary(path: Path) -> dict[str, Any]:
    try:
        s = json.loads(_read_text(path))
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(s, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(s).__name__}")
    if not isinstance(s.get("buses", {}), dict):
        raise ReportError(f"{path}: 'buses' should be an object keyed by bus name")
    return s


def _load_telemetry(path: Path, notes: list[str]) -> tuple[dict[str, dict[str, np.ndarray]],
                                                            list[str]]:
    text = _read_text(path)
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise ReportError(f"{path}: empty (not even a header line)")
    header = rows[0]
    missing = [c for c in REQUIRED_TELEMETRY if c not in header]
    if missing:
        raise ReportError(f"{path}: header lacks column(s) {', '.join(missing)}; got "
                          f"{','.join(header)[:200]}")
    i_body = header.index("body")
    numeric = [c for c in header if c != "body"]
    idx = [header.index(c) for c in numeric]
    i_time = header.index("sim_time_ns")
    per_body: dict[str, list[list[float]]] = {}
    times: dict[str, list[int]] = {}
    for n, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            if n == len(rows) and len(row) < len(header):
                # A run that was cut short may end on a half-written line.
                notes.append(f"{path.name}: the last line ({n}) is incomplete and was ignored")
                continue
            raise ReportError(f"{path}: line {n} has {len(row)} fields, the header {len(header)}")
        try:
            vals = [float(row[j]) if row[j] != "" else math.nan for j in idx]
        except ValueError:
            bad = next(numeric[k] for k, j in enumerate(idx) if not _is_float(row[j]))
            raise ReportError(f"{path}: line {n}, column {bad}: {row[header.index(bad)]!r} is "
                              "not a number") from None
        try:
            t_ns = int(row[i_time])  # exact: a float loses nanoseconds after 104 days
        except ValueError:
            raise ReportError(f"{path}: line {n}, column sim_time_ns: {row[i_time]!r} is not "
                              "a whole number of nanoseconds") from None
        per_body.setdefault(row[i_body], []).append(vals)
        times.setdefault(row[i_body], []).append(t_ns)
    bodies: dict[str, dict[str, np.ndarray]] = {}
    for name, body_rows in per_body.items():
        arr = np.asarray(body_rows, dtype=np.float64)
        cols = {c: arr[:, k] for k, c in enumerate(numeric)}
        cols["sim_time_ns"] = np.asarray(times[name], dtype=np.int64)
        if np.any(np.diff(cols["sim_time_ns"]) <= 0):
            raise ReportError(f"{path}: the rows of body {name!r} are not in increasing "
                              "sim_time_ns order")
        bodies[name] = cols
    groups = [c for c in header if c.startswith("group_")]
    return bodies, groups


def _is_float(s: str) -> bool:
    if s == "":
        return True
    try:
        float(s)
    except ValueError:
        return False
    return True


def _cut_short(text: str, n: int, lines: list[str]) -> bool:
    """Whether line ``n`` (1-based) of ``lines`` is the half-written end of a file whose
    writer was stopped mid-line: the last line, with no newline after it."""
    return n == len(lines) and bool(text) and not text.endswith("\n")


def _load_events(path: Path, notes: list[str]) -> list[dict[str, Any]]:
    if not path.exists():
        notes.append(f"{path.name} is missing: no process events shown")
        return []
    from hil.recording import RecordingError, events_from_jsonl

    _read_text(path)  # a folder, unreadable, not text: named as for the other files
    try:
        return list(events_from_jsonl(path, notes, need="event"))
    except RecordingError as exc:
        raise ReportError(str(exc)) from None


def parse_candump_line(line: str) -> CanFrame:
    """One candump log line as a :class:`CanFrame` (parsed by :mod:`hil.recording`'s
    reader, the time exact to the digit); ValueError if it is not one."""
    from hil.recording import RecordingError
    from hil.recording import parse_candump_line as parse
    from hil.vcan.bits import length_to_dlc

    try:
        parsed = parse(line)
    except RecordingError as exc:
        raise ValueError(str(exc)) from None
    if parsed is None:
        raise ValueError("a blank line")
    t_ns, _, m = parsed
    data = bytes(m.data)
    if m.is_error_frame:
        return CanFrame(t_ns, m.arbitration_id, data, len(data), is_extended=True,
                        is_error=True)
    dlc = length_to_dlc(len(data), is_fd=True) if m.is_fd else int(m.dlc)
    return CanFrame(t_ns, m.arbitration_id, data, dlc, is_extended=m.is_extended_id,
                    is_remote=m.is_remote_frame, is_fd=m.is_fd,
                    bitrate_switch=m.bitrate_switch,
                    error_state_indicator=m.error_state_indicator)


def _load_candump(path: Path, notes: list[str]) -> list[CanFrame]:
    frames = []
    text = _read_text(path)
    lines = text.splitlines()
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            frames.append(parse_candump_line(line))
        except ValueError as exc:
            if _cut_short(text, n, lines):
                notes.append(f"{path.name}: the last line ({n}) is incomplete and was ignored")
                continue
            # the parser's words name the line's text and what is wrong with it
            raise ReportError(f"{path}: line {n}: {exc}") from None
    return frames


def load_run(run_dir: Path) -> RunData:
    """Read and check a run folder.

    :raises ReportError: naming the file that is missing or corrupt.
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ReportError(f"{run_dir}: a file, not a run folder; give the folder `hil run` "
                          "wrote (it holds scenario.toml, telemetry.csv, summary.json)")
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: no such run folder")
    notes: list[str] = []
    scenario = _load_scenario(run_dir / "scenario.toml")
    if (run_dir / "summary.json").exists() or not (run_dir / "telemetry.csv").exists():
        summary = _load_summary(run_dir / "summary.json")
    else:  # the launcher died before its summary (SIGKILL, power): report what was written
        summary = {"outcome": "unfinished",
                   "failure": "no summary.json: the launcher ended without writing it "
                              "(killed?); the sim time is the last tick in telemetry.csv"}
        notes.append("summary.json is missing (the launcher did not finish): the run's "
                     "figures are left out; telemetry, bus logs and events are shown up to "
                     "their last complete line")
    bodies, groups = _load_telemetry(run_dir / "telemetry.csv", notes)
    events = _load_events(run_dir / "events.jsonl", notes)
    frames: dict[str, list[CanFrame]] = {}
    for sail in scenario.get("sail", []):
        p = run_dir / "can" / f"{sail['name']}.log"
        if p.exists():
            frames[sail["name"]] = _load_candump(p, notes)
        else:
            notes.append(f"can/{sail['name']}.log is missing: no estimates, bus load or "
                         f"detection marks for {sail['name']}")
    ticks = np.unique(np.concatenate([b["sim_time_ns"] for b in bodies.values()])) \
        if bodies else np.zeros(0, dtype=np.int64)
    if summary.get("outcome") == "unfinished" and len(ticks):
        summary["sim_seconds"] = float(ticks[-1]) / 1e9  # the last tick telemetry holds
    return RunData(run_dir, scenario, summary, bodies, ticks, groups, events, frames, notes)


# -- derived quantities --------------------------------------------------------------------


def _constants(rd: RunData) -> Any:
    from envsim.constants import get_constants

    return get_constants(str(rd.scenario.get("run", {}).get("constants", "paper")))


def _decoder() -> Callable[[int, bytes], dict[str, Any] | None]:
    from devices.icd import load_database

    db = load_database()
    cache: dict[int, Any] = {}

    def decode(ident: int, data: bytes) -> dict[str, Any] | None:
        if ident not in cache:
            try:
                cache[ident] = db.get_message_by_frame_id(ident)
            except KeyError:
                cache[ident] = None
        msg = cache[ident]
        if msg is None:
            return None
        try:
            d = msg.decode(data, decode_choices=False, scaling=True)
        except Exception:  # a frame a fault mangled: not the report's to judge
            return None
        return dict(d) if isinstance(d, dict) else None

    return decode


def light_drag_lift(pos_m: np.ndarray, normal_local: np.ndarray, k_1au_m_s2: float,
                    reflectivity: float, au_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Drag (along ŝ) and signed lift (across ŝ, + along t̂), m/s², from eq. (4)–(5) in the
    vector form a = k (AU/r)² [f_r cos²θ n̂ + ½ (1 − f_r) cos θ ŝ], n̂ turned away from the sun.

    ``pos_m`` (N, 3) heliocentric, ``normal_local`` (N, 3) as (n_s, n_t, n_h).
    """
    n = np.where(normal_local[:, :1] < 0.0, -normal_local, normal_local)
    cos = n[:, 0]
    r2 = np.sum(pos_m * pos_m, axis=1)
    scale = k_1au_m_s2 * au_m * au_m / r2
    # In the local frame ŝ = (1, 0, 0): a_s is drag; the rest is lift, signed by its t̂ part.
    a_s = scale * (reflectivity * cos * cos * n[:, 0] + 0.5 * (1.0 - reflectivity) * cos)
    a_t = scale * reflectivity * cos * cos * n[:, 1]
    a_h = scale * reflectivity * cos * cos * n[:, 2]
    lift = np.hypot(a_t, a_h) * np.where(a_t < 0.0, -1.0, 1.0)
    return a_s, lift


def _pos(cols: dict[str, np.ndarray]) -> np.ndarray:
    return np.column_stack([cols["x_m"], cols["y_m"], cols["z_m"]])


def _vel(cols: dict[str, np.ndarray]) -> np.ndarray:
    return np.column_stack([cols["vx_m_s"], cols["vy_m_s"], cols["vz_m_s"]])


def _aligned(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray,
                                                                           np.ndarray]:
    """Row indices of the ticks two bodies share, and those ticks."""
    common, ia, ib = np.intersect1d(a["sim_time_ns"], b["sim_time_ns"], return_indices=True)
    return common, ia, ib


def along_track_from(ref: dict[str, np.ndarray], body: dict[str, np.ndarray]) -> dict[str,
                                                                                      np.ndarray]:
    """A body's place against a reference body (the ball), per shared tick: distance (m),
    along-track offset (phase difference × the reference's radius, m, + ahead, as the run's
    summary defines it), radial offset (m) and speed difference (m/s)."""
    t, ir, ib = _aligned(ref, body)
    pr, pb = _pos(ref)[ir], _pos(body)[ib]
    phase = np.arctan2(pb[:, 1], pb[:, 0]) - np.arctan2(pr[:, 1], pr[:, 0])
    phase = (phase + np.pi) % (2 * np.pi) - np.pi
    rr, rb = np.linalg.norm(pr, axis=1), np.linalg.norm(pb, axis=1)
    return {"t_ns": t, "distance_m": np.linalg.norm(pb - pr, axis=1),
            "along_track_m": phase * rr, "radial_m": rb - rr,
            "speed_diff_m_s": np.linalg.norm(_vel(body)[ib], axis=1)
            - np.linalg.norm(_vel(ref)[ir], axis=1)}


def fsw_estimates(rd: RunData) -> dict[str, dict[str, np.ndarray]]:
    """Each sail's FSW_Estimates against the truth of the frame each was sent in: sim time
    (ns), θ estimate and truth (deg), sun distance estimate and truth (AU); invalid
    estimates are NaN."""
    decode = _decoder()
    au_m = _constants(rd).au_m
    out: dict[str, dict[str, np.ndarray]] = {}
    for sail, frames in rd.frames.items():
        truth = rd.bodies.get(sail)
        if truth is None:
            continue
        index = {int(t): i for i, t in enumerate(truth["sim_time_ns"])}
        rows = []
        for f in frames:
            if f.arbitration_id != ID_FSW_ESTIMATES or f.is_error:
                continue
            d = decode(f.arbitration_id, f.data)
            if d is None:
                continue
            frame_t = f.t_ns // rd.frame_ns * rd.frame_ns
            i = index.get(frame_t)
            if i is None:
                continue
            r_au = math.sqrt(truth["x_m"][i] ** 2 + truth["y_m"][i] ** 2
                             + truth["z_m"][i] ** 2) / au_m
            rows.append((frame_t,
                         float(d["ThetaEst_deg"]) if d.get("ThetaValid", 1) else math.nan,
                         truth["theta_deg"][i],
                         float(d["SunDistEst_AU"]) if d.get("DistValid", 1) else math.nan,
                         r_au, int(d.get("Mode", 0))))
        if rows:
            a = np.asarray(rows, dtype=np.float64)
            out[sail] = {"t_ns": a[:, 0].astype(np.int64), "theta_est_deg": a[:, 1],
                         "theta_true_deg": a[:, 2], "dist_est_au": a[:, 3],
                         "dist_true_au": a[:, 4], "mode": a[:, 5].astype(np.int64)}
    return out


def _truth_at(cols: dict[str, np.ndarray], t_ns: int) -> np.ndarray:
    i = int(np.searchsorted(cols["sim_time_ns"], t_ns, side="right")) - 1
    return _pos(cols)[max(i, 0)]


def ranges(rd: RunData) -> dict[str, dict[str, list[tuple[float, float, float]]]]:
    """Ranges measured on board, per sail and kind: (sim time s, measured m, truth m).

    ``stereo``: h = B / (tan a + tan b) from converged STR_Angles, B the board length (its
    STR_BoardCmd, else the scenario), truth the distance to the nearest ball;
    ``flash``: r = sqrt(I / E) from SUN_Flash (and SUN_BackFlash), I the emitter's face
    (four LEDs at their commanded percent, seen on axis), truth the distance to the nearest
    other sail.
    """
    decode = _decoder()
    out: dict[str, dict[str, list[tuple[float, float, float]]]] = {}
    emit_i: dict[str, float] = {}
    for sail, frames in rd.frames.items():
        leds = rd.sail(sail).get("led", {}).get("intensity_w_sr", [1.0] * 8)
        face = max(sum(leds[0:4]), sum(leds[4:8])) if leds else 0.0
        for f in frames:
            if f.arbitration_id == ID_LED_CMD:
                d = decode(f.arbitration_id, f.data)
                if d and d.get("Mode") and d.get("Pattern"):
                    emit_i[sail] = face * float(d.get("Intensity_pct", 100.0)) / 100.0
    for sail, frames in rd.frames.items():
        me = rd.bodies.get(sail)
        if me is None:
            continue
        board_m = float(rd.sail(sail).get("stereo", {}).get("board_length_m", 1.0))
        for f in frames:
            if f.is_error or f.arbitration_id not in (ID_STR_ANGLES, ID_STR_BOARD, ID_SUN_FLASH,
                                                      ID_SUN_BACK_FLASH):
                continue
            d = decode(f.arbitration_id, f.data)
            if d is None:
                continue
            here = _truth_at(me, f.t_ns)
            if f.arbitration_id == ID_STR_BOARD:
                board_m = float(d.get("BoardLength_m", board_m)) or board_m
            elif f.arbitration_id == ID_STR_ANGLES and d.get("Valid") and d.get("Converged"):
                den = math.tan(math.radians(d["AngleA_deg"])) + math.tan(
                    math.radians(d["AngleB_deg"]))
                balls = [_truth_at(rd.bodies[b], f.t_ns) for b in rd.ball_names
                         if b in rd.bodies]
                if den > 0 and balls:
                    truth = min(float(np.linalg.norm(b - here)) for b in balls)
                    out.setdefault(sail, {}).setdefault("stereo", []).append(
                        (f.t_ns / NS_PER_S, board_m / den, truth))
            elif f.arbitration_id in (ID_SUN_FLASH, ID_SUN_BACK_FLASH):
                others = [(float(np.linalg.norm(_truth_at(rd.bodies[o], f.t_ns) - here)), o)
                          for o in emit_i if o != sail and o in rd.bodies]
                if not others:
                    continue
                truth, who = min(others)
                e = 10.0 ** (float(d["Irradiance_dBWm2"]) / 10.0)
                if e > 0 and emit_i[who] > 0:
                    out.setdefault(sail, {}).setdefault("flash", []).append(
                        (f.t_ns / NS_PER_S, math.sqrt(emit_i[who] / e), truth))
    return out


def bus_load_per_second(rd: RunData, bus: str) -> tuple[np.ndarray, np.ndarray]:
    """Bus load (busy fraction 0..1) per whole second of the log (sim seconds), from the
    exact bit count of every logged frame at the scenario's bit rates (error frames not
    counted). In real time a sim second is 1/factor s of the bus's wall-clock time."""
    from hil.vcan.bits import frame_bits, frame_duration_ns

    b = rd.scenario.get("bus", {})
    bitrate = int(b.get("bitrate", 1_000_000))
    data_bitrate = int(b.get("data_bitrate", bitrate))
    busy: dict[int, int] = {}
    for f in rd.frames.get(bus, []):
        if f.is_error:
            continue
        try:
            fb = frame_bits(f.arbitration_id, is_extended=f.is_extended, is_remote=f.is_remote,
                            dlc=f.dlc, data=f.data, is_fd=f.is_fd,
                            bitrate_switch=f.bitrate_switch,
                            error_state_indicator=f.error_state_indicator)
        except ValueError:
            continue
        busy[f.t_ns // NS_PER_S] = busy.get(f.t_ns // NS_PER_S, 0) + frame_duration_ns(
            fb, bitrate, data_bitrate)
    if not busy:
        return np.zeros(0), np.zeros(0)
    run = rd.scenario.get("run", {})
    per_s = NS_PER_S / (float(run.get("realtime_factor", 1.0))
                        if run.get("time_mode") == "realtime" else 1.0)
    secs = np.arange(min(busy), max(busy) + 1)
    return secs.astype(np.float64), np.asarray([busy.get(int(s), 0) / per_s for s in secs])


@dataclass
class Mark:
    """One point on the fault timeline."""

    t_s: float
    row: str
    kind: str  # fault | fired | detected | recovered | error_frame | died
    label: str


def fault_timeline(rd: RunData) -> tuple[list[tuple[str, float, float, str]], list[Mark]]:
    """The fault windows (row, start s, end s, label) and the marks on the fault timeline."""
    end_s = float(rd.summary.get("sim_seconds") or
                  (rd.ticks_ns[-1] / NS_PER_S if len(rd.ticks_ns) else 0.0))
    windows = []
    for f in rd.scenario.get("fault", []):
        e = f.get("end_s")
        windows.append((str(f.get("bus", "?")), float(f.get("start_s", 0.0)),
                        end_s if e is None else float(e), str(f.get("kind", "fault"))))
    marks: list[Mark] = []
    for bus, st in rd.summary.get("buses", {}).items():
        for entry in (st or {}).get("fault_log", []) or []:
            if isinstance(entry, dict) and "t_ns" in entry:
                marks.append(Mark(float(entry["t_ns"]) / NS_PER_S, bus, "fired",
                                  str(entry.get("kind", ""))))
    decode = _decoder()
    for bus, frames in rd.frames.items():
        safe = False
        flags = 0
        for f in frames:
            if f.is_error:
                marks.append(Mark(f.t_ns / NS_PER_S, bus, "error_frame", "error frame"))
            elif f.arbitration_id in EMCY_IDS:
                d = decode(f.arbitration_id, f.data)
                if d is not None:
                    code = int(d.get("ErrorCode", 0))
                    marks.append(Mark(f.t_ns / NS_PER_S, bus,
                                      "recovered" if code == 0 else "detected",
                                      f"EMCY 0x{f.arbitration_id:03X} 0x{code:04X}"))
            elif f.arbitration_id == ID_FSW_ESTIMATES:
                d = decode(f.arbitration_id, f.data)
                if d is not None and (int(d.get("Mode", 0)) == FSW_MODE_SAFE) != safe:
                    safe = not safe
                    marks.append(Mark(f.t_ns / NS_PER_S, bus, "detected" if safe else
                                      "recovered", "FSW SAFE" if safe else "FSW leaves SAFE"))
            elif f.arbitration_id == ID_FSW_HEALTH:
                d = decode(f.arbitration_id, f.data)
                now = int(d.get("Flags", 0)) if d is not None else flags
                if now & ~flags:
                    marks.append(Mark(f.t_ns / NS_PER_S, bus, "detected",
                                      f"FSW health 0x{now:02X}"))
                elif flags and not now:
                    marks.append(Mark(f.t_ns / NS_PER_S, bus, "recovered", "FSW health clear"))
                flags = now
    for ev in rd.events:
        kind = str(ev.get("event"))
        if "sim_time_ns" not in ev or kind in ("run_start",):
            continue
        t = float(ev["sim_time_ns"]) / NS_PER_S
        if kind == "process_died":
            marks.append(Mark(t, str(ev.get("name", "process")), "died",
                              f"{ev.get('name')} died ({ev.get('exit_code')})"))
        elif "recover" in kind:
            marks.append(Mark(t, str(ev.get("bus", ev.get("name", "run"))), "recovered", kind))
        elif "fault" in kind or "detect" in kind:
            marks.append(Mark(t, str(ev.get("bus", ev.get("name", "run"))), "detected", kind))
    return windows, marks


# -- plotting ------------------------------------------------------------------------------


def _time_unit(duration_s: float) -> tuple[float, str]:
    if duration_s > 3 * 3600:
        return 3600.0, "h"
    if duration_s > 1800:
        return 60.0, "min"
    return 1.0, "s"


def _length_unit(extent_m: float) -> tuple[float, str]:
    return (1000.0, "km") if extent_m > 2e4 else (1.0, "m")


@dataclass
class Figure:
    """A plot written to ``report/``: its file, title and caption."""

    path: Path
    title: str
    caption: str


class _Plotter:
    def __init__(self, rd: RunData, out: Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.plt = plt
        self.rd = rd
        self.out = out
        dur = rd.ticks_ns[-1] / NS_PER_S if len(rd.ticks_ns) else 0.0
        self.tdiv, self.tunit = _time_unit(float(dur))
        names = list(rd.bodies)
        cmap = plt.get_cmap("tab10")
        self.colour = {n: cmap(i % 10) for i, n in enumerate(
            [s for s in rd.sail_names if s in rd.bodies] + [n for n in names
                                                             if n not in rd.sail_names])}
        for b in rd.ball_names:
            self.colour[b] = (0.35, 0.35, 0.35, 1.0)

    def t(self, t_ns: np.ndarray) -> np.ndarray:
        return np.asarray(t_ns, dtype=np.float64) / NS_PER_S / self.tdiv

    @property
    def tlabel(self) -> str:
        return f"sim time ({self.tunit})"

    def save(self, fig: Any, name: str) -> Path:
        path = self.out / name
        fig.savefig(path, dpi=100, pil_kwargs={"compress_level": 3})
        self.plt.close(fig)
        return path

    @staticmethod
    def empty(ax: Any, text: str) -> None:
        ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=14,
                color="0.3")

    def sails(self) -> list[str]:
        return [s for s in self.rd.sail_names if s in self.rd.bodies]

    def ball(self) -> str | None:
        return next((b for b in self.rd.ball_names if b in self.rd.bodies), None)

    # each plot ----------------------------------------------------------------------------
    def orbits(self) -> Figure:
        rd, plt = self.rd, self.plt
        au_m = _constants(rd).au_m
        fig, axes = plt.subplots(2, 2, figsize=(12, 9.5))
        ball = self.ball()
        ref_name = ball or (self.sails()[0] if self.sails() else next(iter(rd.bodies), None))
        for k, (ia, ib, an, bn) in enumerate(((0, 1, "x", "y"), (0, 2, "x", "z"))):
            ax = axes[0][k]
            ax.plot([0], [0], marker="o", ms=18, color="gold", mec="orange", ls="")
            ax.annotate("Sun", (0, 0), xytext=(8, 8), textcoords="offset points")
            r0 = None
            for name, cols in rd.bodies.items():
                p = _pos(cols) / au_m
                ax.plot(p[:, ia], p[:, ib], color=self.colour.get(name), lw=2,
                        label=name + (" (ball)" if name in rd.ball_names and name != "ball"
                                      else ""))
                ax.plot(p[-1, ia], p[-1, ib], marker="o", color=self.colour.get(name))
                r0 = r0 or float(np.linalg.norm(p[0]))
            if r0 and ib == 1:
                a = np.linspace(0, 2 * np.pi, 361)
                ax.plot(r0 * np.cos(a), r0 * np.sin(a), ls=":", color="0.6", lw=1,
                        label=f"circle r = {r0:.3f} AU")
            ax.set_xlabel(f"{an} (AU)")
            ax.set_ylabel(f"{bn} (AU)")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"heliocentric {an}–{bn}")
            ax.legend(loc="upper right", fontsize=8)
            ax.grid(alpha=0.3)
            ax = axes[1][k]
            if ref_name is None:
                self.empty(ax, "no telemetry")
                continue
            ref = rd.bodies[ref_name]
            rels = {}
            for name, cols in rd.bodies.items():
                _t, ir, ib2 = _aligned(ref, cols)
                rels[name] = _pos(cols)[ib2] - _pos(ref)[ir]
            ext = max((float(np.max(np.abs(r))) for r in rels.values() if len(r)), default=1.0)
            div, unit = _length_unit(ext)
            for name, rel in rels.items():
                if name == ref_name or not len(rel):
                    continue
                ax.plot(rel[:, ia] / div, rel[:, ib] / div, color=self.colour.get(name), lw=2,
                        label=name)
                ax.plot(rel[-1, ia] / div, rel[-1, ib] / div, marker="o",
                        color=self.colour.get(name))
            ax.plot([0], [0], marker="o", ms=12, color="0.35", ls="",
                    label=ref_name + ("" if ref_name == "ball" else
                                      " (ball)" if ball else " (reference)"))
            # The sun is far along −r of the reference: draw its direction as an arrow.
            p_end = _pos(ref)[-1]
            d = -p_end / np.linalg.norm(p_end)
            v = np.array([d[ia], d[ib]])
            if np.linalg.norm(v) > 1e-9:
                v = v / np.linalg.norm(v)
                lim = max(ext / div, 1e-9)
                ax.annotate("to the Sun", xy=(0.6 * lim * v[0], 0.6 * lim * v[1]),
                            xytext=(0.2 * lim * v[0], 0.2 * lim * v[1]),
                            arrowprops={"arrowstyle": "->", "color": "orange"}, color="orange")
            ax.set_xlabel(f"Δ{an} from {ref_name} ({unit})")
            ax.set_ylabel(f"Δ{bn} from {ref_name} ({unit})")
            ax.set_title(f"{an}–{bn} relative to {ref_name} (inertial axes)")
            ax.legend(loc="best", fontsize=8)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        return Figure(self.save(fig, "orbits.png"), "Orbits",
                      "Top: heliocentric x–y and x–z projections (AU), the Sun at the origin. "
                      "Bottom: the same projections relative to "
                      f"{ref_name or 'the first body'}, where the sails' separation shows.")

    def separation(self) -> Figure:
        rd, plt = self.rd, self.plt
        fig, axes = plt.subplots(3, 1, figsize=(12, 9), sharex=True)
        ball = self.ball()
        if ball is None or not self.sails():
            for ax in axes:
                self.empty(ax, "no ball in this run" if ball is None else "no sails")
            axes[-1].set_xlabel(self.tlabel)
            for ax, lab in zip(axes, ("distance (m)", "along-track (m)", "Δ speed (m/s)"),
                               strict=True):
                ax.set_ylabel(lab)
        else:
            rels = {s: along_track_from(rd.bodies[ball], rd.bodies[s]) for s in self.sails()}
            ext = max((float(np.max(np.abs(r["distance_m"]))) for r in rels.values()
                       if len(r["distance_m"])), default=1.0)
            div, unit = _length_unit(ext)
            for s, r in rels.items():
                c = self.colour.get(s)
                th = self.rd.sail(s).get("fsw", {}).get("theta_deg")
                lab = s + (f" (fsw θ = {th:+.1f}°)" if isinstance(th, float | int) else "")
                axes[0].plot(self.t(r["t_ns"]), r["distance_m"] / div, color=c, label=lab)
                axes[1].plot(self.t(r["t_ns"]), r["along_track_m"] / div, color=c, label=s)
                axes[2].plot(self.t(r["t_ns"]), r["speed_diff_m_s"], color=c, label=s)
            axes[0].set_ylabel(f"distance to {ball} ({unit})")
            axes[1].set_ylabel(f"along-track, + ahead ({unit})")
            axes[1].axhline(0, color="0.5", lw=0.8)
            axes[2].set_ylabel("|v| − |v_ball| (m/s)")
            axes[2].axhline(0, color="0.5", lw=0.8)
            axes[2].set_xlabel(self.tlabel)
            for ax in axes:
                ax.grid(alpha=0.3)
                ax.legend(loc="best", fontsize=8)
        named = f" {ball!r}" if ball and ball != "ball" else ""
        axes[0].set_title(f"sails against the ball{named} (the paper's Fig. 4 effect)")
        fig.tight_layout()
        return Figure(self.save(fig, "separation.png"), "Sails against the ball",
                      "Distance to the ball, along-track place (phase difference × the ball's "
                      "radius, + ahead; the summary's measure) and speed difference. A sail "
                      "at θ < 0 slows and falls behind, at θ > 0 pulls ahead (paper Fig. 4).")

    def attitude(self) -> Figure:
        rd, plt = self.rd, self.plt
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(12, 7.5), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 2]})
        sails = self.sails()
        for k, s in enumerate(sails):
            cols, c = rd.bodies[s], self.colour.get(s)
            a1.plot(self.t(cols["sim_time_ns"]), cols["theta_deg"], color=c, label=f"{s} θ")
            target = rd.sail(s).get("fsw", {})
            if target.get("behaviour") == "hold-theta" and "theta_deg" in target:
                a1.axhline(float(target["theta_deg"]), color=c, ls="--", lw=0.8,
                           label=f"{s} target {float(target['theta_deg']):+.1f}°")
            turns = cols["turning"].astype(int)
            on = turns != 0
            a2.plot(self.t(cols["sim_time_ns"][on]), turns[on] + 0.12 * (k - len(sails) / 2),
                    ls="", marker="|", ms=10, color=c, label=s)
        if not sails:
            self.empty(a1, "no sails")
        a1.set_ylabel("θ (deg)")
        a1.set_title("θ (true, from telemetry) and the turnings the actuators executed")
        a1.legend(loc="best", fontsize=8)
        a1.grid(alpha=0.3)
        a2.set_yticks(range(5), [f"{n} ({i})" for i, n in enumerate(TURN_NAMES)])
        a2.set_ylim(-0.5, 4.5)
        a2.set_ylabel("turning (ICD enum)")
        a2.set_xlabel(self.tlabel)
        a2.grid(alpha=0.3)
        if sails:
            a2.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        return Figure(self.save(fig, "attitude.png"), "θ and turnings",
                      "θ: the sail normal's in-plane angle from the sun line (deg), truth. "
                      "Turnings: one per frame (paper Fig. 3), NONE not drawn.")

    def light_force(self) -> Figure:
        rd, plt = self.rd, self.plt
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
        const = _constants(rd)
        computed = []
        for s in self.sails():
            cols, c = rd.bodies[s], self.colour.get(s)
            if "drag_m_s2" in cols and "lift_m_s2" in cols:
                drag, lift = cols["drag_m_s2"], cols["lift_m_s2"]
            else:
                computed.append(s)
                normal = np.column_stack([cols["n_s"], cols["n_t"], cols["n_h"]])
                drag, lift = light_drag_lift(_pos(cols), normal,
                                             const.sail_light_accel_1au_m_s2,
                                             float(rd.sail(s).get("reflectivity", 1.0)),
                                             const.au_m)
            a1.plot(self.t(cols["sim_time_ns"]), drag, color=c, label=s)
            a2.plot(self.t(cols["sim_time_ns"]), lift, color=c, label=s)
        if not self.sails():
            self.empty(a1, "no sails")
        a1.set_ylabel("drag, along ŝ (m/s²)")
        a2.set_ylabel("lift, across ŝ, + along t̂ (m/s²)")
        a2.set_xlabel(self.tlabel)
        a1.set_title("light force: drag (eq. 4) and lift (eq. 5)")
        for ax in (a1, a2):
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize=8)
            ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
        fig.tight_layout()
        how = ("as recorded by the world in telemetry.csv" if not computed else
               f"computed for {', '.join(computed)} from the truth columns (position, normal "
               "n_s, n_t, n_h) with a = k (AU/r)² [f_r cos²θ n̂ + ½ (1 − f_r) cos θ ŝ], "
               f"k = {const.sail_light_accel_1au_m_s2:.3g} m/s², f_r the sail's reflectivity: "
               "drag its ŝ part, lift the rest, signed by t̂")
        return Figure(self.save(fig, "light_force.png"), "Drag and lift",
                      f"Light acceleration on each sail, {how}. Maximum lift at 1 AU is "
                      "3.51e-4 m/s² at |θ| = 35.26°.")

    def estimates(self, est: dict[str, dict[str, np.ndarray]]) -> Figure:
        plt = self.plt
        fig, axes = plt.subplots(2, 2, figsize=(13, 8), sharex=True)
        for s, e in est.items():
            c, t = self.colour.get(s), self.t(e["t_ns"])
            axes[0][0].plot(t, e["theta_true_deg"], color=c, lw=3, alpha=0.35,
                            label=f"{s} truth")
            axes[0][0].plot(t, e["theta_est_deg"], color=c, lw=1, ls="--",
                            label=f"{s} estimate")
            axes[0][1].plot(t, e["theta_est_deg"] - e["theta_true_deg"], color=c, label=s)
            axes[1][0].plot(t, e["dist_true_au"], color=c, lw=3, alpha=0.35, label=f"{s} truth")
            axes[1][0].plot(t, e["dist_est_au"], color=c, lw=1, ls="--", label=f"{s} estimate")
            axes[1][1].plot(t, e["dist_est_au"] - e["dist_true_au"], color=c, label=s)
        if not est:
            for ax in axes.flat:
                self.empty(ax, "no FSW_Estimates frames in the CAN logs")
        axes[0][0].set_ylabel("θ (deg)")
        axes[0][1].set_ylabel("θ estimate − truth (deg)")
        axes[1][0].set_ylabel("sun distance (AU)")
        axes[1][1].set_ylabel("sun distance estimate − truth (AU)")
        axes[0][0].set_title("flight software's θ against truth")
        axes[0][1].set_title("θ error (reported in 0.005° steps)")
        axes[1][0].set_title("sun distance against truth")
        axes[1][1].set_title("sun distance error (reported in 1e-4 AU steps)")
        for ax in axes.flat:
            ax.grid(alpha=0.3)
            if est:
                ax.legend(loc="best", fontsize=8)
        for ax in axes[1]:
            ax.set_xlabel(self.tlabel)
        fig.tight_layout()
        return Figure(self.save(fig, "estimates.png"), "Flight-software estimates",
                      "The flight software's FSW_Estimates (0x410, decoded from the candump "
                      "logs with the DBC), each against the truth of the frame it was sent in; "
                      "invalid estimates are left out. The run's summary gives their RMS.")

    def ranges(self, rg: dict[str, dict[str, list[tuple[float, float, float]]]]) -> Figure:
        plt = self.plt
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
        markers = {"stereo": "o", "flash": "."}
        for s, kinds in rg.items():
            c = self.colour.get(s)
            for kind, pts in kinds.items():
                a = np.asarray(pts)
                t = a[:, 0] / self.tdiv
                a1.plot(t, a[:, 2], color=c, lw=3, alpha=0.35, label=f"{s} {kind} truth")
                a1.plot(t, a[:, 1], color=c, ls="", marker=markers[kind],
                        label=f"{s} {kind} measured")
                a2.plot(t, a[:, 1] - a[:, 2], color=c, ls="", marker=markers[kind],
                        label=f"{s} {kind}")
        a1.set_ylabel("range (m)")
        a2.set_ylabel("measured − truth (m)")
        a2.set_xlabel(self.tlabel)
        a1.set_title("ranges measured on board against truth")
        for ax in (a1, a2):
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        return Figure(self.save(fig, "ranges.png"), "Ranges",
                      "Stereo: h = B / (tan a + tan b) from converged STR_Angles, against the "
                      "distance to the nearest ball. Flash: r = sqrt(I / E) from SUN_Flash, I "
                      "the emitter's four LEDs of one face at the commanded percent, assumed "
                      "seen on axis, against the distance to the nearest lit sail.")

    def bus_load(self) -> Figure:
        rd, plt = self.rd, self.plt
        fig, ax = plt.subplots(figsize=(12, 4.5))
        buses = list(rd.frames) or list(rd.summary.get("buses", {}))
        cmap = plt.get_cmap("tab10")
        for i, bus in enumerate(buses):
            secs, load = bus_load_per_second(rd, bus)
            c = self.colour.get(bus, cmap(i % 10))
            if len(secs):
                ax.step(secs / self.tdiv, 100 * load, where="post", color=c,
                        label=f"{bus} (from the log)")
            st = rd.summary.get("buses", {}).get(bus, {}) or {}
            if isinstance(st.get("bus_load_mean"), float | int):
                ax.axhline(100 * float(st["bus_load_mean"]), color=c, ls="--", lw=0.8,
                           label=f"{bus} arbiter mean {100 * float(st['bus_load_mean']):.3f} %")
        if not buses:
            self.empty(ax, "no buses")
        ax.set_xlabel(self.tlabel)
        ax.set_ylabel("bus load (% of bus time)")
        ax.set_title("bus load per second of bus time")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        if buses:
            ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        return Figure(self.save(fig, "bus_load.png"), "Bus load",
                      "Busy time per second of bus time, summed from every logged frame's exact "
                      "bit count (stuff bits, intermission) at the scenario's bit rates; dashed: "
                      "the arbiter's own mean over its last 60 s, from summary.json.")

    def deadlines(self) -> Figure:
        rd, plt = self.rd, self.plt
        s = rd.summary
        fig, ax = plt.subplots(figsize=(12, 4))
        labels = ["world: missed deadlines"]
        values = [int(s.get("missed_deadlines") or 0)]
        for bus, st in (s.get("buses") or {}).items():
            labels.append(f"{bus}: missed barriers")
            values.append(int((st or {}).get("missed_barriers") or 0))
        bars = ax.barh(labels, values, color=["tab:red" if v else "tab:green" for v in values])
        for b, v in zip(bars, values, strict=True):
            ax.annotate(str(v), (b.get_width(), b.get_y() + b.get_height() / 2),
                        xytext=(4, 0), textcoords="offset points", va="center")
        ax.set_xlabel("count (frames, lockstep rounds)")
        ax.set_xlim(0, max(1, *values) * 1.15)
        frames = s.get("frames", 0)
        ax.set_title(f"missed deadlines: {values[0]} of {frames} world frames")
        ax.grid(alpha=0.3, axis="x")
        fig.tight_layout()
        return Figure(self.save(fig, "deadlines.png"), "Missed deadlines",
                      "World frames that advanced on the lockstep deadline instead of on every "
                      "actuator's command, and per bus the lockstep barriers a node missed.")

    def faults(self) -> tuple[Figure, bool]:
        plt = self.plt
        windows, marks = fault_timeline(self.rd)
        fig, ax = plt.subplots(figsize=(12, 4))
        rows = list(dict.fromkeys([w[0] for w in windows] + [m.row for m in marks]))
        y = {r: i for i, r in enumerate(rows)}
        for row, a, b, lab in windows:
            ax.barh(y[row], (b - a) / self.tdiv, left=a / self.tdiv, height=0.5,
                    color="tab:orange", alpha=0.35)
            ax.annotate(lab, (a / self.tdiv, y[row] + 0.3), fontsize=8)
        style = {"fired": ("|", "tab:orange", "fault fired"),
                 "detected": ("v", "tab:red", "detected"),
                 "recovered": ("^", "tab:green", "recovered"),
                 "error_frame": ("x", "tab:purple", "error frame"),
                 "died": ("X", "black", "process died")}
        for kind, (mk, col, lab) in style.items():
            pts = [m for m in marks if m.kind == kind]
            if pts:
                ax.plot([m.t_s / self.tdiv for m in pts], [y[m.row] for m in pts], ls="",
                        marker=mk, color=col, ms=9, label=f"{lab} ({len(pts)})")
        any_fault = bool(windows or marks)
        end = float(self.rd.summary.get("sim_seconds") or 0.0) or (
            self.rd.ticks_ns[-1] / NS_PER_S if len(self.rd.ticks_ns) else 1.0)
        ax.set_xlim(0, max(end, 1e-9) / self.tdiv)
        if any_fault:
            ax.set_yticks(range(len(rows)), rows)
            ax.set_ylim(-0.7, len(rows) - 0.3)
            ax.legend(loc="upper right", fontsize=8)
        else:
            ax.set_yticks([])
            self.empty(ax, "no faults")
        ax.set_xlabel(self.tlabel)
        ax.set_ylabel("bus / process")
        ax.set_title("fault timeline: injected windows, fires, detection and recovery")
        ax.grid(alpha=0.3, axis="x")
        fig.tight_layout()
        return Figure(self.save(fig, "faults.png"), "Fault timeline",
                      "Shaded: the scenario's [[fault]] windows; |: each fire in the arbiter's "
                      "fault log; ▼ detected (a device EMCY with an error code, the flight "
                      "software entering SAFE or raising a health flag, fault events); ▲ "
                      "recovered (EMCY NO_ERROR, leaving SAFE, health flags clear); × error "
                      "frames on the wire; process deaths."), any_fault

    def groups(self) -> Figure:
        rd, plt = self.rd, self.plt
        cols = rd.group_columns
        fig, axes = plt.subplots(len(cols), 1, figsize=(12, 2.6 * len(cols) + 1), sharex=True,
                                 squeeze=False)
        for ax, col in zip(axes[:, 0], cols, strict=True):
            # A swarm figure is the same for every body of a tick: plot it once then.
            series = {b: (c["sim_time_ns"], c[col]) for b, c in rd.bodies.items()
                      if col in c and np.isfinite(c[col]).any()}
            values = list(series.values())
            same = len(values) > 1 and all(
                np.array_equal(values[0][0], v[0]) and np.allclose(values[0][1], v[1],
                                                                   equal_nan=True)
                for v in values[1:])
            for b, (t, v) in (list(series.items())[:1] if same else series.items()):
                ok = np.isfinite(v)
                ax.plot(self.t(t[ok]), v[ok], color=None if same else self.colour.get(b),
                        label="swarm" if same else b)
            if not series:
                self.empty(ax, "no values")
            ax.set_ylabel(f"{col[6:]} ({_unit_of(col)})", fontsize=9)
            ax.grid(alpha=0.3)
            if series:
                ax.legend(loc="best", fontsize=8)
        axes[-1, 0].set_xlabel(self.tlabel)
        axes[0, 0].set_title("group metrics over time")
        fig.tight_layout()
        return Figure(self.save(fig, "group.png"), "Group metrics",
                      f"The telemetry's group columns: {', '.join(cols)}.")


_UNITS = (("_m_s2", "m/s²"), ("_m_s", "m/s"), ("_km", "km"), ("_m", "m"), ("_deg", "deg"),
          ("_rad", "rad"), ("_au", "AU"), ("_ns", "ns"), ("_s", "s"), ("_pct", "%"),
          ("_hz", "Hz"), ("_w_m2", "W/m²"))


def _unit_of(col: str) -> str:
    low = col.lower()
    for suffix, unit in _UNITS:
        if low.endswith(suffix):
            return unit
    return "count" if low.endswith(("_n", "_count")) else "1"


# -- the page ------------------------------------------------------------------------------


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        if v == 0 or math.isnan(v):
            return f"{v:g}"
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.6g}"
    return str(v)


def _table(headers: Iterable[str], rows: Iterable[Iterable[Any]]) -> str:
    h = "".join(f"<th>{html.escape(str(x))}</th>" for x in headers)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(x))}</td>" for x in r) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _summary_html(rd: RunData) -> str:
    s = rd.summary
    top = [("scenario", s.get("scenario")), ("overrides", " ".join(s.get("overrides") or [])
                                             or None),
           ("outcome", s.get("outcome")), ("failure", s.get("failure")),
           ("sim time (s)", s.get("sim_seconds")), ("wall time (s)", s.get("wall_seconds")),
           ("realtime factor (sim s / wall s)", s.get("realtime_factor")),
           ("world frames", s.get("frames")), ("missed deadlines", s.get("missed_deadlines")),
           ("faults fired", s.get("faults_fired")),
           ("malformed payloads", s.get("malformed_payloads"))]
    parts = [_table(("figure", "value"), top)]
    buses = s.get("buses") or {}
    if buses:
        parts.append("<h3>Buses</h3>" + _table(
            ("bus", "frames", "load mean (%)", "load max (%)", "error frames", "rejected",
             "missed barriers"),
            [(b, st.get("frames"), None if st.get("bus_load_mean") is None else
              100 * float(st["bus_load_mean"]), None if st.get("bus_load_max") is None else
              100 * float(st["bus_load_max"]), st.get("error_frames"), st.get("rejected_total"),
              st.get("missed_barriers")) for b, st in buses.items() if isinstance(st, dict)]))
    errs = s.get("estimate_errors") or {}
    final = s.get("final") or {}
    if errs or final:
        rows = []
        for sail in dict.fromkeys([*errs, *final]):
            e, f = errs.get(sail) or {}, final.get(sail) or {}
            th, di = e.get("theta_deg") or {}, e.get("sun_distance_au") or {}
            rows.append((sail, f.get("theta_deg"), f.get("along_track_from_ball_m"),
                         f.get("speed_diff_m_s"), th.get("rms"), th.get("max_abs"),
                         di.get("rms"), th.get("n")))
        parts.append("<h3>Sails</h3>" + _table(
            ("sail", "final θ (deg)", "along-track from ball (m, + ahead)",
             "speed − ball (m/s)", "θ est. RMS error (deg)", "θ est. max |error| (deg)",
             "sun dist. est. RMS error (AU)", "estimates"), rows))
    procs = s.get("processes") or []
    if procs:
        parts.append("<details><summary>Processes</summary>" + _table(
            ("name", "role", "pid", "exit code", "malformed payloads"),
            [(p.get("name"), p.get("role"), p.get("pid"), p.get("exit_code"),
              p.get("malformed_payloads")) for p in procs if isinstance(p, dict)])
            + "</details>")
    return "\n".join(parts)


_CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1300px;color:#222}
table{border-collapse:collapse;margin:.5em 0 1em}td,th{border:1px solid #ccc;padding:3px 8px;
text-align:left;font-size:14px}th{background:#f2f2f2}figure{margin:1.5em 0}
img,video{max-width:100%;border:1px solid #ddd}figcaption{font-size:14px;color:#444}
.note{color:#a40}.ok{color:#070}
"""


def _img(path: Path, run_dir: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    rel = path.relative_to(run_dir).as_posix()
    return (f'<img src="data:image/png;base64,{data}" data-file="{html.escape(rel)}" '
            f'alt="{html.escape(alt)}">')


def _page(rd: RunData, figures: list[Figure], any_fault: bool, anim: Path | None,
          poster: Path | None, anim_note: str) -> str:
    name = html.escape(str(rd.summary.get("scenario") or rd.run_dir.name))
    out = [f"<!doctype html><html lang=en><head><meta charset=utf-8>"
           f"<title>ants-hil run report: {name}</title><style>{_CSS}</style></head><body>",
           f"<h1>Run report: {name}</h1>",
           f"<p>Run folder <code>{html.escape(str(rd.run_dir))}</code>, run id "
           f"<code>{html.escape(str(rd.summary.get('run_id', '?')))}</code>; "
           f"{len(rd.ticks_ns)} frames of telemetry for {len(rd.bodies)} bodies.</p>",
           "<h2>Summary</h2>", _summary_html(rd)]
    for n in rd.notes:
        out.append(f'<p class="note">{html.escape(n)}</p>')
    for fig in figures:
        out.append(f"<h2>{html.escape(fig.title)}</h2><figure>")
        if fig.path.name == "faults.png":
            out.append('<p class="ok">no faults</p>' if not any_fault else "")
        out.append(_img(fig.path, rd.run_dir, fig.title))
        out.append(f"<figcaption>{html.escape(fig.caption)}</figcaption></figure>")
    if anim is not None:
        rel = html.escape(anim.relative_to(rd.run_dir).as_posix())
        out.append("<h2>Animation</h2><figure>")
        if anim.suffix == ".mp4":
            poster_attr = ""
            if poster is not None:
                poster_attr = (' poster="data:image/png;base64,'
                               f'{base64.b64encode(poster.read_bytes()).decode("ascii")}" '
                               f'data-file="{html.escape(poster.relative_to(rd.run_dir).as_posix())}"')
            out.append(f'<video controls preload="none" width="1280"{poster_attr}>'
                       f'<source src="{rel}" type="video/mp4"></video>')
        elif anim.suffix == ".gif":
            out.append(f'<img src="{rel}" alt="animation of the run">')
        out.append(f'<figcaption>{html.escape(anim_note)} <a href="{rel}">{rel}</a>'
                   "</figcaption></figure>")
    out.append(f"<p><small>Written by <code>hil report</code> at "
               f"{time.strftime('%Y-%m-%d %H:%M:%S')}.</small></p></body></html>")
    return "\n".join(out)


def build_report(run_dir: Path, *, animation: bool = True,
                 progress: IO[str] | None = None) -> Path:
    """Write ``RUN_DIR/report/`` (PNG plots, the animation) and ``RUN_DIR/report.html``;
    return the page's path. Progress goes to ``progress`` (default stderr).

    :raises ReportError: a file of the run folder is missing or corrupt (named).
    """
    stream = sys.stderr if progress is None else progress
    run_dir = Path(run_dir)
    rd = load_run(run_dir)
    out = run_dir / "report"
    out.mkdir(exist_ok=True)
    for old in out.glob("*.png"):  # the page shows exactly what this build wrote
        old.unlink()
    p = _Plotter(rd, out)
    est = fsw_estimates(rd)
    rg = ranges(rd)
    steps: list[tuple[str, Callable[[], Figure]]] = [
        ("orbits", p.orbits), ("separation", p.separation), ("attitude", p.attitude),
        ("light force", p.light_force), ("estimates", lambda: p.estimates(est))]
    if rg:
        steps.append(("ranges", lambda: p.ranges(rg)))
    steps += [("bus load", p.bus_load), ("deadlines", p.deadlines)]
    any_fault = False

    def faults() -> Figure:
        nonlocal any_fault
        fig, any_fault = p.faults()
        return fig

    steps.append(("faults", faults))
    if rd.group_columns:
        steps.append(("group metrics", p.groups))
    total = len(steps) + (1 if animation else 0)
    figures = []
    for k, (label, fn) in enumerate(steps, start=1):
        print(f"hil report: [{k}/{total}] {label}", file=stream, flush=True)
        figures.append(fn())
    anim_path: Path | None = None
    poster: Path | None = None
    note = ""
    if animation:
        from hil.animate import animate

        print(f"hil report: [{total}/{total}] animation", file=stream, flush=True)
        anim_path = animate(run_dir, progress=stream, data=rd)
        poster = out / "animation_poster.png"
        if not poster.exists():
            poster = None
        note = {".mp4": "MP4 (MPEG-4 Part 2, mp4v): browsers may not play it; open it with "
                        "VLC or mpv.",
                ".gif": "Animated GIF (no video encoder opened).",
                }.get(anim_path.suffix, "PNG frames (no video encoder opened).")
    page = run_dir / "report.html"
    page.write_text(_page(rd, figures, any_fault, anim_path, poster, note))
    print(f"hil report: wrote {page}", file=stream, flush=True)
    return page
