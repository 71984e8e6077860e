"""System tests of the virtual CAN bus: real arbiter and node processes over zenoh.

Every wait is on a signal (a line from a child, a received frame, a stats answer that
travels behind the frames it counts, a lockstep TIME event); timeouts are failure guards.
"""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import pytest

from envsim.wire import ClockTick, clock_key
from hil.vcan.bits import frame_bits, frame_duration_ns
from hil.vcan.wire import TxBatch, pack_pause, pause_key
from hil.vcan.wire_model import Frame

if TYPE_CHECKING:
    from conftest import ArbiterProcess, Child

pytestmark = pytest.mark.system

PY = sys.executable
CANNODE = str(Path(__file__).with_name("_cannode.py"))
GUARD_S = 60.0  # failure guard for whole phases on a loaded 2-core machine


def read_log(path: Path) -> list[tuple[int, int]]:
    return [(int(a), int(b)) for a, b in (line.split() for line in path.read_text().splitlines())]


def start_nodes(
    spawn: Callable[..., Child], arb: ArbiterProcess, tmp_path: Path,
    specs: list[dict[str, Any]],
) -> list[Child]:
    """Start one _cannode per spec, wait until all are attached, then say GO to all."""
    nodes = []
    for i, spec in enumerate(specs):
        nodes.append(spawn(
            PY, CANNODE, "--endpoint", arb.endpoint, "--run", arb.run, "--channel", "sail0",
            "--node", f"n{i}", "--index", str(i), "--count", str(spec["count"]),
            "--rate", str(spec.get("rate", 1000)), "--expect", spec["expect"],
            "--log", str(tmp_path / f"n{i}.log"),
        ))
    for n in nodes:
        n.wait_for("ATTACHED", GUARD_S)
    for n in nodes:
        n.say("GO")
    return nodes


def test_three_processes_agree_on_one_order(
    arbiter_factory: Callable[..., ArbiterProcess], spawn: Callable[..., Child], tmp_path: Path
) -> None:
    arb = arbiter_factory(["sail0"])
    count = 1500  # each, at 1000 frames/s: 3000 frames/s on the bus (~40 % load)
    expect = ",".join(f"{i}:{count}" for i in range(3))
    nodes = start_nodes(spawn, arb, tmp_path, [{"count": count, "expect": expect}] * 3)
    for n in nodes:
        n.wait_for("DONE", GUARD_S)
        assert n.wait_exit() == 0
    logs = [read_log(tmp_path / f"n{i}.log") for i in range(3)]
    assert len(logs[0]) == 3 * count
    assert logs[0] == logs[1] == logs[2], "every node saw the same frames in the same order"
    for i in range(3):
        assert [s for j, s in logs[0] if j == i] == list(range(count)), "per-node FIFO"
    switches = sum(1 for a, b in itertools.pairwise(logs[0]) if a[0] != b[0])
    # One sender after the other would give 2 switches; interleaved senders give hundreds
    # (on a loaded machine they run in bursts of a few frames, so not one per frame).
    assert switches > 100, "the senders' frames were interleaved on the wire"
    stats = arb.stats("sail0")
    assert stats["frames_delivered"] == 3 * count
    assert stats["rejected_total"] == 0
    assert arb.stop() == 0, "the arbiter exits cleanly on SIGTERM"


