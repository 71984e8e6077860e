"""The ``hil`` command line.

Subcommands (``hil <command> --help`` for each)::

    hil run SCENARIO [--out DIR] [--set KEY=VALUE]... [--realtime FACTOR]
    hil canbus CHANNEL... [--port P] [--run R] [--bitrate B] [--mode realtime|lockstep]
    hil candump CHANNEL [-l FILE] [-n COUNT]
    hil cansend CHANNEL 123#DEADBEEF
    hil bridge CHANNEL --to socketcan:vcan0
    hil report RUN_DIR [--no-animation]
    hil replay RUN_DIR --sail NAME [--fsw-cmd ...]
    hil mcap RUN_DIR

``canbus`` hosts the arbiter of one or more virtual CAN buses and prints the
``CAN_CONFIG`` to export; ``candump`` and ``cansend`` behave like can-utils' tools on such a
bus. They find the arbiter from ``--endpoint``/``--port``/``--run``, else from
``CAN_CONFIG`` or a python-can config file, else from ``ANTS_HIL_ENDPOINT``/``ANTS_HIL_RUN``.

To add a subcommand, write ``_x_args(parser)`` and ``_x(args) -> int`` and append a row to
:data:`COMMANDS`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple, TextIO

import can

from hil import ConfigError, HilError
from hil.vcan.bits import CAN_FD_LENGTHS

__all__ = ["COMMANDS", "build_parser", "format_frame_line", "format_log_line", "main",
           "parse_frame"]

CAN_ERR_FLAG = 0x20000000
CANFD_BRS = 0x01
CANFD_ESI = 0x02


class Command(NamedTuple):
    """One subcommand: its name, one-line help, argument setup and body (returns status)."""

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# -- frame text (can-utils syntax) ----------------------------------------------------------


def format_log_line(msg: can.Message, channel: str) -> str:
    """One candump log line, ``(1700000000.000000) sail0 123#DEADBEEF`` (no newline).

    Standard ids as 3 hex digits, extended as 8; remote frames ``123#R`` (``R<dlc>`` when
    dlc > 0); FD frames ``123##<flags><data>`` with the BRS (1) / ESI (2) nibble; error
    frames with ``CAN_ERR_FLAG`` in the id, as ``candump -l`` writes them.
    ``msg.timestamp`` is written as is (the hil bus gives bus time in seconds).
    """
    return format_frame_line(
        msg.timestamp, channel, msg.arbitration_id, bytes(msg.data), msg.dlc,
        extended=msg.is_extended_id, remote=msg.is_remote_frame, fd=msg.is_fd,
        brs=msg.bitrate_switch, esi=msg.error_state_indicator, error=msg.is_error_frame)


def format_frame_line(timestamp: float, channel: str, ident: int, data: bytes, dlc: int, *,
                      extended: bool = False, remote: bool = False, fd: bool = False,
                      brs: bool = False, esi: bool = False, error: bool = False) -> str:
    """:func:`format_log_line` of a frame given by its fields (no Message to build: the
    recorder writes every frame of every bus)."""
    ts = f"({timestamp:.6f}) {channel} "
    if error:
        return f"{ts}{CAN_ERR_FLAG | ident:08X}#{data.hex().upper()}"
    text_id = f"{ident:08X}" if extended else f"{ident:03X}"
    if remote:
        return f"{ts}{text_id}#R{dlc if dlc else ''}"
    if fd:
        nibble = (CANFD_BRS if brs else 0) | (CANFD_ESI if esi else 0)
        return f"{ts}{text_id}##{nibble:X}{data.hex().upper()}"
    return f"{ts}{text_id}#{data.hex().upper()}"


def _hex_bytes(text: str, what: str) -> bytes:
    digits = text.replace(".", "")
    if len(digits) % 2:
        raise ConfigError(f"{what}: odd number of hex digits in {text!r}")
    try:
        return bytes.fromhex(digits)
    except ValueError:
        raise ConfigError(f"{what}: {text!r} is not hex bytes") from None


def parse_frame(text: str) -> can.Message:
    """A frame in cansend syntax as a python-can Message.

    ``123#DEADBEEF`` standard (3 hex digits), ``12345678#..`` extended (8 digits),
    ``123#R`` / ``123#R8`` remote with optional length, ``123##1AABB`` CAN FD with the flags
    nibble (1 = BRS, 2 = ESI) then data; FD data is padded with zeros to the next valid FD
    length, as the kernel does. Bytes may be separated by dots (``11.22.33``).

    :raises ConfigError: (a ValueError) with what is wrong and the accepted forms.
    """
    usage = ("expected <id>#<data>, <id>#R[len], or <id>##<flags><data>; <id> is 3 hex "
             "digits (standard) or 8 (extended), e.g. 123#DEADBEEF")
    ident_text, sep, rest = text.strip().partition("#")
    if not sep:
        raise ConfigError(f"{text!r}: no '#'; {usage}")
    if len(ident_text) not in (3, 8):
        raise ConfigError(f"{text!r}: id {ident_text!r} must be 3 or 8 hex digits; {usage}")
    try:
        ident = int(ident_text, 16)
    except ValueError:
        raise ConfigError(f"{text!r}: id {ident_text!r} is not hex; {usage}") from None
    extended = len(ident_text) == 8
    if not extended and ident > 0x7FF:
        raise ConfigError(f"{text!r}: standard id 0x{ident:X} > 0x7FF")
    if extended and ident > 0x1FFFFFFF:
        raise ConfigError(f"{text!r}: extended id 0x{ident:X} > 0x1FFFFFFF")
    if rest.startswith("#"):
        if len(rest) < 2:
            raise ConfigError(f"{text!r}: CAN FD needs a flags nibble after '##'; {usage}")
        try:
            nibble = int(rest[1], 16)
        except ValueError:
            raise ConfigError(f"{text!r}: FD flags {rest[1]!r} is not a hex digit") from None
        data = _hex_bytes(rest[2:], text)
        if len(data) > 64:
            raise ConfigError(f"{text!r}: CAN FD carries at most 64 bytes, got {len(data)}")
        length = next(n for n in CAN_FD_LENGTHS if n >= len(data))
        data += bytes(length - len(data))
        return can.Message(arbitration_id=ident, is_extended_id=extended, is_fd=True,
                           bitrate_switch=bool(nibble & CANFD_BRS),
                           error_state_indicator=bool(nibble & CANFD_ESI), data=data)
    if rest[:1] in ("R", "r"):
        dlc_text = rest[1:]
        if dlc_text and not (dlc_text.isdigit() and int(dlc_text) <= 8):
            raise ConfigError(f"{text!r}: remote length {dlc_text!r} must be 0..8")
        return can.Message(arbitration_id=ident, is_extended_id=extended,
                           is_remote_frame=True, dlc=int(dlc_text or 0))
    data = _hex_bytes(rest, text)
    if len(data) > 8:
        raise ConfigError(f"{text!r}: classical CAN carries at most 8 bytes (use ## for FD)")
    return can.Message(arbitration_id=ident, is_extended_id=extended, data=data)


# -- shared options -------------------------------------------------------------------------


def tcp_port(text: str) -> int:
    """An argparse ``type``: a TCP port, 1 … 65535 (else a usage error, status 2)."""
    try:
        port = int(text)
    except ValueError:
        port = 0
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port 1 … 65535, got {text!r}")
    return port


def _add_bus_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("channel", help="bus name, e.g. sail0")
    p.add_argument("--endpoint", help="arbiter endpoint tcp/127.0.0.1:PORT (else CAN_CONFIG)")
    p.add_argument("--port", type=tcp_port,
                   help="short for --endpoint tcp/127.0.0.1:PORT")
    p.add_argument("--run", help="run id (else CAN_CONFIG, $ANTS_HIL_RUN, or 'dev')")
    p.add_argument("--node", help="node name on the bus (default: generated)")
    p.add_argument("--from", dest="run_dir", metavar="RUN_DIR",
                   help="the bus of a `hil run` that is going on: its endpoint and run id "
                   "from RUN_DIR/events.jsonl")


def live_bus_address(run_dir: str) -> tuple[str, str]:
    """``(endpoint, run id)`` of the arbiter of a run that is going on, from its folder's
    ``events.jsonl`` (the last ``arbiter_ready``); :class:`ConfigError` saying why not."""
    import json
    from pathlib import Path

    events = Path(run_dir) / "events.jsonl"
    if not events.is_file():
        raise ConfigError(f"--from {run_dir}: no events.jsonl there; give the folder "
                          "`hil run` is writing (its --out)")
    ready: dict[str, Any] | None = None
    ended = False
    with events.open() as f:
        for line in f:
            try:
                ev = json.loads(line)
            except ValueError:
                continue  # a line the launcher is still writing
            if ev.get("event") == "arbiter_ready":
                ready = ev
            ended = ended or ev.get("event") == "run_end"
    if ready is None:
        raise ConfigError(f"--from {run_dir}: its bus arbiter is not up yet (no arbiter_ready "
                          "in events.jsonl)")
    if ended:
        raise ConfigError(f"--from {run_dir}: that run has ended; its frames are in "
                          f"{Path(run_dir) / 'can'}/<sail>.log")
    return str(ready["endpoint"]), str(ready["run"])


def _bus_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The hil bus's settings from the options given, with its endpoint found as
    :class:`~hil.vcan.interface.HilBus` finds it (the options, else CAN_CONFIG / config
    files, else ``$ANTS_HIL_ENDPOINT``) and checked before anything connects: none at all,
    or one off loopback (the bench's network rule), is a :class:`ConfigError`."""
    import os

    from envsim.wire import NetworkRuleError, loopback_endpoint, zenoh_config
    from hil.vcan.interface import ENV_ENDPOINT

    kwargs: dict[str, Any] = {k: getattr(args, k) for k in ("endpoint", "port", "run", "node")
                              if getattr(args, k) is not None}
    if getattr(args, "run_dir", None):
        if {"endpoint", "port", "run"} & set(kwargs):
            raise ConfigError("--from takes the endpoint and run id from the run folder: "
                              "give it without --endpoint, --port and --run")
        kwargs["endpoint"], kwargs["run"] = live_bus_address(args.run_dir)
    try:
        cfg = can.util.load_config(config={"interface": "hil", "channel": args.channel,
                                           **kwargs})
    except ValueError as exc:  # e.g. CAN_CONFIG that is not JSON
        raise ConfigError(f"the bus settings (CAN_CONFIG or a python-can config file): {exc}"
                          ) from None
    endpoint, port = cfg.get("endpoint"), cfg.get("port")
    try:
        if endpoint is None and port is not None:
            endpoint = loopback_endpoint(int(port))
        if endpoint is None:
            endpoint = os.environ.get(ENV_ENDPOINT)
        if endpoint is None:
            raise ConfigError(
                "no bus to join: give --endpoint tcp/127.0.0.1:PORT (or --port PORT, or --from "
                "RUN_DIR), or export the CAN_CONFIG that `hil canbus "
                f"{args.channel}` prints (or ${ENV_ENDPOINT})")
        zenoh_config(connect=[str(endpoint)], mode="client")  # the network rule
    except NetworkRuleError as exc:
        raise ConfigError(str(exc)) from None
    kwargs["endpoint"] = str(endpoint)
    return kwargs


