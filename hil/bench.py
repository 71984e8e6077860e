"""Benchmarks of the bench's machinery.

``python -m hil.bench can [--json] [--nodes 3] [--duration 3] [--loads 0.5,1.0]``

Measures the virtual CAN bus with real processes on this machine:

* for each offered load (a fraction of what one 1 Mbit/s bus carries with these frames),
  ``--nodes`` node processes each send ``load × capacity / nodes`` 8-byte frames/s for
  ``--duration`` s through a realtime arbiter, and receive every frame (own echo included);
* checks at every receiver: no loss, no duplicate, no reordering, and one identical order at
  all receivers;
* one-way latency (``time.monotonic_ns`` at ``send()`` in one process to the ``recv()``
  return in another; CLOCK_MONOTONIC is system-wide) p50/p99, at each load;
* CPU per frame: arbiter and nodes (user + system time over the run / frames on the bus);
* the same traffic over plain zenoh pub/sub between the same kind of processes (clients of
  a bare router, no arbiter): its loss and the share of frames whose predecessor differs
  between receivers — what the arbiter exists to prevent.

``python -m hil.bench loop [--sails 1,4,10] [--duration 600] [--devices basic|all] [--json]``

The whole bench in lockstep, every process real, for each sail count: simulated seconds
per wall second, CPU per frame by process kind, the wall time the arbiters waited for
answers and, with the ``basic`` devices (sun sensor, actuator, clock), the same frames in
one process without zenoh. Beside them, the floor that messaging sets: a round trip on a
local link (the arbiter's Unix socket to a node on its host, :mod:`hil.vcan.local`) to a
process that answers at once, times the lockstep rounds a frame takes; and a zenoh round
trip between a router process (as the arbiter's) and a client, what the world's ticks and
images cost; and :mod:`hil.floor`, the same processes passing a frame's lockstep messages
with no work in them. ``all`` puts every device on every sail (LED
array, stereo rig and shutter bank too, used as the sensor scenarios use them).

Numbers depend on the machine and on whatever else runs on it; the load average is
reported with them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import struct
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

import numpy as np

__all__ = ["main"]

_DATA = struct.Struct("<BI3x")  # sender index, seq, padding: 8 bytes
BENCH_ID = 0x100  # node i sends on BENCH_ID + i
CAN_P99_TARGET_US = 1000.0  # one-way latency at 50 % load, real time (virtual CAN issue)
_GUARD_S = 60.0  # failure guard while waiting for children
FLOOR_SECONDS = 2.0  # wall seconds of hil.floor's skeleton per sail count


# -- node process ---------------------------------------------------------------------------


def _node_main(args: argparse.Namespace) -> int:
    """One bench node: send a paced numbered stream, record every frame received."""
    total = args.nodes * args.count
    t_send = np.zeros(args.count, dtype=np.int64)
    rx_key = np.zeros(total, dtype=np.int64)  # sender << 32 | seq, in receive order
    rx_t = np.zeros(total, dtype=np.int64)
    rx_sof = np.zeros(total, dtype=np.int64)  # hil: the frame's start of frame, monotonic ns
    n_rx = 0
    origin = 0
    if args.transport == "hil":
        import can

        from hil.vcan.interface import HilBus

        bus = HilBus(args.channel, endpoint=args.endpoint, run=args.run, node=f"b{args.index}",
                     receive_own_messages=True)
        ident = BENCH_ID + args.index

        def send(data: bytes) -> None:
            bus.send(can.Message(arbitration_id=ident, data=data, is_extended_id=False))

        origin = int(bus.query_stats()["clock_origin_monotonic_ns"])
        last_bus_ns = [0]

        def receive(timeout: float) -> bytes | None:
            msg = bus.recv(timeout)
            if msg is None:
                return None
            last_bus_ns[0] = round(msg.timestamp * 1e9)
            return bytes(msg.data)

        def close() -> None:
            bus.shutdown()
    else:
        import queue

        import zenoh

        from envsim.wire import zenoh_config

        session = zenoh.open(zenoh_config(connect=[args.endpoint], mode="client"))
        pub = session.declare_publisher(f"ants/{args.run}/bench/raw/{args.index}",
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        sub = session.declare_subscriber(f"ants/{args.run}/bench/raw/*",
                                         zenoh.handlers.FifoChannel(8192))
        inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()

        def pump() -> None:
            while True:
                try:
                    inbox.put(sub.handler.recv().payload.to_bytes())
                except zenoh.ZError:
                    return

        threading.Thread(target=pump, daemon=True).start()

        def send(data: bytes) -> None:
            pub.put(data)

        last_bus_ns = [0]

        def receive(timeout: float) -> bytes | None:
            try:
                return inbox.get(timeout=timeout)
            except queue.Empty:
                return None

        def close() -> None:
            session.close()

    print("ATTACHED", flush=True)
    if sys.stdin.readline().strip() != "GO":
        close()
        return 2
    r0 = resource.getrusage(resource.RUSAGE_SELF)

    def sender() -> None:
        t0 = time.monotonic()
        sent = 0
        while sent < args.count:
            due = min(args.count, int((time.monotonic() - t0) * args.rate) + 1)
            while sent < due:
                t_send[sent] = time.monotonic_ns()
                send(_DATA.pack(args.index, sent))
                sent += 1
            time.sleep(0.001)

    th = threading.Thread(target=sender, daemon=True)
    th.start()
    deadline = time.monotonic() + args.count / args.rate + _GUARD_S
    unpack = _DATA.unpack
    while n_rx < total and time.monotonic() < deadline:
        data = receive(1.0)
        if data is None:
            continue
        t = time.monotonic_ns()
        index, seq = unpack(data)
        rx_key[n_rx] = (index << 32) | seq
        rx_t[n_rx] = t
        rx_sof[n_rx] = last_bus_ns[0] + origin if origin else 0
        n_rx += 1
    th.join()
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    np.savez(args.out, t_send=t_send, rx_key=rx_key[:n_rx], rx_t=rx_t[:n_rx],
             rx_sof=rx_sof[:n_rx], cpu_s=np.array(cpu_s))
    close()
    return 0


def _router_main(args: argparse.Namespace) -> int:
    """A bare zenoh router on loopback (the plain pub/sub reference)."""
    import signal

    import zenoh

    from envsim.wire import zenoh_config

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = zenoh.open(zenoh_config(listen=[args.endpoint], mode="router"))
    print(f"READY {args.endpoint}", flush=True)
    while not stop.wait(1.0):
        pass
    session.close()
    return 0


def _echo_main(args: argparse.Namespace) -> int:
    """A zenoh client that answers every ping at once, on zenoh's receiving thread as the
    bench's nodes do (the round-trip reference of the loop benchmark)."""
    import signal

    import zenoh

    from envsim.wire import direct_callback, key, zenoh_config

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = zenoh.open(zenoh_config(connect=[args.endpoint], mode="client"))
    pub = session.declare_publisher(key(args.run, "bench", "pong"), express=True)
    def answer(sample: zenoh.Sample) -> None:
        pub.put(sample.payload.to_bytes())

    sub = session.declare_subscriber(key(args.run, "bench", "ping"),
                                     direct_callback(answer))
    print("READY", flush=True)
    while not stop.wait(1.0):
        pass
    sub.undeclare()
    session.close()
    return 0


