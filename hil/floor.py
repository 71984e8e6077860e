"""The messaging floor of the lockstep bench: its processes and messages, with no work.

``python -m hil.floor [--sails 1,10] [--seconds 4] [--json]``

The loop benchmark (``python -m hil.bench loop``) measures the bench; this measures what
the bench's shape costs by itself on this machine. It starts the same processes as a
lockstep run of ``n`` sails with the basic devices, as small Python programs that only
pass messages: a hub (the arbiter), a world, a recorder (the launcher), and per sail a
clock, a sun sensor, an actuator and a flight software. Each frame they exchange the
messages a bench frame takes, over ``SOCK_SEQPACKET`` Unix sockets (the bench's local
link; the cheapest messaging there is between Python processes, cheaper than the zenoh
hops that the world's ticks, images and actuations take in the bench):

1. the world sends the tick to the hub and an image to each sun sensor; each sun sensor
   sends its frames to the hub;
2. the hub runs each bus's lockstep rounds as the bench's arbiter does (the bench makes
   five a frame): it delivers to the nodes of the round and waits for each to answer —
   the clock and the actuator (the tick), the flight software and the clock (the time
   beacon and its own echo), the flight software (the follow-up), the flight software and
   the sun sensor (the sun records), the flight software and the actuator (the turning
   command and the heartbeats); a bus goes through its rounds as soon as its tick and sun
   frames are in, beside the others;
3. at each bus's end the hub sends its log to the recorder and the actuation to the world;
   once every bus is done the world sends the truth to the recorder and begins the next
   frame.

That is 10 node wake-ups per sail and frame (the loop benchmark puts the bench's nodes on
a CPU about 15 times per sail and frame, zenoh's threads in the sun sensor among them), and
every message a few bytes, so the figure is an upper bound: no bench with these processes
and this lockstep, written in Python, runs faster here. Frames are 1 s of sim time, as
the loop benchmark's, so frames per wall second is the real-time factor.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import selectors
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

__all__ = ["FloorResult", "describe", "floor", "main"]

NODES = ("clock", "sunsensor", "actuator", "fsw")
# Each bus's lockstep rounds in a frame: the nodes a round delivers to (see the docstring).
ROUNDS: tuple[tuple[str, ...], ...] = (("clock", "actuator"), ("fsw", "clock"), ("fsw",),
                                       ("fsw", "sunsensor"), ("fsw", "actuator"))
_GUARD_S = 30.0
_MAX = 4096


def _recv(sock: socket.socket) -> bytes:
    data = sock.recv(_MAX)
    if not data:
        raise SystemExit(0)  # the other side went: the run is over
    return data


def _node(fds: list[int]) -> None:
    """A node: answers every delivery at once; a sun sensor (two fds) also sends its
    frames when the world's image comes."""
    hub = socket.socket(fileno=fds[0])
    print("READY", flush=True)
    if len(fds) == 1:
        while True:
            _recv(hub)
            hub.send(b"a")
    world = socket.socket(fileno=fds[1])
    sel = selectors.DefaultSelector()
    sel.register(hub, selectors.EVENT_READ)
    sel.register(world, selectors.EVENT_READ)
    while True:
        for key, _ in sel.select():
            sock = key.fileobj
            assert isinstance(sock, socket.socket)
            _recv(sock)
            hub.send(b"a" if sock is hub else b"f")


def _recorder(fds: list[int]) -> None:
    sel = selectors.DefaultSelector()
    for fd in fds:
        sel.register(socket.socket(fileno=fd), selectors.EVENT_READ)
    print("READY", flush=True)
    while True:
        for key, _ in sel.select():
            sock = key.fileobj
            assert isinstance(sock, socket.socket)
            _recv(sock)


def _world(fds: list[int], n: int, seconds: float) -> None:
    """fds: hub, recorder, then each sail's sun sensor. Prints frames per wall second."""
    hub, rec = socket.socket(fileno=fds[0]), socket.socket(fileno=fds[1])
    suns = [socket.socket(fileno=fd) for fd in fds[2:]]
    print("READY", flush=True)
    sys.stdin.readline()  # go: every process is up and idle
    frames = 0
    t0 = time.perf_counter()
    c0 = resource.getrusage(resource.RUSAGE_SELF)
    while (elapsed := time.perf_counter() - t0) < seconds:
        hub.send(b"t")
        for s in suns:
            s.send(b"i" * 64)
        for _ in range(n):
            _recv(hub)  # each bus's actuation
        rec.send(b"r" * 64)
        frames += 1
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    print(json.dumps({"frames": frames, "wall_s": elapsed, "world_cpu_s": cpu}), flush=True)
    sys.stdin.readline()  # the others' CPU is read while they still run (idle now)