def _open_bus(args: argparse.Namespace, **extra: Any) -> can.BusABC:
    """A hil bus from the options given, the rest from CAN_CONFIG / config files / env."""
    return can.Bus(interface="hil", channel=args.channel, **_bus_kwargs(args), **extra)


def _sigterm_as_interrupt() -> None:
    def raise_interrupt(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, raise_interrupt)


# -- canbus ---------------------------------------------------------------------------------


def _canbus_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("channels", nargs="+", metavar="CHANNEL", help="bus names, e.g. sail0")
    p.add_argument("--port", type=int, help="router port on 127.0.0.1 (default: a free one)")
    p.add_argument("--run", default="dev", help="run id; keys live under ants/<run>/ (dev)")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="bit/s (1000000)")
    p.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bit/s (default: same)")
    p.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime",
                   help="bus time from the wall clock, or from ClockTicks on ants/<run>/clock")
    p.add_argument("--seed", type=int, default=0, help="seed of probabilistic faults")
    p.add_argument("--berr-reporting", action="store_true",
                   help="an error frame for every bus error, not only state changes")
    p.add_argument("--stats-period", type=float, default=1.0, help="seconds between stats")
    p.add_argument("--frame-ms", type=int, default=1000,
                   help="lockstep: the world's frame; the wire runs at most this far past a tick")
    p.add_argument("--quantum-us", type=int, default=1000,
                   help="lockstep: bus time per round before every node must catch up (1000)")
    p.add_argument("--barrier-deadline", type=float, default=10.0,
                   help="lockstep: wall seconds to wait for a node before going on (10)")
    p.add_argument("--faults", metavar="FILE",
                   help="JSON list of scenario [[fault]] tables to install at start")
    p.add_argument("--no-local-links", action="store_true",
                   help="serve nodes over zenoh only, no Unix socket for nodes on this host")