def _echo_local_main(args: argparse.Namespace) -> int:
    """A node on a local link that answers every ping at once from the thread that waits
    on the link, as a lockstep node does (the loop benchmark's round-trip reference)."""
    from hil.vcan import local

    sock = local.connect(args.address, local.pack_hello(args.run, "bench", "echo", "-",
                                                        "all"), _GUARD_S)
    print("READY", flush=True)
    while payload := sock.recv(local.LOCAL_MAX_MESSAGE):
        sock.send(payload)
    return 0


def local_round_trip_us(n: int = 2000) -> dict[str, float]:
    """Round trips on a local link (:mod:`hil.vcan.local`) between this process, serving it
    from a link hub's thread as the arbiter does, and a node process that answers at once:
    a lockstep round with no work in it. µs, p50/p99."""
    from envsim.wire import new_run_id
    from hil.vcan import local

    run = new_run_id()
    rtt_ns = np.zeros(n, dtype=np.int64)
    state = {"next": 0, "sent_ns": 0}
    done = threading.Event()
    links: list[local.ArbiterLink] = []

    def on_messages(items: list[tuple[str, bytes]]) -> None:
        now = time.perf_counter_ns()
        for _, payload in items:
            seq = struct.unpack("<q", payload)[0]
            if seq != state["next"]:
                continue
            rtt_ns[seq] = now - state["sent_ns"]
            state["next"] = seq + 1
            if seq + 1 == n:
                done.set()
                return
            state["sent_ns"] = time.perf_counter_ns()
            links[0].send(struct.pack("<q", seq + 1))

    listener = local.LocalListener(local.local_address(run, "bench"),
                                   lambda link, _: links.append(link), on_messages,
                                   lambda _: None, lambda: None)
    listener.start()
    proc = subprocess.Popen([sys.executable, "-m", "hil.bench", "_echo_local", "--address",
                             listener.address, "--run", run], stdout=subprocess.PIPE,
                            text=True, stdin=subprocess.DEVNULL)
    try:
        _readline(proc, "READY")
        state["sent_ns"] = time.perf_counter_ns()
        links[0].send(struct.pack("<q", 0))
        if not done.wait(_GUARD_S):
            raise RuntimeError(f"local-link round trips: {state['next']} of {n} in "
                               f"{_GUARD_S:.0f} s")
    finally:
        listener.close()  # the echo sees its link close and exits
        _stop(proc)
    us = rtt_ns / 1e3
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "n": float(n)}