def test_killed_node_does_not_wedge_the_bus(
    arbiter_factory: Callable[..., ArbiterProcess], spawn: Callable[..., Child], tmp_path: Path
) -> None:
    arb = arbiter_factory(["sail0"])
    count = 1500
    survivors = "1:1500,2:1500"
    victim, *others = start_nodes(spawn, arb, tmp_path, [
        {"count": 1_000_000, "expect": ""},  # sends until killed
        {"count": count, "expect": survivors},
        {"count": count, "expect": survivors},
    ])
    victim.wait_for("PROGRESS 500", GUARD_S)
    victim.proc.send_signal(signal.SIGKILL)  # mid-stream, possibly mid-frame
    assert victim.wait_exit() == -signal.SIGKILL
    for n in others:
        n.wait_for("DONE", GUARD_S)
        assert n.wait_exit() == 0
    a, b = (read_log(tmp_path / f"n{i}.log") for i in (1, 2))
    assert a == b
    for i in (1, 2):
        assert [s for j, s in a if j == i] == list(range(count))
    victim_frames = [s for j, s in a if j == 0]
    # What it had on the wire before it died reached everyone; its queue was discarded.
    assert victim_frames == list(range(len(victim_frames))) and victim_frames
    stats = arb.stats("sail0")
    assert stats["nodes"]["n0"]["attached"] is False, "the dead node was detached"
    assert arb.alive()


def test_malformed_input_is_rejected_counted_and_survived(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., Any]
) -> None:
    arb = arbiter_factory(["sail0"])
    bad, listener = bus_on(arb, node="bad"), bus_on(arb)
    bad_frames = [
        Frame(0x10, bytes(9), 9),  # classical CAN with 9 bytes: oversized DLC
        Frame(0x11, bytes(2), 2, bitrate_switch=True),  # BRS on a classical frame
        Frame(0x12, bytes(10), 10, is_fd=True),  # 10 is no CAN FD length
        Frame(0x800, b""),  # standard id out of range
    ]
    for f in bad_frames:
        bad.send_raw(TxBatch((f,)).pack())
    bad.send_raw(b"\xff\x00garbage")  # not a message at all
    bad.send_raw(TxBatch((Frame(0x13, b"\x01"),)).pack()[:-1])  # truncated
    bad.send(can.Message(arbitration_id=0x14, data=b"ok", is_extended_id=False))
    stats = bad.query_stats()  # travels behind everything above: a barrier
    assert stats["nodes"]["bad"]["rejected"] == {
        "dlc": 2, "fd_flags": 1, "id_range": 1, "malformed_payload": 2}
    assert stats["malformed_payloads"] == 2
    assert stats["rejected_total"] == 6
    got = listener.recv(timeout=10)
    assert got is not None and bytes(got.data) == b"ok", "only the valid frame went out"
    assert arb.alive()
    bad.send(can.Message(arbitration_id=0x15, data=b"still", is_extended_id=False))
    got = listener.recv(timeout=10)
    assert got is not None and bytes(got.data) == b"still", "the bus still works"


def test_nodes_notice_when_the_arbiter_goes(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., Any]
) -> None:
    arb = arbiter_factory(["sail0"])
    bus = bus_on(arb)
    assert arb.stop() == 0
    msg = bus.recv(timeout=GUARD_S)
    assert msg is not None and msg.is_error_frame and msg.arbitration_id & 0x40  # BUSOFF
    assert bus.state is can.BusState.ERROR
    with pytest.raises(can.CanOperationError, match="is gone"):
        bus.send(can.Message(arbitration_id=0x1, data=b"", is_extended_id=False))