def load_faults(path: str) -> tuple[tuple[str, Any], ...]:
    """Scenario fault tables (JSON) as (channel, FaultRule) pairs for the arbiter."""
    from hil.vcan.wire_model import FaultRule

    rules = []
    try:
        with open(path) as fh:
            tables = json.load(fh)
    except OSError as exc:
        raise ConfigError(f"--faults {path}: cannot read it ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--faults {path}: not valid JSON ({exc})") from None
    if not isinstance(tables, list):
        raise ConfigError(f"--faults {path}: expected a JSON list of fault tables")
    for i, f in enumerate(tables):
        try:
            end = f.get("end_s")
            rules.append((f["bus"], FaultRule(
                kind=f["kind"], ids=frozenset(f["ids"]) if f.get("ids") else None,
                node=f.get("node"), probability=float(f.get("probability", 1.0)),
                start_ns=round(float(f.get("start_s", 0.0)) * 1e9),
                end_ns=None if end is None else round(float(end) * 1e9),
                delay_ns=round(float(f.get("delay_ms", 0.0)) * 1e6),
                babble_id=int(f.get("babble_id", 0)),
            )))
        except KeyError as exc:
            raise ConfigError(f"--faults {path}: table {i} lacks {exc}") from None
        except (AttributeError, TypeError, ValueError) as exc:
            raise ConfigError(f"--faults {path}: table {i}: {exc}") from None
    return tuple(rules)