def zenoh_round_trip_us(n: int = 2000) -> dict[str, float]:
    """Round trips between this process, hosting a zenoh router as the arbiter does, and a
    client process that answers at once: the messaging a lockstep round costs with no work
    in it (the arbiter sends, a node answers). Each ping goes out from zenoh's receiving
    thread as the previous pong arrives, as the arbiter runs its rounds. µs, p50/p99."""
    import zenoh

    from envsim.wire import (
        direct_callback,
        free_tcp_port,
        key,
        loopback_endpoint,
        new_run_id,
        zenoh_config,
    )

    endpoint, run = loopback_endpoint(free_tcp_port()), new_run_id()
    session = zenoh.open(zenoh_config(listen=[endpoint], mode="router"))
    proc = subprocess.Popen([sys.executable, "-m", "hil.bench", "_echo", "--endpoint",
                             endpoint, "--run", run], stdout=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)
    rtt_ns = np.zeros(n, dtype=np.int64)
    cond = threading.Condition()
    state = {"next": 0, "sent_ns": 0, "done": False}
    try:
        _readline(proc, "READY")
        pub = session.declare_publisher(key(run, "bench", "ping"), express=True)

        def on_pong(sample: Any) -> None:
            seq = struct.unpack("<q", sample.payload.to_bytes())[0]
            now = time.perf_counter_ns()
            with cond:
                if seq < 0:  # a warm-up ping's answer: the route is up, start measuring
                    if state["next"] == 0 and not state["sent_ns"]:
                        state["sent_ns"] = time.perf_counter_ns()
                        pub.put(struct.pack("<q", 0))
                    return
                if seq != state["next"]:
                    return
                rtt_ns[seq] = now - int(state["sent_ns"])
                state["next"] = seq + 1
                if seq + 1 == n:
                    state["done"] = True
                    cond.notify_all()
                    return
                state["sent_ns"] = time.perf_counter_ns()
            pub.put(struct.pack("<q", seq + 1))

        sub = session.declare_subscriber(key(run, "bench", "pong"),
                                         direct_callback(on_pong))
        guard = time.monotonic() + _GUARD_S
        with cond:
            while not state["done"]:
                if time.monotonic() > guard:
                    raise RuntimeError(f"zenoh round trips: {state['next']} of {n} in "
                                       f"{_GUARD_S:.0f} s")
                if not state["sent_ns"]:
                    pub.put(struct.pack("<q", -1))  # until the echo's subscription is routed
                cond.wait(0.05)
        sub.undeclare()
    finally:
        _stop(proc)
        session.close()
    us = rtt_ns / 1e3
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "n": float(n)}


