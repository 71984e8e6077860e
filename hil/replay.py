"""``hil replay RUN_DIR --sail I``: one sail's recorded device traffic, fed open-loop to a
fresh flight software; its commands compared with the recorded ones.

The flight software acts only on the frames it receives (its time is the sail clock's
beacon, which is a frame too), so its answers to the recorded device frames must be the
recorded answers, byte for byte, E2E counters and CRCs included. A bug seen in a run is
then reproduced without the world, the devices or the other sails, and a change to the
flight software shows where it first behaves differently.

How it goes:

1. The sail's frames are read from the run folder's ``can/<sail>.log``; each is the
   flight software's when the DBC names ``FSW`` as its sender (``--fsw-id`` adds ids a
   flight software of your own sends), else a device's. Error frames are left out (no node
   sent them).
2. A bus of its own: ``hil canbus <sail>`` in real-time mode on a free loopback port with a
   fresh run id, i.e. the bench's own virtual CAN bus (one arbiter, the ``hil`` python-can
   interface). The flight software is started exactly as ``hil run`` starts it, with the
   run's config for that sail (``config/<sail>-fsw.json``) in which only ``bus`` is
   changed, so nothing in it needs to know it is replayed; it has ``--join-timeout`` wall
   seconds (60) to start and join the bus. Real time, not lockstep: with no world there
   are no clock ticks, and the flight software never reads bus time.
3. Ordered open-loop feed: the recorded device frames go out in order up to the next
   recorded flight-software frame; then the replay waits (``--timeout``, wall seconds) for
   the flight software's next frame and compares it with that recorded one; and so on to
   the recording's last flight-software frame (device frames after it are not sent: the
   run ended before their answers). Finally it waits ``--settle`` seconds for frames the
   recording does not have.
4. The first difference is reported: the recorded time (sim seconds), the id and DBC
   name, the recorded and replayed bytes and their DBC decoding, and the signals that
   differ; or the frame that did not come, or the one that was not recorded.

Exit status 0 when every flight-software frame is identical, 1 with the report when not,
2 for a bad command line or run folder. Everything the replay starts is stopped by PID
however it ends; its config and logs go to ``<RUN_DIR>/replay/<sail>/`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import select
import shlex
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil import HilError

__all__ = [
    "Difference",
    "RecordedFrame",
    "ReplayError",
    "ReplayResult",
    "add_replay_args",
    "load_recorded",
    "replay",
    "replay_command",
    "replay_main",
]

START_TIMEOUT_S = 60.0  # for the replay's own bus arbiter to come up
STOP_GRACE_S = 5.0
DEFAULT_JOIN_TIMEOUT_S = 60.0  # a first start on 2 cores compiles (numba) for a while
DEFAULT_TIMEOUT_S = 10.0
DEFAULT_SETTLE_S = 0.5
NS = 1_000_000_000


class ReplayError(HilError):
    """The replay could not be set up or run; the message says what to fix."""


@dataclass(frozen=True)
class RecordedFrame:
    """One frame of the recorded bus: its time (ns, as logged), the frame, and whether the
    flight software sent it."""

    t_ns: int
    msg: Any  # can.Message
    fsw: bool
    line: int  # line number in the candump log


@dataclass(frozen=True)
class Difference:
    """The first place where the replayed flight software did not do what it did in the run.

    ``kind`` is ``"mismatch"`` (another frame came), ``"missing"`` (none came within the
    timeout), or ``"extra"`` (a frame came where the recording has none). ``t_ns`` is the
    recorded frame's time, or for an extra frame the time of the last device frame sent.
    """

    kind: str
    index: int  # position among the flight software's frames (0-based)
    t_ns: int
    recorded: Any | None  # can.Message
    replayed: Any | None  # can.Message
    line: int | None = None


@dataclass
class ReplayResult:
    """What a replay did and found."""

    sail: str
    device_frames_sent: int = 0
    fsw_frames_expected: int = 0
    fsw_frames_matched: int = 0
    first_difference: Difference | None = None
    wall_s: float = 0.0
    out_dir: Path | None = None
    fsw_command: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        """Every flight-software frame came back as recorded, and nothing more."""
        return self.first_difference is None

    def report(self, db: Any = None) -> str:
        """A human-readable report (decoded with the cantools database ``db`` if given)."""
        head = (f"replay of {self.sail}: {self.device_frames_sent} device frames sent, "
                f"{self.fsw_frames_matched} of {self.fsw_frames_expected} flight-software "
                f"frames identical ({self.wall_s:.1f} s)")
        d = self.first_difference
        if d is None:
            return head + "\nno difference"
        lines = [head]
        what = {"mismatch": "a different frame", "missing": "no frame",
                "extra": "a frame the recording does not have"}[d.kind]
        ref = d.recorded if d.recorded is not None else d.replayed
        lines.append(f"first difference at t = {d.t_ns / NS:.6f} s (flight-software frame "
                     f"#{d.index}{f', log line {d.line}' if d.line else ''}): the replay sent "
                     f"{what}" + (f", id {_ident(ref)} {_name(db, ref)}" if ref is not None
                                  else ""))
        rec_sig = _decode(db, d.recorded)
        rep_sig = _decode(db, d.replayed)
        lines.append(f"  recorded: {_frame_text(d.recorded)}  {_sig_text(rec_sig)}")
        lines.append(f"  replayed: {_frame_text(d.replayed)}  {_sig_text(rep_sig)}")
        if rec_sig is not None and rep_sig is not None and d.recorded is not None \
                and d.replayed is not None \
                and d.recorded.arbitration_id == d.replayed.arbitration_id:
            diff = [f"{k} {rec_sig.get(k, '—')} → {rep_sig.get(k, '—')}"
                    for k in dict.fromkeys([*rec_sig, *rep_sig])
                    if rec_sig.get(k) != rep_sig.get(k)]
            if diff:
                lines.append("  differs in: " + ", ".join(diff))
        return "\n".join(lines)

    def as_dict(self, db: Any = None) -> dict[str, Any]:
        """The result as JSON-ready data (``--json``)."""
        d = self.first_difference
        diff = None
        if d is not None:
            diff = {"kind": d.kind, "index": d.index, "t_ns": d.t_ns, "line": d.line,
                    "recorded": _frame_dict(db, d.recorded),
                    "replayed": _frame_dict(db, d.replayed)}
        return {"sail": self.sail, "identical": self.identical,
                "device_frames_sent": self.device_frames_sent,
                "fsw_frames_expected": self.fsw_frames_expected,
                "fsw_frames_matched": self.fsw_frames_matched, "wall_s": self.wall_s,
                "fsw_command": self.fsw_command, "first_difference": diff}


# -- frames and their text ----------------------------------------------------------------------


def _ident(msg: Any) -> str:
    return f"0x{msg.arbitration_id:08X}" if msg.is_extended_id else f"0x{msg.arbitration_id:03X}"


def _db_message(db: Any, msg: Any) -> Any:
    if db is None or msg is None:
        return None
    try:
        return db.get_message_by_frame_id(msg.arbitration_id)
    except KeyError:
        return None


def _name(db: Any, msg: Any) -> str:
    m = _db_message(db, msg)
    return m.name if m is not None else "(not in the DBC)"


def _decode(db: Any, msg: Any) -> dict[str, Any] | None:
    m = _db_message(db, msg)
    if m is None:
        return None
    try:
        decoded = m.decode(bytes(msg.data), decode_choices=True)
    except Exception:
        return None
    return {k: (str(v) if not isinstance(v, int | float) else v)
            for k, v in dict(decoded).items()}


def _frame_text(msg: Any) -> str:
    if msg is None:
        return "—"
    flags = "".join(f for f, on in (("FD ", msg.is_fd), ("RTR ", msg.is_remote_frame)) if on)
    data = bytes(msg.data).hex(" ").upper() or "(no data)"
    return f"{_ident(msg)} [{len(msg.data)}] {flags}{data}"


def _sig_text(sig: dict[str, Any] | None) -> str:
    if sig is None:
        return ""
    return "{" + ", ".join(f"{k}: {v}" for k, v in sig.items()) + "}"


def _frame_dict(db: Any, msg: Any) -> dict[str, Any] | None:
    if msg is None:
        return None
    return {"arbitration_id": msg.arbitration_id, "is_extended": msg.is_extended_id,
            "is_fd": msg.is_fd, "is_remote": msg.is_remote_frame,
            "data_hex": bytes(msg.data).hex().upper(), "name": _name(db, msg),
            "signals": _decode(db, msg)}


def _same(a: Any, b: Any) -> bool:
    return (a.arbitration_id == b.arbitration_id and a.is_extended_id == b.is_extended_id
            and a.is_fd == b.is_fd and a.is_remote_frame == b.is_remote_frame
            and bytes(a.data) == bytes(b.data)
            and (not a.is_remote_frame or a.dlc == b.dlc))


# -- the run folder -------------------------------------------------------------------------------


def _scenario(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "scenario.toml"
    try:
        return tomllib.loads(path.read_text())
    except OSError:
        raise ReplayError(f"{run_dir} is not a run folder (no scenario.toml); give the folder "
                          "`hil run` wrote") from None
    except tomllib.TOMLDecodeError as exc:
        raise ReplayError(f"{path}: not TOML ({exc})") from None


def _sail_entry(sc: dict[str, Any], sail: str | None, run_dir: Path) -> dict[str, Any]:
    sails = sc.get("sail", [])
    names = [s.get("name") for s in sails]
    if sail is None:  # no --sail: the run's only sail
        if len(sails) == 1:
            return dict(sails[0])
        raise ReplayError(f"--sail: the run has {len(sails)} sails ({', '.join(map(str, names))}); "
                          "give one by its index (0 …) or its name")
    if sail.isdigit() and sail not in names:
        i = int(sail)
        if not 0 <= i < len(sails):
            raise ReplayError(f"--sail {sail}: the run has {len(sails)} sail(s): {names}")
        return dict(sails[i])
    for s in sails:
        if s.get("name") == sail:
            return dict(s)
    raise ReplayError(f"--sail {sail!r}: no such sail in {run_dir / 'scenario.toml'}; "
                      f"expected an index 0..{len(sails) - 1} or one of {names}")


def _fsw_ids(db: Any) -> set[tuple[int, bool]]:
    return {(m.frame_id, bool(m.is_extended_frame)) for m in db.messages
            if "FSW" in (m.senders or [])}


def load_recorded(run_dir: Path, sail: str, db: Any,
                  extra_fsw_ids: Sequence[int] = ()) -> list[RecordedFrame]:
    """The sail's frames from its candump log, each marked as the flight software's or not."""
    from hil.recording import RecordingError, parse_candump_line

    log = run_dir / "can" / f"{sail}.log"
    if not log.is_file():
        raise ReplayError(f"no candump log {log}: the run was made with outputs.candump "
                          "off, or the sail is not in it")
    fsw = _fsw_ids(db)
    extra = set(extra_fsw_ids)
    out = []
    with log.open() as fh:
        for lineno, line in enumerate(fh, 1):
            try:
                parsed = parse_candump_line(line)
            except RecordingError as exc:
                raise ReplayError(f"{log}:{lineno}: {exc}") from None
            if parsed is None:
                continue
            t_ns, _, msg = parsed
            if msg.is_error_frame:
                continue
            key = (msg.arbitration_id, bool(msg.is_extended_id))
            out.append(RecordedFrame(t_ns, msg, key in fsw or msg.arbitration_id in extra,
                                     lineno))
    return out


# -- processes ------------------------------------------------------------------------------------


def _stop(proc: subprocess.Popen[Any] | None) -> None:
    """SIGTERM, then SIGKILL, a process we started; by its PID only."""
    if proc is None:
        return
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


def _start_arbiter(sail: str, run_id: str, sc: dict[str, Any], log: Path
                   ) -> tuple[subprocess.Popen[str], str]:
    bus = sc.get("bus", {})
    cmd = [sys.executable, "-m", "hil", "canbus", sail, "--run", run_id, "--mode", "realtime"]
    if bus.get("bitrate"):
        cmd += ["--bitrate", str(int(bus["bitrate"]))]
    if bus.get("data_bitrate"):
        cmd += ["--data-bitrate", str(int(bus["data_bitrate"]))]
    with log.open("w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL,
                                text=True, start_new_session=True)
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], START_TIMEOUT_S)
    line = proc.stdout.readline() if ready else ""
    if not line.startswith("READY "):
        _stop(proc)
        raise ReplayError(f"the replay's bus arbiter did not start; see {log}")
    return proc, line.split()[1]


def _last_line(log: Path) -> str:
    """The last non-empty line of a log (only its end is read), or "" if there is none."""
    try:
        with log.open("rb") as fh:
            size = fh.seek(0, os.SEEK_END)
            fh.seek(max(0, size - 8192))
            tail = fh.read().decode(errors="replace")
    except OSError:
        return ""
    lines = [line.strip() for line in tail.splitlines() if line.strip()]
    return lines[-1] if lines else ""


def _exited(proc: subprocess.Popen[bytes], when: str, log: Path) -> ReplayError:
    """The error for a flight software that ended ``when``, with the last line it wrote
    (usually the reason: an unknown config key, a Python exception)."""
    last = _last_line(log)
    return ReplayError(f"the flight software exited with code {proc.returncode} {when}; "
                       + (f"the last line of {log}: {last}" if last else f"{log} is empty"))


class _AttachWatch:
    """Watches a bus's event stream for a node other than ours attaching."""

    def __init__(self, session: Any, run_id: str, channel: str, ours: str) -> None:
        from hil.vcan.wire import KIND_EVENT, BusEvent, EventKind, iter_unbundled, log_key

        self.cond = threading.Condition()
        self.nodes: list[str] = []

        def on_rx(sample: Any) -> None:
            try:
                for payload in iter_unbundled(sample.payload.to_bytes()):
                    if payload[:1] != bytes((KIND_EVENT,)):
                        continue
                    ev = BusEvent.unpack(payload)
                    if ev.event is EventKind.ATTACHED and ev.node != ours:
                        with self.cond:
                            self.nodes.append(ev.node)
                            self.cond.notify_all()
            except ValueError:
                return

        # The arbiter's record stream carries every event, whatever route the nodes read.
        self.sub = session.declare_subscriber(log_key(run_id, channel), on_rx)

    def wait(self, proc: subprocess.Popen[bytes], timeout: float, log: Path) -> str:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not self.nodes:
                if proc.poll() is not None:
                    raise _exited(proc, "before it joined the bus", log)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ReplayError(f"the flight software did not join the bus within "
                                      f"{timeout:g} s (--join-timeout); see {log}")
                self.cond.wait(min(left, 0.2))
            return self.nodes[0]