def _canbus(args: argparse.Namespace) -> int:
    from hil.vcan.arbiter import Arbiter, ArbiterConfig
    from hil.vcan.arbiter import main as arbiter_main

    config = ArbiterConfig(
        channels=tuple(args.channels), run=args.run, port=args.port,
        bitrate_bps=args.bitrate, data_bitrate_bps=args.data_bitrate, mode=args.mode,
        seed=args.seed, berr_reporting=args.berr_reporting, stats_period_s=args.stats_period,
        frame_ns=args.frame_ms * 1_000_000, quantum_ns=args.quantum_us * 1000,
        barrier_deadline_s=args.barrier_deadline,
        faults=load_faults(args.faults) if args.faults else (),
        local_links=not args.no_local_links,
    )

    def hint(arbiter: Arbiter) -> None:
        cfg = {"interface": "hil", "endpoint": arbiter.endpoint, "run": args.run}
        ch = args.channels[0]
        print(f"export CAN_CONFIG='{json.dumps(cfg)}'", file=sys.stderr)
        print(f"# then e.g.: hil candump {ch}  |  hil cansend {ch} 123#DEADBEEF  |  "
              f"python -m can.logger -i hil -c {ch}", file=sys.stderr, flush=True)

    return arbiter_main(config, on_ready=hint)


# -- candump --------------------------------------------------------------------------------


def _candump_args(p: argparse.ArgumentParser) -> None:
    _add_bus_options(p)
    p.add_argument("-l", "--log", metavar="FILE",
                   help="write the candump log to FILE instead of stdout")
    p.add_argument("-n", "--count", type=int, help="exit after COUNT frames")
    p.add_argument("--filter", nargs="+", metavar="ID:MASK", default=(),
                   help="hex id:mask filters (a frame passes if any matches)")


def _parse_filters(items: Sequence[str]) -> list[Any]:
    filters = []
    for item in items:
        ident, sep, mask = item.partition(":")
        try:
            if not sep:
                raise ValueError(item)
            filters.append({"can_id": int(ident, 16), "can_mask": int(mask, 16)})
        except ValueError:
            raise ConfigError(f"--filter {item!r}: expected hex ID:MASK, e.g. 123:7FF") \
                from None
    return filters