# -- orchestration --------------------------------------------------------------------------


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _machine_cpu() -> tuple[int, int]:
    """(busy, total) jiffies of all CPUs since boot, from /proc/stat."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + fields[4]  # idle + iowait
    return sum(fields) - idle, sum(fields)


def _readline(proc: subprocess.Popen[str], prefix: str) -> str:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith(prefix):
        raise RuntimeError(f"child said {line!r}, expected {prefix!r}")
    return line.strip()


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@dataclass
class RunResult:
    """One traffic run: ``nodes`` senders/receivers at ``offered_fps`` in total."""

    transport: str
    load: float
    offered_fps: float
    frames_expected: int
    sustained_fps: float = 0.0
    lost: int = 0  # frames some receiver never got (summed over receivers)
    duplicated: int = 0
    reordered: int = 0  # per-sender order violations (summed over receivers)
    same_order_everywhere: bool = False
    frames_in_different_order: int = 0  # frames whose predecessor differs between receivers
    latency_p50_us: float = 0.0
    latency_p99_us: float = 0.0
    latency_max_us: float = 0.0
    # hil only: send() → the frame's end on the wire (its start of frame, from the
    # Message's timestamp, plus its exact length), and that end → recv() returns
    to_wire_end_p50_us: float = 0.0
    to_wire_end_p99_us: float = 0.0
    after_wire_end_p50_us: float = 0.0
    after_wire_end_p99_us: float = 0.0
    before_wire_end: int = 0  # frames a receiver got before their end of frame (must be 0)
    cpu_us_per_frame: dict[str, float] = field(default_factory=dict)
    machine_busy: float = 0.0  # share of all CPUs busy during the run (everything)
    others_busy: float = 0.0  # share of all CPUs used by processes not in this run


def _run(transport: str, nodes: int, load: float, capacity_fps: float, duration_s: float,
         tmp: Path) -> RunResult:
    from envsim.wire import free_tcp_port, loopback_endpoint, new_run_id

    py = sys.executable
    run = new_run_id()
    offered = load * capacity_fps
    per_node = offered / nodes
    count = max(1, int(per_node * duration_s))
    if transport == "hil":
        server = subprocess.Popen([py, "-m", "hil.cli", "canbus", "bench", "--run", run],
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        endpoint = _readline(server, "READY").split()[1]
    else:
        endpoint = loopback_endpoint(free_tcp_port())
        server = subprocess.Popen([py, "-m", "hil.bench", "_router", "--endpoint", endpoint],
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        _readline(server, "READY")
    children: list[subprocess.Popen[str]] = []
    try:
        for i in range(nodes):
            children.append(subprocess.Popen(
                [py, "-m", "hil.bench", "_node", "--transport", transport,
                 "--endpoint", endpoint, "--run", run, "--channel", "bench", "--index", str(i),
                 "--nodes", str(nodes), "--count", str(count), "--rate", str(per_node),
                 "--out", str(tmp / f"{transport}-{load}-{i}.npz")],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
        for c in children:
            _readline(c, "ATTACHED")
        server_cpu0 = _cpu_s(server.pid)
        busy0, total0 = _machine_cpu()
        wall0 = time.monotonic()
        for c in children:
            assert c.stdin is not None
            c.stdin.write("GO\n")
            c.stdin.flush()
        for c in children:
            c.wait(count / per_node + 2 * _GUARD_S)
        server_cpu = _cpu_s(server.pid) - server_cpu0
        busy1, total1 = _machine_cpu()
        wall_s = time.monotonic() - wall0
    finally:
        for c in children:
            _stop(c)
        _stop(server)
    data = [np.load(tmp / f"{transport}-{load}-{i}.npz") for i in range(nodes)]
    res = _analyse(transport, load, offered, nodes, count, data, server_cpu)
    ours_s = server_cpu + sum(float(d["cpu_s"]) for d in data)
    res.machine_busy = (busy1 - busy0) / max(1, total1 - total0)
    res.others_busy = max(0.0, res.machine_busy - ours_s / (wall_s * (os.cpu_count() or 1)))
    return res


def _frame_lengths_ns(sender: int, count: int, bitrate: int = 1_000_000) -> Any:
    """How long each of a bench node's frames holds the wire, ns (exact bit counts, stuff
    bits and intermission included, as the wire model counts them)."""
    from hil.vcan.bits import frame_bits, frame_duration_ns

    return np.array([frame_duration_ns(frame_bits(BENCH_ID + sender, is_extended=False,
                                                  is_remote=False, dlc=8,
                                                  data=_DATA.pack(sender, seq)), bitrate)
                     for seq in range(count)], dtype=np.int64)


def _analyse(transport: str, load: float, offered: float, nodes: int, count: int,
             data: list[Any], server_cpu_s: float) -> RunResult:
    expected = nodes * count
    res = RunResult(transport, load, offered, expected)
    seqs = [d["rx_key"] for d in data]
    for s in seqs:
        unique = np.unique(s)
        res.lost += expected - unique.size
        res.duplicated += s.size - unique.size
        for i in range(nodes):
            mine = s[(s >> 32) == i] & 0xFFFFFFFF
            res.reordered += int(np.count_nonzero(np.diff(mine) <= 0))
    res.same_order_everywhere = all(np.array_equal(seqs[0], s) for s in seqs)
    # A frame is "in a different order" if its predecessor is not the same at all receivers.
    preds: dict[int, set[int]] = {}
    for s in seqs:
        for prev, cur in zip(s[:-1].tolist(), s[1:].tolist(), strict=True):
            preds.setdefault(cur, set()).add(prev)
    res.frames_in_different_order = sum(1 for p in preds.values() if len(p) > 1)
    lat = []
    length_ns = [_frame_lengths_ns(s, count) for s in range(nodes)]
    to_end: list[Any] = []
    after_end: list[Any] = []
    t_first = min(int(d["t_send"][0]) for d in data)
    t_last = max(int(d["rx_t"][-1]) for d in data if d["rx_t"].size)
    for r, d in enumerate(data):
        senders = d["rx_key"] >> 32
        seq = d["rx_key"] & 0xFFFFFFFF
        for s in range(nodes):
            if s == r:
                continue
            sel = senders == s
            t_send = data[s]["t_send"][seq[sel]]
            lat.append(d["rx_t"][sel] - t_send)
            sof = d["rx_sof"][sel]
            if sof.size and sof.all():
                wire_end = sof + length_ns[s][seq[sel]]
                to_end.append(wire_end - t_send)
                after_end.append(d["rx_t"][sel] - wire_end)
                res.before_wire_end += int(np.count_nonzero(d["rx_t"][sel] < wire_end))
    if to_end:
        a, b = np.concatenate(to_end) / 1e3, np.concatenate(after_end) / 1e3
        res.to_wire_end_p50_us, res.to_wire_end_p99_us = map(float, np.percentile(a, [50, 99]))
        res.after_wire_end_p50_us, res.after_wire_end_p99_us = map(
            float, np.percentile(b, [50, 99]))
    if lat:
        all_lat = np.concatenate(lat) / 1e3
        res.latency_p50_us = float(np.percentile(all_lat, 50))
        res.latency_p99_us = float(np.percentile(all_lat, 99))
        res.latency_max_us = float(all_lat.max())
    delivered = min(s.size for s in seqs)
    res.sustained_fps = delivered / max(1e-9, (t_last - t_first) / 1e9)
    node_cpu = sum(float(d["cpu_s"]) for d in data)
    res.cpu_us_per_frame = {
        "server": server_cpu_s / expected * 1e6,
        "nodes_total": node_cpu / expected * 1e6,
        "per_node": node_cpu / nodes / expected * 1e6,
    }
    return res


def _capacity_fps(bitrate: int = 1_000_000) -> float:
    """Frames/s one bus carries back to back with the bench's 8-byte frames."""
    lengths = np.concatenate([_frame_lengths_ns(i, 3000, bitrate)[::7] for i in range(3)])
    return float(1e9 / lengths.mean())