def _fsw_command(sc_sail: dict[str, Any], fsw_cmd: str | Sequence[str] | None,
                 cfg: Path) -> list[str]:
    """The flight software's command line, as ``hil run`` builds it: a user command gets the
    config path appended; the bench's own is ``python -m flightsw --config FILE``."""
    if fsw_cmd:
        user = shlex.split(fsw_cmd) if isinstance(fsw_cmd, str) else list(fsw_cmd)
        return [*user, str(cfg)]
    scenario_cmd = (sc_sail.get("fsw") or {}).get("command")
    if scenario_cmd:
        return [*scenario_cmd, str(cfg)]
    return [sys.executable, "-m", "flightsw", "--config", str(cfg)]


def _parse_set(items: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise ReplayError(f"--set {item!r}: expected KEY=VALUE, e.g. --set theta_deg=-20")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


# -- the replay -----------------------------------------------------------------------------------


def replay(run_dir: str | Path, sail: str | None, *, fsw_cmd: str | Sequence[str] | None = None,
           sets: Sequence[str] = (), timeout_s: float = DEFAULT_TIMEOUT_S,
           settle_s: float = DEFAULT_SETTLE_S, out_dir: str | Path | None = None,
           until_s: float | None = None, extra_fsw_ids: Sequence[int] = (),
           join_timeout_s: float = DEFAULT_JOIN_TIMEOUT_S) -> ReplayResult:
    """Replay one sail of a run folder against a fresh flight software (module docstring).

    :param sail: the sail's name or its index in the scenario; None: the only sail.
    :param fsw_cmd: the flight software's command (the config path is appended), default the
        scenario's ``sail.fsw.command`` or ``python -m flightsw --config``.
    :param sets: ``KEY=VALUE`` changes to the flight software's config (JSON values).
    :param timeout_s: wall seconds to wait for each flight-software frame.
    :param settle_s: wall seconds to wait, after the last one, for frames not recorded.
    :param until_s: replay only the recording's first ``until_s`` sim seconds.
    :param join_timeout_s: wall seconds to wait for the flight software to start and join
        the bus, before the first frame is sent.
    :raises ReplayError: for a bad run folder or when the processes cannot be started.
    """
    import can
    import zenoh

    from devices.icd import load_database
    from envsim.wire import new_run_id, zenoh_config

    t_start = time.monotonic()
    run = Path(run_dir)
    sc = _scenario(run)
    entry = _sail_entry(sc, None if sail is None else str(sail), run)
    name = str(entry["name"])
    cfg_src = run / "config" / f"{name}-fsw.json"
    try:
        cfg = json.loads(cfg_src.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ReplayError(f"cannot read the flight software's config {cfg_src}: {exc}") from None
    cfg.update(_parse_set(sets))
    db = load_database()
    frames = load_recorded(run, name, db, extra_fsw_ids)
    if until_s is not None:
        frames = [f for f in frames if f.t_ns <= round(until_s * NS)]
    last_fsw = max((i for i, f in enumerate(frames) if f.fsw), default=-1)
    frames = frames[:last_fsw + 1]
    out = Path(out_dir) if out_dir is not None else run / "replay" / name
    if out.exists() and not out.is_dir():
        raise ReplayError(f"--out {out}: is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReplayError(f"cannot create the replay's folder {out}: {exc.strerror or exc} "
                          "(give another with --out)") from None
    result = ReplayResult(name, fsw_frames_expected=sum(f.fsw for f in frames), out_dir=out)

    run_id = new_run_id()
    arbiter: subprocess.Popen[str] | None = None
    fsw: subprocess.Popen[bytes] | None = None
    session: Any = None
    bus: Any = None
    fsw_log = out / "fsw.log"
    try:
        arbiter, endpoint = _start_arbiter(name, run_id, sc, out / "arbiter.log")
        session = zenoh.open(zenoh_config(connect=[endpoint], mode="client"))
        bus = can.Bus(interface="hil", channel=name, endpoint=endpoint, run=run_id,
                      node="replay")
        watch = _AttachWatch(session, run_id, name, "replay")
        cfg["bus"] = {"interface": "hil", "channel": name, "endpoint": endpoint, "run": run_id,
                      "node": "fsw"}
        cfg_path = out / "fsw.json"
        cfg_path.write_text(json.dumps(cfg, indent=1, sort_keys=True))
        result.fsw_command = _fsw_command(entry, fsw_cmd, cfg_path)
        with fsw_log.open("wb") as log:
            try:
                fsw = subprocess.Popen(result.fsw_command, stdout=log, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL, start_new_session=True)
            except OSError as exc:
                raise ReplayError(f"cannot start the flight software "
                                  f"{result.fsw_command}: {exc}") from None
        watch.wait(fsw, join_timeout_s, fsw_log)
        _feed(bus, frames, result, timeout_s, settle_s, fsw, fsw_log)
    finally:
        if bus is not None:
            bus.shutdown()
        _stop(fsw)
        if session is not None:
            session.close()
        _stop(arbiter)
        result.wall_s = time.monotonic() - t_start
    return result


def _recv_fsw(bus: Any, deadline: float) -> Any | None:
    """The flight software's next data frame before the wall-clock deadline, or None."""
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        msg = bus.recv(timeout=left)
        if msg is None:
            return None
        if not msg.is_error_frame:
            return msg


def _feed(bus: Any, frames: list[RecordedFrame], result: ReplayResult, timeout_s: float,
          settle_s: float, fsw: subprocess.Popen[bytes], fsw_log: Path) -> None:
    import can

    index = 0
    last_device_ns = 0
    for f in frames:
        if not f.fsw:
            m = f.msg
            bus.send(can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                                 is_remote_frame=m.is_remote_frame, is_fd=m.is_fd,
                                 bitrate_switch=m.bitrate_switch,
                                 error_state_indicator=m.error_state_indicator, dlc=m.dlc,
                                 data=bytes(m.data)))
            result.device_frames_sent += 1
            last_device_ns = f.t_ns
            continue
        got = _recv_fsw(bus, time.monotonic() + timeout_s)
        if got is None:
            if fsw.poll() is not None:
                raise _exited(fsw, "during the replay", fsw_log)
            result.first_difference = Difference("missing", index, f.t_ns, f.msg, None, f.line)
            return
        if not _same(got, f.msg):
            result.first_difference = Difference("mismatch", index, f.t_ns, f.msg, got, f.line)
            return
        result.fsw_frames_matched += 1
        index += 1
    extra = _recv_fsw(bus, time.monotonic() + settle_s)
    if extra is not None:
        result.first_difference = Difference("extra", index, last_device_ns, None, extra)


# -- command line ---------------------------------------------------------------------------------


def hex_can_id(text: str) -> int:
    """An argparse ``type``: a CAN id in hex (``412``, ``0x412``, up to ``1FFFFFFF``)."""
    try:
        ident = int(text, 16)
    except ValueError:
        ident = -1
    if not 0 <= ident <= 0x1FFFFFFF:
        raise argparse.ArgumentTypeError(f"expected a hex CAN id such as 0x412 (at most "
                                         f"0x1FFFFFFF), got {text!r}")
    return ident


def seconds_type(zero_ok: bool) -> Callable[[str], float]:
    """An argparse ``type``: a finite number of seconds, ≥ 0 if ``zero_ok`` else > 0."""
    bound = "≥ 0" if zero_ok else "> 0"

    def seconds(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and (value >= 0 if zero_ok else value > 0)):
            raise argparse.ArgumentTypeError(f"expected seconds {bound}, got {text!r}")
        return value

    return seconds


def add_replay_args(p: argparse.ArgumentParser) -> None:
    """The options of ``hil replay``."""
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder `hil run` wrote")
    p.add_argument("--sail", metavar="I",
                   help="the sail: its index in the scenario (0, 1, …) or its name; "
                        "needed when the run has more than one")
    p.add_argument("--fsw-cmd", metavar="CMD",
                   help="flight software to replay (shell words; the config path is appended), "
                        "default: the run's, e.g. 'python my_fsw.py'")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="change the flight software's config (JSON value), e.g. step_deg=1.0")
    p.add_argument("--until", type=seconds_type(zero_ok=True), metavar="S", dest="until_s",
                   help="replay only the first S simulated seconds")
    p.add_argument("--timeout", type=seconds_type(zero_ok=False), default=DEFAULT_TIMEOUT_S,
                   metavar="S",
                   help=f"wall seconds to wait for each flight-software frame "
                        f"({DEFAULT_TIMEOUT_S:g})")
    p.add_argument("--join-timeout", type=seconds_type(zero_ok=False),
                   default=DEFAULT_JOIN_TIMEOUT_S, metavar="S",
                   help=f"wall seconds to wait, before the first frame, for the flight software "
                        f"to start and join the bus ({DEFAULT_JOIN_TIMEOUT_S:g})")
    p.add_argument("--settle", type=seconds_type(zero_ok=True), default=DEFAULT_SETTLE_S,
                   metavar="S",
                   help=f"wall seconds to wait at the end for frames the recording does not have "
                        f"({DEFAULT_SETTLE_S:g})")
    p.add_argument("--fsw-id", dest="fsw_ids", action="append", default=[],
                   type=hex_can_id, metavar="HEXID",
                   help="an id (hex) the flight software sends that the DBC does not say")
    p.add_argument("--out", type=Path, help="folder for the replay's config and logs "
                                           "(default RUN_DIR/replay/<sail>)")
    p.add_argument("--json", type=Path, metavar="FILE",
                   help="also write the result as JSON (its folder must exist)")