def _candump(args: argparse.Namespace) -> int:
    filters = _parse_filters(args.filter) or None
    try:
        out: TextIO = open(args.log, "w") if args.log else sys.stdout  # noqa: SIM115
    except OSError as exc:
        raise ConfigError(f"--log {args.log}: cannot write it: {exc.strerror or exc}") from None
    _sigterm_as_interrupt()
    seen = 0
    try:
        with _open_bus(args, can_filters=filters) as bus:
            print(f"candump: listening on {bus.channel_info}", file=sys.stderr, flush=True)
            while args.count is None or seen < args.count:
                msg = bus.recv(timeout=0)
                if msg is None:
                    out.flush()  # idle: make what we have visible, then block
                    msg = bus.recv()
                    if msg is None:
                        continue
                out.write(format_log_line(msg, args.channel) + "\n")
                seen += 1
    except KeyboardInterrupt:
        pass
    finally:
        out.flush()
        if out is not sys.stdout:
            out.close()
    return 0


# -- cansend --------------------------------------------------------------------------------


def _cansend_args(p: argparse.ArgumentParser) -> None:
    _add_bus_options(p)
    p.add_argument("frame", help="123#DEADBEEF, 12345678#.., 123#R, 123##1AABB")
    p.add_argument("--timeout", type=float, default=5.0,
                   help="seconds to wait until the frame is on the wire (5)")


def _cansend(args: argparse.Namespace) -> int:
    msg = parse_frame(args.frame)
    with _open_bus(args, receive_own_messages=True) as bus:
        bus.send(msg)
        # Leaving detaches the node, which discards frames not yet on the wire: wait for
        # our own echo, which comes once the frame has been transmitted.
        deadline = time.monotonic() + args.timeout
        errors = 0
        while (left := deadline - time.monotonic()) > 0:
            echo = bus.recv(timeout=left)
            if echo is not None and echo.is_error_frame:
                errors += 1
            elif echo is not None and not echo.is_rx:
                return 0
        why = ("it was never acknowledged: is another node on the bus? (e.g. `hil candump "
               f"{args.channel}`)" if errors else
               "a lockstep bus sends only as sim time advances")
        print(f"hil cansend: the frame was not transmitted within {args.timeout} s; {why}",
              file=sys.stderr)
        return 1


# -- entry point ----------------------------------------------------------------------------

# -- run ------------------------------------------------------------------------------------


def default_out(name: str, root: str | Path = "runs") -> Path:
    """``runs/<name>-<date>-<time>``, with ``-2``, ``-3`` … if a run of the same second
    took it (runs started one after another in a loop)."""
    base = Path(root) / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out, k = base, 1
    while out.exists():
        k += 1
        out = base.with_name(f"{base.name}-{k}")
    return out