def _can_bench(args: argparse.Namespace) -> int:
    capacity = _capacity_fps()
    loads: list[float] = args.loads
    results: list[RunResult] = []
    with TemporaryDirectory() as tmp:
        for load in loads:
            results.append(_run("hil", args.nodes, load, capacity, args.duration, Path(tmp)))
        results.append(_run("zenoh", args.nodes, max(loads), capacity, args.duration,
                            Path(tmp)))
    report = {
        "machine": {"cpus": os.cpu_count(), "loadavg": os.getloadavg()},
        "bus_capacity_fps": capacity,
        "nodes": args.nodes,
        "duration_s": args.duration,
        "runs": [asdict(r) for r in results],
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"bus capacity with these 8-byte frames at 1 Mbit/s: {capacity:.0f} frames/s; "
          f"{args.nodes} node processes, {args.duration} s per run; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"{'transport':9} {'load':>5} {'offered':>8} {'sustained':>9} {'lost':>5} {'dup':>4} "
          f"{'reord':>5} {'1 order':>7} {'diff.ord':>8} {'p50 µs':>7} {'p99 µs':>7} "
          f"{'srv µs/f':>8} {'node µs/f':>9} {'others':>6}")
    for r in results:
        print(f"{r.transport:9} {r.load:5.2f} {r.offered_fps:8.0f} {r.sustained_fps:9.0f} "
              f"{r.lost:5d} {r.duplicated:4d} {r.reordered:5d} "
              f"{'yes' if r.same_order_everywhere else 'NO':>7} "
              f"{r.frames_in_different_order:8d} {r.latency_p50_us:7.0f} "
              f"{r.latency_p99_us:7.0f} {r.cpu_us_per_frame['server']:8.1f} "
              f"{r.cpu_us_per_frame['per_node']:9.1f} {r.others_busy:6.0%}")
    for r in results:
        if r.transport == "hil":
            print(f"hil {r.load:.2f}: send→end of frame on the wire p50 "
                  f"{r.to_wire_end_p50_us:.0f} µs, p99 {r.to_wire_end_p99_us:.0f} µs; end of "
                  f"frame→recv p50 {r.after_wire_end_p50_us:.0f} µs, p99 "
                  f"{r.after_wire_end_p99_us:.0f} µs; received before their end: "
                  f"{r.before_wire_end}")
    for r in results:
        if r.transport != "hil":
            continue
        if r.load >= 1.0:
            clean = (r.lost == r.duplicated == r.reordered == 0 and r.same_order_everywhere
                     and r.sustained_fps >= 0.99 * r.offered_fps)
            print(f"target, 100 % load with no loss and one order at every receiver: "
                  f"{'met' if clean else 'NOT met'} ({r.sustained_fps:.0f} frames/s)")
        elif abs(r.load - 0.5) < 1e-9:
            met = r.latency_p99_us <= CAN_P99_TARGET_US
            print(f"target, p99 ≤ {CAN_P99_TARGET_US:.0f} µs at 50 % load: "
                  f"{'met' if met else 'NOT met'} ({r.latency_p99_us:.0f} µs)")
    return 0


# -- loop: the whole bench in lockstep -------------------------------------------------------

LOOP_TARGETS = {1: 1000.0, 10: 100.0}  # simulated seconds per wall second (bench issue)
# With every device on, the sensor issue asks the 10-sail bench to stay ≥ 100×.
LOOP_TARGETS_ALL = {10: 100.0}
REFERENCES = "NOS3 0.66–0.75× (1 spacecraft), 0.22× (8); PX4 SITL lockstep tests at 10×"
# What each sail carries: the bench issue's three devices, or every device of the sensor
# issue (the in-process bench has no stereo rig or shutter bank, so "all" has no
# in-process reference).
LOOP_DEVICES = {"basic": ("sunsensor", "actuator", "clock"),
                "all": ("sunsensor", "actuator", "clock", "led", "stereo", "shutter")}
AU_M = 149_597_870_000.0
LOOP_SPACING_M = 1000.0  # along the orbit between neighbouring sails, "all" devices