def replay_command(args: argparse.Namespace) -> int:
    """Run ``hil replay`` from parsed arguments; 0 identical, 1 different, 2 unusable."""
    from devices.icd import load_database

    try:
        if args.json is not None:  # before the replay, not after it has been done for nothing
            _check_json_path(args.json)
        result = replay(args.run_dir, args.sail, fsw_cmd=args.fsw_cmd, sets=args.sets,
                        timeout_s=args.timeout, settle_s=args.settle, out_dir=args.out,
                        until_s=args.until_s, extra_fsw_ids=args.fsw_ids,
                        join_timeout_s=args.join_timeout)
    except ReplayError as exc:
        print(f"hil replay: error: {exc}", file=sys.stderr)
        return 2
    db = load_database()
    print(result.report(db))
    if args.json is not None:
        try:
            args.json.write_text(json.dumps(result.as_dict(db), indent=1))
        except OSError as exc:
            print(f"hil replay: error: --json {args.json}: cannot write it: "
                  f"{exc.strerror or exc}", file=sys.stderr)
            return 2
    return 0 if result.identical else 1


def _check_json_path(path: Path) -> None:
    """A ``--json`` file can be written where it is asked for, else a :class:`ReplayError`."""
    if path.is_dir():
        raise ReplayError(f"--json {path}: is a folder; give a file name, e.g. {path / 'x.json'}")
    folder = path.parent
    if not folder.is_dir():
        raise ReplayError(f"--json {path}: there is no folder {folder} to write it in")
    if not os.access(folder, os.W_OK):
        raise ReplayError(f"--json {path}: the folder {folder} is not writable")


def replay_main(argv: Sequence[str] | None = None) -> int:
    """``hil replay`` as a function: parse ``argv`` and run it."""
    p = argparse.ArgumentParser(prog="hil replay", description=__doc__.split("\n\n")[0])
    add_replay_args(p)
    return replay_command(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(replay_main())
