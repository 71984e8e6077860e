"""The local link (hil.vcan.local): nodes on the arbiter's host send and receive over a
Unix socket; nodes on zenoh share the same bus and see the same wire."""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.vcan import local
from hil.vcan.interface import VcanInitializationError
from hil.vcan.wire import local_key

if TYPE_CHECKING:
    from conftest import ArbiterProcess

GUARD_S = 60.0


def _address(arb: ArbiterProcess, channel: str = "sail0") -> str:
    for reply in arb.session().get(local_key(arb.run, channel), timeout=10):
        if reply.ok is not None:
            return bytes(reply.ok.payload.to_bytes()).decode()
    raise AssertionError("the arbiter gave no local-link address")


def _frames(bus: can.BusABC, n: int) -> list[tuple[int, bytes]]:
    out = []
    while len(out) < n:
        msg = bus.recv(timeout=GUARD_S)
        assert msg is not None, f"only {len(out)} of {n} frames came"
        out.append((msg.arbitration_id, bytes(msg.data)))
    return out


@pytest.mark.system
def test_local_and_zenoh_nodes_share_one_bus_and_one_order(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., can.BusABC]
) -> None:
    arb = arbiter_factory(["sail0"])
    a = bus_on(arb, node="a")  # on this host: the local link by default
    z = bus_on(arb, node="z", transport="zenoh")
    every = bus_on(arb, node="every", receive_own_messages=True)  # the bus's rx stream
    watcher = bus_on(arb, node="watcher", transport="zenoh", receive_own_messages=True)
    assert (a.transport, z.transport, every.transport, watcher.transport) == (
        "local", "zenoh", "local", "zenoh")
    n = 300

    def send(bus: can.BusABC, ident: int) -> None:
        for i in range(n):
            bus.send(can.Message(arbitration_id=ident, data=i.to_bytes(2, "little"),
                                 is_extended_id=False))

    senders = [threading.Thread(target=send, args=(b, i)) for b, i in ((a, 0x100), (z, 0x200))]
    for t in senders:
        t.start()
    for t in senders:
        t.join(GUARD_S)
    seen_every, seen_watcher = _frames(every, 2 * n), _frames(watcher, 2 * n)
    assert seen_every == seen_watcher, "both routes, both transports: one wire order"
    for ident in (0x100, 0x200):
        assert [int.from_bytes(d, "little") for i, d in seen_every if i == ident] == list(
            range(n)), "each sender's frames in the order sent"
    assert [i for i, _ in _frames(a, n)] == [0x200] * n, "a gets z's frames, not its own"
    assert [i for i, _ in _frames(z, n)] == [0x100] * n
    stats = a.query_stats()  # type: ignore[attr-defined]
    assert stats["local_links"] == 2 and stats["local_links_refused"] == 0


@pytest.mark.system
def test_a_local_link_is_refused_where_the_arbiter_offers_none_or_the_hello_is_wrong(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., can.BusABC]
) -> None:
    off = arbiter_factory(["sail0"], extra=("--no-local-links",))
    with pytest.raises(VcanInitializationError, match=r"no local link.*offers none"):
        bus_on(off, transport="local")
    assert bus_on(off).transport == "zenoh", "auto falls back to zenoh"

    arb = arbiter_factory(["sail0"])
    address = _address(arb)
    with pytest.raises(ConnectionRefusedError, match="not run 'other'"):
        local.connect(address, local.pack_hello("other", "sail0", "n", "s", "own"), 10)
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    raw.settimeout(GUARD_S)
    raw.connect("\0" + address[1:])
    raw.send(b"\x05 not a hello")
    answer = raw.recv(4096)
    assert answer.startswith(local.NO) and b"HELLO" in answer
    assert raw.recv(4096) == b"", "the arbiter closed the link"
    raw.close()
    with pytest.raises(VcanInitializationError, match="not one of"):
        bus_on(arb, transport="carrier pigeon")
    bus = bus_on(arb, transport="local")
    stats = bus.query_stats()  # type: ignore[attr-defined]
    assert stats["local_links_refused"] == 2 and stats["malformed_payloads"] == 1
    assert stats["local_links"] == 1, "the arbiter still serves links"