def _loop_scenario(n_sails: int, duration_s: float, devices: str = "basic") -> str:
    """The loop benchmark's scenario: ``n_sails`` sails holding θ = −35.3° beside a ball.

    With ``devices="all"`` each sail also carries the LED array, the stereo rig and the
    shutter bank and uses them as the sensor scenarios do: the sails are 1 km apart along
    the orbit, the flight software runs the firefly link (its sun sensor reads flashes
    at 10 Hz; a hello every 30 s) and keeps its stereo rig tracking the ball; the shutter
    bank is powered (heartbeat, status) but sends no bulk data, which is a transfer
    between one pair of sails (``scenarios/bulk-link.toml`` measures that).
    """
    if devices not in LOOP_DEVICES:
        raise ValueError(f"devices: got {devices!r}; expected one of {', '.join(LOOP_DEVICES)}")
    lines = [f"[run]\nname = \"loop{n_sails}\"\nduration_s = {duration_s}\nseed = 1\n",
             "[[ball]]\nname = \"ball\"\n"]
    for i in range(n_sails):
        if devices == "all":
            phase = math.degrees((i + 1) * LOOP_SPACING_M / AU_M)
            kit = ", ".join(f'"{d}"' for d in LOOP_DEVICES["all"])
            lines.append(f"[[sail]]\nname = \"s{i}\"\nphase_deg = {phase!r}\n"
                         f"clock_drift_ppm = {5.0 * i}\ndevices = [{kit}]\n"
                         "[sail.fsw]\ntheta_deg = -35.3\nfirefly = true\n"
                         "firefly_hello_s = 30.0\nstereo_track = true\n")
        else:
            lines.append(f"[[sail]]\nname = \"s{i}\"\nphase_deg = {i * 1e-6}\n"
                         f"clock_drift_ppm = {5.0 * i}\n[sail.fsw]\ntheta_deg = -35.3\n")
    return "\n".join(lines)


def _cpu_by_stage(cpu_s: dict[str, float]) -> dict[str, float]:
    """A run's per-process CPU seconds (or any per-process figure) grouped by what the
    processes are."""
    out: dict[str, float] = {}
    for name, sec in cpu_s.items():
        kind = name.rsplit("-", 1)[-1] if "-" in name else name
        label = {"world": "world (physics, rendering, truth)",
                 "arbiter": "bus arbiters (wire model, lockstep rounds) + zenoh router",
                 "fsw": "flight software", "clock": "device: sail clock",
                 "actuator": "device: attitude actuator", "sunsensor": "device: sun sensor",
                 "led": "device: LED array", "stereo": "device: stereo camera rig",
                 "shutter": "device: shutter bank",
                 "launcher": "launcher (recording telemetry and CAN logs)"}.get(kind, kind)
        out[label] = out.get(label, 0.0) + sec
    return out


def inprocess_figures(sc: Any, frames: int) -> dict[str, Any]:
    """The same scenario's frames in one process with no zenoh (:mod:`hil.inprocess`):
    the computing a frame needs, by stage, without any messaging. ms per frame."""
    from collections import defaultdict

    from hil.inprocess import InProcessBench

    b = InProcessBench(sc)
    b.world.warm_up()
    b.run(3)  # first frames: caches, lazily compiled paths
    acc: dict[str, float] = defaultdict(float)
    clock = time.perf_counter

    def timed(stage: str, fn: Any) -> Any:
        def wrapper(*a: Any, **k: Any) -> Any:
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                acc[stage] += clock() - t0
        return wrapper

    w = b.world
    w.sense_sunsensor = timed("render (sun sensor images)", w.sense_sunsensor)  # type: ignore[method-assign]
    w.truth = timed("world (physics, truth)", w.truth)  # type: ignore[method-assign]
    w.step = timed("world (physics, truth)", w.step)  # type: ignore[method-assign]
    for bus, devs in zip(b.buses, b.devices, strict=True):
        for verb in ("advance", "submit", "next_event_ns"):
            setattr(bus.wire, verb, timed("CAN wire model", getattr(bus.wire, verb)))
        for node, handler in bus.handlers.items():
            bus.handlers[node] = timed("flight software" if node == "fsw" else "devices",
                                       handler)
        for dev in devs.values():
            for verb in ("on_tick", "on_image"):
                if hasattr(dev, verb):
                    setattr(dev, verb, timed("devices", getattr(dev, verb)))
    t0 = clock()
    b.run(frames)
    total = clock() - t0
    stages = {k: 1e3 * v / frames for k, v in sorted(acc.items())}
    stages["bench loop (scheduling frames)"] = 1e3 * total / frames - sum(stages.values())
    return {"ms_per_frame": 1e3 * total / frames, "realtime_factor": frames / total,
            "stage_ms_per_frame": stages}