def make_out_folder(path: Path, option: str = "--out") -> None:
    """Create the output folder ``path`` (and its parents) before any work is done, so
    that a path that cannot be one is a :class:`ConfigError` (status 2) naming it and the
    system's reason, not a traceback later on."""
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{option} {path}: is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{option} {path}: cannot create the folder: "
                          f"{exc.strerror or exc}") from None


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario file, e.g. scenarios/demo.toml")
    p.add_argument("--out", metavar="DIR",
                   help="run folder (default: runs/<name>-<date>-<time>, -2, -3 … after "
                        "it if that is taken)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field, e.g. --set run.duration_s=60 (repeatable)")
    p.add_argument("--realtime", type=float, metavar="FACTOR",
                   help="real-time mode at FACTOR × the wall clock instead of lockstep")
    p.add_argument("--no-report", action="store_true",
                   help="do not write report.html and its plots at the end of the run")
    p.add_argument("--mcap", action="store_true",
                   help="record every zenoh stream and CAN frame into RUN_DIR/run.mcap")
    p.add_argument("--mcap-images", action="store_true",
                   help="--mcap, with the sensor images (large)")


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hil.launcher import Run
    from hil.scenario import ScenarioError, load

    overrides = list(args.set)
    if args.realtime is not None:
        overrides += ["run.time_mode=realtime", f"run.realtime_factor={args.realtime}"]
    if args.mcap:
        overrides.append("outputs.mcap=true")
    if args.mcap_images:
        overrides.append("outputs.mcap_images=true")
    try:
        sc = load(args.scenario, overrides)
    except ScenarioError as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return 2
    name = sc.data["run"]["name"]
    out = Path(args.out) if args.out else default_out(name)
    if out.is_dir() and any(out.iterdir()):
        print(f"hil run: {out} exists and is not empty; give another --out", file=sys.stderr)
        return 2
    from hil.topology import realtime_warnings

    for warning in realtime_warnings(sc):
        print(f"hil run: warning: {warning}", file=sys.stderr)
    run = Run(sc, out)
    if missing := run.missing_programs():
        for m in missing:
            print(f"hil run: {m}", file=sys.stderr)
        return 2
    make_out_folder(out)
    status = run.execute()
    # From here the run is over: a reader that went away (2>&1 | head) must not cost it its
    # report, nor turn its status into the broken pipe's.
    err: Any = _Tolerant(sys.stderr)
    s: dict[str, Any] = run.summary
    print(f"hil run: {s['outcome']} — {s['sim_seconds']:.1f} sim s in {s['wall_seconds']:.2f} "
          f"wall s ({s['realtime_factor']:.1f}× real time), {s['missed_deadlines']} missed "
          f"deadlines; run folder {out}", file=err)
    if s["failure"]:
        print(f"hil run: {s['failure']}", file=err)
    for sail, e in s["estimate_errors"].items():
        th, dist = e["theta_deg"], e["sun_distance_au"]
        fin = s["final"].get(sail, {})
        where = ""
        if "along_track_from_ball_m" in fin:
            d = fin["along_track_from_ball_m"]
            where = (f", {abs(d):.1f} m {'ahead of' if d > 0 else 'behind'} the ball "
                     f"({fin['speed_diff_m_s']:+.4f} m/s)")
        if th or dist:
            own = (f"its own estimates: θ rms error "
                   f"{th['rms'] if th else float('nan'):.4f}° (reported in 0.005° steps), "
                   f"sun distance rms error {dist['rms'] if dist else float('nan'):.1e} AU")
        else:  # flight software of the user's that sends no FSW_Estimates, or none yet
            own = "no valid FSW_Estimates on its bus to check against the truth"
        theta = (f"θ {fin['theta_deg']:+.2f}°" if "theta_deg" in fin
                 else "no telemetry of it")
        print(f"  {sail}: {theta}{where}; {own}", file=err)
    if not args.no_report and sc.data["outputs"].get("report", True) \
            and not run.summary.get("frames"):
        print("hil run: no report: the run ended before its first frame", file=err)
    elif not args.no_report and sc.data["outputs"].get("report", True):
        # A failed run's report is the most useful one; a report error never changes the
        # run's status.
        from hil.report import build_report

        try:
            page = build_report(out, progress=err)
        except Exception as exc:
            print(f"hil run: warning: no report: {exc}", file=err)
        else:
            print(f"hil run: report {page}", file=err)
    return status


class _Tolerant:
    """A text stream that stops writing, silently, once its reader has gone (a broken
    pipe, a closed file): what is said after a run must not stop the rest of its work."""

    def __init__(self, stream: TextIO) -> None:
        self._stream: TextIO | None = stream

    def write(self, text: str) -> int:
        if self._stream is not None:
            try:
                self._stream.write(text)
            except (OSError, ValueError):
                self._gone()
        return len(text)

    def flush(self) -> None:
        if self._stream is not None:
            try:
                self._stream.flush()
            except (OSError, ValueError):
                self._gone()

    def isatty(self) -> bool:
        return self._stream is not None and self._stream.isatty()

    def _gone(self) -> None:
        # the interpreter flushes the stream once more on its way out: let that go nowhere
        import os

        if self._stream is not None:
            with contextlib.suppress(OSError, ValueError):
                os.dup2(os.open(os.devnull, os.O_WRONLY), self._stream.fileno())
        self._stream = None


# -- campaign -------------------------------------------------------------------------------


def _campaign_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario file, e.g. scenarios/single-sail.toml")
    p.add_argument("--faults", default="all",
                   help="'all' or comma-separated catalogue names (e.g. dead,kill-fsw)")
    p.add_argument("--out", metavar="DIR", help="campaign folder (default: "
                   "runs/campaign-<date>-<time>)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field for every run (repeatable)")
    p.add_argument("--start-s", type=float, default=15.0, help="fault start, sim s (15)")
    p.add_argument("--fault-s", type=float, default=10.0, help="fault length, sim s (10)")
    p.add_argument("--duration-s", type=float, default=40.0, help="each run, sim s (40)")