def test_realtime_frames_start_when_sent_and_reach_every_node_at_their_end(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., Any]
) -> None:
    arb = arbiter_factory(["sail0"])
    tx, rx = bus_on(arb, node="tx", receive_own_messages=True), bus_on(arb, node="rx")
    origin = int(arb.stats("sail0")["clock_origin_monotonic_ns"])  # bus time 0, monotonic

    def start_end(m: can.Message) -> tuple[int, int]:
        """Start and end of frame on CLOCK_MONOTONIC: the SOF stamp plus the frame's exact
        length (bits counted from its bit stream, at the arbiter's 1 Mbit/s)."""
        sof = origin + round(m.timestamp * 1e9)
        fb = frame_bits(m.arbitration_id, is_extended=False, is_remote=False, dlc=m.dlc,
                        data=bytes(m.data))
        return sof, sof + frame_duration_ns(fb, 1_000_000)

    # One at a time, each sent once the last has reached both nodes: the bus is idle.
    started_in_call = 0
    for i in range(50):
        before = time.monotonic_ns()
        tx.send(can.Message(arbitration_id=0x123, data=bytes([i] * 8), is_extended_id=False))
        after = time.monotonic_ns()
        for b in (rx, tx):  # the other node, and the sender's own echo
            m = b.recv(timeout=GUARD_S)
            got = time.monotonic_ns()
            assert m is not None and bytes(m.data) == bytes([i] * 8)
            sof, eof = start_end(m)
            assert sof >= before, "a frame never starts before it is sent"
            assert got >= eof, "no node gets a frame before its end of frame"
        started_in_call += sof <= after
    # It starts at the send() call, not when it reaches the arbiter (a hop later); an
    # arbiter wake-up between the two (its stats, once a second) may move a few.
    assert started_in_call >= 45
    # Queued behind each other, frames tile the wire, and each arrives after its end.
    send_numbered(tx, 30)
    ends = []
    for _ in range(30):
        m = rx.recv(timeout=GUARD_S)
        got = time.monotonic_ns()
        assert m is not None
        sof, eof = start_end(m)
        assert got >= eof
        ends.append((sof, eof))
    gaps = [b[0] - a[1] for a, b in itertools.pairwise(ends)]
    assert min(gaps) >= 0, "one frame at a time on the wire"
    assert gaps.count(0) >= 20, "back to back: each starts at the end of the one before"


def test_a_node_whose_clock_is_not_the_arbiters_is_not_held_for_ever(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., Any],
    caplog: pytest.LogCaptureFixture,
) -> None:
    arb = arbiter_factory(["sail0"])
    tx, rx = bus_on(arb, node="tx"), bus_on(arb, node="rx")
    rx._origin_ns += 3_600 * 10**9  # as if on another host: its frames end an hour ahead
    tx.send(can.Message(arbitration_id=0x7, data=b"\x01", is_extended_id=False))
    m = rx.recv(timeout=GUARD_S)
    assert m is not None and bytes(m.data) == b"\x01", "delivered, not held for an hour"
    assert "clock origin does not apply here" in caplog.text


def send_numbered(bus: Any, n: int) -> None:
    """Queue n 8-byte frames on id 0x100, frame i filled with byte i."""
    for i in range(n):
        bus.send(can.Message(arbitration_id=0x100, data=bytes([i] * 8), is_extended_id=False))


# Lockstep nodes on a local link read it from the threads that wait (no reader thread);
# on zenoh, zenoh's thread hands them the deliveries: both ways must behave the same.
TRANSPORTS = pytest.mark.parametrize("transport", ["local", "zenoh"])


@TRANSPORTS
def test_lockstep_delivers_only_as_sim_time_advances(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., Any], transport: str
) -> None:
    # A world frame of 1 ms: after the tick at t the wire may run to t + 1 ms.
    arb = arbiter_factory(["sail0"], mode="lockstep", extra=["--frame-ms", "1"])
    sender, receiver = bus_on(arb, transport=transport), bus_on(arb, transport=transport)
    n = 50
    send_numbered(sender, n)
    stats = sender.query_stats()
    assert stats["frames_submitted"] == n
    assert stats["frames_delivered"] == 0, "no sim time has passed"
    assert receiver.recv(timeout=0) is None

    session = arb.session()
    got: list[can.Message] = []
    counts = []
    for t_ns in (0, 1_000_000, 2_000_000, 99_000_000):
        session.put(clock_key(arb.run), ClockTick(t_ns).pack())
        end = t_ns + 1_000_000
        # Take frames as they come (a node in recv() is caught up, so the wire moves on)
        # until the TIME event says everything up to the frame's end is out.
        while not (receiver.wait_bus_time(end, timeout=0) and receiver.recv(timeout=0) is None):
            m = receiver.recv(timeout=0.05)
            if m is not None:
                assert m.timestamp < end / 1e9, "nothing is delivered ahead of sim time"
                got.append(m)
        counts.append(len(got))
    # 8 data bytes at 1 Mbit/s take 111–135 µs: 7–9 frames fit in each millisecond.
    assert 7 <= counts[0] <= 9, counts
    assert 14 <= counts[1] <= 18 and 21 <= counts[2] <= 27, counts
    assert counts[-1] == n, "none dropped"
    assert [m.data[0] for m in got] == list(range(n))
    assert all(a.timestamp < b.timestamp for a, b in itertools.pairwise(got))


