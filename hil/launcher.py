"""``hil run``: launch, clock, supervise and record one bench run, then stop everything.

Order of events:

1. the scenario is validated (a bad file exits 2 before anything starts);
2. the run folder is made and the scenario as run (overrides applied) is written to it;
3. the arbiter process starts; it hosts the run's zenoh router on a free loopback port and
   one wire per sail bus, and says ``READY`` on its stdout;
4. the launcher opens its own zenoh session to record the truth, the world's status and
   every bus's frames, and watches the processes' liveliness tokens;
5. the world, every device and every flight software start (each its own process, each
   with a JSON config in ``config/``, its output in ``logs/``); when all are up the
   launcher says ``start`` and the world's first frame begins;
6. the launcher shows progress, and stops the run when the world is done, when a process
   dies (with its exit code in the events and the summary), or on Ctrl-C;
7. every child gets SIGTERM, then SIGKILL if it has not gone within a few seconds; the
   summary is written. No process is left behind.

In lockstep every child (the arbiter too) runs under SCHED_BATCH (:func:`batch_scheduling`).

Faults (:mod:`hil.faults`): bus faults go to the arbiter (``--faults``), device and image
faults into the configs of the processes that apply them; the launcher watches the world's
clock ticks and logs each fault in ``events.jsonl`` when it fires and when it clears
(``fault_fired``/``fault_cleared``, sim ns, kind, target, parameters), and does the process
faults itself, by PID: SIGKILL, SIGSTOP/SIGCONT, a restart. A process that dies is started
again (a fresh boot, same config) when its fault or its sail's ``restart`` list says so; the
run goes on and ``process_restart`` records the gap. Every child gets SIGKILL from the
kernel if the launcher itself dies (``PR_SET_PDEATHSIG``): a launcher killed with SIGKILL
leaves no process behind, and its files (flushed line by line) up to that moment.
"""

from __future__ import annotations

import bisect
import collections
import contextlib
import csv
import ctypes
import errno
import json
import math
import os
import select
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from hil import HilError
from hil.scenario import Scenario
from hil.topology import Proc, processes

# A frame of a bus log as the recorder holds it: bus time (ns), id, data, DLC, wire flags.
_CanRow = tuple[int, int, bytes, int, int]

STOP_GRACE_S = 5.0
WORLD_DONE_GRACE_S = 2.0  # a world that exited 0: how long its last status may lag its exit
START_TIMEOUT_S = 120.0
TICKS_KEPT = 4096  # real time: world ticks kept to date the buses' frames
MEMORY_PERIOD_S = 5.0  # wall seconds between memory samples (memory.csv)
# How a child ends when it was told to stop (clean exit, or SIGINT/SIGTERM not handled).
STOPPED_EXIT_CODES = (0, -signal.SIGINT, -signal.SIGTERM)
PR_SET_PDEATHSIG = 1
INJECTED_ID0 = 1000  # ids of faults injected during a run (declared ones: their index)

try:  # resolved here, not in the forked child (which may only make the call)
    _PRCTL: Any = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # not Linux
    _PRCTL = None


def _die_with_parent() -> None:
    # In the child between fork and exec: the kernel kills it when the launcher's thread
    # that started it goes (a launcher killed with SIGKILL leaves nothing behind).
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, int(signal.SIGKILL))


def _die_with_parent_batch() -> None:
    # Lockstep: SCHED_BATCH as well (see batch_scheduling).
    _die_with_parent()
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))


ENV_SCHED_BATCH = "HIL_SCHED_BATCH"


def batch_scheduling(time_mode: str) -> bool:
    """Whether a run's processes get Linux's SCHED_BATCH policy: in lockstep, unless
    ``$HIL_SCHED_BATCH`` is ``0``.

    Lockstep is throughput, and its rounds are messages from one process to another: under
    the default policy the woken receiver preempts the sender in the middle of its
    ``send()`` (a non-blocking socket send took 60-110 µs on average in the arbiter, 33-40
    µs under SCHED_BATCH), and the sender runs again only after it. SCHED_BATCH keeps
    full time slices and only gives up preemption on wake-up; it needs no privilege. Real
    time keeps the default: there a woken device must run at once."""
    return time_mode == "lockstep" and os.environ.get(ENV_SCHED_BATCH, "1") != "0"


class RunError(HilError):
    """The run could not start or was cut short; the message says what happened."""


@dataclass
class Child:
    """A process the launcher started."""

    proc: Proc
    popen: subprocess.Popen[bytes]
    log: IO[bytes]
    exit_code: int | None = None
    expected_exit: bool = False  # a process fault stopped it: not a failure of the run
    replaced: bool = False  # a restart took its place


class Events:
    """``events.jsonl``: one JSON object a line, flushed as it is written."""

    def __init__(self, path: Path) -> None:
        self._f = path.open("a", buffering=1)
        self._lock = threading.Lock()
        self.counts: collections.Counter[str] = collections.Counter()
        self.listeners: list[Callable[[dict[str, Any]], None]] = []

    def __call__(self, event: str, /, **fields: Any) -> None:
        rec = {"event": event, "wall_time": round(time.time(), 6), **fields}
        with self._lock:
            self.counts[event] += 1
            if not self._f.closed:
                self._f.write(json.dumps(rec, sort_keys=True, default=str) + "\n")
                self._f.flush()
        for fn in self.listeners:
            fn(rec)

    def close(self) -> None:
        self._f.close()