def _campaign(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hil.campaign import run_campaign
    from hil.scenario import ScenarioError

    out = Path(args.out) if args.out else default_out("campaign")
    try:
        run_campaign(args.scenario, out, faults=args.faults, overrides=list(args.set),
                     start_s=args.start_s, fault_s=args.fault_s, duration_s=args.duration_s)
    except ScenarioError as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130  # what was done is written; run_campaign said where
    return 0


# -- render ---------------------------------------------------------------------------------


def _render_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario file, e.g. scenarios/demo.toml")
    p.add_argument("--sail", required=True, metavar="I", help="sail index (0 …) or name")
    p.add_argument("--device", required=True, metavar="NAME", help="sensor, e.g. sunsensor")
    p.add_argument("--at", required=True, type=float, metavar="SECONDS",
                   help="simulated time of the exposure")
    p.add_argument("--out", default=".", metavar="DIR", help="folder for the PNG and JSON")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field (repeatable)")
    p.add_argument("--pose", action="append", default=[], metavar="KEY=VALUE",
                   help="the stereo rig's pose: board_deg, board_m, pan_a_deg, pan_b_deg "
                        "(--device stereo-a or stereo-b only)")


def _render(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hil.render import render, write
    from hil.scenario import ScenarioError, load

    try:
        sc = load(args.scenario, list(args.set))
    except ScenarioError as exc:
        print(f"hil render: {exc}", file=sys.stderr)
        return 2
    opts: dict[str, float] = {}
    for item in args.pose:
        k, sep, v = item.partition("=")
        try:
            if not sep or k not in ("board_deg", "board_m", "pan_a_deg", "pan_b_deg"):
                raise ValueError
            opts[k] = float(v)
        except ValueError:
            print(f"hil render: --pose {item!r}: expected KEY=NUMBER with KEY one of board_deg, "
                  "board_m, pan_a_deg, pan_b_deg", file=sys.stderr)
            return 2
    out = Path(args.out)
    created = not out.exists()
    make_out_folder(out)  # before the world is advanced, which can take long
    try:
        rendered, common = render(sc, args.sail, args.device, args.at, opts, sys.stderr)
    except (HilError, KeyboardInterrupt) as exc:
        if created:  # a refused request leaves no empty folder of ours behind
            with contextlib.suppress(OSError):
                out.rmdir()
        if isinstance(exc, KeyboardInterrupt):
            print("hil render: interrupted, nothing written", file=sys.stderr)
            return 130
        print(f"hil render: {exc}", file=sys.stderr)
        return 2
    stem = f"{common['sail']}-{args.device}-{common['sim_time_ns'] // 1_000_000_000}s"
    for path in write(Path(args.out), stem, rendered, common):
        print(path)
    return 0


# -- bridge ---------------------------------------------------------------------------------


def _bridge_args(p: argparse.ArgumentParser) -> None:
    _add_bus_options(p)
    p.add_argument("--to", required=True, metavar="INTERFACE:CHANNEL",
                   help="the other bus, e.g. socketcan:vcan0 (any python-can interface)")


def _open_far_bus(to: str, interface: str, channel: str) -> can.BusABC:
    """The ``--to`` bus; a kernel without SocketCAN or a CAN interface that is not there
    is a :class:`ConfigError` (as ``hil candump`` on a channel the arbiter does not serve),
    another system error a :class:`HilError`: one line either way, no traceback."""
    import errno
    import logging

    # python-can logs the failed bind before raising it: the line below says it once.
    quiet = logging.NullHandler()
    logging.getLogger("can").addHandler(quiet)
    try:
        return can.Bus(interface=interface, channel=channel)
    except OSError as exc:
        if interface == "socketcan" and exc.errno == errno.EAFNOSUPPORT:
            raise ConfigError(f"--to {to}: SocketCAN is not available on this kernel "
                              f"({exc.strerror}); it needs the can and can_raw modules, and "
                              "vcan for a virtual bus") from None
        if interface == "socketcan" and exc.errno == errno.ENODEV:
            raise ConfigError(f"--to {to}: no CAN interface {channel!r} on this machine (a "
                              f"virtual one: ip link add dev {channel} type vcan && ip link "
                              f"set up {channel})") from None
        raise HilError(f"--to {to}: cannot open it: {exc.strerror or exc}") from None
    finally:
        logging.getLogger("can").removeHandler(quiet)


def _bridge(args: argparse.Namespace) -> int:
    from hil.vcan.bridge import run_bridge

    interface, sep, other = args.to.partition(":")
    if not sep or not interface or not other:
        raise ConfigError(f"--to {args.to!r}: expected INTERFACE:CHANNEL, e.g. socketcan:vcan0")
    if "multicast" in interface:
        raise ConfigError(f"--to {args.to!r}: {interface} sends off this machine; the bench "
                          "never uses it")
    if interface not in can.VALID_INTERFACES:
        raise ConfigError(f"--to {args.to!r}: no python-can interface {interface!r}; expected "
                          f"one of {', '.join(sorted(can.VALID_INTERFACES))}")
    hil_kwargs = _bus_kwargs(args)  # a bad bench-bus setting is refused before --to opens
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with _open_far_bus(args.to, interface, other) as far, \
            can.Bus(interface="hil", channel=args.channel, **hil_kwargs) as hil_bus:
        print(f"bridge: {args.channel} <-> {args.to}", file=sys.stderr, flush=True)
        c = run_bridge(hil_bus, far, stop)
    print(f"bridge: forwarded {c.a_to_b} to {args.to}, {c.b_to_a} to {args.channel}, "
          f"{c.failed} failed", file=sys.stderr)
    return 0


# -- report ---------------------------------------------------------------------------------


def _report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder written by `hil run`")
    p.add_argument("--no-animation", action="store_true",
                   help="plots and page only, no animation (faster)")


def _report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hil.report import ReportError, build_report

    try:
        page = build_report(Path(args.run_dir), animation=not args.no_animation)
    except ReportError as exc:
        print(f"hil report: {exc}", file=sys.stderr)
        return 2
    print(page)
    return 0


# -- replay and recording ---------------------------------------------------------------------


def _replay_args(p: argparse.ArgumentParser) -> None:
    from hil.replay import add_replay_args

    add_replay_args(p)


def _replay(args: argparse.Namespace) -> int:
    from hil.replay import replay_command

    return replay_command(args)


def _mcap_args(p: argparse.ArgumentParser) -> None:
    from hil.recording import add_mcap_args

    add_mcap_args(p)


def _mcap(args: argparse.Namespace) -> int:
    from hil.recording import mcap_command

    return mcap_command(args)


COMMANDS: list[Command] = [
    Command("run", "run a scenario: every process real, a run folder written", _run_args, _run),
    Command("campaign", "run every catalogue fault in turn and tabulate detection and "
            "recovery", _campaign_args, _campaign),
    Command("render", "render one sensor image of a scenario, with its truth sidecar",
            _render_args, _render),
    Command("report", "plots, an animation and one HTML page of a run folder", _report_args,
            _report),
    Command("replay", "feed one sail's recorded device frames to a fresh flight software and "
            "compare its answers", _replay_args, _replay),
    Command("mcap", "convert a run folder into one MCAP file", _mcap_args, _mcap),
    Command("canbus", "host the arbiter of virtual CAN buses", _canbus_args, _canbus),
    Command("candump", "print or log the frames of a bus (candump log format)", _candump_args,
            _candump),
    Command("cansend", "send one frame (can-utils syntax)", _cansend_args, _cansend),
    Command("bridge", "join a bench bus to another python-can bus (e.g. SocketCAN vcan0)",
            _bridge_args, _bridge),
]


def build_parser() -> argparse.ArgumentParser:
    """The ``hil`` parser with one subparser per row of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="hil", description="ants-hil: a hardware-in-the-loop bench for the flight "
        "software of solar-sail swarms. `hil COMMAND --help` for each command.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for cmd in COMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.add_arguments(p)
        p.set_defaults(func=cmd.run, command_parser=p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``hil`` with ``argv`` (default: the process arguments); return the exit status.
    Output piped to a reader that stops early (``hil candump sail0 | head``) ends it
    quietly with status 1."""
    from envsim.cli import pipe_safe

    return pipe_safe(lambda: _main(argv))


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    # The subcommand's parser leaves options it does not know to the top level, whose
    # parse_args would then show `usage: hil COMMAND ...`; they are the subcommand's
    # mistake, so its usage and name go with the error.
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        getattr(args, "command_parser", parser).error(
            f"unrecognized arguments: {' '.join(unknown)}")
    if not hasattr(args, "func"):
        parser.print_help(sys.stderr)
        return 2
    try:
        status: int = args.func(args)
    except ConfigError as exc:  # bad input (an argument, a setting): a usage error
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (HilError, can.CanError, ValueError) as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return 1
    return status


if __name__ == "__main__":
    sys.exit(main())