def test_the_arbiters_sends_never_block_on_a_node_that_does_not_read() -> None:
    got: list[tuple[str, bytes]] = []
    links: list[local.ArbiterLink] = []
    gone = threading.Event()

    def on_hello(link: local.ArbiterLink, hello: dict[str, str]) -> str | None:
        links.append(link)
        return None

    listener = local.LocalListener(
        local.local_address("t", "sail0"), on_hello, got.extend, lambda _: gone.set(),
        lambda: None)
    listener.start()
    try:
        node = local.connect(listener.address, local.pack_hello("t", "sail0", "n", "s", "all"),
                             GUARD_S)
        (link,) = links
        n, size = 5000, 1000  # 5 MB: far more than a socket buffer holds
        for i in range(n):  # the node reads nothing meanwhile
            link.send(i.to_bytes(4, "little") + bytes(size - 4))
        assert link.backlog, "what the socket could not take waits in the backlog"
        node.settimeout(GUARD_S)
        seq = [int.from_bytes(node.recv(local.LOCAL_MAX_MESSAGE)[:4], "little")
               for _ in range(n)]
        assert seq == list(range(n)), "every message, in order, once the node reads"
        node.send(b"hi")
        node.close()
        assert gone.wait(GUARD_S), "the arbiter is told when the link closes"
        assert got == [("n", b"hi")]
    finally:
        listener.close()


@pytest.mark.system
def test_a_lockstep_node_on_its_link_wakes_select_on_fileno_and_recv_reads_the_link(
    arbiter_factory: Callable[..., ArbiterProcess], bus_on: Callable[..., can.BusABC]
) -> None:
    # No reader thread: fileno() is readable while the link holds news, and recv(0) reads
    # it, as a device's main loop does (select on the bus, then take what is queued).
    import select

    from envsim.wire import ClockTick, clock_key

    arb = arbiter_factory(["sail0"], mode="lockstep", extra=["--frame-ms", "1"])
    sender, receiver = bus_on(arb, node="s"), bus_on(arb, node="r")
    assert receiver.transport == "local"
    for i in range(5):
        sender.send(can.Message(arbitration_id=0x100 + i, data=b"x", is_extended_id=False))
    assert sender.query_stats()["frames_submitted"] == 5  # type: ignore[attr-defined]
    arb.session().put(clock_key(arb.run), ClockTick(0).pack())
    got: list[int] = []
    while len(got) < 5:
        ready, _, _ = select.select([receiver.fileno()], [], [], GUARD_S)
        assert ready, f"select woke with {len(got)} of 5 frames"
        while (m := receiver.recv(timeout=0)) is not None:
            got.append(m.arbitration_id)
    assert got == [0x100 + i for i in range(5)]
    assert receiver.wait_bus_time(1_000_000, timeout=GUARD_S)  # type: ignore[attr-defined]


# -- hostile local-link traffic ----------------------------------------------------------------

_HELLO_FIELDS = st.fixed_dictionaries({}, optional={
    "schema": st.one_of(st.just(1), st.integers(-3, 3), st.text(max_size=3)),
    "run": st.one_of(st.just("hostile"), st.text(max_size=12)),
    "channel": st.one_of(st.just("sail0"), st.text(max_size=12)),
    "node": st.one_of(st.just("n"), st.text(max_size=40)),
    "session": st.one_of(st.just("s"), st.text(max_size=12), st.integers()),
    "route": st.one_of(st.sampled_from(["all", "own"]), st.text(max_size=5)),
})
_FIRST = st.one_of(st.binary(max_size=200),
                   _HELLO_FIELDS.map(lambda d: local.HELLO + json.dumps(d).encode()))


@pytest.fixture(scope="module")
def hostile_arbiter() -> Iterator[Any]:
    from hil.vcan.arbiter import Arbiter, ArbiterConfig

    arb = Arbiter(ArbiterConfig(channels=("sail0",), run="hostile", mode="lockstep"))
    arb.start()
    try:
        yield arb
    finally:
        arb.close()


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(first=_FIRST, rest=st.lists(st.binary(min_size=1, max_size=120), max_size=4))
def test_hostile_local_link_traffic_is_refused_or_counted_never_a_crash(
    hostile_arbiter: Any, first: bytes, rest: list[bytes]
) -> None:
    bus = hostile_arbiter.buses["sail0"]
    address = bus.listener.address
    before = bus.stats()
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    raw.settimeout(GUARD_S)
    try:
        raw.connect("\0" + address[1:])
        if first:  # SEQPACKET carries no empty message: an empty one is a close
            raw.send(first)
        answer = raw.recv(4096) if first else b""
        if answer == local.OK:
            for payload in rest:  # as messages of a node that is not attached: counted
                raw.send(payload)
    finally:
        raw.close()
    # A refusal is counted before its answer goes out; a stranger's frames are never taken.
    after = bus.stats()
    if first and answer != local.OK:
        assert answer[:1] == local.NO
        assert after["local_links_refused"] == before["local_links_refused"] + 1
    assert after["frames_submitted"] == before["frames_submitted"], "no stranger's frame"
    assert hostile_arbiter.hub._thread.is_alive(), "the links' thread survives"