def _hub(fds: list[int], n: int) -> None:
    """fds: world, recorder, then per sail its nodes in NODES order."""
    world, rec = socket.socket(fileno=fds[0]), socket.socket(fileno=fds[1])
    nodes = [{name: socket.socket(fileno=fds[2 + 4 * i + k]) for k, name in enumerate(NODES)}
             for i in range(n)]
    sel = selectors.DefaultSelector()
    sel.register(world, selectors.EVENT_READ, (-1, ""))
    for i, bus in enumerate(nodes):
        for name, sock in bus.items():
            sel.register(sock, selectors.EVENT_READ, (i, name))
    state = {"ticked": False}
    sun_in = [False] * n
    round_of = [-1] * n  # -1: waiting for the tick and its sun frames; len(ROUNDS): done
    owed = [0] * n
    print("READY", flush=True)

    def start_round(i: int) -> None:
        r = round_of[i]
        if r == len(ROUNDS):
            rec.send(b"l" * 64)  # the bus's log of the frame
            if all(x == len(ROUNDS) for x in round_of):  # every bus done: the next frame
                state["ticked"] = False
                sun_in[:] = [False] * n
                round_of[:] = [-1] * n
            world.send(b"d")  # the actuation
            return
        for name in ROUNDS[r]:
            nodes[i][name].send(b"d" * 32)
        owed[i] = len(ROUNDS[r])

    while True:
        for key, _ in sel.select():
            conn = key.fileobj
            assert isinstance(conn, socket.socket)
            i, name = key.data
            msg = _recv(conn)
            if i < 0:
                state["ticked"] = True
            elif msg == b"f":
                sun_in[i] = True
            else:
                owed[i] -= 1
                if owed[i] == 0:
                    round_of[i] += 1
                    start_round(i)
                continue
            for j in range(n):
                if state["ticked"] and sun_in[j] and round_of[j] == -1:
                    round_of[j] = 0
                    start_round(j)


@dataclass(frozen=True)
class FloorResult:
    """One skeleton run: frames (1 s of sim time each) per wall second, and CPU."""

    sails: int
    processes: int
    realtime_factor: float
    cpu_ms_per_frame: float  # every skeleton process, user + system
    node_wakeups_per_sail_frame: int
    cpu_ms_per_frame_by_role: dict[str, float]  # hub, world, recorder, nodes (all sails)


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _line(p: subprocess.Popen[str], timeout_s: float) -> str:
    """The next line a child prints, within ``timeout_s`` (else RuntimeError)."""
    assert p.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    if not sel.select(timeout_s):
        raise RuntimeError(f"a skeleton process (pid {p.pid}) said nothing in {timeout_s:.0f} s")
    line = p.stdout.readline()
    if not line:
        raise RuntimeError(f"a skeleton process (pid {p.pid}) ended with status {p.wait()}")
    return line


def _ready(p: subprocess.Popen[str]) -> None:
    if _line(p, _GUARD_S).strip() != "READY":
        raise RuntimeError(f"a skeleton process (pid {p.pid}) did not start")