def wall_duration(seconds: float) -> str:
    """A wall-clock duration for people: ``42 s``, ``12 min 05 s``, ``5 h 28 min``."""
    if not math.isfinite(seconds):
        return "?"
    s = max(0, round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


# Seconds of wall time between the plain progress lines written where there is no terminal
# (a log file, nohup, CI): a long run says how far it is without a bar's carriage returns.
PROGRESS_LINE_PERIOD_S = 30.0


class Progress:
    """A one-line progress bar on a terminal (sim time, realtime factor, ETA); elsewhere
    a plain line every :data:`PROGRESS_LINE_PERIOD_S`."""

    def __init__(self, duration_ns: int, stream: IO[str]) -> None:
        self.duration_ns = duration_ns
        self.stream = stream
        self.enabled = stream.isatty()
        self.t0 = time.monotonic()
        self._last = 0.0 if self.enabled else self.t0
        self._gone = False  # the stream broke (a reader that stopped): say no more

    def update(self, sim_ns: int, force: bool = False) -> None:
        now = time.monotonic()
        period = 0.2 if self.enabled else PROGRESS_LINE_PERIOD_S
        if self._gone or (now - self._last < period and not (force and self.enabled)):
            return
        try:
            self._draw(now, sim_ns)
        except (OSError, ValueError):  # BrokenPipeError, a closed file: not worth a run
            self._gone = True

    def _draw(self, now: float, sim_ns: int) -> None:
        self._last = now
        wall = max(now - self.t0, 1e-9)
        frac = min(1.0, sim_ns / self.duration_ns) if self.duration_ns else 1.0
        rtf = sim_ns / 1e9 / wall
        eta = (self.duration_ns - sim_ns) / 1e9 / rtf if rtf > 0 else math.inf
        if not self.enabled:
            self.stream.write(f"hil run: sim {sim_ns / 1e9:.1f} of {self.duration_ns / 1e9:.1f}"
                              f" s ({100 * frac:.1f} %), {rtf:.1f}× real time, "
                              f"ETA {wall_duration(eta)}\n")
            self.stream.flush()
            return
        bar = "#" * int(30 * frac)
        self.stream.write(f"\r[{bar:<30}] sim {sim_ns / 1e9:9.1f} s  {rtf:8.1f}× real time  "
                          f"ETA {wall_duration(eta):>12} ")
        self.stream.flush()

    def done(self) -> None:
        if self.enabled and not self._gone:
            with contextlib.suppress(OSError, ValueError):
                self.stream.write("\n")
                self.stream.flush()


class Launcher:
    """One run of a scenario."""

    def __init__(self, sc: Scenario, out_dir: Path, *, progress: IO[str] | None = None) -> None:
        self.sc = sc
        self.out = out_dir
        self.progress_stream = progress if progress is not None else sys.stderr
        self.children: list[Child] = []
        self.arbiter: subprocess.Popen[str] | None = None
        self.endpoint = ""
        self.run_id = ""
        self.stop_requested = threading.Event()
        self.outcome = "running"
        self.failure: str | None = None
        self._preexec = (_die_with_parent_batch
                         if batch_scheduling(sc.data["run"]["time_mode"]) else _die_with_parent)

    # -- processes --------------------------------------------------------------------------
    def _start_child(self, p: Proc, cfg_dir: Path, log_dir: Path) -> Child:
        cfg_path = cfg_dir / f"{p.name}.json"
        cfg_path.write_text(json.dumps(p.config, indent=1, sort_keys=True))
        cmd = [sys.executable, "-m", p.module, *p.args, str(cfg_path)]
        if p.role == "fsw":
            user = self._user_fsw_command(p)
            cmd = [*user, str(cfg_path)] if user else [sys.executable, "-m", "flightsw", "--config",
                                                        str(cfg_path)]
        log = (log_dir / f"{p.name}.log").open("ab")
        try:
            popen = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True,
                                     preexec_fn=self._preexec)
        except OSError as exc:  # a command of the user's not found, not executable, …
            log.close()
            raise RunError(f"process {p.name} ({p.role}) could not be started: "
                           f"{shlex.join(cmd)}: {exc.strerror or exc}"
                           f"{_missing_interpreter(cmd[0], exc)}") from None
        child = Child(p, popen, log)
        self.children.append(child)
        return child

    def missing_programs(self) -> list[str]:
        """What is wrong with the scenario's own flight-software commands before anything
        starts: a program that is neither on PATH nor an executable file."""
        return [f"{self.sc.source}: sail[{i}].fsw.command: {shlex.join(cmd)}: {cmd[0]!r} is "
                f"not a program on PATH nor an executable file"
                for i, sail in enumerate(self.sc.sails) if (cmd := sail["fsw"]["command"])
                and shutil.which(cmd[0]) is None]

    def _user_fsw_command(self, p: Proc) -> list[str] | None:
        for sail in self.sc.sails:
            if sail["name"] == p.sail and sail["fsw"]["command"]:
                return list(sail["fsw"]["command"])
        return None

    def _start_arbiter(self, log_dir: Path) -> None:
        # No --port: the arbiter picks a free one and picks again if another process binds
        # it first (a port chosen here could be taken before the arbiter binds it).
        r = self.sc.data["run"]
        cmd = [sys.executable, "-m", "hil", "canbus", *[s["name"] for s in self.sc.sails],
               "--run", self.run_id, "--mode", r["time_mode"],
               "--bitrate", str(self.sc.data["bus"]["bitrate"]),
               "--data-bitrate", str(self.sc.data["bus"]["data_bitrate"]),
               "--seed", str(r["seed"]), "--frame-ms", str(r["frame_ms"]),
               "--quantum-us", str(self.sc.data["bus"]["lockstep_quantum_us"])]
        if self.sc.data["bus"]["berr_reporting"]:
            cmd.append("--berr-reporting")
        from hil.faults import BusFault, from_scenario

        bus_faults = [f.table() for f in from_scenario(self.sc) if isinstance(f, BusFault)]
        if bus_faults:
            fpath = self.out / "config" / "faults.json"
            fpath.write_text(json.dumps(bus_faults, indent=1))
            cmd += ["--faults", str(fpath)]
        self.arbiter_log = (log_dir / "arbiter.log").open("w")
        self.arbiter = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.arbiter_log,
                                        stdin=subprocess.DEVNULL, text=True,
                                        start_new_session=True, preexec_fn=self._preexec)
        assert self.arbiter.stdout is not None
        ready, _, _ = select.select([self.arbiter.stdout], [], [], START_TIMEOUT_S)
        line = self.arbiter.stdout.readline() if ready else ""  # READY, or EOF if it died
        if not line.startswith("READY "):
            if self.arbiter.poll() is None:
                raise RunError(f"the bus arbiter said nothing in {START_TIMEOUT_S:.0f} s; see "
                               f"{log_dir / 'arbiter.log'}")
            code = self.arbiter.wait(timeout=STOP_GRACE_S)
            raise RunError(f"the bus arbiter did not start (exit code {code}); see "
                           f"{log_dir / 'arbiter.log'}")
        self.endpoint = line.split()[1]

    def stop_all(self) -> None:
        """SIGTERM every child we started (flight software first), then SIGKILL."""
        rank = {"fsw": 0, "device": 1, "world": 2}
        order = sorted(self.children, key=lambda c: rank[c.proc.role])
        for c in order:
            if c.proc.role == "world" and self.outcome == "finished":
                # It said it is done and is on its way out: let it go by itself.
                with contextlib.suppress(subprocess.TimeoutExpired):
                    c.popen.wait(timeout=STOP_GRACE_S)
            if c.popen.poll() is None:
                _signal(c.popen.pid, signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for c in order:
            try:
                c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal(c.popen.pid, signal.SIGKILL)
                c.popen.wait()
            if c.exit_code is None:
                c.exit_code = c.popen.returncode
            c.log.close()
        if self.arbiter is not None and self.arbiter.poll() is None:
            _signal(self.arbiter.pid, signal.SIGTERM)
            try:
                self.arbiter.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                _signal(self.arbiter.pid, signal.SIGKILL)
                self.arbiter.wait()


def process_schedstat(pid: int) -> tuple[float, float, int] | None:
    """What the scheduler says of a running process so far, summed over its live threads: CPU
    seconds, seconds it was ready to run but waited for a CPU, and how many times a thread
    of it was put on a CPU (each wake-up once, each preemption once more). Linux; else None.

    From ``/proc/<pid>/task/*/schedstat`` (nanoseconds), not the 10-ms ticks of
    ``/proc/<pid>/stat``: a bench process uses a few ms a second.
    """
    cpu = wait = slices = 0
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    for t in tasks:
        try:
            with open(f"/proc/{pid}/task/{t}/schedstat") as f:
                a, b, c = f.read().split()[:3]
            cpu, wait, slices = cpu + int(a), wait + int(b), slices + int(c)
        except (OSError, ValueError):
            continue  # a thread that ended meanwhile
    return cpu / 1e9, wait / 1e9, slices



class ErrorStats:
    """Count, mean, rms and largest magnitude of a stream of errors, in constant memory."""

    __slots__ = ("max_abs", "n", "sum", "sum_sq")

    def __init__(self) -> None:
        self.n, self.sum, self.sum_sq, self.max_abs = 0, 0.0, 0.0, 0.0

    def add(self, x: float) -> None:
        self.n += 1
        self.sum += x
        self.sum_sq += x * x
        self.max_abs = max(self.max_abs, abs(x))

    def summary(self) -> dict[str, float] | None:
        if not self.n:
            return None
        return {"n": self.n, "mean": self.sum / self.n,
                "rms": math.sqrt(self.sum_sq / self.n), "max_abs": self.max_abs}


def process_memory_kib(pid: int) -> tuple[int, int] | None:
    """Resident memory of a process and the shared memory in it (KiB, VmRSS and RssShmem
    of /proc/<pid>/status); None if gone."""
    rss = shmem = None
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1])
                elif line.startswith("RssShmem:"):
                    shmem = int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None if rss is None else (rss, shmem or 0)


def _process_stats(log: Path) -> dict[str, Any]:
    """The counters a process printed as its last ``STATS {json}`` line (none if it died)."""
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return {}
    for line in reversed(lines):
        if line.startswith("STATS "):
            try:
                d = json.loads(line[6:])
            except json.JSONDecodeError:
                return {}
            return d if isinstance(d, dict) else {}
    return {}


def _signal(pid: int, sig: int) -> None:
    # Only our own children, by PID; one that already went is fine.
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, sig)


def in_view_counts(pos_m: Any, e3: Any, half_angle_deg: float, range_m: float,
                   back: Any = None) -> Any:
    """How many other sails each sail has inside its flash receiver's field: within
    ``half_angle_deg`` of its body +e3 (the sun sensor's axis), or of −e3 too where
    ``back`` (N,) says the sensor has a back head, and closer than ``range_m``.
    ``pos_m`` (N, 3) and ``e3`` (N, 3, unit) inertial; returns (N,) integers."""
    import numpy as np

    rel = pos_m[None, :, :] - pos_m[:, None, :]  # rel[i, j]: from sail i to sail j
    dist = np.linalg.norm(rel, axis=-1)
    np.fill_diagonal(dist, np.inf)
    cos = np.einsum("ijk,ik->ij", rel, e3) / np.where(np.isfinite(dist), dist, 1.0)
    if back is not None:
        cos = np.where(np.asarray(back, dtype=bool)[:, None], np.abs(cos), cos)
    seen = (dist < range_m) & (cos >= math.cos(math.radians(half_angle_deg)))
    return seen.sum(axis=1)


class SwarmMetrics:
    """The swarm's group metrics (hil.groups) on the truth of every frame: the telemetry's
    ``group_*`` columns and summary.json's ``group`` block. Sails only; the first ball
    counts for sail–ball collisions (its radius plus half the collision distance)."""

    COLUMNS = ("group_groups_n", "group_share", "group_radius_m", "group_speed_m_s",
               "group_nn_min_m", "group_nn_mean_m", "group_contacts_n", "group_collisions_n",
               "group_in_view_n")

    def __init__(self, sail_names: list[str], swarm: dict[str, Any],
                 ball: tuple[str, float] | None, back: list[bool] | None = None) -> None:
        from hil.groups import CollisionCounter

        self.names = list(sail_names)
        self.back = back  # which sails' sun sensors have a back head (in view both ways)
        self.cfg = dict(swarm)
        self.ball = ball
        self.collisions = CollisionCounter(len(self.names), float(swarm["collision_m"]))
        self.ball_collisions = CollisionCounter(
            2, (ball[1] if ball else 1.0) + 0.5 * float(swarm["collision_m"]))
        self.times_ns: list[int] = []
        self.share: list[float] = []
        self.groups: list[int] = []
        self.min_nn_m = math.inf
        self.in_view_sum = 0.0
        self.frames = 0
        self.last: dict[str, Any] = {}

    def update(self, t: Any) -> tuple[dict[str, Any], dict[str, int]]:
        """One truth frame: the swarm's row values and each sail's in-view count."""
        import numpy as np

        from envsim.physics import local_frame
        from hil.groups import group_metrics

        by_name = {b.name: b for b in t.bodies}
        if len(self.names) < 2 or any(n not in by_name for n in self.names):
            return {}, {}
        bodies = [by_name[n] for n in self.names]
        pos = np.array([b.pos_m for b in bodies], dtype=np.float64)
        vel = np.array([b.vel_m_s for b in bodies], dtype=np.float64)
        nl = np.array([b.normal_local for b in bodies], dtype=np.float64)
        s_hat, t_hat, h_hat = local_frame(pos)
        e3 = nl[:, :1] * s_hat + nl[:, 1:2] * t_hat + nl[:, 2:3] * h_hat
        m = group_metrics(pos, float(self.cfg["link_m"]), float(self.cfg["collision_m"]), vel)
        self.collisions.update(pos)
        if self.ball is not None and self.ball[0] in by_name:
            bp = np.array(by_name[self.ball[0]].pos_m, dtype=np.float64)
            near = int(np.argmin(np.linalg.norm(pos - bp, axis=-1)))
            self.ball_collisions.update(np.array([bp, pos[near]]))
        view = in_view_counts(pos, e3, float(self.cfg["view_half_angle_deg"]),
                              float(self.cfg["view_range_m"]), self.back)
        self.times_ns.append(int(t.sim_time_ns))
        self.share.append(float(m.largest_share))
        self.groups.append(int(m.n_groups))
        self.min_nn_m = min(self.min_nn_m, float(m.nn_min_m))
        self.in_view_sum += float(view.mean()) / (len(self.names) - 1)
        self.frames += 1
        row = {"group_groups_n": int(m.n_groups), "group_share": float(m.largest_share),
               "group_radius_m": float(m.largest_radius_m),
               "group_speed_m_s": float(m.largest_speed_m_s),
               "group_nn_min_m": float(m.nn_min_m), "group_nn_mean_m": float(m.nn_mean_m),
               "group_contacts_n": int(m.in_contact),
               "group_collisions_n": self.collisions.events}
        self.last = row
        return row, {n: int(v) for n, v in zip(self.names, view.tolist(), strict=True)}

    def summary(self) -> dict[str, Any]:
        """summary.json's ``group`` block."""
        import numpy as np

        from hil.groups import time_to_aggregate

        t_agg = time_to_aggregate(np.array(self.times_ns, dtype=np.int64),
                                  np.array(self.share)) if self.times_ns else None
        first = self.times_ns[0] if self.times_ns else 0
        return {
            "sails": len(self.names), **{k: self.cfg[k] for k in sorted(self.cfg)},
            "frames": self.frames,
            "final_share": self.last.get("group_share"),
            "final_groups": self.last.get("group_groups_n"),
            "final_radius_m": self.last.get("group_radius_m"),
            "final_nn_mean_m": self.last.get("group_nn_mean_m"),
            "final_nn_min_m": self.last.get("group_nn_min_m"),
            "min_nn_m": self.min_nn_m if self.frames else None,
            "max_share": max(self.share) if self.share else None,
            "collisions": self.collisions.events,
            "collision_pairs": [[self.names[a], self.names[b]]
                                for a, b in sorted(self.collisions.pairs)],
            "ball_collisions": self.ball_collisions.events if self.ball else None,
            "aggregate_s": None if t_agg is None else (t_agg - first) / 1e9,
            # the mean share of the other sails inside each sail's flash receiver's field
            "in_view_share": self.in_view_sum / self.frames if self.frames else None,
        }