@TRANSPORTS
def test_a_node_catching_up_wakes_for_frames_and_for_bus_time_not_by_polling(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., Any], transport: str
) -> None:
    # How a device catches up to a frame's end: wait for frames or the time, take what is
    # queued, again. Every wake-up must bring frames or the time (no timeout: no polling).
    arb = arbiter_factory(["sail0"], mode="lockstep", extra=["--frame-ms", "1"])
    sender, receiver = bus_on(arb, transport=transport), bus_on(arb, transport=transport)
    n = 20
    send_numbered(sender, n)
    assert sender.query_stats()["frames_submitted"] == n
    session = arb.session()
    got: list[can.Message] = []
    wakes = empty_wakes = 0
    for t_ns in (0, 1_000_000, 2_000_000):
        session.put(clock_key(arb.run), ClockTick(t_ns).pack())
        end = t_ns + 1_000_000
        while not receiver.wait_bus_time(end, timeout=0):
            reached = receiver.wait_bus_time_or_rx(end, timeout=GUARD_S)
            wakes += 1
            taken = 0
            while (m := receiver.recv(timeout=0)) is not None:
                assert m.timestamp < end / 1e9, "nothing is delivered ahead of sim time"
                got.append(m)
                taken += 1
            empty_wakes += not (taken or reached)
        while (m := receiver.recv(timeout=0)) is not None:  # delivered with the TIME event
            got.append(m)
    assert [m.data[0] for m in got] == list(range(n)), "every frame, in order"
    assert empty_wakes == 0, f"{empty_wakes} of {wakes} wake-ups brought nothing"

    # A waiter is woken by the bus closing, not left to its timeout.
    done = threading.Event()

    def wait_far() -> None:
        receiver.wait_bus_time_or_rx(10**18, timeout=GUARD_S)
        done.set()

    waiter = threading.Thread(target=wait_far)
    waiter.start()
    receiver.shutdown()
    assert done.wait(GUARD_S / 2), "shutdown woke the waiter"
    waiter.join()


@TRANSPORTS
def test_the_worlds_ticks_come_relayed_in_bus_order_each_once(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., Any], transport: str
) -> None:
    # A device that sends on the world's frames takes the ticks from its bus: each tick at
    # t once, in order, after every frame that ends by t and before any that ends later.
    # The world runs ahead here (four ticks at once, as a world with no actuator to wait
    # for), so the arbiter relays ticks it took frames ago.
    arb = arbiter_factory(["sail0"], mode="lockstep", extra=["--frame-ms", "1"])
    sender = bus_on(arb, node="sender", transport=transport)
    dev = bus_on(arb, node="dev", transport=transport, lockstep_ticked=True,
                 can_filters=[{"can_id": 0x100, "can_mask": 0x7FF}])
    everything = bus_on(arb, node="all", transport=transport, receive_own_messages=True)
    assert not everything.lockstep_on_tick(lambda t: None), "the all route gets no ticks"
    everything.shutdown()  # it would take every frame and never answer
    got: list[can.Message] = []
    ticks: list[tuple[int, int]] = []  # (tick, frames taken before it)

    def on_tick(t_ns: int) -> None:
        ticks.append((t_ns, len(got)))
        dev.lockstep_ready(t_ns + 1_000_000)  # quiet until the next frame, as a device

    assert dev.lockstep_on_tick(on_tick)
    dev.barrier()
    n = 30  # 8 data bytes at 1 Mbit/s: 111-135 us each, about 4 ms of wire
    send_numbered(sender, n)
    assert sender.query_stats()["frames_submitted"] == n
    session = arb.session()
    frame_ticks = [k * 1_000_000 for k in range(5)]
    for t_ns in frame_ticks:
        session.put(clock_key(arb.run), ClockTick(t_ns).pack())
    deadline = time.monotonic() + GUARD_S
    while len(got) < n or len(ticks) < len(frame_ticks):
        assert time.monotonic() < deadline, (len(got), ticks)
        m = dev.recv(timeout=0.05)
        if m is not None:
            got.append(m)
    assert [t for t, _ in ticks] == frame_ticks, "each tick once, in order"
    assert [m.data[0] for m in got] == list(range(n))
    ends = [round(m.timestamp * 1e9) + frame_duration_ns(frame_bits(
        0x100, is_extended=False, is_remote=False, dlc=8, data=bytes(m.data)), 1_000_000)
        for m in got]
    for t_ns, before in ticks:
        assert all(e <= t_ns for e in ends[:before]), f"tick {t_ns}: a later frame before it"
        assert all(e > t_ns for e in ends[before:]), f"tick {t_ns}: an earlier frame after it"
    assert 0 < ticks[1][1] < ticks[3][1] < n, "frames between the ticks"
    stats = dev.query_stats()
    assert stats["ticks_relayed"] == len(frame_ticks)