def floor(n: int, seconds: float = 4.0) -> FloorResult:
    """Run the skeleton of ``n`` sails for ``seconds`` of wall time."""
    if n < 1:
        raise ValueError(f"sails: got {n}; expected ≥ 1")
    procs: list[subprocess.Popen[str]] = []
    mine: list[socket.socket] = []

    def pair() -> tuple[socket.socket, socket.socket]:
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        mine.extend((a, b))
        return a, b

    roles: dict[int, str] = {}

    def spawn(role: str, fds: list[int], *extra: str) -> subprocess.Popen[str]:
        p = subprocess.Popen([sys.executable, "-m", "hil.floor", f"_{role}", *extra,
                              "--fds", ",".join(map(str, fds))], pass_fds=fds,
                             stdout=subprocess.PIPE, text=True,
                             stdin=subprocess.PIPE if role == "world" else subprocess.DEVNULL)
        procs.append(p)
        roles[p.pid] = role
        return p

    try:
        hub_world, world_hub = pair()
        hub_rec, rec_hub = pair()
        world_rec, rec_world = pair()
        hub_fds = [hub_world.fileno(), hub_rec.fileno()]
        world_fds = [world_hub.fileno(), world_rec.fileno()]
        for _ in range(n):
            for name in NODES:
                h, node = pair()
                hub_fds.append(h.fileno())
                if name == "sunsensor":
                    w, s = pair()
                    world_fds.append(w.fileno())
                    spawn("node", [node.fileno(), s.fileno()])
                else:
                    spawn("node", [node.fileno()])
        spawn("recorder", [rec_hub.fileno(), rec_world.fileno()])
        spawn("hub", hub_fds, "--sails", str(n))
        world = spawn("world", world_fds, "--sails", str(n), "--seconds", str(seconds))
        for s in mine:  # the children hold their ends now
            s.close()
        mine.clear()
        for p in procs:
            _ready(p)
        cpu0 = {p.pid: _cpu_s(p.pid) for p in procs}
        assert world.stdin is not None and world.stdout is not None
        world.stdin.write("go\n")
        world.stdin.flush()
        out = _line(world, seconds + _GUARD_S)
        by_role = dict.fromkeys(("hub", "world", "recorder", "node"), 0.0)
        for p in procs:
            if p is not world:
                by_role[roles[p.pid]] += _cpu_s(p.pid) - cpu0[p.pid]
        by_role["world"] = json.loads(out)["world_cpu_s"]
        world.stdin.close()
    finally:
        for s in mine:
            s.close()
        for p in procs:  # the world's end closes its sockets, and each child's in turn
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    r = json.loads(out)
    frames = r["frames"]
    return FloorResult(n, len(procs) + 1, frames / r["wall_s"],
                       sum(by_role.values()) / frames * 1e3, sum(len(x) for x in ROUNDS) + 1,
                       {k: v / frames * 1e3 for k, v in by_role.items()})


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.floor", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd")
    for role in ("node", "recorder", "hub", "world"):
        q = sub.add_parser(f"_{role}")
        q.add_argument("--fds", required=True)
        q.add_argument("--sails", type=int, default=1)
        q.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--sails", default="1,10", help="sail counts (1,10)")
    p.add_argument("--seconds", type=float, default=4.0, help="wall seconds per count (4)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.cmd:
        fds = [int(x) for x in args.fds.split(",")]
        role = args.cmd[1:]
        try:
            if role == "node":
                _node(fds)
            elif role == "recorder":
                _recorder(fds)
            elif role == "hub":
                _hub(fds, args.sails)
            else:
                _world(fds, args.sails, args.seconds)
        except (SystemExit, ConnectionError, KeyboardInterrupt):
            pass
        return 0
    try:
        counts = [int(x) for x in args.sails.split(",")]
    except ValueError:
        p.error(f"--sails {args.sails!r}: expected sail counts, e.g. 1,10")
    if any(c < 1 for c in counts) or args.seconds <= 0:
        p.error("--sails: counts ≥ 1; --seconds: > 0")
    load = os.getloadavg()[0]
    results = [floor(c, args.seconds) for c in counts]
    if args.json:
        print(json.dumps([asdict(r) for r in results], indent=2))
        return 0
    print(f"hil floor: the lockstep bench's processes and messages with no work in them "
          f"({os.cpu_count()} CPUs, load {load:.2f} before)")
    for r in results:
        print(f"  {describe(r)}")
    return 0


def describe(r: FloorResult) -> str:
    """One line of a :class:`FloorResult`."""
    roles = ", ".join(f"{k} {v:.3f}" for k, v in r.cpu_ms_per_frame_by_role.items())
    return (f"{r.sails:3d} sail(s): {r.realtime_factor:7.1f}× real time at most, "
            f"{r.processes} processes, {r.cpu_ms_per_frame:.3f} ms CPU per frame ({roles}; "
            f"{r.node_wakeups_per_sail_frame - 1} deliveries and an image per sail)")


if __name__ == "__main__":
    sys.exit(main())