def swarm_metrics_for(sc: Scenario) -> SwarmMetrics | None:
    """The scenario's swarm metrics (``[swarm]``; ``auto``: on when some sail runs the
    agent), or None when off or with fewer than 2 sails."""
    sails = [s["name"] for s in sc.sails]
    balls = sc.data["ball"]
    sw = dict(sc.data["swarm"])
    on = sw.pop("metrics")
    if on == "auto":
        on = "on" if any(s["fsw"]["behaviour"] == "agent" for s in sc.sails) else "off"
    if on != "on" or len(sails) < 2:
        return None
    return SwarmMetrics(sails, sw, (balls[0]["name"], float(balls[0]["radius_m"]))
                        if balls else None,
                        [bool(s["sunsensor"]["back_flash"]) for s in sc.sails])


@dataclass
class Recorder:
    """Writes what the run produces as it comes: telemetry, candump logs, events."""

    out: Path
    sail_names: list[str]
    telemetry: bool = True
    candump: bool = True
    frames: dict[str, int] = field(default_factory=dict)
    _tele: Any = None
    _tele_file: Any = None
    _dumps: dict[str, IO[str]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    swarm: SwarmMetrics | None = None  # with ≥ 2 sails: the group_* columns

    TELEMETRY_FIELDS = (
        "sim_time_ns", "body", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s",
        "n_s", "n_t", "n_h", "theta_deg", "cone_deg", "drag_m_s2", "lift_m_s2", "turning",
        "sun_visible", "sun_alpha_deg", "sun_beta_deg", "irradiance_w_m2",
    )

    def open(self) -> None:
        if self.telemetry:
            self._tele_file = (self.out / "telemetry.csv").open("w", newline="", buffering=1)
            self._tele = csv.writer(self._tele_file)
            self._tele.writerow(self.TELEMETRY_FIELDS
                                + (SwarmMetrics.COLUMNS if self.swarm else ()))
        if self.candump:
            (self.out / "can").mkdir(exist_ok=True)
            for name in self.sail_names:
                self._dumps[name] = (self.out / "can" / f"{name}.log").open("w", buffering=1)
        for name in self.sail_names:
            self.frames[name] = 0

    def truth(self, t: Any) -> None:
        with self._lock:
            row, view = self.swarm.update(t) if self.swarm else ({}, {})
            if self._tele is None:
                return
            for b in t.bodies:
                extra: list[str] = []
                if self.swarm is not None:
                    # the swarm's figures on every sail's row, the ball's left empty; the
                    # in-view count is the sail's own
                    vals = {**row, "group_in_view_n": view.get(b.name, "")} \
                        if b.name in view else {}
                    extra = [repr(vals[c]) if c in vals else "" for c in SwarmMetrics.COLUMNS]
                self._tele.writerow([
                    t.sim_time_ns, b.name, *(repr(x) for x in b.pos_m),
                    *(repr(x) for x in b.vel_m_s), *(repr(x) for x in b.normal_local),
                    repr(b.theta_deg), repr(b.cone_deg), repr(b.drag_m_s2), repr(b.lift_m_s2),
                    b.turning, int(b.sun_visible), repr(b.sun_alpha_deg), repr(b.sun_beta_deg),
                    repr(b.irradiance_w_m2), *extra,
                ])
            self._tele_file.flush()

    def can_line(self, channel: str, line: str) -> None:
        self.can_lines(channel, [line])

    def can_lines(self, channel: str, lines: list[str]) -> None:
        if not lines:
            return
        with self._lock:
            self.frames[channel] = self.frames.get(channel, 0) + len(lines)
            f = self._dumps.get(channel)
            if f is not None and not f.closed:  # a late delivery after close: counted only
                f.write("\n".join(lines) + "\n")

    def close(self) -> None:
        with self._lock:
            self._tele = None  # what still arrives (a late callback) is not written
            if self._tele_file is not None:
                self._tele_file.close()
            for f in self._dumps.values():
                f.flush()
                os.fsync(f.fileno())
                f.close()


# The flight software's frames the launcher reads as they pass (estimates, agent, health).
_READ_IDS = frozenset((0x410, 0x412, 0x413, 0x414))


def _raw_to_message(rec: Any, channel: str) -> Any:
    import can

    from hil.vcan.wire import FLAG_BRS, FLAG_ERROR, FLAG_ESI, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE

    _seq, t0, _t1, _sender, _to, ident, flags, dlc, data = rec
    return can.Message(timestamp=t0 / 1e9, arbitration_id=ident, data=bytes(data), dlc=dlc,
                       is_extended_id=bool(flags & FLAG_EXTENDED),
                       is_remote_frame=bool(flags & FLAG_REMOTE), is_fd=bool(flags & FLAG_FD),
                       bitrate_switch=bool(flags & FLAG_BRS),
                       error_state_indicator=bool(flags & FLAG_ESI),
                       is_error_frame=bool(flags & FLAG_ERROR), channel=channel)


class Run(Launcher):
    """A launcher that also records and summarises: ``Run(sc, out).execute()``."""

    truth_listeners: list[Callable[[Any], None]]
    can_listeners: list[Callable[[str, Any], None]]

    def __init__(self, sc: Scenario, out_dir: Path, **kwargs: Any) -> None:
        super().__init__(sc, out_dir, **kwargs)
        self.mcap: Any = None  # hil.recording.McapRecorder when [outputs] mcap
        self.truth_listeners = []
        self.can_listeners = []
        self.event_listeners: list[Callable[[dict[str, Any]], None]] = []
        self.world_status: Any = None
        self._missed_seen = 0  # the world's missed deadlines logged as events so far
        self.truth_by_time: dict[int, Any] = {}
        # The flight software's estimates against truth, as running sums (a month-long run
        # must not keep every error: a soak found the launcher growing 1 MiB per sim hour).
        self.theta_errors: dict[str, ErrorStats] = {}
        self.dist_errors: dict[str, ErrorStats] = {}
        self.range_errors: dict[str, ErrorStats] = {}  # FSW_Ranging − truth (m)
        self.wall_start = 0.0
        self.wall_end = 0.0
        self.run_wall_start = 0.0
        self.bus_stats: dict[str, dict[str, Any]] = {}
        self.pending_estimates: dict[int, list[tuple[str, dict[str, Any]]]] = {}
        self.bus_time_ns: dict[str, int] = {}
        self._sched_start: dict[str, tuple[float, float, int]] = {}
        self.cpu_seconds: dict[str, float] = {}  # per process, while the run ran
        self.cpu_wait_seconds: dict[str, float] = {}  # ready to run, no CPU free
        self.scheduled_in: dict[str, int] = {}  # times put on a CPU (wake-ups, preemptions)
        self._drained = threading.Condition()
        self._match_lock = threading.Lock()  # truth and bus frames come on different threads
        # Real time: the buses run on the wall clock. The arbiter's clock origin and, per
        # world tick, when the world sent it, turn a frame's bus time into sim time.
        self._rt_origin_ns: int | None = None
        self._tick_mono: list[int] = []
        self._tick_sim: list[int] = []
        self._can_pending: dict[str, list[_CanRow]] = {}  # bus log rows after the last tick
        # Real time: estimates on the bus after the last tick we have: their frame is known
        # once the next tick comes (it may reach us after them), or the run ends.
        self._undated: list[tuple[int, str, dict[str, Any]]] = []
        self.finished = threading.Event()
        self.stop_signal: list[str] = []  # the signal that stopped the run, in words
        # Faults: (id, fault) in the order they were declared or injected; the world's last
        # clock tick; restarts due (sim ns, process name, down since sim ns).
        self.fault_schedule: list[tuple[int, Any]] = []
        self._fired: set[int] = set()
        self._cleared: set[int] = set()
        self._fault_lock = threading.RLock()
        self._pending_inject: list[tuple[int, Any]] = []
        self._inject_log: list[tuple[int, Any]] = []
        self._restarts: list[tuple[int, str, int]] = []
        # Frames the world is held before, with how many reasons each (a restart that must
        # be up; a process fault that must land between two frames), and the latter apart.
        self._holds: collections.Counter[int] = collections.Counter()
        self._fences: collections.Counter[int] = collections.Counter()
        self._to_release: list[tuple[int, int]] = []
        self._down_since: dict[str, int] = {}
        self.tick_ns = -1
        self.session: Any = None
        self.modes: dict[str, int] = {}
        self.health_flags: dict[str, int] = {}  # the last FSW_Health.Flags per sail
        self.agent_tally: dict[str, dict[str, Any]] = {}  # FSW_Agent per sail (behaviour agent)
        self.restart_count = 0
        self._wake: threading.Condition | None = None
        self._alive: set[str] = set()
        self.memory: dict[str, dict[str, Any]] = {}  # process → first/last/max RSS (KiB)
        self._memory_next = 0.0
        self._memory_file: Any = None
        self._last_startup_s = 0.0

    # -- faults ----------------------------------------------------------------------------
    def inject(self, table: dict[str, Any]) -> Any:
        """Add a fault to the running bench (a ``[[fault]]`` table, times in sim s); it is
        logged when it fires and clears like a declared one. Raises ScenarioError for a bad
        table and ValueError for a start the world has already passed."""
        from hil.faults import from_table

        sails = {s["name"]: list(s["devices"]) for s in self.sc.sails}
        f = from_table(table, source="inject", path="fault", sails=sails,
                       run_seed=int(self.sc.data["run"]["seed"]))
        with self._fault_lock:
            if self.tick_ns >= 0 and f.start_ns <= self.tick_ns:
                raise ValueError(f"fault {f.kind} at {f.start_ns / 1e9:.3f} s: the world is "
                                 f"already at {self.tick_ns / 1e9:.3f} s; inject it later")
            fid = INJECTED_ID0 + sum(1 for i, _ in self.fault_schedule if i >= INJECTED_ID0)
            self.fault_schedule.append((fid, f))
            if isinstance(getattr(self, "events", None), Events):
                self.events("fault_injected", id=fid, **f.describe())
            else:  # before the run's files exist: logged when they do
                self._inject_log.append((fid, f))
            if self.session is None:
                self._pending_inject.append((fid, f))
            else:
                self._send_fault(fid, f)
                self._send_hold(f)
        return f

    def _send_fault(self, fid: int, f: Any) -> None:
        import zenoh

        from envsim.wire import key
        from hil.faults import BusFault
        from hil.vcan.wire import fault_key, pack_fault_rule

        block = zenoh.CongestionControl.BLOCK
        if isinstance(f, BusFault):
            self.session.put(fault_key(self.run_id, f.sail), pack_fault_rule(f.rule()),
                             congestion_control=block)
        elif f.device:
            self.session.put(key(self.run_id, "ctl", "fault", f.sail, f.device), f.wire(fid),
                             congestion_control=block)

    def _restart_due(self, f: Any) -> int | None:
        """When a process fault's restart is due (sim ns), or None."""
        if getattr(f, "kind", "") == "restart":
            return int(f.start_ns)
        if getattr(f, "kind", "") == "kill" and (
                f.restart or (f.restart is None and self._in_restart_list(f.proc_name))):
            return int(f.start_ns if f.end_ns is None else f.end_ns)
        return None

    def _send_hold(self, f: Any) -> None:
        """Ask the world to wait before the frame after a restart is due, until the
        restarted process is up (released in :meth:`_do_restarts`); and before the frame in
        which a process fault starts (or a pause ends), until the signal is sent (released
        from the run's loop once the world says it waits: :meth:`_on_held`).

        A process signalled on the frame's tick instead would race the frame: a sensor
        killed "at 33 s" might or might not get its 33-s exposure out first. Held, the
        frame before is complete (lockstep: the world had every actuation of it, so every
        record it was made from) and the frame's exposure is not yet rendered."""
        from hil.faults import ProcessFault

        if self.session is None:
            return
        due = self._restart_due(f)
        if due is not None:
            self._hold(due + self._frame_ns())
        if isinstance(f, ProcessFault):
            frame = self._frame_ns()
            ends = [f.end_ns] if f.kind == "pause" and f.end_ns is not None else []
            for t in [f.start_ns, *ends]:
                t = -(-int(t) // frame) * frame  # the first frame at or after t
                self._fences[t] += 1
                self._hold(t)

    def _hold(self, t_ns: int) -> None:
        import zenoh

        from envsim.wire import key

        self._holds[t_ns] += 1
        self.session.put(key(self.run_id, "ctl", "hold"), t_ns.to_bytes(8, "little", signed=True),
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def _on_held(self, t: int) -> None:
        """The world waits before frame ``t``: do the faults due by then (the tick that
        follows finds them done), and let the run's loop release the frame."""
        self._on_tick(t)
        with self._fault_lock:
            n = self._fences.pop(t, 0)
            if n:
                self._to_release.append((t, n))
        if n and self._wake is not None:
            with self._wake:
                self._wake.notify_all()

    def _do_releases(self) -> None:
        with self._fault_lock:
            todo, self._to_release = self._to_release, []
        for t, n in todo:
            self._release(t, n)

    def _frame_ns(self) -> int:
        return int(self.sc.data["run"]["frame_ms"]) * 1_000_000

    def _date_tick(self, t: int, sent_ns: int | None) -> None:
        """Real time: keep when the world sent the tick of frame ``t`` (CLOCK_MONOTONIC,
        from the tick's attachment; else when it reached us), and match the estimates that
        waited for it: those on the bus before it belong to the frames before."""
        if self._rt_origin_ns is None:
            return
        mono = time.monotonic_ns() if sent_ns is None else sent_ns
        with self._match_lock:
            if self._tick_mono and mono < self._tick_mono[-1]:
                return  # out of order (only a receipt time can be): the frame keeps its start
            self._tick_mono.append(mono)
            self._tick_sim.append(t)
            if len(self._tick_mono) > 2 * TICKS_KEPT:
                del self._tick_mono[:TICKS_KEPT], self._tick_sim[:TICKS_KEPT]
            ready = [u for u in self._undated if u[0] < mono]
            self._undated = [u for u in self._undated if u[0] >= mono]
        for u_mono, channel, sig in ready:
            self._match_at(self._sim_ns_at(u_mono), channel, sig)

    def _date_the_rest(self) -> None:
        """At the end: the estimates after the last tick are in its frame."""
        with self._match_lock:
            rest, self._undated = self._undated, []
        for mono, channel, sig in rest:
            self._match_at(self._sim_ns_at(mono), channel, sig)

    def _on_tick(self, t: int) -> None:
        """A world frame starts at sim ``t``: log the faults that fire or clear, and do the
        process faults (on zenoh's thread: a signal lands within the frame)."""
        from hil.faults import ProcessFault

        with self._fault_lock:
            self.tick_ns = max(self.tick_ns, t)
            for fid, f in self.fault_schedule:
                if fid not in self._fired and f.start_ns <= t:
                    self._fired.add(fid)
                    self.events("fault_fired", id=fid, sim_time_ns=f.start_ns, tick_ns=t,
                                **f.describe())
                    if isinstance(f, ProcessFault):
                        self._process_fault(f, t, begin=True)
                if (f.end_ns is not None and fid in self._fired and fid not in self._cleared
                        and f.end_ns <= t):
                    self._cleared.add(fid)
                    self.events("fault_cleared", id=fid, sim_time_ns=f.end_ns, tick_ns=t,
                                **f.describe())
                    if isinstance(f, ProcessFault):
                        self._process_fault(f, t, begin=False)
        if self._wake is not None:
            with self._wake:
                self._wake.notify_all()

    def _live_child(self, name: str) -> Child | None:
        for c in reversed(self.children):
            if c.proc.name == name and not c.replaced and c.popen.poll() is None:
                return c
        return None

    def _process_fault(self, f: Any, t: int, *, begin: bool) -> None:
        name = f.proc_name
        if f.kind == "pause":
            c = self._live_child(name)
            if c is not None:
                _signal(c.popen.pid, signal.SIGSTOP if begin else signal.SIGCONT)
                self._tell_arbiter_paused(c, begin)
                self.events("process_paused" if begin else "process_resumed", name=name,
                            pid=c.popen.pid, sim_time_ns=t)
            return
        if not begin:
            return
        c = self._live_child(name)
        if c is None:
            self.events("fault_no_target", name=name, kind=f.kind, sim_time_ns=t)
            return
        c.expected_exit = True
        self._down_since[name] = t
        _signal(c.popen.pid, signal.SIGKILL if f.kind == "kill" else signal.SIGTERM)
        self.events("process_killed" if f.kind == "kill" else "process_stopped", name=name,
                    pid=c.popen.pid, sim_time_ns=t)
        due = self._restart_due(f)
        if due is not None:
            self._restarts.append((due, name, t))

    def _tell_arbiter_paused(self, c: Child, paused: bool) -> None:
        """A stopped node on a bench bus: its arbiter must not wait for it (see
        hil.vcan.arbiter, ``_on_pause``); a node on another bus has no arbiter to tell."""
        import zenoh

        from hil.vcan.wire import pack_pause, pause_key

        bus = c.proc.config.get("bus")
        if self.session is None or not isinstance(bus, dict) or bus.get("interface") != "hil":
            return
        self.session.put(pause_key(self.run_id, str(bus["channel"])),
                         pack_pause(str(bus["node"]), paused),
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def _restart_policy(self, c: Child) -> bool:
        return self._in_restart_list(c.proc.name)

    def _in_restart_list(self, name: str) -> bool:
        """Whether process ``name`` (``sail0-fsw``) is in its sail's ``restart`` list."""
        return any(name == f"{sail['name']}-{k}" for sail in self.sc.sails
                   for k in sail["restart"])

    def _do_restarts(self, cfg_dir: Path, log_dir: Path) -> None:
        """Start again (fresh boot, same config) the processes whose restart is due."""
        with self._fault_lock:
            due = [r for r in self._restarts if r[0] <= self.tick_ns]
            self._restarts = [r for r in self._restarts if r[0] > self.tick_ns]
        for due_ns, name, down_ns in due:
            old = next((c for c in reversed(self.children)
                        if c.proc.name == name and not c.replaced), None)
            if old is None:
                continue
            try:
                old.popen.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                _signal(old.popen.pid, signal.SIGKILL)
                old.popen.wait()
            old.exit_code = old.popen.returncode
            old.replaced = True
            old.log.close()
            new = self._start_child(old.proc, cfg_dir, log_dir)
            self.restart_count += 1
            up = self._await_up(new)
            # The world waits (held) before the frame after the restart was due.
            t = due_ns + self._frame_ns()
            self.events("process_restart", name=name, role=old.proc.role, pid=new.popen.pid,
                        old_pid=old.popen.pid, old_exit_code=old.exit_code, sim_time_ns=t,
                        down_since_ns=down_ns, gap_ns=t - down_ns, up=up,
                        startup_wall_s=round(self._last_startup_s, 3))
            self._release(due_ns + self._frame_ns())

    def _await_up(self, c: Child) -> bool:
        """Wait until a (re)started process has its liveliness token (the flight software:
        its bus node); False if it died or did not come up in START_TIMEOUT_S."""
        from envsim.wire import key

        t0 = time.monotonic()
        self._last_startup_s = 0.0
        cond, alive = self._wake, self._alive
        if cond is None:
            return False
        want = key(self.run_id, "proc", c.proc.name)
        with cond:
            while True:
                if c.proc.role == "fsw":
                    ok = any(f"/can/{c.proc.sail}/node/fsw/" in n for n in alive)
                else:
                    ok = want in alive
                if ok or c.popen.poll() is not None or self.stop_requested.is_set() \
                        or time.monotonic() - t0 > START_TIMEOUT_S:
                    self._last_startup_s = time.monotonic() - t0
                    return ok
                cond.wait(0.1)

    def _release(self, t_ns: int, reasons: int = 1) -> None:
        """Drop ``reasons`` of the world's hold before frame ``t_ns``; with none left, the
        world goes on."""
        import zenoh

        from envsim.wire import key

        with self._fault_lock:
            self._holds[t_ns] -= reasons
            if self._holds[t_ns] > 0:
                return
            del self._holds[t_ns]
        if self.session is not None:
            self.session.put(key(self.run_id, "ctl", "release"),
                             t_ns.to_bytes(8, "little", signed=True),
                             congestion_control=zenoh.CongestionControl.BLOCK)

    # -- recording -------------------------------------------------------------------------
    def _on_truth(self, payload: bytes) -> None:
        from envsim.wire import Truth

        try:
            t = Truth.unpack(payload)
        except ValueError:
            self.events("malformed", source="truth")
            return
        self.recorder.truth(t)
        self.last_sim_ns = t.sim_time_ns
        if t.missed_deadlines > self._missed_seen:
            # The frame at t waited out its deadline (logs/world.log says for whom).
            self.events("deadline_missed", sim_time_ns=t.sim_time_ns,
                        missed=t.missed_deadlines - self._missed_seen,
                        total=t.missed_deadlines)
            self._missed_seen = t.missed_deadlines
        with self._match_lock:
            self.truth_by_time[t.sim_time_ns] = t
            # keep a bounded window: estimates refer to the last few frames only
            if len(self.truth_by_time) > 64:
                for k in sorted(self.truth_by_time)[:-32]:
                    del self.truth_by_time[k]
            for channel, sig in self.pending_estimates.pop(t.sim_time_ns, []):
                self._match_estimates(t, channel, sig)
        for fn in self.truth_listeners:
            fn(t)

    def _on_rx(self, channel: str, payload: bytes) -> None:
        from hil.vcan.wire import (
            FLAG_ERROR,
            KIND_BUNDLE,
            KIND_EVENT,
            KIND_RX,
            BusEvent,
            EventKind,
            iter_rx_records,
            iter_unbundled,
            on_the_wire,
        )

        if payload and payload[0] == KIND_BUNDLE:  # a lockstep frame's log, TIME event too
            try:
                parts = list(iter_unbundled(payload))
            except ValueError:
                self.events("malformed", source=f"can/{channel}")
                return
            for part in parts:
                self._on_rx(channel, part)
            return
        if payload and payload[0] == KIND_EVENT:
            # Bus events travel on the same key; a lockstep TIME event says every frame up
            # to that bus time has been delivered (the end of a run waits for it).
            try:
                ev = BusEvent.unpack(payload)
            except ValueError:
                return
            if ev.event is EventKind.TIME:
                with self._drained:
                    self.bus_time_ns[channel] = max(self.bus_time_ns.get(channel, 0),
                                                    ev.bus_time_ns)
                    self._drained.notify_all()
            return
        if not payload or payload[0] != KIND_RX:
            return
        try:
            records = list(iter_rx_records(payload))
        except ValueError:
            self.events("malformed", source=f"can/{channel}")
            return
        rows: list[_CanRow] = []
        listeners = self.can_listeners
        for rec in on_the_wire(records, self._last_seq.get(channel, -1)):
            _seq, t0, _t1, _sender, _to, ident, flags, dlc, data = rec
            error = bool(flags & FLAG_ERROR)
            # The line from the record's fields: a Message only for the frames read below.
            rows.append((t0, ident, bytes(data), dlc, flags))
            if not (listeners or (ident in _READ_IDS and not error)):
                continue
            msg = _raw_to_message(rec, channel)
            if msg.arbitration_id in (0x410, 0x413) and not msg.is_error_frame:
                self._on_estimates(channel, msg)
            elif msg.arbitration_id == 0x412 and not msg.is_error_frame:
                self._on_agent(channel, msg)
            elif msg.arbitration_id == 0x414 and not msg.is_error_frame:
                self._on_health(channel, msg)
            for fn in listeners:
                fn(channel, msg)
        self._write_can(channel, rows)
        if records:
            self._last_seq[channel] = records[-1][0]

    def _write_can(self, channel: str, rows: list[_CanRow]) -> None:
        """The bus log's lines, stamped in sim seconds. Lockstep: the bus time is sim time.
        Real time: the bus runs on the wall clock from the arbiter's origin, and a frame is
        dated as the estimates are (:meth:`_sim_ns_at`): by the last world tick sent before
        it, plus the wall time since at the run's factor, within that tick's frame, so the
        dates follow the world even where it fell behind. A frame therefore waits here
        until a later tick has reached us (a tick may reach the recorder after the frames it
        caused): a frame's worth at most; what still waits at the end, see
        :meth:`_flush_can_pending`."""
        if self.sc.data["run"]["time_mode"] != "realtime":
            self._can_lines(channel, rows, None)
            return
        origin = self._rt_origin_ns
        if origin is None and self.run_wall_start:  # no clock origin from the arbiter
            with self._match_lock:
                rows = self._can_pending.pop(channel, []) + rows
            self._can_lines(channel, rows, None)
            return
        with self._match_lock:
            held = self._can_pending.setdefault(channel, [])
            held.extend(rows)
            if origin is None or not self._tick_mono:
                return
            cut = bisect.bisect_left(held, self._tick_mono[-1] - origin, key=lambda r: r[0])
            ready = held[:cut]
            del held[:cut]
            times = [self._sim_ns_at_locked(origin + r[0]) for r in ready]
        self._can_lines(channel, ready, times)

    def _can_lines(self, channel: str, rows: list[_CanRow], sim_ns: list[int] | None) -> None:
        """Write rows to the channel's bus log, at ``sim_ns`` (None: at their bus times)."""
        from hil.cli import format_frame_line
        from hil.vcan.wire import (
            FLAG_BRS,
            FLAG_ERROR,
            FLAG_ESI,
            FLAG_EXTENDED,
            FLAG_FD,
            FLAG_REMOTE,
        )

        # (real time: whole µs, down, so that a frame dated at its frame's last ns prints
        # inside it, not rounded up into the next)
        times = [r[0] for r in rows] if sim_ns is None else [t // 1000 * 1000 for t in sim_ns]
        self.recorder.can_lines(channel, [format_frame_line(
            t / 1e9, channel, ident, data, dlc, extended=bool(flags & FLAG_EXTENDED),
            remote=bool(flags & FLAG_REMOTE), fd=bool(flags & FLAG_FD),
            brs=bool(flags & FLAG_BRS), esi=bool(flags & FLAG_ESI),
            error=bool(flags & FLAG_ERROR)) for t, (_, ident, data, dlc, flags) in
            zip(times, rows, strict=True)])

    def _bus_sim_ns(self, bus_ns: int) -> int | None:
        """Real time, for the MCAP recorder: the sim time (ns) of a bus time now, by the
        ticks that have reached us (a frame after the last of them is placed after it,
        within its frame); None before the first tick or without the arbiter's origin."""
        origin = self._rt_origin_ns
        if origin is None:
            return None
        with self._match_lock:
            if not self._tick_mono:
                return None
            return self._sim_ns_at_locked(origin + bus_ns)

    def _flush_can_pending(self) -> None:
        """At the end: the frames still waiting, dated by the last tick (in bus time if
        none ever came)."""
        origin = self._rt_origin_ns
        with self._match_lock:
            pending, self._can_pending = self._can_pending, {}
            dated = {ch: ([self._sim_ns_at_locked(origin + r[0]) for r in rows]
                          if origin is not None and self._tick_mono else None)
                     for ch, rows in pending.items()}
        for channel, rows in pending.items():
            self._can_lines(channel, rows, dated[channel])

    @staticmethod
    def _signals(message: Any, msg: Any, choices: bool = False) -> dict[str, Any] | None:
        # A flight-software frame's signals by the DBC; None for one that does not decode.
        try:
            decoded = message.decode(bytes(msg.data), decode_choices=choices)
        except Exception:
            return None
        return decoded if isinstance(decoded, dict) else None

    def _sim_ns_of(self, bus_s: float) -> int:
        """The sim time of a frame's bus timestamp (seconds). Lockstep: the same. Real
        time: the bus runs on the wall clock, so see :meth:`_sim_ns_at`."""
        mono = self._mono_of(bus_s)
        return round(bus_s * 1e9) if mono is None else self._sim_ns_at(mono)

    def _mono_of(self, bus_s: float) -> int | None:
        """Real time: CLOCK_MONOTONIC of a bus timestamp; None in lockstep."""
        if self._rt_origin_ns is None:
            return None
        return self._rt_origin_ns + round(bus_s * 1e9)

    def _sim_ns_at(self, mono: int) -> int:
        """Real time: the sim time at CLOCK_MONOTONIC ``mono``: that of the last world tick
        sent before it, plus the wall time since then at the run's factor (within that
        frame); before the first tick, the first tick's."""
        with self._match_lock:
            return self._sim_ns_at_locked(mono)

    def _sim_ns_at_locked(self, mono: int) -> int:
        run = self.sc.data["run"]
        frame_ns = int(run["frame_ms"]) * 1_000_000
        i = bisect.bisect_right(self._tick_mono, mono) - 1
        if i < 0:
            return self._tick_sim[0] if self._tick_sim else 0
        since = round((mono - self._tick_mono[i]) * float(run["realtime_factor"]))
        return self._tick_sim[i] + min(since, frame_ns - 1)

    def _on_estimates(self, channel: str, msg: Any) -> None:
        # The flight software's own estimates, compared with the truth of that frame.
        ranging = msg.arbitration_id == 0x413
        sig = self._signals(self._fsw_ranging if ranging else self._fsw_estimates, msg)
        if sig is None:
            return
        mode = -1 if ranging else int(sig["Mode"])
        if not ranging and self.modes.get(channel) != mode:
            from flightsw.behaviours import Mode

            self.modes[channel] = mode
            self.events("mode", sail=channel, mode=mode,
                        mode_name=Mode(mode).name if mode in Mode._value2member_map_ else "?",
                        sim_time_ns=self._sim_ns_of(msg.timestamp))
        mono = self._mono_of(msg.timestamp)
        if mono is not None:
            with self._match_lock:
                if not self._tick_mono or mono >= self._tick_mono[-1]:
                    # After the last tick we have: the next may be on its way to us.
                    self._undated.append((mono, channel, sig))
                    if len(self._undated) > TICKS_KEPT:  # no more ticks come: keep the last
                        del self._undated[:-TICKS_KEPT // 2]
                    return
        self._match_at(self._sim_ns_of(msg.timestamp), channel, sig)

    def _match_at(self, sim_ns: int, channel: str, sig: dict[str, Any]) -> None:
        """Match estimates on the bus at ``sim_ns`` with the truth of their frame, now or
        when it comes."""
        frame_ns = int(self.sc.data["run"]["frame_ms"]) * 1_000_000
        frame_t = sim_ns // frame_ns * frame_ns
        with self._match_lock:
            truth = self.truth_by_time.get(frame_t)
            if truth is None:
                # The world publishes a frame's truth once every actuator has spoken, which
                # is after the estimates went out: keep them until it comes.
                self.pending_estimates.setdefault(frame_t, []).append((channel, sig))
                if len(self.pending_estimates) > 64:  # never matched: drop the oldest
                    for k in sorted(self.pending_estimates)[:-32]:
                        del self.pending_estimates[k]
                return
            self._match_estimates(truth, channel, sig)

    def _on_health(self, channel: str, msg: Any) -> None:
        # The flight software's FSW_Health: an event each time its flags change.
        sig = self._signals(self._fsw_health, msg)
        if sig is None:
            return
        flags = int(sig["Flags"])
        if self.health_flags.get(channel, 0) == flags:
            return
        from flightsw.health import HealthFlag

        self.health_flags[channel] = flags
        self.events("health", sail=channel, flags=flags,
                    flag_names=[f.name for f in HealthFlag if f and flags & f],
                    error_frames=int(sig["ErrorFrames"]), e2e_errors=int(sig["E2eErrors"]),
                    device_resets=int(sig["DeviceResets"]),
                    last_reset_node=int(sig["LastResetNode"]),
                    spot_ratio=float(sig["SpotRatio"]),
                    sim_time_ns=self._sim_ns_of(msg.timestamp))

    def _on_agent(self, channel: str, msg: Any) -> None:
        # The Sail Agent's step report: which layer won and in which state, tallied per sail.
        sig = self._signals(self._fsw_agent, msg, choices=True)
        if sig is None:
            return
        tally = self.agent_tally.setdefault(channel, {"steps": 0, "turnings": 0, "layers": {},
                                                      "states": {}})
        tally["steps"] += 1
        tally["turnings"] += str(sig["Turn"]) != "NONE"
        for key, name in (("layers", "Layer"), ("states", "State")):
            v = str(sig[name])
            tally[key][v] = tally[key].get(v, 0) + 1

    def _match_estimates(self, truth: Any, channel: str, sig: dict[str, Any]) -> None:
        body = next((b for b in truth.bodies if b.name == channel), None)
        if body is None:
            return
        if "StereoRange_m" in sig:  # FSW_Ranging: the rig's target is the first ball
            ball = next((b for b in truth.bodies if b.name in self._ball_names), None)
            if sig["StereoValid"] and ball is not None:
                true_m = math.dist(body.pos_m, ball.pos_m)
                self.range_errors.setdefault(channel, ErrorStats()).add(
                    float(sig["StereoRange_m"]) - true_m)
            return
        if sig["ThetaValid"]:
            err = float(sig["ThetaEst_deg"]) - body.theta_deg
            self.theta_errors.setdefault(channel, ErrorStats()).add(err)
        if sig["DistValid"]:
            r_au = math.sqrt(sum(x * x for x in body.pos_m)) / self._au_m
            self.dist_errors.setdefault(channel, ErrorStats()).add(
                float(sig["SunDistEst_AU"]) - r_au)

    # -- the run ---------------------------------------------------------------------------
    def execute(self) -> int:
        """Run to the end; return 0 on success, 1 if the run failed or was interrupted."""
        import zenoh

        from devices.icd import load_database
        from envsim.constants import get_constants
        from envsim.wire import (
            ClockTick,
            WorldStatus,
            clock_key,
            direct_callback,
            key,
            new_run_id,
            tick_sent_at_of,
            zenoh_config,
        )
        from hil.faults import from_scenario
        from hil.vcan.wire import log_key, node_token_wildcard

        self.out.mkdir(parents=True, exist_ok=True)
        cfg_dir, log_dir = self.out / "config", self.out / "logs"
        cfg_dir.mkdir(exist_ok=True)
        log_dir.mkdir(exist_ok=True)
        (self.out / "scenario.toml").write_text(
            f"# {self.sc.source}" + (f" --set {' '.join(self.sc.overrides)}"
                                     if self.sc.overrides else "") + "\n" + self.sc.to_toml())
        self.events = Events(self.out / "events.jsonl")
        self.events.listeners = self.event_listeners
        with self._fault_lock:
            for fid, f in self._inject_log:
                self.events("fault_injected", id=fid, **f.describe())
            self._inject_log.clear()
        outputs = self.sc.data["outputs"]
        sails = [s["name"] for s in self.sc.sails]
        balls = self.sc.data["ball"]
        swarm = swarm_metrics_for(self.sc)
        self.recorder = Recorder(self.out, sails, telemetry=outputs["telemetry"],
                                 candump=outputs["candump"], swarm=swarm)
        self.recorder.open()
        self._last_seq: dict[str, int] = {}
        self._fsw_estimates = load_database().get_message_by_name("FSW_Estimates")
        self._fsw_agent = load_database().get_message_by_name("FSW_Agent")
        self._fsw_health = load_database().get_message_by_name("FSW_Health")
        self._fsw_ranging = load_database().get_message_by_name("FSW_Ranging")
        self._ball_names = [b["name"] for b in balls[:1]]
        self._au_m = get_constants(self.sc.data["run"]["constants"]).au_m
        self.last_sim_ns = 0
        self.run_id = new_run_id()
        with self._fault_lock:
            self.fault_schedule[:0] = list(enumerate(from_scenario(self.sc)))
        outputs = self.sc.data["outputs"]
        if outputs["mcap"] or outputs["mcap_images"]:
            from hil.recording import McapRecorder

            self.mcap = McapRecorder(
                self.out / "run.mcap", run_id=self.run_id, images=bool(outputs["mcap_images"]),
                bus_to_sim=(self._bus_sim_ns if self.sc.data["run"]["time_mode"] == "realtime"
                            else None))
        duration_ns = round(self.sc.data["run"]["duration_s"] * 1e9)
        progress = Progress(duration_ns, self.progress_stream)
        self.wall_start = time.monotonic()
        prev_handlers = _install_signal_handlers(self.stop_requested, self.stop_signal)
        status_cond = threading.Condition()
        self._wake = status_cond
        alive: set[str] = set()
        self._alive = alive
        try:
            self._start_arbiter(log_dir)
            self.events("arbiter_ready", endpoint=self.endpoint, run=self.run_id,
                        pid=self.arbiter.pid if self.arbiter else None)
            with zenoh.open(zenoh_config(connect=[self.endpoint], mode="client")) as session:

                def on_status(sample: Any) -> None:
                    try:
                        st = WorldStatus.unpack(bytes(sample.payload))
                    except ValueError:
                        self.events("malformed", source="world/status")
                        return
                    with status_cond:
                        self.world_status = st
                        status_cond.notify_all()

                def on_token(sample: Any) -> None:
                    name = str(sample.key_expr)
                    with status_cond:
                        if sample.kind == zenoh.SampleKind.PUT:
                            alive.add(name)
                        else:
                            alive.discard(name)
                        status_cond.notify_all()

                def on_tick(sample: Any) -> None:
                    try:
                        t = ClockTick.unpack(bytes(sample.payload)).sim_time_ns
                    except ValueError:
                        self.events("malformed", source="clock")
                        return
                    att = sample.attachment
                    self._date_tick(t, tick_sent_at_of(None if att is None else bytes(att)))
                    self._on_tick(t)

                def on_held(sample: Any) -> None:
                    payload = bytes(sample.payload)
                    if len(payload) != 8:
                        self.events("malformed", source="world")
                        return
                    self._on_held(int.from_bytes(payload, "little", signed=True))

                subs = [
                    session.declare_subscriber(clock_key(self.run_id), on_tick),
                    session.declare_subscriber(key(self.run_id, "ctl", "held"), on_held),
                    # Truth and the bus logs, a dozen samples a frame, are recorded on
                    # zenoh's own thread: handing each to a Python thread of its
                    # subscriber cost every one a wake-up. Their handlers never wait.
                    session.declare_subscriber(key(self.run_id, "truth"), direct_callback(
                        lambda s: self._on_truth(bytes(s.payload)))),
                    session.declare_subscriber(key(self.run_id, "world", "status"), on_status),
                    session.liveliness().declare_subscriber(key(self.run_id, "proc", "*"),
                                                            on_token, history=True),
                ]
                for sail in self.sc.sails:
                    ch = sail["name"]
                    subs.append(session.declare_subscriber(
                        log_key(self.run_id, ch), direct_callback(self._rx_handler(ch))))
                    subs.append(session.liveliness().declare_subscriber(
                        node_token_wildcard(self.run_id, ch), on_token, history=True))
                if self.mcap is not None:  # before any process starts: nothing is missed
                    subs += self.mcap.subscribe(session, self.run_id)
                procs = processes(self.sc, self.run_id, self.endpoint)
                for p in procs:
                    c = self._start_child(p, cfg_dir, log_dir)
                    self.events("process_start", name=p.name, role=p.role, pid=c.popen.pid)
                self._await_ready(procs, alive, status_cond)
                if self.sc.data["run"]["time_mode"] == "realtime":
                    self._rt_origin_ns = self._arbiter_origin(session)
                with self._fault_lock:  # injected before the start: in place for frame 0
                    self.session = session
                    for fid, f in self._pending_inject:
                        self._send_fault(fid, f)
                    self._pending_inject.clear()
                    for _, f in self.fault_schedule:
                        self._send_hold(f)
                session.put(key(self.run_id, "ctl", "start"), b"",
                            congestion_control=zenoh.CongestionControl.BLOCK)
                self.run_wall_start = time.monotonic()
                self._sched_start = self._sched_now()
                self.events("run_start", sim_time_ns=0,
                            startup_s=round(self.run_wall_start - self.wall_start, 3))
                while True:
                    with status_cond:
                        status_cond.wait(0.1)
                        st = self.world_status
                    if st is not None:
                        progress.update(st.sim_time_ns)
                    self._sample_memory(st.sim_time_ns if st else 0)
                    self._do_releases()
                    self._do_restarts(cfg_dir, log_dir)
                    dead = self._dead_child()
                    if dead is not None and dead.proc.role == "world" and dead.exit_code == 0:
                        # It ended on its own: its last status (done) may still be on the
                        # way, behind its exit.
                        with status_cond:
                            status_cond.wait_for(lambda: self.world_status is not None
                                                 and self.world_status.done,
                                                 WORLD_DONE_GRACE_S)
                            st = self.world_status
                    if st is not None and st.done:
                        self.outcome = "finished"
                        break
                    if dead is not None and dead.exit_code in STOPPED_EXIT_CODES:
                        # A Ctrl-C on a terminal (or a SIGTERM to the process group) reaches
                        # every child with the launcher: a child that stopped cleanly is
                        # most likely that, so give the launcher's own handler a moment.
                        self.stop_requested.wait(STOP_GRACE_S / 10)
                    if dead is not None and not self.stop_requested.is_set():
                        self._report_dead(dead)
                        break
                    if self.stop_requested.is_set():
                        self.outcome = "interrupted"
                        self.failure = ("stopped by the user ("
                                        + (self.stop_signal[0] if self.stop_signal
                                           else "Ctrl-C") + ")")
                        self.events("interrupted")
                        break
                progress.update(st.sim_time_ns if st else 0, force=True)
                progress.done()
                self._sample_memory(st.sim_time_ns if st else 0, force=True)
                if self.outcome == "finished" and self.sc.data["run"]["time_mode"] == "lockstep":
                    self._await_buses_drained(duration_ns)
                self.wall_end = time.monotonic()
                sched = self._sched_now()
                both = [n for n in self._sched_start if n in sched]
                self.cpu_seconds = {n: sched[n][0] - self._sched_start[n][0] for n in both}
                self.cpu_wait_seconds = {n: sched[n][1] - self._sched_start[n][1] for n in both}
                self.scheduled_in = {n: sched[n][2] - self._sched_start[n][2] for n in both}
                self._collect_bus_stats(session)
                with self._fault_lock:
                    self.session = None
                for s in subs:
                    s.undeclare()
        except RunError as exc:
            if self.stop_requested.is_set() and not self.failure:  # Ctrl-C while starting
                self.outcome, self.failure = "interrupted", str(exc)
                self.events("interrupted")
            else:
                self.outcome, self.failure = "failed", str(exc)
                self.events("run_failed", reason=str(exc))
        finally:
            if not self.wall_end:
                self.wall_end = time.monotonic()
            if self._memory_file is not None:
                self._memory_file.close()
            self.session = None
            self.stop_all()
            for c in self.children:
                self.events("process_exit", name=c.proc.name, role=c.proc.role,
                            pid=c.popen.pid, exit_code=c.exit_code)
            _restore_signal_handlers(prev_handlers)
            self._flush_can_pending()
            self.recorder.close()
            self.write_summary()
            if self.mcap is not None:  # after the summary: it is attached to the file
                try:
                    self.mcap.close(run_dir=self.out)
                except HilError as exc:  # the file is closed and readable up to the error
                    self.events("mcap_error", error=str(exc))
            # The last line of every run, however it ended (a SIGKILLed launcher writes
            # none: its absence says the run was cut short).
            self.events("run_end", outcome=self.outcome, failure=self.failure,
                        sim_time_ns=self.world_status.sim_time_ns if self.world_status else 0)
            self.events.close()
            self.finished.set()
        return 0 if self.outcome == "finished" else 1

    def _await_buses_drained(self, end_ns: int) -> None:
        """Wait until every bus has delivered its frames up to the end of the last frame,
        so the logs end at the same frame in every run (a wall guard only bounds it)."""
        guard = time.monotonic() + STOP_GRACE_S * 2
        names = [s["name"] for s in self.sc.sails]
        with self._drained:
            while any(self.bus_time_ns.get(n, 0) < end_ns for n in names):
                left = guard - time.monotonic()
                if left <= 0:
                    self.events("buses_not_drained", bus_time_ns=dict(self.bus_time_ns))
                    return
                self._drained.wait(min(left, 0.1))

    def _rx_handler(self, channel: str) -> Callable[[Any], None]:
        def handle(sample: Any) -> None:
            self._on_rx(channel, bytes(sample.payload))

        return handle

    def _await_ready(self, procs: list[Proc], alive: set[str], cond: threading.Condition) -> None:
        from envsim.wire import key

        want = set()
        for p in procs:
            if p.role == "fsw":
                continue  # the flight software knows no zenoh: its bus node is its token
            want.add(key(self.run_id, "proc", p.name))
        fsw_channels = {p.sail for p in procs if p.role == "fsw" and p.sail is not None}
        deadline = time.monotonic() + START_TIMEOUT_S
        with cond:
            while True:
                missing = want - alive
                fsw_up = {ch for ch in fsw_channels if any(
                    f"/can/{ch}/node/fsw/" in name for name in alive)}
                if not missing and fsw_up == fsw_channels:
                    return
                dead = self._dead_child(starting=True)
                if dead is not None and dead.exit_code in STOPPED_EXIT_CODES:
                    # Ctrl-C on a terminal reaches the children too (see the run loop).
                    cond.wait(STOP_GRACE_S / 10)
                if self.stop_requested.is_set():
                    raise RunError("stopped by the user while starting")
                if dead is not None:
                    self._report_dead(dead)
                    raise RunError(self.failure or "a process died while starting")
                if time.monotonic() > deadline:
                    raise RunError(f"processes not up after {START_TIMEOUT_S:.0f} s: "
                                   f"{sorted(missing) + sorted(fsw_channels - fsw_up)}")
                cond.wait(0.1)

    def _pids(self) -> dict[str, int]:
        """Every live process of the run by name, the arbiter and the launcher included."""
        pids = {c.proc.name: c.popen.pid for c in self.children if not c.replaced}
        if self.arbiter is not None:
            pids["arbiter"] = self.arbiter.pid
        pids["launcher"] = os.getpid()
        return pids

    def _sched_now(self) -> dict[str, tuple[float, float, int]]:
        """:func:`process_schedstat` of every process of the run, the launcher included."""
        out = {}
        for name, pid in self._pids().items():
            s = process_schedstat(pid)
            if s is not None:
                out[name] = s
        return out

    def _sample_memory(self, sim_ns: int, *, force: bool = False) -> None:
        """Every MEMORY_PERIOD_S of wall time, one row per process in ``memory.csv``
        (flushed: a killed run keeps it), and the first, last and largest of each."""
        now = time.monotonic()
        if not force and now < self._memory_next:
            return
        self._memory_next = now + MEMORY_PERIOD_S
        if self._memory_file is None:
            self._memory_file = (self.out / "memory.csv").open("w", newline="")
            self._memory_file.write("wall_s,sim_time_ns,process,rss_kib,shmem_kib\n")
        wall = now - (self.run_wall_start or self.wall_start)
        for name, pid in sorted(self._pids().items()):
            got = process_memory_kib(pid)
            if got is None:
                continue
            kib, shmem = got
            self._memory_file.write(f"{wall:.1f},{sim_ns},{name},{kib},{shmem}\n")
            m = self.memory.setdefault(name, {"first_kib": kib, "first_sim_s": sim_ns / 1e9,
                                              "max_kib": kib})
            m.update(last_kib=kib, last_sim_s=sim_ns / 1e9, max_kib=max(m["max_kib"], kib))
        self._memory_file.flush()

    def _dead_child(self, starting: bool = False) -> Child | None:
        """A child that died unexpectedly (not one a process fault stopped, nor, once the
        run is going, one its sail's ``restart`` list brings back: that restart is queued).
        While ``starting``, every death counts: a process that cannot start would only die
        again, and the run has no frame yet to restart it at."""
        for c in list(self.children):
            if c.exit_code is None and not c.replaced and c.popen.poll() is not None:
                c.exit_code = c.popen.returncode
                if c.expected_exit:
                    continue  # a process fault did it; its restart (if any) is queued
                if (not starting and getattr(self, "_restarts", None) is not None
                        and self._restart_policy(c)):
                    t = getattr(self, "tick_ns", 0)
                    self.events("process_died", name=c.proc.name, role=c.proc.role,
                                pid=c.popen.pid, exit_code=c.exit_code, sim_time_ns=t,
                                restart=True)
                    with self._fault_lock:
                        self._restarts.append((t, c.proc.name, t))
                    continue
                return c
        if self.arbiter is not None and self.arbiter.poll() is not None:
            raise RunError(f"the bus arbiter exited with code {self.arbiter.returncode}")
        return None

    def _report_dead(self, c: Child) -> None:
        self.outcome = "failed"
        self.failure = (f"process {c.proc.name} (pid {c.popen.pid}, {c.proc.role}) exited with "
                        f"code {c.exit_code} at sim time {self.last_sim_ns / 1e9:.3f} s; "
                        f"see {self.out / 'logs' / (c.proc.name + '.log')}")
        self.events("process_died", name=c.proc.name, role=c.proc.role, pid=c.popen.pid,
                    exit_code=c.exit_code, sim_time_ns=self.last_sim_ns)

    # -- summary ---------------------------------------------------------------------------
    def write_summary(self) -> dict[str, Any]:
        """``summary.json``: the figures of the run."""
        self._date_the_rest()
        st = self.world_status
        # The world's status comes every so often; a run that stops between two has its
        # truth further on (a death was reported at a sim time past the summary's).
        sim_s = max(st.sim_time_ns if st else 0, getattr(self, "last_sim_ns", 0)) / 1e9
        started = self.run_wall_start or self.wall_start
        wall = max(self.wall_end - started, 1e-9)

        def stats(e: ErrorStats | None) -> dict[str, float] | None:
            return e.summary() if e is not None else None

        stats_by_bus = self._bus_stats()
        final = self._final_bodies()
        process_stats = {c.proc.name: _process_stats(self.out / "logs" / f"{c.proc.name}.log")
                         for c in self.children}
        faults = self._fault_summary()
        summary: dict[str, Any] = {
            "scenario": self.sc.source,
            "overrides": self.sc.overrides,
            "run_id": self.run_id,
            "outcome": self.outcome,
            "failure": self.failure,
            "sim_seconds": sim_s,
            "wall_seconds": wall,
            "startup_seconds": max(0.0, started - self.wall_start),
            "realtime_factor": sim_s / wall,
            "frames": st.frames if st else 0,
            "missed_deadlines": st.missed_deadlines if st else 0,
            "processes": [{"name": c.proc.name, "pid": c.popen.pid, "role": c.proc.role,
                           "exit_code": c.exit_code, **process_stats[c.proc.name]}
                          for c in self.children],
            # CPU each process used from the start of the run to its end (startup left out;
            # "arbiter" hosts the buses and the zenoh router, "launcher" records).
            "cpu_seconds": dict(self.cpu_seconds),
            "cpu_wait_seconds": dict(self.cpu_wait_seconds),
            "scheduled_in": dict(self.scheduled_in),
            # resident memory per process (KiB), sampled into memory.csv as the run ran
            "memory": self.memory,
            # refused by the processes, and by the bench's own recorder
            "malformed_payloads": self.events.counts["malformed"] + sum(
                int(v.get("malformed_payloads") or 0) for v in process_stats.values()),
            "buses": {name: {"frames": self.recorder.frames.get(name, 0),
                             **stats_by_bus.get(name, {})}
                      for name in self.recorder.sail_names},
            # the catalogue's faults (hil.faults), declared and injected, as they fired
            "faults_fired": faults["fired"],
            "faults": faults,
            # frames the buses' faults acted on (dropped, corrupted, delayed, …), every one
            "bus_fault_actions": sum(int(b.get("fault_log_length") or 0)
                                     for b in stats_by_bus.values()),
            "process_restarts": self.restart_count,
            "final": final,
            # the swarm's group metrics on the truth (hil.groups; [swarm] of the scenario)
            "group": self.recorder.swarm.summary() if self.recorder.swarm else None,
            # the Sail Agent's FSW_Agent reports: steps, turnings, winning layers, states
            "agent": {k: self.agent_tally[k] for k in sorted(self.agent_tally)} or None,
            "estimate_errors": {
                name: {"theta_deg": stats(self.theta_errors.get(name)),
                       "sun_distance_au": stats(self.dist_errors.get(name)),
                       "stereo_range_m": stats(self.range_errors.get(name))}
                for name in self.recorder.sail_names
            },
        }
        (self.out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
        self.summary = summary
        return summary

    def _fault_summary(self) -> dict[str, Any]:
        with self._fault_lock:
            sched = list(self.fault_schedule)
            fired, cleared = set(self._fired), set(self._cleared)
        by_kind: dict[str, dict[str, int]] = {}
        for fid, f in sched:
            k = by_kind.setdefault(f.kind, {"declared": 0, "injected": 0, "fired": 0,
                                            "cleared": 0})
            k["injected" if fid >= INJECTED_ID0 else "declared"] += 1
            k["fired"] += fid in fired
            k["cleared"] += fid in cleared
        return {"declared": sum(1 for i, _ in sched if i < INJECTED_ID0),
                "injected": sum(1 for i, _ in sched if i >= INJECTED_ID0),
                "fired": len(fired), "cleared": len(cleared), "by_kind": by_kind}

    def _final_bodies(self) -> dict[str, dict[str, float]]:
        """Each sail's last true θ and its place relative to the first ball (the paper's
        Fig. 4 measure: along-track metres, + ahead)."""
        if not self.truth_by_time:
            return {}
        last = self.truth_by_time[max(self.truth_by_time)]
        balls = {b["name"] for b in self.sc.data["ball"]}
        ball = next((b for b in last.bodies if b.name in balls), None)
        out: dict[str, dict[str, float]] = {}
        for b in last.bodies:
            if b.name in balls:
                continue
            entry = {"theta_deg": b.theta_deg, "lift_m_s2": b.lift_m_s2}
            if ball is not None:
                phase = math.atan2(b.pos_m[1], b.pos_m[0]) - math.atan2(ball.pos_m[1],
                                                                          ball.pos_m[0])
                phase = (phase + math.pi) % (2 * math.pi) - math.pi
                r_ball = math.sqrt(sum(x * x for x in ball.pos_m))
                entry["along_track_from_ball_m"] = phase * r_ball
                entry["speed_diff_m_s"] = (math.sqrt(sum(v * v for v in b.vel_m_s))
                                           - math.sqrt(sum(v * v for v in ball.vel_m_s)))
            out[b.name] = entry
        return out

    def _arbiter_origin(self, session: Any) -> int | None:
        """Real time: CLOCK_MONOTONIC at the buses' time 0 (one arbiter serves them all),
        from its stats; None if it does not answer (sim times then stay bus times)."""
        from hil.vcan.wire import stats_key, unpack_stats

        ch = self.sc.sails[0]["name"] if self.sc.sails else None
        if ch is None:
            return None
        for reply in session.get(stats_key(self.run_id, ch), timeout=5.0):
            if reply.ok is None:
                continue
            try:
                return int(unpack_stats(reply.ok.payload.to_bytes())["clock_origin_monotonic_ns"])
            except (ValueError, KeyError, TypeError):
                continue
        self.events("no_clock_origin", channel=ch)
        return None

    def _collect_bus_stats(self, session: Any) -> None:
        """Ask each bus's arbiter for its counters, bus load and fault log (once, at the end;
        the answer also means every frame it published has reached us)."""
        from hil.vcan.wire import stats_key, unpack_stats

        for sail in self.sc.sails:
            ch = sail["name"]
            for reply in session.get(stats_key(self.run_id, ch), timeout=5.0):
                if reply.ok is None:
                    continue
                try:
                    st = unpack_stats(reply.ok.payload.to_bytes())
                except ValueError:
                    continue
                # over the whole run (the arbiter's per-second list is its last minute)
                secs = int(st.get("load_seconds") or 0)
                self.bus_stats[ch] = {
                    "bus_load_mean": int(st.get("busy_ns") or 0) / (secs * 1e9) if secs else 0.0,
                    "bus_load_max": float(st.get("load_max") or 0.0),
                    "frames_delivered": st.get("frames_delivered"),
                    "frames_dropped": st.get("frames_dropped"),  # hidden by a drop fault
                    "rejected_total": st.get("rejected_total"),
                    "error_frames": st.get("error_frames"),
                    "missed_barriers": st.get("missed_barriers"),
                    # nodes whose zenoh token lapsed while their local link stayed open
                    # (stopped past zenoh's lease): kept on the bus
                    "tokens_lapsed": st.get("tokens_lapsed"),
                    "lockstep_rounds": st.get("lockstep_rounds"),
                    "ticks_relayed": st.get("ticks_relayed"),
                    "lockstep_round_wait_s": st.get("lockstep_round_wait_s"),
                    "lockstep_last_to_catch_up": st.get("lockstep_last_to_catch_up"),
                    "nodes": st.get("nodes"),
                    "fault_log": st.get("fault_log", []),  # its last RECENT_FAULTS entries
                    "fault_log_length": st.get("fault_log_length",
                                               len(st.get("fault_log") or [])),
                }

    def _bus_stats(self) -> dict[str, dict[str, Any]]:
        return self.bus_stats


def _missing_interpreter(program: str, exc: OSError) -> str:
    """Why exec found no file where the program is there: its ``#!`` interpreter is
    missing (the kernel's ENOENT names neither)."""
    path = shutil.which(program)
    if exc.errno != errno.ENOENT or path is None:
        return ""
    try:
        with open(path, "rb") as fh:
            first = fh.readline(256)
    except OSError:
        return ""
    if not first.startswith(b"#!"):
        return ""
    interpreter = first[2:].decode(errors="replace").split()
    if not interpreter:
        return " (its #! line names no interpreter)"
    return f" (the interpreter on its #! line, {interpreter[0]}, is not there)"


def _install_signal_handlers(stop: threading.Event, got: list[str] | None = None
                             ) -> dict[int, Any]:
    """SIGINT and SIGTERM set ``stop``; the first one's words go into ``got``."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    prev: dict[int, Any] = {}
    words = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}

    def handler(signum: int, _frame: Any) -> None:
        if got is not None and not got:
            got.append(words.get(signal.Signals(signum), signal.Signals(signum).name))
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        prev[sig] = signal.signal(sig, handler)
    return prev


def _restore_signal_handlers(prev: dict[int, Any]) -> None:
    for sig, handler in prev.items():
        signal.signal(sig, handler)