@TRANSPORTS
def test_a_node_is_sent_the_time_events_it_waits_for_and_no_others(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., Any], transport: str,
    monkeypatch: pytest.MonkeyPatch
) -> None:
    # A TIME event wakes a node: it gets one only for a bus time it waits for (asked when
    # it starts to wait), at once if the bus is there already, and none once it says it
    # no longer waits (the actuator, once its frame's command came).
    from hil.vcan.wire import BusEvent, EventKind

    arb = arbiter_factory(["sail0"], mode="lockstep", extra=["--frame-ms", "1"])
    dev = bus_on(arb, node="dev", transport=transport,
                 can_filters=[{"can_id": 0x100, "can_mask": 0x7FF}])
    # On the bus's one stream (the "all" route), every TIME event: where the bus is.
    watcher = bus_on(arb, node="watcher", transport=transport, receive_own_messages=True)
    times: list[int] = []
    on_event = dev._on_event

    def counting(ev: BusEvent) -> None:
        if ev.event is EventKind.TIME:
            times.append(ev.bus_time_ns)
        on_event(ev)

    monkeypatch.setattr(dev, "_on_event", counting)
    session = arb.session()
    ticked: list[int] = []

    def world_to(last_ms: int) -> None:
        for k in range(len(ticked), last_ms + 1):
            session.put(clock_key(arb.run), ClockTick(k * 1_000_000).pack())
            ticked.append(k)
        assert watcher.wait_bus_time((last_ms + 1) * 1_000_000, timeout=GUARD_S)
        dev.barrier()  # and every event sent to dev before now has come

    assert not dev.wait_bus_time(1_000_000, timeout=0)  # asks
    world_to(0)
    assert dev.wait_bus_time(1_000_000, timeout=GUARD_S)
    assert times == [1_000_000]
    world_to(5)  # five more frames, nobody waiting
    assert times == [1_000_000], "no TIME event for a node that waits for none"
    assert dev.wait_bus_time(3_000_000, timeout=GUARD_S), "asked late: answered at once"
    assert times == [1_000_000, 6_000_000]
    assert not dev.wait_bus_time(9_000_000, timeout=0)  # a poll asks too…
    dev.forget_bus_time()  # …and this takes it back (with the next message: an Idle)
    assert dev.recv(timeout=0) is None
    # The word and the world's ticks reach the arbiter by different ways (on zenoh, from
    # two sessions), in either order: let it have the word before the ticks go out.
    dev.barrier()
    world_to(11)
    assert times == [1_000_000, 6_000_000], "no TIME event for a wait given up"
    assert dev.wait_bus_time(12_000_000, timeout=GUARD_S) and times[-1] == 12_000_000


