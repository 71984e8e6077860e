"""Contract suite: one set of bus behaviours, run against every CAN transport present.

Transports: ``hil`` (our plugin against a real arbiter process), python-can's in-process
``virtual``, and ``socketcan`` on ``vcan0`` (skipped when the kernel has no vcan0). The
flight software opens its bus with ``can.Bus(interface=..., channel=...)``; what it relies
on is written down here once.

Also here: the contracts of the messages between nodes and arbiter (pack/unpack round
trips) and of the zenoh configuration rules.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import queue
import select
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from envsim.wire import (
    ClockTick,
    NetworkRuleError,
    free_tcp_port,
    key,
    zenoh_config,
)
from envsim.wire import WireFormatError as EnvsimWireFormatError
from hil import ConfigError, WireFormatError
from hil.cli import main as hil_main
from hil.vcan.wire import (
    BusEvent,
    EventKind,
    Mode,
    RxBatch,
    RxRecord,
    TxBatch,
    pack_rx_batch,
)
from hil.vcan.wire_model import Delivery, Frame

if TYPE_CHECKING:
    from conftest import ArbiterProcess

RECV_TIMEOUT_S = 10.0  # failure guard only: frames arrive in well under a millisecond
NO_VCAN0 = "no vcan0 (kernel has no vcan module: ip link add dev vcan0 type vcan)"


@dataclass
class Transport:
    """Opens buses on one fresh channel of one transport; shuts them all down after."""

    name: str
    open_bus: Callable[..., can.BusABC]
    has_fileno: bool
    buses: list[can.BusABC] = field(default_factory=list)

    def bus(self, **kwargs: Any) -> can.BusABC:
        b = self.open_bus(**kwargs)
        self.buses.append(b)
        return b


@pytest.fixture(params=["hil", "virtual", "socketcan"])
def transport(request: pytest.FixtureRequest) -> Iterator[Transport]:
    name = request.param
    if name == "hil":
        arb: ArbiterProcess = request.getfixturevalue("shared_arbiter")
        channel = arb.take_channel()

        def open_bus(**kw: Any) -> can.BusABC:
            return can.Bus(interface="hil", channel=channel, endpoint=arb.endpoint,
                           run=arb.run, **kw)

        t = Transport(name, open_bus, has_fileno=True)
    elif name == "virtual":
        channel = f"contract-{uuid.uuid4().hex}"

        def open_bus(**kw: Any) -> can.BusABC:
            return can.Bus(interface="virtual", channel=channel, **kw)

        t = Transport(name, open_bus, has_fileno=False)
    else:
        if not Path("/sys/class/net/vcan0").exists():
            pytest.skip(NO_VCAN0)

        def open_bus(**kw: Any) -> can.BusABC:
            return can.Bus(interface="socketcan", channel="vcan0", fd=True, **kw)

        t = Transport(name, open_bus, has_fileno=True)
    try:
        yield t
    finally:
        for b in t.buses:
            b.shutdown()


def recv(bus: can.BusABC) -> can.Message:
    msg = bus.recv(timeout=RECV_TIMEOUT_S)
    assert msg is not None, "no frame within the failure guard"
    return msg


def same_frame(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_fd, a.dlc,
            bytes(a.data), a.bitrate_switch) == (
        b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_fd, b.dlc,
        bytes(b.data), b.bitrate_switch)


# -- bus behaviour, every transport ---------------------------------------------------------


def test_send_and_receive(transport: Transport) -> None:
    a, b = transport.bus(), transport.bus()
    sent = can.Message(arbitration_id=0x123, data=b"\xde\xad\xbe\xef", is_extended_id=False)
    a.send(sent)
    got = recv(b)
    assert same_frame(got, sent)
    assert got.is_rx
    assert not got.is_error_frame


def test_one_sender_order_is_kept(transport: Transport) -> None:
    a, b = transport.bus(), transport.bus()
    sent = [can.Message(arbitration_id=0x700 - i, data=bytes([i]), is_extended_id=False)
            for i in range(50)]  # falling ids: order must not follow priority within a node
    for m in sent:
        a.send(m)
    got = [recv(b) for _ in sent]
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in sent]


def test_extended_and_remote_frames(transport: Transport) -> None:
    a, b = transport.bus(), transport.bus()
    frames = [
        can.Message(arbitration_id=0x1ABCDEF0, data=b"\x01\x02", is_extended_id=True),
        can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0x0, data=b"", is_extended_id=False),
    ]
    for m in frames:
        a.send(m)
    for m in frames:
        assert same_frame(recv(b), m)


def test_fd_frames(transport: Transport) -> None:
    a, b = transport.bus(), transport.bus()
    frames = [
        can.Message(arbitration_id=0x10, data=bytes(range(64)), is_fd=True,
                    bitrate_switch=True, is_extended_id=False),
        can.Message(arbitration_id=0x1234567, data=bytes(range(12)), is_fd=True,
                    is_extended_id=True),
    ]
    for m in frames:
        a.send(m)
    for m in frames:
        got = recv(b)
        assert same_frame(got, m)
        assert got.is_fd


def test_filters(transport: Transport) -> None:
    a = transport.bus()
    b = transport.bus(can_filters=[{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}])
    # Same sender, order kept: if 0x124 and the extended 0x123 passed, they would come first.
    a.send(can.Message(arbitration_id=0x124, data=b"\x01", is_extended_id=False))
    a.send(can.Message(arbitration_id=0x123, data=b"\x02", is_extended_id=True))
    a.send(can.Message(arbitration_id=0x123, data=b"\x03", is_extended_id=False))
    got = recv(b)
    assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (0x123, b"\x03", False)
    b.set_filters(None)
    a.send(can.Message(arbitration_id=0x456, data=b"\x04", is_extended_id=False))
    assert recv(b).arbitration_id == 0x456


def test_own_messages(transport: Transport) -> None:
    echoing = transport.bus(receive_own_messages=True)
    quiet = transport.bus()
    watcher = transport.bus()
    # The quiet node's frame is on the wire before the echoing node sends (two processes'
    # sends race to the wire; seeing the frame arrive settles it).
    quiet.send(can.Message(arbitration_id=0x010, data=b"q", is_extended_id=False))
    assert bytes(recv(watcher).data) == b"q"
    echoing.send(can.Message(arbitration_id=0x020, data=b"e", is_extended_id=False))
    first, second = recv(echoing), recv(echoing)
    assert (bytes(first.data), first.is_rx) == (b"q", True)
    assert (bytes(second.data), second.is_rx) == (b"e", False), "own echo, marked not-rx"
    assert bytes(recv(quiet).data) == b"e", "a node without receive_own_messages skips its own"
    assert bytes(recv(watcher).data) == b"e", "same wire order"


def test_notifier_thread(transport: Transport) -> None:
    a, b = transport.bus(), transport.bus()
    reader = can.BufferedReader()
    notifier = can.Notifier(b, [reader], timeout=0.1)
    try:
        a.send(can.Message(arbitration_id=0x42, data=b"n", is_extended_id=False))
        got = reader.get_message(timeout=RECV_TIMEOUT_S)
        assert got is not None and got.arbitration_id == 0x42
    finally:
        notifier.stop()


def test_fileno_with_asyncio_notifier(transport: Transport) -> None:
    if not transport.has_fileno:
        pytest.skip(f"{transport.name} has no fileno()")
    a, b = transport.bus(), transport.bus()

    async def main() -> can.Message:
        reader = can.AsyncBufferedReader()
        notifier = can.Notifier(b, [reader], loop=asyncio.get_running_loop())
        try:
            a.send(can.Message(arbitration_id=0x43, data=b"a", is_extended_id=False))
            return await asyncio.wait_for(reader.get_message(), RECV_TIMEOUT_S)
        finally:
            notifier.stop()

    assert asyncio.run(main()).arbitration_id == 0x43


def test_fileno_is_readable_while_frames_are_queued(transport: Transport) -> None:
    if not transport.has_fileno:
        pytest.skip(f"{transport.name} has no fileno()")
    a, b = transport.bus(), transport.bus()
    fd = b.fileno()
    assert select.select([fd], [], [], 0)[0] == []
    a.send(can.Message(arbitration_id=0x44, data=b"1", is_extended_id=False))
    a.send(can.Message(arbitration_id=0x45, data=b"2", is_extended_id=False))
    assert select.select([fd], [], [], RECV_TIMEOUT_S)[0] == [fd]
    assert recv(b).arbitration_id == 0x44
    if select.select([fd], [], [], 0)[0] == []:  # the second frame may still be in flight
        assert select.select([fd], [], [], RECV_TIMEOUT_S)[0] == [fd]
    assert recv(b).arbitration_id == 0x45
    assert select.select([fd], [], [], 0)[0] == [], "drained: no longer readable"


def test_send_periodic(transport: Transport) -> None:
    a, b = transport.bus(), transport.bus()
    period_s, count = 0.01, 20
    msg = can.Message(arbitration_id=0x99, data=b"\xaa\x55", is_extended_id=False)
    task = a.send_periodic(msg, period_s)
    try:
        got = [recv(b) for _ in range(count)]
    finally:
        task.stop()
    assert all(same_frame(m, msg) for m in got)
    span_s = got[-1].timestamp - got[0].timestamp
    expected_s = (count - 1) * period_s
    assert 0.5 * expected_s <= span_s <= 3 * expected_s, (span_s, expected_s)


def test_shutdown_twice_is_harmless(transport: Transport) -> None:
    bus = transport.bus()
    bus.shutdown()
    bus.shutdown()


# -- hil-only contract: what the plugin adds ------------------------------------------------


@pytest.fixture
def hil_bus(shared_arbiter: ArbiterProcess,
            bus_on: Callable[..., can.BusABC]) -> Callable[..., can.BusABC]:
    """Buses on a fresh channel of the shared arbiter (shut down by ``bus_on``)."""
    channel = shared_arbiter.take_channel()
    return lambda **kw: bus_on(shared_arbiter, channel, **kw)


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x800, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x20000000, data=b"", is_extended_id=True),
        can.Message(arbitration_id=1, data=b"", bitrate_switch=True, is_extended_id=False),
        can.Message(arbitration_id=1, is_fd=True, data=bytes(10), dlc=10, check=False),
        can.Message(arbitration_id=1, is_remote_frame=True, is_fd=True, check=False),
        can.Message(arbitration_id=1, data=bytes(9), dlc=9, check=False),
        can.Message(arbitration_id=1, is_error_frame=True),
    ],
    ids=["std-id", "ext-id", "brs-classic", "fd-len-10", "remote-fd", "dlc-9", "error"],
)
def test_hil_refuses_invalid_frames_locally(
    hil_bus: Callable[..., can.BusABC], msg: can.Message
) -> None:
    bus = hil_bus()
    with pytest.raises(can.CanOperationError):
        bus.send(msg)


def test_hil_timestamps_are_bus_time_of_delivery(hil_bus: Callable[..., can.BusABC]) -> None:
    a, b = hil_bus(receive_own_messages=True), hil_bus()
    a.send(can.Message(arbitration_id=0x1, data=bytes(8), is_extended_id=False))
    a.send(can.Message(arbitration_id=0x1, data=bytes(8), is_extended_id=False))
    m1, m2 = recv(b), recv(b)
    assert recv(a).timestamp == m1.timestamp, "every node sees the same delivery time"
    # Back to back at 1 Mbit/s: the second ends at least one frame time (>= 111 µs) later.
    assert m2.timestamp - m1.timestamp >= 111e-6 - 1e-9


def test_hil_config_from_can_config_env(
    shared_arbiter: ArbiterProcess, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("CAN_CONFIG", json.dumps(
        {"interface": "hil", "endpoint": shared_arbiter.endpoint, "run": shared_arbiter.run}))
    channel = shared_arbiter.take_channel()
    with can.Bus(channel=channel) as a, can.Bus(channel=channel, node="second") as b:
        assert type(a).__name__ == "HilBus"
        a.send(can.Message(arbitration_id=0x5, data=b"e", is_extended_id=False))
        assert recv(b).arbitration_id == 0x5


def test_hil_config_from_python_can_config_file(
    shared_arbiter: ArbiterProcess, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("CAN_CONFIG", raising=False)
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    channel = shared_arbiter.take_channel()
    path = tmp_path / "can.ini"
    path.write_text(f"[default]\ninterface = hil\nchannel = {channel}\n"
                    f"endpoint = {shared_arbiter.endpoint}\nrun = {shared_arbiter.run}\n")
    config = can.util.load_config(path=path)
    with can.Bus(**config) as a, can.Bus(**config) as b:
        a.send(can.Message(arbitration_id=0x6, data=b"f", is_extended_id=False))
        assert recv(b).arbitration_id == 0x6


def test_hil_tells_what_to_do_when_misconfigured(shared_arbiter: ArbiterProcess) -> None:
    with pytest.raises(can.CanInitializationError, match="serves no channel 'nope'"):
        can.Bus(interface="hil", channel="nope", endpoint=shared_arbiter.endpoint,
                run=shared_arbiter.run)
    # a bad channel name is a bad setting: ConfigError too, so `hil candump` exits with 2
    with pytest.raises(ConfigError, match="serves no channel 'nope'"):
        can.Bus(interface="hil", channel="nope", endpoint=shared_arbiter.endpoint,
                run=shared_arbiter.run)
    assert hil_main(["candump", "nope", "--endpoint", shared_arbiter.endpoint,
                     "--run", shared_arbiter.run]) == 2
    with pytest.raises(can.CanInitializationError, match="no arbiter answers"):
        can.Bus(interface="hil", channel="t0", endpoint=f"tcp/127.0.0.1:{free_tcp_port()}")
    with pytest.raises(can.CanInitializationError, match="only talks zenoh on loopback"):
        can.Bus(interface="hil", channel="t0", endpoint="tcp/0.0.0.0:7447")


def test_hil_second_node_with_the_same_name_is_refused(
    hil_bus: Callable[..., can.BusABC]
) -> None:
    hil_bus(node="fsw")
    with pytest.raises(can.CanInitializationError, match="already attached"):
        hil_bus(node="fsw")


def test_hil_bitrate_must_match_the_bus(hil_bus: Callable[..., can.BusABC]) -> None:
    hil_bus(bitrate=1_000_000)
    with pytest.raises(can.CanInitializationError, match="runs at 1000000 bit/s"):
        hil_bus(bitrate=500_000)


def test_hil_stats_query_is_a_barrier(hil_bus: Callable[..., can.BusABC]) -> None:
    a = hil_bus()
    for i in range(100):
        a.send(can.Message(arbitration_id=0x100, data=bytes([i]), is_extended_id=False))
    stats = a.query_stats()
    assert stats["nodes"][a.node]["submitted"] == 100


def test_hil_lone_node_goes_error_passive_and_says_so(
    hil_bus: Callable[..., can.BusABC]
) -> None:
    lone = hil_bus()
    assert lone.state is can.BusState.ACTIVE
    lone.send(can.Message(arbitration_id=0x7, data=b"?", is_extended_id=False))
    # Nobody ACKs: the controller retransmits, TEC climbs by 8 a try: warning, then passive.
    while True:
        msg = recv(lone)
        assert msg.is_error_frame, "only error frames reach a lone node"
        assert msg.arbitration_id & 0x004, "CAN_ERR_CRTL: a controller state change"
        if msg.data[1] & 0x20:  # CAN_ERR_CRTL_TX_PASSIVE
            break
        assert msg.data[1] & 0x08, "CAN_ERR_CRTL_TX_WARNING on the way"
    assert msg.data[6] >= 128, "TEC in data[6]"
    assert lone.state is can.BusState.PASSIVE
    stats = lone.query_stats()  # type: ignore[attr-defined]
    assert stats["nodes"][lone.node]["state"] == "error_passive"  # type: ignore[attr-defined]


def test_hil_fault_rules_reach_the_wire(
    shared_arbiter: ArbiterProcess, hil_bus: Callable[..., can.BusABC]
) -> None:
    from hil.vcan.wire import fault_key, pack_fault_rule
    from hil.vcan.wire_model import FaultRule

    a, b = hil_bus(), hil_bus()
    channel = a.channel  # type: ignore[attr-defined]
    shared_arbiter.session().put(fault_key(shared_arbiter.run, channel),
                                 pack_fault_rule(FaultRule("drop", ids=frozenset({0x66}))))
    # Put and query go over one link to callbacks run in arrival order: the answer counts it.
    assert shared_arbiter.stats(channel)["fault_rules"] == 1
    a.send(can.Message(arbitration_id=0x66, data=b"x", is_extended_id=False))
    a.send(can.Message(arbitration_id=0x67, data=b"y", is_extended_id=False))
    assert recv(b).arbitration_id == 0x67, "the dropped frame never reached the receiver"
    log = a.query_stats()["fault_log"]  # type: ignore[attr-defined]
    assert [(e["kind"], e["arbitration_id"]) for e in log] == [("drop", 0x66)]


# -- message contracts ----------------------------------------------------------------------

ids = st.integers(0, 0x1FFFFFFF)
frames = st.builds(
    Frame, ids, st.binary(max_size=64), st.one_of(st.none(), st.integers(0, 64)),
    st.booleans(), st.booleans(), st.booleans(), st.booleans(), st.booleans(), st.booleans(),
)


@given(st.lists(frames, max_size=20))
def test_tx_batch_round_trip(fs: list[Frame]) -> None:
    batch = TxBatch(tuple(fs))
    assert TxBatch.unpack(batch.pack()) == batch


@given(st.lists(st.tuples(st.integers(0, 2**63), st.integers(0, 2**40), frames,
                          st.integers(0, 65535), st.integers(0, 65535)), max_size=20))
def test_rx_batch_round_trip(items: list[tuple[int, int, Frame, int, int]]) -> None:
    recs = tuple(RxRecord(seq, t, t + 1000, s, to, f) for seq, t, f, s, to in items)
    out = RxBatch.unpack(RxBatch(recs).pack())
    for a, b in zip(out.records, recs, strict=True):
        assert (a.seq, a.t_start_ns, a.t_end_ns, a.sender_id, a.to_id) == (
            b.seq, b.t_start_ns, b.t_end_ns, b.sender_id, b.to_id)
        want_dlc = len(b.frame.data) if b.frame.dlc is None else b.frame.dlc
        assert a.frame == dataclasses.replace(b.frame, dlc=want_dlc)


def test_rx_batches_split_and_skip_departed_recipients() -> None:
    f = Frame(0x1, b"\x00" * 8, 8)
    ds = [Delivery(i, i, i + 1, "a", f) for i in range(2500)]
    ds.append(Delivery(2500, 0, 1, "", f, to="gone"))
    payloads = pack_rx_batch(ds, {"a": 1})
    records = [r for p in payloads for r in RxBatch.unpack(p).records]
    assert len(payloads) == 3
    assert [r.seq for r in records] == list(range(2500))
    assert {r.sender_id for r in records} == {1}


@given(st.sampled_from(list(EventKind)), st.integers(0, 65535), st.text(max_size=40),
       st.integers(-(2**63), 2**63 - 1), st.sampled_from(list(Mode)))
def test_bus_event_round_trip(kind: EventKind, node_id: int, name: str, t: int,
                              mode: Mode) -> None:
    ev = BusEvent(kind, node_id, name[:60], t, 1_000_000, 0, mode, "abc")
    if len(ev.node.encode()) <= 255:
        assert BusEvent.unpack(ev.pack()) == ev


@pytest.mark.parametrize("payload", [b"", b"\x01", b"\x01\x01\x01\x00", b"\x02\x01\x00\x00",
                                     b"\x01\x09\x00\x00", b"\x01\x01\x01\x00\x01\x00\x00\x00"
                                     b"\x40\x00\x00", b"garbage!garbage!"])
def test_tx_unpack_refuses_garbage(payload: bytes) -> None:
    with pytest.raises(WireFormatError):
        TxBatch.unpack(payload)


@given(st.integers(-(2**63), 2**63 - 1))
def test_clock_tick_round_trip(t: int) -> None:
    assert ClockTick.unpack(ClockTick(t).pack()) == ClockTick(t)


def test_clock_tick_refuses_other_payloads() -> None:
    for payload in (b"", b"\x20\x02" + bytes(8), b"\x21\x01" + bytes(8), bytes(11)):
        with pytest.raises(EnvsimWireFormatError):
            ClockTick.unpack(payload)


# -- network rules --------------------------------------------------------------------------


@pytest.mark.parametrize("endpoint", ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "udp/127.0.0.1:7447",
                                      "tcp/localhost:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:0",
                                      "tcp/192.168.1.2:7447", "tcp/127.0.0.1:70000"])
def test_zenoh_config_refuses_non_loopback(endpoint: str) -> None:
    with pytest.raises(NetworkRuleError, match=r"tcp/127\.0\.0\.1:<port>"):
        zenoh_config(listen=[endpoint], mode="router")
    with pytest.raises(NetworkRuleError):
        zenoh_config(connect=[endpoint], mode="client")


def test_zenoh_config_is_explicit() -> None:
    port = free_tcp_port()
    cfg = zenoh_config(listen=[f"tcp/127.0.0.1:{port}"], mode="router")
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == [f"tcp/127.0.0.1:{port}"]
    assert json.loads(cfg.get_json("connect/endpoints")) == []
    client = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"], mode="client")
    assert json.loads(client.get_json("listen/endpoints")) == []
    with pytest.raises(NetworkRuleError):
        zenoh_config(mode="router")
    with pytest.raises(NetworkRuleError):
        zenoh_config(mode="client")


def test_nothing_under_ants_is_dropped() -> None:
    # zenoh's default congestion control drops under load; every session of the bench
    # turns it to BLOCK for the bench's keys, even for a publisher that asks for DROP.
    port = free_tcp_port()
    with zenoh.open(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"], mode="router")) as r, \
            zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"], mode="client")) as c:
        got: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
        sub = r.declare_subscriber("ants/qos/**", got.put)
        pub = c.declare_publisher("ants/qos/x", congestion_control=zenoh.CongestionControl.DROP)
        for _ in range(50):  # until the subscription has reached the client (a guard)
            pub.put(b"x")
            try:
                sample = got.get(timeout=0.1)
                break
            except queue.Empty:
                continue
        else:
            pytest.fail("no sample in 5 s")
        assert sample.congestion_control == zenoh.CongestionControl.BLOCK
        sub.undeclare()


def test_keys_live_under_the_run() -> None:
    assert key("r1", "can", "sail0", "rx") == "ants/r1/can/sail0/rx"
    assert key("r1", "can", "*", "arbiter") == "ants/r1/can/*/arbiter"
    for bad in ("", "a/b", "a b", "a*", "$x", "a?"):
        with pytest.raises(NetworkRuleError):
            key(bad)
        with pytest.raises(NetworkRuleError):
            key("r1", bad)