def loop_figures(n_sails: int, duration_s: float, workdir: Path,
                 devices: str = "basic") -> dict[str, Any]:
    """Run ``n_sails`` sails (each: world share, its devices — ``LOOP_DEVICES[devices]`` —,
    a bus, flight software) in lockstep for ``duration_s`` sim seconds; return the speed
    and where the time went: each process's CPU per frame while the run ran, the wall time
    the arbiters waited for answers, and (``basic`` devices) the same frames computed in
    one process without zenoh."""
    from hil.launcher import Run
    from hil.scenario import load

    machine: list[tuple[int, int]] = []

    class MeasuredRun(Run):
        def _sched_now(self) -> dict[str, tuple[float, float, int]]:
            machine.append(_machine_cpu())  # at the run's start and at its end
            return super()._sched_now()

    name = f"loop{n_sails}" + ("" if devices == "basic" else f"-{devices}")
    path = workdir / f"{name}.toml"
    path.write_text(_loop_scenario(n_sails, duration_s, devices))
    sc = load(path)
    run = MeasuredRun(sc, workdir / name)
    run.progress_stream = open(os.devnull, "w")  # noqa: SIM115 - closed with the run
    status = run.execute()
    s = run.summary
    buses = s["buses"].values()
    rounds = sum(b.get("lockstep_rounds") or 0 for b in buses)
    wait_s = sum(b.get("lockstep_round_wait_s") or 0.0 for b in buses)
    frames = max(1, s["frames"])
    wall = s["wall_seconds"]
    cpu = _cpu_by_stage(s.get("cpu_seconds", {}))
    cpu_wait = _cpu_by_stage(s.get("cpu_wait_seconds", {}))
    slices = _cpu_by_stage({k: float(v) for k, v in s.get("scheduled_in", {}).items()})
    ours_s = sum(cpu.values())
    busy = 0.0
    if len(machine) >= 2:
        (b0, t0), (b1, t1) = machine[0], machine[-1]
        busy = (b1 - b0) / max(1, t1 - t0)
    cores = os.cpu_count() or 1
    inproc = (inprocess_figures(sc, max(10, min(frames, 60))) if devices == "basic"
              else None)
    targets = LOOP_TARGETS if devices == "basic" else LOOP_TARGETS_ALL
    return {
        "sails": n_sails,
        "devices": list(LOOP_DEVICES[devices]),
        "status": status,
        "sim_seconds": s["sim_seconds"],
        "wall_seconds": wall,
        "startup_seconds": s["startup_seconds"],
        "realtime_factor": s["realtime_factor"],
        "target": targets.get(n_sails),
        "missed_deadlines": s["missed_deadlines"],
        "wall_ms_per_frame": 1e3 * wall / frames,
        "cpu_ms_per_frame": {k: 1e3 * v / frames for k, v in cpu.items()},
        # Per sail and frame: the scheduler's view, steadier than the wall clock on a
        # shared host (how often each kind of process was put on a CPU, how long it
        # waited for one).
        "scheduled_in_per_sail_frame": {k: v / frames / n_sails for k, v in slices.items()},
        "cpu_wait_ms_per_frame": {k: 1e3 * v / frames for k, v in cpu_wait.items()},
        "cpu_cores_used": ours_s / wall,
        "machine_busy": busy,  # share of all CPUs busy during the run (everything)
        "others_busy": max(0.0, busy - ours_s / (wall * cores)),
        "stage_ms_per_frame": {
            "CAN lockstep rounds (arbiters waiting for the nodes they delivered to: link "
            "hops + device and flight software reactions), summed over buses":
                1e3 * wait_s / frames,
        },
        "rounds_per_frame_per_bus": rounds / frames / n_sails,
        "last_to_catch_up": {k: v for b in buses
                             for k, v in (b.get("lockstep_last_to_catch_up") or {}).items()},
        "in_process": inproc,
    }