def test_the_arbiter_keeps_the_latest_ticks_and_counts_those_it_forgot() -> None:
    from hil.vcan.arbiter import TICKS_KEPT, _Clock
    from hil.vcan.wire import Mode

    clock = _Clock(Mode.LOCKSTEP)
    for t in range(0, 50, 5):
        assert clock.on_tick(t)
    assert not clock.on_tick(3), "backwards: refused"
    assert clock.ticks_from(0, 12) == ([0, 5, 10], 3, 0)  # up to the wire's time only
    assert clock.ticks_from(3, 10**9) == ([15, 20, 25, 30, 35, 40, 45], 10, 0)
    assert clock.ticks_from(10, 10**9) == ([], 10, 0)
    for t in range(50, 5 * (TICKS_KEPT + 20), 5):
        clock.on_tick(t)
    # A bus still at the 4th tick: the 17 after it that fell out of the window are lost.
    got, nxt, lost = clock.ticks_from(3, 10**18)
    assert (len(got), nxt, lost, got[0]) == (TICKS_KEPT, TICKS_KEPT + 20, 17, 100)


def test_a_realtime_bus_relays_no_ticks(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., Any]
) -> None:
    # Real time has no rounds to order a tick in: devices take it from the world's key.
    bus = bus_on(arbiter_factory(["sail0"]), can_filters=[{"can_id": 1, "can_mask": 0x7FF}])
    assert not bus.lockstep_on_tick(lambda t: None)


def test_a_stopped_node_the_bench_names_is_not_waited_for(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., Any]
) -> None:
    # "b" takes every frame but never answers, as a process under SIGSTOP. Named paused,
    # the wire runs to the frame's end without it; continued (and still silent), the
    # arbiter waits for it again, until the barrier deadline passes it over.
    arb = arbiter_factory(["sail0"], mode="lockstep",
                          extra=["--frame-ms", "1", "--barrier-deadline", "1"])
    sender, receiver = bus_on(arb, node="a"), bus_on(arb, node="r")
    stopped = bus_on(arb, node="b")
    session = arb.session()

    def notice(payload: bytes, paused: list[str]) -> dict[str, Any]:
        session.put(pause_key(arb.run, "sail0"), payload)
        for _ in range(1000):  # another session's put: ask until it has been taken
            if (stats := receiver.query_stats())["paused_nodes"] == paused:
                return stats
        raise AssertionError(f"the arbiter never had {paused} paused")

    session.put(pause_key(arb.run, "sail0"), b"{not json")
    assert notice(pack_pause("b", True), ["b"])["malformed_payloads"] == 1
    for t_ns, paused in ((0, True), (1_000_000, False)):
        if not paused:
            notice(pack_pause("b", False), [])
        send_numbered(sender, 3)
        session.put(clock_key(arb.run), ClockTick(t_ns).pack())
        end = t_ns + 1_000_000
        while not receiver.wait_bus_time(end, timeout=0):
            receiver.wait_bus_time_or_rx(end, timeout=GUARD_S)
            while receiver.recv(timeout=0) is not None:
                pass
        missed = receiver.query_stats()["missed_barriers"]
        assert missed == 0 if paused else missed >= 1, (paused, missed)
    assert stopped.recv(timeout=0) is not None, "the stopped node was sent the frames"


# -- tools ----------------------------------------------------------------------------------

DBC = """VERSION ""

BU_: SAIL

BO_ 291 Beacon: 4 SAIL
 SG_ Counter : 0|16@1+ (1,0) [0|65535] "" SAIL
 SG_ Level : 16|16@1+ (0.5,0) [0|32767] "V" SAIL
"""


def test_candump_and_cansend(
    arbiter_factory: Callable[..., ArbiterProcess], spawn: Callable[..., Child],
    tmp_path: Path,
) -> None:
    arb = arbiter_factory(["sail0"])
    log = tmp_path / "dump.log"
    bus_args = ["--endpoint", arb.endpoint, "--run", arb.run]
    dump = spawn(PY, "-m", "hil.cli", "candump", "sail0", *bus_args, "-n", "4", "-l", str(log),
                 stderr_lines=True)
    assert dump.err is not None
    dump.err.wait_for("candump: listening", GUARD_S)
    frames = ["123#2A000A00", "12345678#DEADBEEF", "123#R4", "123##1AABBCCDDEEFF00112233"]
    for text in frames:
        subprocess.run([PY, "-m", "hil.cli", "cansend", "sail0", *bus_args, text],
                       check=True, timeout=GUARD_S)
    assert dump.wait_exit(GUARD_S) == 0
    lines = log.read_text().splitlines()
    assert [line.split(" ", 2)[1:] for line in lines] == [
        ["sail0", "123#2A000A00"], ["sail0", "12345678#DEADBEEF"], ["sail0", "123#R4"],
        ["sail0", "123##1AABBCCDDEEFF001122330000"]]  # padded to 12
    msgs = list(can.LogReader(log))
    assert [m.arbitration_id for m in msgs] == [0x123, 0x12345678, 0x123, 0x123]
    assert msgs[1].is_extended_id and msgs[2].is_remote_frame and msgs[2].dlc == 4
    assert msgs[3].is_fd and msgs[3].bitrate_switch and len(msgs[3].data) == 12
    assert all(a.timestamp <= b.timestamp for a, b in itertools.pairwise(msgs))
    dbc = tmp_path / "beacon.dbc"
    dbc.write_text(DBC)
    decoded = subprocess.run(
        [str(Path(PY).with_name("cantools")), "decode", "--single-line", str(dbc)],
        input=log.read_text(), capture_output=True, text=True, timeout=GUARD_S, check=True,
    ).stdout
    assert "Beacon(Counter: 42, Level: 5.0 V)" in decoded, decoded


def test_cansend_refuses_bad_syntax(arbiter_factory: Callable[..., ArbiterProcess]) -> None:
    arb = arbiter_factory(["sail0"])
    out = subprocess.run(
        [PY, "-m", "hil.cli", "cansend", "sail0", "--endpoint", arb.endpoint, "--run", arb.run,
         "1234#00"], capture_output=True, text=True, timeout=GUARD_S,
    )
    assert out.returncode == 2, "bad input: a usage error"
    assert "must be 3 or 8 hex digits" in out.stderr


# can.logger leaves SIGINT to the interpreter: the spawn fixture gives it the default action
# even when pytest runs in a background job that ignores SIGINT (conftest says why).
@pytest.mark.parametrize("how", ["CAN_CONFIG", "--bus-kwargs"])
def test_python_can_logger_works_on_the_bus(
    how: str, arbiter_factory: Callable[..., ArbiterProcess], spawn: Callable[..., Child],
    bus_on: Callable[..., Any],
) -> None:
    arb = arbiter_factory(["sail0"])
    argv = [PY, "-m", "can.logger", "-i", "hil", "-c", "sail0"]
    env = {}
    if how == "CAN_CONFIG":
        env["CAN_CONFIG"] = json.dumps({"endpoint": arb.endpoint, "run": arb.run})
    else:
        argv += ["--bus-kwargs", f"endpoint={arb.endpoint}", f"run={arb.run}"]
    logger = spawn(*argv, env=env)
    logger.wait_for("Connected to HilBus", GUARD_S)
    sender = bus_on(arb)
    sender.send(can.Message(arbitration_id=0x321, data=b"\x01\x02", is_extended_id=False))
    line = logger.wait_for("Timestamp:", GUARD_S)  # the logger prints each frame it gets
    assert "321" in line and "01 02" in line and "sail0" in line
    logger.proc.send_signal(signal.SIGINT)
    assert logger.wait_exit(GUARD_S) == 0