def _loop_bench(args: argparse.Namespace) -> int:
    import tempfile

    from hil.floor import describe, floor

    t0 = time.monotonic()

    def note(what: str) -> None:  # progress on stderr: the results go to stdout at the end
        print(f"hil bench loop: {what} ({time.monotonic() - t0:.0f} s)", file=sys.stderr,
              flush=True)

    note("round trips: zenoh, local link")
    rtt = zenoh_round_trip_us()  # before the runs, on the machine as they find it
    link_rtt = local_round_trip_us()
    note(f"the messaging floor (python -m hil.floor), {FLOOR_SECONDS:g} s per sail count")
    floors = [floor(n, FLOOR_SECONDS) for n in args.sails]
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="hil-loop-") as tmp:
        for n in args.sails:
            note(f"{n} sail(s), {args.duration:g} sim s in lockstep, every process real")
            results.append(loop_figures(n, args.duration, Path(tmp), args.devices))
            note(f"{n} sail(s): {results[-1]['realtime_factor']:.1f}× real time")
    if args.json:
        print(json.dumps({"loop": results, "zenoh_round_trip_us": rtt,
                          "local_link_round_trip_us": link_rtt,
                          "floor": [asdict(f) for f in floors],
                          "references": REFERENCES}, indent=1))
        return 0
    print("hil bench loop: lockstep, every process real (world, devices, buses, flight "
          f"software); {os.cpu_count()} CPUs; devices per sail: "
          f"{', '.join(LOOP_DEVICES[args.devices])}")
    for r in results:
        target = r["target"]
        verdict = "" if target is None else (
            f"  (target ≥ {target:g}×: {'met' if r['realtime_factor'] >= target else 'NOT met'})")
        print(f"  {r['sails']:3d} sail(s): {r['realtime_factor']:7.1f}× real time, "
              f"{r['wall_ms_per_frame']:.2f} ms per 1-s frame, "
              f"{r['rounds_per_frame_per_bus']:.1f} lockstep rounds/frame/bus, "
              f"{r['missed_deadlines']} missed deadlines{verdict}")
        print(f"        CPU per frame while running ({r['cpu_cores_used']:.2f} of "
              f"{os.cpu_count()} cores; others on the machine used "
              f"{r['others_busy']:.0%} of it):")
        slices = r.get("scheduled_in_per_sail_frame", {})
        waits = r.get("cpu_wait_ms_per_frame", {})
        print(f"        {'CPU':>8s}     {'on-CPU':>6s}  {'waiting':>8s}   (per frame; on-CPU: "
              "times put on a CPU per sail, wake-ups and preemptions; waiting: ready, no CPU "
              "free)")
        for stage, ms in sorted(r["cpu_ms_per_frame"].items(), key=lambda kv: -kv[1]):
            print(f"        {ms:8.3f} ms  {slices.get(stage, 0.0):6.1f}  "
                  f"{waits.get(stage, 0.0):6.3f} ms  {stage}")
        if slices:
            print(f"        {sum(slices.values()):19.1f}  {sum(waits.values()):6.3f} ms  "
                  "all processes")
        for stage, ms in r["stage_ms_per_frame"].items():
            print(f"        {ms:8.3f} ms  wall: {stage}")
        ip = r["in_process"]
        if ip is None:
            print("        (no in-process reference: the in-process bench has no stereo rig "
                  "or shutter bank)")
            continue
        print(f"        the same frames in one process, no zenoh: {ip['ms_per_frame']:.3f} ms "
              f"per frame ({ip['realtime_factor']:.0f}× real time):")
        for stage, ms in ip["stage_ms_per_frame"].items():
            print(f"        {ms:8.3f} ms  {stage}")
    rounds = results[0]["rounds_per_frame_per_bus"] if results else 0.0
    floor_ms = rounds * link_rtt["p50_us"] / 1e3
    print(f"  local-link round trip between a link hub's thread (as the arbiter's) and a node "
          f"process that answers at once (a lockstep round with no work in it): p50 "
          f"{link_rtt['p50_us']:.0f} µs, p99 {link_rtt['p99_us']:.0f} µs; {rounds:.1f} rounds "
          f"a frame cost a bus at least {floor_ms:.2f} ms"
          + (f" (≤ {1e3 / floor_ms:.0f}× from the rounds alone)" if floor_ms > 0 else ""))
    print(f"  zenoh round trip between the arbiter's router process and a client process "
          f"(the world's ticks and images, and nodes on another host, travel on zenoh): p50 "
          f"{rtt['p50_us']:.0f} µs, p99 {rtt['p99_us']:.0f} µs")
    print("  the same processes and lockstep messages with no work in them (python -m "
          "hil.floor): what the bench's shape costs by itself; the rest of each figure above "
          "is the Python the processes run at each wake-up")
    for f in floors:
        print(f"    {describe(f)}")
    print(f"  references: {REFERENCES}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m hil.bench``."""
    from envsim.cli import positive, positive_list

    parser = argparse.ArgumentParser(prog="python -m hil.bench", description=__doc__)
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("can", help="virtual CAN bus: throughput, order, latency, CPU")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--nodes", type=positive(int), default=3, help="node processes (3)")
    p.add_argument("--duration", type=positive(float), default=3.0,
                   help="seconds of traffic per run")
    p.add_argument("--loads", type=positive_list(float), default="0.5,1.0",
                   help="offered loads as fractions of bus capacity (0.5,1.0)")
    p.set_defaults(func=_can_bench)
    lp = sub.add_parser("loop", help="the whole bench in lockstep: sim s per wall s")
    lp.add_argument("--sails", type=positive_list(int), default="1,4,10",
                    help="sail counts (1,4,10)")
    lp.add_argument("--duration", type=positive(float), default=600.0,
                    help="sim seconds per run (600: long enough that start-up transients "
                         "and one-off costs, such as the first memory sample, weigh little)")
    lp.add_argument("--devices", choices=sorted(LOOP_DEVICES), default="basic",
                    help="what each sail carries: basic (sun sensor, actuator, clock) or "
                         "all (also the LED array, stereo rig and shutter bank)")
    lp.add_argument("--json", action="store_true")
    lp.set_defaults(func=_loop_bench)
    n = sub.add_parser("_node", help=argparse.SUPPRESS)
    for opt in ("--transport", "--endpoint", "--run", "--channel", "--out"):
        n.add_argument(opt, required=True)
    for opt in ("--index", "--nodes", "--count"):
        n.add_argument(opt, type=int, required=True)
    n.add_argument("--rate", type=float, required=True)
    n.set_defaults(func=_node_main)
    e = sub.add_parser("_echo", help=argparse.SUPPRESS)
    for opt in ("--endpoint", "--run"):
        e.add_argument(opt, required=True)
    e.set_defaults(func=_echo_main)
    el = sub.add_parser("_echo_local", help=argparse.SUPPRESS)
    for opt in ("--address", "--run"):
        el.add_argument(opt, required=True)
    el.set_defaults(func=_echo_local_main)
    r = sub.add_parser("_router", help=argparse.SUPPRESS)
    r.add_argument("--endpoint", required=True)
    r.set_defaults(func=_router_main)
    args = parser.parse_args(argv)
    status: int = args.func(args)
    return status


if __name__ == "__main__":
    from envsim.cli import pipe_safe

    sys.exit(pipe_safe(main))
