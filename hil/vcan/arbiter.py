"""The bus arbiter process: one zenoh router, one wire model per CAN bus.

Every frame of a bus goes through its arbiter. Nodes (python-can ``HilBus`` instances in
any process) connect to the arbiter's zenoh router as clients and publish their frames on
their own ``tx`` key (a node on this host sends and receives them on its local link
instead, a Unix socket: :mod:`hil.vcan.local`; everything below holds for both); the
arbiter submits them to a :class:`~hil.vcan.wire_model.WireModel`, which arbitrates,
accounts bit time and error counters, and the arbiter republishes the deliveries, batched:
on the bus's ``rx`` key for nodes that take every frame, and on each other node's own key
only the deliveries its filters pass (its "route", see :mod:`hil.vcan.wire`). One publisher
in wire order: every node sees the frames it takes in the same order as every other node;
recorders read the ``log`` key.

Bus time, integer ns, comes from one of two clocks:

``realtime``
    ``time.monotonic_ns()`` since the arbiter started (``ATTACHED`` tells each node the
    origin on CLOCK_MONOTONIC). A node stamps each frame with the bus time of its
    ``send()`` (``TxAt``; the arbiter keeps it within ``STAMP_WINDOW_NS`` before the
    frame's arrival and never later), so a frame sent to an idle bus starts when it was
    sent, not when it arrived. A transmission is decided at its start of frame, and its
    delivery goes out then; each receiver holds it until the wall clock reaches its
    ``t_end_ns``. So a frame reaches the apps at its end of frame, or as soon after as
    the two hops (local link or zenoh) allow, and the hop to the receivers runs while the
    frame is still on the wire. The scheduler sleeps on an Event with a timeout to the
    wire's next start (no busy loop), and a new submission wakes it.
``lockstep``
    Simulated time. After the :class:`envsim.wire.ClockTick` at t on ``ants/<run>/clock``
    the wire may run to t + ``frame_ns``, no further. Nodes stamp each frame with the bus
    time it enters the wire (``TxAt``) and say when they have handled every delivery
    (``Idle``, with a promise of how far they will stay quiet). The arbiter runs in rounds:
    once every attached node is caught up it delivers up to ``quantum_ns`` of bus time,
    never past the smallest promise, then waits for the nodes it delivered to (a node it
    sent nothing owes no answer; deliveries nobody takes are run through in the same
    round); a node that does not answer within ``barrier_deadline_s`` is counted as a
    missed barrier and passed over. When nothing is left to deliver up to the frame's end
    it publishes a ``TIME`` event: to every node that wants them, or, for a node that asks
    only when it waits (``Subscribe.time_on_request``), once the bus reaches the time it
    asked for (``WantTime``), so a node that waits for no bus time is not woken by them.
    Same inputs, same bits. The round runs on the thread that brings the last answer,
    zenoh's or the local links' hub's (no hand-over to another thread on the way). Nodes
    that ask (``Subscribe.want_ticks``) also get each world tick as a ``TICK`` event, sent
    once the wire has delivered everything up to the tick's time: a device that sends on
    the world's frames (the clock, the actuator) takes them in bus order from its link,
    one message, where a zenoh sample from the world costs its process three threads'
    wake-ups.

Nodes attach and detach through zenoh liveliness tokens: a node process that dies (even by
SIGKILL) loses its TCP link, zenoh withdraws its token, and the arbiter detaches it; its
queued frames are discarded, a frame already on the wire completes. A node on a local link
is detached when its link closes (a process that dies closes it at once); a token withdrawn
while the link stays open (a process stopped for longer than zenoh's lease, 10 s) leaves it
on the bus, counted in ``tokens_lapsed``. Two processes claiming one node name: the second
is refused.

The arbiter counts everything it rejects (undecodable payloads, frames the wire model
refuses) per node and per reason. It serves those counters, the bus load per second and
the fault log as JSON on ``ants/<run>/can/<ch>/stats``, published every
``stats_period_s`` and answered to queries. Fault rules (JSON, see
:func:`hil.vcan.wire.pack_fault_rule`) put on ``ants/<run>/can/<ch>/fault`` are installed
in the wire model. A pause notice on ``ants/<run>/can/<ch>/pause`` (JSON, see
:func:`hil.vcan.wire.pack_pause`; the launcher sends one when it stops or continues a
node's process) takes a node out of the lockstep rounds while it is stopped. A node's
``Barrier`` message is answered (``BARRIER`` event) once
everything the node sent before it has been taken, so ``HilBus.query_stats`` sends one
first and its answer counts the node's frames.

Set ``HIL_TRACE=1`` to have a lockstep arbiter print, when it stops, how long each node
took to catch up after a round (p50/p90 in ms, on stderr): where lockstep time goes.

Usage: ``hil canbus sail0 sail1 --run dev`` (see :mod:`hil.cli`), or :func:`main` with an
:class:`ArbiterConfig`. On stdout it prints one line when ready::

    READY tcp/127.0.0.1:40123 run=dev channels=sail0,sail1 mode=realtime bitrate=1000000

It exits with status 0 on SIGTERM or SIGINT.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TextIO

import zenoh

from envsim.wire import (
    ClockTick,
    NetworkRuleError,
    clock_key,
    direct_callback,
    free_tcp_port,
    key,
    loopback_endpoint,
    zenoh_config,
)
from envsim.wire import WireFormatError as EnvsimWireFormatError
from hil import ConfigError, WireFormatError
from hil.vcan import bits
from hil.vcan.local import ArbiterLink, LinkHub, LocalListener, local_address
from hil.vcan.wire import (
    KIND_BARRIER,
    KIND_BUNDLE,
    KIND_IDLE,
    KIND_SUBSCRIBE,
    KIND_TX_AT,
    KIND_WANT_TIME,
    NEVER_NS,
    ROUTE_OWN,
    Barrier,
    BusEvent,
    CanFilter,
    EventKind,
    Idle,
    Mode,
    Subscribe,
    TxBatch,
    WantTime,
    arbiter_token_key,
    bundle_all,
    fault_key,
    filters_match,
    iter_bundle,
    local_key,
    log_key,
    node_rx_key,
    node_token_wildcard,
    pack_rx_batch,
    pack_stats,
    parse_node_token,
    pause_key,
    rx_key,
    stats_key,
    tx_wildcard,
    unpack_fault_rule,
    unpack_pause,
    unpack_tx_at,
)
from hil.vcan.wire_model import Delivery, Frame, SubmitStatus, WireModel

__all__ = ["Arbiter", "ArbiterConfig", "main"]

log = logging.getLogger(__name__)

TX_QUEUE_SAMPLES = 8192  # zenoh-side buffer of tx samples; full → back-pressure, not loss
CLOCK_QUEUE_SAMPLES = 1024  # world ticks waiting for the arbiter's clock thread
TICKS_KEPT = 4096  # lockstep: the world's latest ticks, for the buses to relay (TICK)
TX_DRAIN_MAX = 256  # tx samples handled per lock acquisition
RECENT_LOAD_SECONDS = 60  # load_per_second entries in the stats
RECENT_FAULTS = 200  # fault_log entries in the stats
_TRACE: list[tuple[str, int, float]] = [("", 0, 0.0)] if os.environ.get("HIL_TRACE") else []
FRUITLESS_STEP_NS = 1_000_000  # realtime: wire steps that deliver nothing, at most 1 kHz
_PORT_ATTEMPTS = 8
_BARRIER_KIND = bytes((KIND_BARRIER,))
_TX_AT_KIND = bytes((KIND_TX_AT,))
_IDLE_KIND = bytes((KIND_IDLE,))
_SUBSCRIBE_KIND = bytes((KIND_SUBSCRIBE,))
_BUNDLE_KIND = bytes((KIND_BUNDLE,))
_WANT_TIME_KIND = bytes((KIND_WANT_TIME,))
LOG_FLUSH_DELIVERIES = 4096  # lockstep: publish the log early if a frame brings this many
LOG_PERIOD_NS = 20_000_000  # realtime: the log goes out at most this often (recorders only)
_PR_SET_TIMERSLACK = 29  # linux/prctl.h
# Realtime: a frame's send stamp is kept within this much before its arrival (a node whose
# clock disagrees cannot move a frame further into the past), and never after it.
STAMP_WINDOW_NS = 5_000_000


@dataclass(frozen=True)
class ArbiterConfig:
    """What one arbiter process serves.

    :ivar channels: bus names (each a key chunk, e.g. ``sail0``).
    :ivar run: run id; every key is under ``ants/<run>/``.
    :ivar port: TCP port of the router on 127.0.0.1; None picks a free one.
    :ivar bitrate_bps: nominal bit rate, bit/s.
    :ivar data_bitrate_bps: CAN FD data-phase bit rate, bit/s (None: nominal).
    :ivar mode: ``"realtime"`` or ``"lockstep"`` (see the module docstring).
    :ivar seed: seed of the wire models' probabilistic faults.
    :ivar berr_reporting: error frame per bus error, as SocketCAN's berr-reporting.
    :ivar stats_period_s: seconds between stats publications.
    :ivar frame_ns: lockstep: the world's frame; after the tick at t the wire may run to
        t + frame_ns, no further, so frames that do not fit spill into the next frame.
    :ivar quantum_ns: lockstep: bus time delivered per round before the arbiter waits for
        every node to be caught up (an answer enters the wire at most this late).
    :ivar barrier_deadline_s: lockstep: wall seconds to wait for nodes to catch up before
        the arbiter goes on without them (counted as a missed barrier, logged).
    :ivar faults: FaultRule objects to install on every bus named in them at start.
    :ivar local_links: also serve nodes on this host over a Unix socket per bus
        (:mod:`hil.vcan.local`); False: zenoh only.
    """

    channels: tuple[str, ...]
    run: str = "dev"
    port: int | None = None
    bitrate_bps: int = 1_000_000
    data_bitrate_bps: int | None = None
    mode: Literal["realtime", "lockstep"] = "realtime"
    seed: int = 0
    berr_reporting: bool = False
    stats_period_s: float = 1.0
    frame_ns: int = 1_000_000_000
    quantum_ns: int = 1_000_000
    barrier_deadline_s: float = 10.0
    faults: tuple[Any, ...] = ()
    local_links: bool = True

    def __post_init__(self) -> None:
        if not self.channels:
            raise ConfigError("ArbiterConfig.channels: give at least one bus name, e.g. sail0")
        if len(set(self.channels)) != len(self.channels):
            raise ConfigError(f"ArbiterConfig.channels has duplicates: {list(self.channels)}")
        try:
            for ch in self.channels:
                key(self.run, "can", ch)
            if self.port is not None:
                loopback_endpoint(self.port)
        except NetworkRuleError as exc:
            raise ConfigError(f"ArbiterConfig: {exc}") from None
        if self.mode not in ("realtime", "lockstep"):
            raise ConfigError(
                f"ArbiterConfig.mode must be 'realtime' or 'lockstep', got {self.mode!r}"
            )
        if self.bitrate_bps <= 0:
            raise ConfigError(f"ArbiterConfig.bitrate_bps must be > 0, got {self.bitrate_bps}")
        if self.data_bitrate_bps is not None and self.data_bitrate_bps <= 0:
            raise ConfigError(
                f"ArbiterConfig.data_bitrate_bps must be > 0 or None, got {self.data_bitrate_bps}"
            )
        if self.stats_period_s <= 0:
            raise ConfigError(
                f"ArbiterConfig.stats_period_s must be > 0, got {self.stats_period_s}"
            )


class _Clock:
    """Bus time for every channel of one arbiter, integer ns."""

    def __init__(self, mode: Mode) -> None:
        self.mode = mode
        self._t0 = time.monotonic_ns()
        # Realtime bus time 0 on CLOCK_MONOTONIC (system-wide): lets tools on this machine
        # relate t_end_ns to their own monotonic clock.
        self.origin_monotonic_ns = self._t0
        self._lock = threading.Lock()
        self.tick_ns = 0  # lockstep: last sim time seen
        self.ticks = 0  # lockstep: ticks accepted
        self.ticks_rejected = 0  # malformed or going backwards
        # The latest ticks' times, for the buses' TICK events: a bus relays a tick once its
        # wire has delivered everything before it, which may be a few ticks later when the
        # world runs ahead (a world with no actuator to wait for).
        self.recent: deque[int] = deque(maxlen=TICKS_KEPT)
        self.kept = 0  # ticks ever put in recent

    def wall_ns(self) -> int:
        """Realtime bus time: monotonic ns since the arbiter started."""
        return time.monotonic_ns() - self._t0

    def on_tick(self, sim_time_ns: int) -> bool:
        """Record a lockstep tick; False if it goes backwards (ignored, counted)."""
        with self._lock:
            if sim_time_ns < self.tick_ns:
                self.ticks_rejected += 1
                return False
            self.tick_ns = sim_time_ns
            self.ticks += 1
            if not self.recent or sim_time_ns > self.recent[-1]:
                self.recent.append(sim_time_ns)
                self.kept += 1
            return True

    def ticks_from(self, index: int, upto_ns: int) -> tuple[list[int], int, int]:
        """The ticks from the ``index``-th taken (0: the first) at times up to ``upto_ns``,
        in order; the index after them; and how many from ``index`` on were forgotten (only
        the last :data:`TICKS_KEPT` are kept)."""
        with self._lock:
            recent = self.recent
            first = self.kept - len(recent)  # the index of recent[0]
            lost = max(0, first - index)
            newer = list(itertools.islice(reversed(recent), self.kept - max(index, first)))
        out = [t for t in reversed(newer) if t <= upto_ns]  # ascending: a prefix
        return out, max(index, first) + len(out), lost


@dataclass
class _NodeCounters:
    submitted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)


@dataclass(slots=True)
class _Route:
    """Where an attached node reads, and what it takes (see :mod:`hil.vcan.wire`, Routes).

    Until an ``own`` node's first ``Subscribe`` the arbiter sends it every delivery, its
    echo included: more than it keeps, never less.
    """

    session_id: str
    own: bool  # its own stream (else the bus's rx stream, every delivery)
    key: str  # its own stream's key (events addressed to it go there when own)
    filters: tuple[CanFilter, ...] | None = None
    receive_own: bool = True
    want_time: bool = False
    want_ticks: bool = False
    time_on_request: bool = False  # TIME events only when asked (WantTime), one per ask
    time_wanted_ns: int = NEVER_NS  # time_on_request: the bus time it waits for
    time_events: int = 0  # TIME events sent to it (each one wakes it)
    last_seq: int = -1  # seq of the last delivery it was sent: lockstep, it owes an Idle
    _takes: dict[tuple[int, bool], bool] = field(default_factory=dict)

    def takes(self, d: Delivery, name: str) -> bool:
        """Whether the node keeps delivery ``d`` (HilBus applies the same rules)."""
        if d.to is not None:
            return d.to == name
        if d.sender == name and not self.receive_own:
            return False
        f = d.frame
        if f.is_error_frame or self.filters is None:
            return True
        k = (f.arbitration_id, f.is_extended)
        hit = self._takes.get(k)
        if hit is None:
            hit = self._takes[k] = filters_match(self.filters, *k)
        return hit

    def subscribe(self, sub: Subscribe) -> None:
        self.filters, self.receive_own = sub.filters, sub.receive_own
        self.want_time = self.want_time or sub.want_time
        self.want_ticks = self.want_ticks or sub.want_ticks
        self.time_on_request = sub.time_on_request
        self._takes.clear()

    def sends_time(self, t_ns: int) -> bool:
        """Whether a ``TIME`` event of ``t_ns`` goes to this own-route node (marks an ask
        answered)."""
        if not (self.own and self.want_time):
            return False
        if self.time_on_request:
            if t_ns < self.time_wanted_ns:
                return False
            self.time_wanted_ns = NEVER_NS
        self.time_events += 1
        return True


def run_wire(model: WireModel, safe: int, quantum_ns: int, out: list[Delivery],
             owed: Callable[[list[Delivery]], bool]) -> bool:
    """Advance ``model`` a quantum at a time up to ``safe`` (ns), appending its deliveries
    to ``out``, until one is ``owed`` an answer (then True) or nothing is left to do by
    ``safe``.

    The model may name an event at exactly ``safe`` that advancing to ``safe`` does not act
    on (a stuck-dominant window that starts there): the wire is then at ``safe`` and the
    event waits for a later horizon, rather than being asked for again and again.
    """
    nxt = model.next_event_ns()
    while nxt is not None and nxt <= safe:
        target = min(safe, max(nxt, model.now_ns) + quantum_ns)
        if target <= model.now_ns:
            return False
        got = model.advance(target)
        if got:
            out.extend(got)
            if owed(got):
                return True
        nxt = model.next_event_ns()
    return False


class _Bus:
    """One channel: its wire model, its tx thread and its scheduler thread."""

    def __init__(self, arbiter: Arbiter, channel: str) -> None:
        cfg = arbiter.config
        self.arbiter = arbiter
        self.channel = channel
        self.run = cfg.run
        self.clock = arbiter.clock
        self.model = WireModel(
            bitrate=cfg.bitrate_bps,
            data_bitrate=cfg.data_bitrate_bps,
            seed=cfg.seed,
            berr_reporting=cfg.berr_reporting,
        )
        self.lock = threading.Lock()  # guards the model and everything below
        self.wake = threading.Event()
        # Events to publish, each with its destination: a node's own key, or None for the
        # bus's rx stream. Every event also goes to the log.
        self.events: list[tuple[str | None, BusEvent]] = []
        self.node_ids: dict[str, int] = {}  # every name ever attached → its id (never reused)
        self.attached: dict[str, _Route] = {}  # attached name → its process and route
        self.counters: dict[str, _NodeCounters] = {}
        self.malformed_payloads = 0
        self.deliveries_published = 0
        self.rx_messages_published = 0
        self.refused = 0
        self.fault_rules = 0
        self.faults_rejected = 0
        self._next_id = 1
        self.deadline_ns: int | None = None  # bus time the scheduler sleeps until (realtime)
        # Lockstep: per attached node, (next seq it has handled, its promise in bus time).
        self.idle: dict[str, tuple[int, int]] = {}
        # Nodes the bench has stopped (SIGSTOP): owed no answer, their promise not kept to.
        self.paused: set[str] = set()
        self.last_time_ns = -1  # lockstep: the last TIME event's bus time
        self.last_tick_ns = -1  # lockstep: the last world tick relayed (TICK events)
        self.ticks_relayed = 0
        self.ticks_not_relayed = 0  # forgotten before the wire got to them (TICKS_KEPT)
        self._tick_index = 0  # the index of the next of the clock's ticks to relay
        self.log_items: list[BusEvent | list[Delivery]] = []  # lockstep: not yet published
        self.log_deliveries = 0
        self.missed_barriers = 0
        self.rounds = 0
        self.round_wait_s = 0.0  # wall time spent waiting for nodes to catch up
        self.published_at = 0.0
        self.last_idle_node = ""
        self.slowest: Counter[str] = Counter()  # which node was last to catch up, per round
        self._threads: list[threading.Thread] = []
        self._stop = arbiter.stopping
        self._entities: list[Any] = []
        self._session: zenoh.Session | None = None
        self._node_pubs: dict[str, Any] = {}  # own-route keys → publishers (publisher only)
        # Local links (hil.vcan.local): a node's own-stream key → its socket, from its HELLO
        # on; and the attached rx-stream nodes that read it on a socket. Replaced, never
        # changed in place (the round reads them outside the lock).
        self.listener: LocalListener | None = None
        self.links: dict[str, ArbiterLink] = {}
        self.links_all: tuple[ArbiterLink, ...] = ()
        self.zenoh_all = 0  # attached rx-stream nodes that read it on zenoh
        self.local_links_refused = 0
        self.tokens_lapsed = 0  # tokens withdrawn while the node's local link stayed open
        # Lockstep: one round at a time, whichever thread runs it (see _step).
        self._step_lock = threading.Lock()
        self._waiting_since: float | None = None  # wall time the last round went out
        self._stats_period_ns = int(cfg.stats_period_s * 1e9)
        self._next_stats = time.monotonic_ns() + self._stats_period_ns

    # -- setup / teardown -------------------------------------------------------------------

    def declare(self, session: zenoh.Session) -> None:
        """Declare this bus's zenoh entities (publisher first, so no event is lost)."""
        self._session = session
        self.pub = self._declare_pub(rx_key(self.run, self.channel))
        # The record for tools is not waited on: let zenoh batch it with what follows.
        self.log_pub = session.declare_publisher(
            log_key(self.run, self.channel),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self.tx_sub: Any
        if self.clock.mode is Mode.LOCKSTEP:
            # Lockstep waits on every answer: take it on zenoh's thread and run the round
            # there (a thread in between costs a wake-up per round).
            self.tx_sub = session.declare_subscriber(
                tx_wildcard(self.run, self.channel),
                direct_callback(self._on_tx),
            )
        else:
            # Realtime: a Rust-side channel drained in batches by our tx thread, so a busy
            # bus costs one lock per batch and zenoh's routing threads (this process is
            # the router) never wait for the GIL.
            self.tx_sub = session.declare_subscriber(
                tx_wildcard(self.run, self.channel),
                zenoh.handlers.FifoChannel(TX_QUEUE_SAMPLES),
            )
        liveliness = session.liveliness()
        self.node_sub = liveliness.declare_subscriber(
            node_token_wildcard(self.run, self.channel),
            direct_callback(self._on_token),
            history=True,
        )
        self.fault_sub = session.declare_subscriber(
            fault_key(self.run, self.channel),
            direct_callback(self._on_fault),
        )
        self.pause_sub = session.declare_subscriber(
            pause_key(self.run, self.channel),
            direct_callback(self._on_pause),
        )
        self.stats_queryable = session.declare_queryable(
            stats_key(self.run, self.channel),
            direct_callback(self._on_stats_query),
        )
        self._entities = [self.stats_queryable, self.pause_sub, self.fault_sub,
                          self.node_sub, self.tx_sub, self.pub, self.log_pub]
        if self.arbiter.config.local_links:
            self.listener = LocalListener(
                local_address(self.run, self.channel), self._on_hello, self._on_local,
                self._on_link_gone, self._on_bad_link, hub=self.arbiter.hub)
            self._entities.insert(0, session.declare_queryable(
                local_key(self.run, self.channel), direct_callback(self._on_local_query)))
        # Last: a node that sees this token finds everything above in place.
        self.token = liveliness.declare_token(arbiter_token_key(self.run, self.channel))
        self._entities.insert(0, self.token)

    def _declare_pub(self, key_expr: str) -> Any:
        assert self._session is not None
        return self._session.declare_publisher(
            key_expr,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=True,  # send at once, not batched with what follows: latency first
        )

    def start(self) -> None:
        """Start the tx (realtime) and scheduler threads."""
        loops = [(self._schedule_loop, "sched")]
        if self.clock.mode is Mode.REALTIME:
            loops.insert(0, (self._tx_loop, "tx"))
        for target, name in loops:
            t = threading.Thread(target=target, name=f"arbiter-{self.channel}-{name}",
                                 daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        """Stop the threads and undeclare (the session is closed by the Arbiter)."""
        self.wake.set()  # with arbiter.stopping set: the scheduler returns
        for t in self._threads:
            if t.name.endswith("sched"):
                t.join(timeout=5)  # before its publisher goes away
        for ent in [*self._entities, *self._node_pubs.values()]:
            with contextlib.suppress(zenoh.ZError):
                ent.undeclare()  # the tx subscriber's undeclare ends the tx thread's recv()
        self._node_pubs.clear()
        if self.listener is not None:
            self.listener.close()  # its nodes see their sockets close
        for t in self._threads:
            t.join(timeout=5)

    # -- node attach / detach ---------------------------------------------------------------

    def _on_token(self, sample: zenoh.Sample) -> None:
        try:
            name, session_id, route = parse_node_token(str(sample.key_expr))
        except ValueError:
            return
        own = route == ROUTE_OWN
        own_key = node_rx_key(self.run, self.channel, name, session_id)
        put = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            now = self.model.now_ns
            r = self.attached.get(name)
            owner = r.session_id if r is not None else None
            link = self.links.get(own_key)
            if put:
                if owner == session_id:
                    return  # the same token reported twice
                if owner is not None:
                    self.refused += 1
                    # A refused node on a local link hears it there, whatever its route.
                    self.events.append((own_key if own or link is not None else None, BusEvent(
                        EventKind.REFUSED, 0, name, now, detail=session_id)))
                    log.warning("%s: refused a second node named %r", self.channel, name)
                else:
                    self.model.attach(name)
                    self.attached[name] = _Route(session_id, own, own_key)
                    if not own:
                        if link is not None:
                            self.links_all = (*self.links_all, link)
                        else:
                            self.zenoh_all += 1
                    node_id = self.node_ids.get(name)
                    if node_id is None:
                        node_id = self.node_ids[name] = self._next_id
                        self._next_id += 1
                    self.counters.setdefault(name, _NodeCounters())
                    cfg = self.arbiter.config
                    realtime = self.clock.mode is Mode.REALTIME
                    self.events.append((own_key if own else None, BusEvent(
                        EventKind.ATTACHED, node_id, name, now, cfg.bitrate_bps,
                        cfg.data_bitrate_bps or 0, self.clock.mode, session_id,
                        self.clock.origin_monotonic_ns if realtime else 0)))
            elif owner == session_id:
                if link is not None:
                    # Its local link is still open, so its process is alive: stopped (a
                    # pause fault, a debugger) or too busy to keep its zenoh session past
                    # the lease, which zenoh then closes. The link's close is what says a
                    # node is gone (:meth:`_on_link_gone`); it stays on the bus, and its
                    # token comes back when its session reconnects.
                    self.tokens_lapsed += 1
                    log.info("%s: %r lost its zenoh token but not its local link; kept",
                             self.channel, name)
                    return
                self._detach_locked(name)
            else:
                return  # a refused duplicate went away
        self._kick()

    def _detach_locked(self, name: str) -> None:
        """Take an attached node off the bus (its token went, or its local link closed)."""
        self.model.detach(name)
        r = self.attached.pop(name)
        link = self.links.get(r.key)
        if not r.own:
            if link is not None:
                self.links_all = tuple(x for x in self.links_all if x is not link)
            else:
                self.zenoh_all -= 1
        if link is not None:
            self.links = {k: v for k, v in self.links.items() if k != r.key}
        self.idle.pop(name, None)
        self.events.append((None, BusEvent(EventKind.DETACHED, self.node_ids[name], name,
                                           self.model.now_ns)))

    def _on_fault(self, sample: zenoh.Sample) -> None:
        try:
            rule = unpack_fault_rule(sample.payload.to_bytes())
        except WireFormatError as exc:
            with self.lock:
                self.faults_rejected += 1
            log.warning("%s: fault rule refused: %s", self.channel, exc)
            return
        with self.lock:
            self.model.add_fault(rule)
            self.fault_rules += 1
        self._kick()  # a rule may change when the wire's next event is

    def _on_pause(self, sample: zenoh.Sample) -> None:
        """The bench stopped or continued a node's process. Stopped, it answers nothing: the
        wire goes on without its answers and past its last promise (a hung device on a real
        bus), and the deliveries it misses wait in its socket. Continued, it is waited for
        again: it must catch up with them, and promise anew, before the wire moves on."""
        try:
            node, paused = unpack_pause(sample.payload.to_bytes())
        except WireFormatError as exc:
            with self.lock:
                self.malformed_payloads += 1
            log.warning("%s: pause notice refused: %s", self.channel, exc)
            return
        with self.lock:
            if paused:
                self.paused.add(node)
            else:
                self.paused.discard(node)
                if self._waiting_since is None and node in self._behind():
                    # It owes answers for what it missed: the barrier deadline runs now.
                    self._waiting_since = time.monotonic()
        self._kick()

    # -- transmissions ----------------------------------------------------------------------

    def _tx_loop(self) -> None:
        """Realtime: drain the tx channel in batches (one lock per batch, not per frame)."""
        handler = self.tx_sub.handler
        while True:
            try:
                samples = [handler.recv()]
                while len(samples) < TX_DRAIN_MAX:
                    s = handler.try_recv()
                    if s is None:
                        break
                    samples.append(s)
            except zenoh.ZError:
                return  # subscriber undeclared: shutting down
            if self._take(samples):
                self.wake.set()

    def _on_tx(self, sample: zenoh.Sample) -> None:
        """Lockstep: take a node's message on zenoh's thread and, if the wire may move,
        run the round at once (no hand-over to another thread on the way)."""
        self._take((sample,))
        self._step()

    # -- local links ------------------------------------------------------------------------

    def _on_local_query(self, query: zenoh.Query) -> None:
        """Where this bus's local link listens (a node on this host connects there)."""
        if self.listener is not None:
            query.reply(query.key_expr, self.listener.address.encode())

    def _on_hello(self, link: ArbiterLink, hello: dict[str, str]) -> str | None:
        """A node opens a local link: accept it for its own-stream key, or say why not."""
        if hello["run"] != self.run or hello["channel"] != self.channel:
            with self.lock:
                self.local_links_refused += 1
            return (f"this link serves run {self.run!r} channel {self.channel!r}, not run "
                    f"{hello['run']!r} channel {hello['channel']!r}")
        try:
            own_key = node_rx_key(self.run, self.channel, hello["node"], hello["session"])
        except NetworkRuleError as exc:
            with self.lock:
                self.local_links_refused += 1
            return str(exc)
        with self.lock:
            if own_key in self.links:
                self.local_links_refused += 1
                return f"node {hello['node']!r} of session {hello['session']} has a link already"
            self.links = {**self.links, own_key: link}
        return None

    def _on_local(self, items: list[tuple[str, bytes]]) -> None:
        """Messages from local links (their listener's thread), as from the tx key."""
        if self._take_payloads(items) and self.clock.mode is Mode.REALTIME:
            self.wake.set()
        elif self.clock.mode is Mode.LOCKSTEP:
            self._step()

    def _on_link_gone(self, link: ArbiterLink) -> None:
        """A local link closed: its node shut down or died. Everything it sent came before
        the close, so it is detached now (its token's withdrawal, later, finds it gone)."""
        hello = link.hello
        if hello is None:
            return
        own_key = node_rx_key(self.run, self.channel, hello["node"], hello["session"])
        with self.lock:
            if self.links.get(own_key) is not link:
                return
            r = self.attached.get(hello["node"])
            if r is not None and r.key == own_key:
                self._detach_locked(hello["node"])
            else:
                self.links = {k: v for k, v in self.links.items() if k != own_key}
        self._kick()

    def _on_bad_link(self) -> None:
        with self.lock:
            self.malformed_payloads += 1
            self.local_links_refused += 1

    def _take(self, samples: Iterable[zenoh.Sample]) -> bool:
        """Decode and apply nodes' tx messages from zenoh; True if the scheduler should act
        now."""
        return self._take_payloads(
            [(str(s.key_expr).rpartition("/")[2], s.payload.to_bytes()) for s in samples])

    def _take_payloads(self, items: Iterable[tuple[str, bytes]]) -> bool:
        """Decode and apply nodes' messages, as (node, payload); True if the scheduler
        should act now."""
        model = self.model
        ok = SubmitStatus.OK
        realtime = self.clock.mode is Mode.REALTIME
        decoded: list[tuple[str, Any]] = []

        def decode(node: str, payload: bytes) -> None:
            head = payload[:1]
            if head == _TX_AT_KIND:
                decoded.append((node, unpack_tx_at(payload)))
            elif head == _IDLE_KIND:
                decoded.append((node, Idle.unpack(payload)))
            elif head == _BARRIER_KIND:
                decoded.append((node, Barrier.unpack(payload)))
            elif head == _SUBSCRIBE_KIND:
                decoded.append((node, Subscribe.unpack(payload)))
            elif head == _WANT_TIME_KIND:
                decoded.append((node, WantTime.unpack(payload)))
            else:
                decoded.append((node, TxBatch.unpack(payload).frames))

        for node, payload in items:
            try:
                if payload[:1] == _BUNDLE_KIND:
                    for part in iter_bundle(payload):
                        if part[:1] == _BUNDLE_KIND:
                            raise WireFormatError("a bundle inside a bundle")
                        decode(node, part)
                else:
                    decode(node, payload)
            except WireFormatError as exc:
                with self.lock:
                    self.malformed_payloads += 1
                    self.counters.setdefault(node, _NodeCounters()).rejected[
                        "malformed_payload"] += 1
                log.debug("%s: malformed tx payload from %r: %s", self.channel, node, exc)
        if not decoded:
            return False
        with self.lock:
            t = self.clock.wall_ns() if realtime else model.now_ns
            for node, item in decoded:
                if isinstance(item, Barrier):
                    r = self.attached.get(node)
                    self.events.append((r.key if r is not None and r.own else None, BusEvent(
                        EventKind.BARRIER, self.node_ids.get(node, 0), node, t,
                        detail=str(item.token))))
                    continue
                if isinstance(item, Subscribe):
                    r = self.attached.get(node)
                    if r is not None and r.own:
                        had_time = r.want_time
                        r.subscribe(item)
                        if not (had_time or r.time_on_request):
                            # It asks now: tell it where the bus is (its stream is in
                            # order, so every earlier delivery is already on its way).
                            self._time_now_to(r)
                    continue
                if isinstance(item, WantTime):
                    r = self.attached.get(node)
                    if r is not None and r.own and r.want_time:
                        r.time_wanted_ns = item.bus_time_ns
                        self._time_now_to(r)  # the bus is there already: say so at once
                    continue
                if isinstance(item, Idle):
                    if node in self.attached:
                        self.idle[node] = (item.next_seq, item.promise_ns)
                        self.last_idle_node = node
                        if _TRACE and self.published_at:
                            _TRACE.append((node, item.next_seq,
                                           time.monotonic() - self.published_at))
                    continue
                c = self.counters.get(node)
                if c is None:
                    c = self.counters[node] = _NodeCounters()
                if isinstance(item, tuple) and len(item) == 2 and isinstance(item[1], Frame):
                    at, frame = item
                    frames: tuple[Frame, ...] = (frame,)
                    if realtime:  # the send's stamp, within the window before arrival
                        at = min(max(at, t - STAMP_WINDOW_NS), t)
                    t_sub = max(at, model.now_ns)
                else:
                    frames, t_sub = item, t
                for f in frames:
                    status = model.submit(node, f, t_sub)
                    if status is ok:
                        c.submitted += 1
                    else:
                        c.rejected[status.value] += 1
            # Wake the scheduler only if it must act sooner than it planned: events to
            # publish, or (realtime) a wire event before its deadline. On a busy bus a
            # new frame only joins the queue, and the wake would be wasted.
            due = bool(self.events) or not realtime
            if realtime and not due:
                nxt = model.next_start_ns()
                deadline = self.deadline_ns
                due = nxt is not None and (deadline is None or nxt < deadline)
        return due

    def _time_now_to(self, r: _Route) -> None:
        """Queue a ``TIME`` event of where the bus is for ``r``, if it is sent one now
        (:meth:`_Route.sends_time`). Under the lock."""
        if self.last_time_ns >= 0 and r.sends_time(self.last_time_ns):
            self.events.append((r.key, BusEvent(EventKind.TIME, 0, "", self.last_time_ns,
                                                mode=Mode.LOCKSTEP)))

    # -- deliveries -------------------------------------------------------------------------

    def _plan(self, events: list[tuple[str | None, BusEvent]], deliveries: list[Delivery],
              time_event_ns: int | None = None, ticks: Sequence[int] = ()
              ) -> list[tuple[str | None, bytes]]:
        """What to publish for these events, deliveries and relayed world ticks, in order,
        as (destination, payload): a node's own key, or None for the bus's rx stream. Marks
        what each node was sent (``_Route.last_seq``) and queues everything but the ticks
        for the log. Under the lock."""
        plan: list[tuple[str | None, bytes]] = []
        routes = self.attached
        to_all = any(not r.own for r in routes.values())
        for dest, ev in events:
            if dest is None:
                if to_all:
                    plan.append((None, ev.pack()))
            else:
                plan.append((dest, ev.pack()))
            if dest is None or ev.event is not EventKind.TIME:
                self.log_items.append(ev)
        if deliveries:
            node_ids = self.node_ids
            # A delivery to a node that has gone reaches nobody; the log keeps the wire's view.
            live = [d for d in deliveries if d.to is None or d.to in routes]
            if live:
                last = live[-1].seq
                if to_all:
                    plan.extend((None, p) for p in pack_rx_batch(live, node_ids))
                for name, r in routes.items():
                    if not r.own:
                        r.last_seq = last
                        continue
                    mine = [d for d in live if r.takes(d, name)]
                    if mine:
                        r.last_seq = mine[-1].seq
                        plan.extend((r.key, p) for p in pack_rx_batch(mine, node_ids))
            self.log_items.append(deliveries)
            self.log_deliveries += len(deliveries)
            self.deliveries_published += len(deliveries)
        if time_event_ns is not None:
            ev = BusEvent(EventKind.TIME, 0, "", time_event_ns, mode=Mode.LOCKSTEP)
            payload = ev.pack()
            if to_all:
                plan.append((None, payload))
            plan.extend((r.key, payload) for r in routes.values() if r.sends_time(time_event_ns))
            self.log_items.append(ev)
        if ticks:
            keys = [r.key for r in routes.values() if r.own and r.want_ticks]
            for t in ticks:
                payload = BusEvent(EventKind.TICK, 0, "", t, mode=Mode.LOCKSTEP).pack()
                plan.extend((k, payload) for k in keys)
        self.rx_messages_published += len(plan)
        return plan

    def _take_log(self) -> list[bytes]:
        """The log's pending items as payloads (deliveries packed together), and clear it.
        Under the lock."""
        out: list[bytes] = []
        run: list[Delivery] = []
        for item in self.log_items:
            if isinstance(item, list):
                run.extend(item)
                continue
            if run:
                out.extend(pack_rx_batch(run, self.node_ids))
                run = []
            out.append(item.pack())
        if run:
            out.extend(pack_rx_batch(run, self.node_ids))
        self.log_items = []
        self.log_deliveries = 0
        return out

    def _publish(self, plan: list[tuple[str | None, bytes]], log_payloads: list[bytes]) -> bool:
        """Publish a plan (see :meth:`_plan`) and log payloads, in that order; False if the
        session closed under us while shutting down. Only the scheduler thread publishes to
        nodes and the log, so this runs outside the lock."""
        pubs = self._node_pubs
        links, links_all, zenoh_all = self.links, self.links_all, self.zenoh_all
        try:
            for dest, payload in plan:
                if dest is None:
                    if zenoh_all:
                        self.pub.put(payload)
                    for each in links_all:
                        each.send(payload)
                    continue
                link = links.get(dest)
                if link is not None:
                    link.send(payload)
                    continue
                pub = pubs.get(dest)
                if pub is None:
                    pub = pubs[dest] = self._declare_pub(dest)
                pub.put(payload)
            for payload in bundle_all(log_payloads):  # a frame's log: one sample
                self.log_pub.put(payload)
        except zenoh.ZError:
            if self._stop.is_set():
                return False
            raise
        return True

    def _forget_gone(self) -> None:
        """Undeclare the own-stream publishers of nodes that have gone (scheduler thread;
        under the round lock, as lockstep rounds publish from zenoh's threads)."""
        with self._step_lock:
            with self.lock:
                live = {r.key for r in self.attached.values() if r.own}
            for k in [k for k in self._node_pubs if k not in live]:
                with contextlib.suppress(zenoh.ZError):
                    self._node_pubs.pop(k).undeclare()

    def _schedule_loop(self) -> None:
        """Realtime: publish each transmission when the wall clock reaches its start (no
        busy loop); receivers hold it until its end."""
        if self.clock.mode is Mode.LOCKSTEP:
            self._lockstep_loop()
            return
        model = self.model
        clock = self.clock
        period_ns = int(self.arbiter.config.stats_period_s * 1e9)
        next_stats = time.monotonic_ns() + period_ns
        next_log = 0
        timed_out = False
        while not self._stop.is_set():
            self.wake.clear()
            mono = time.monotonic_ns()
            with self.lock:
                now = max(clock.wall_ns(), model.now_ns)
                # What has started by now is decided: out at once, held by the receivers
                # until its end of frame (+ 1: a transmission starting at now is decided).
                deliveries = model.advance_started(now + 1)
                events, self.events = self.events, []
                nxt = model.next_start_ns()
                self.deadline_ns = nxt
                plan = self._plan(events, deliveries) if deliveries or events else []
                # Recorders are not waited on: one log message per period, not per delivery.
                log_payloads: list[bytes] = []
                if self.log_items and mono >= next_log:
                    log_payloads = self._take_log()
                    next_log = mono + LOG_PERIOD_NS
                log_pending = bool(self.log_items)
            if not self._publish(plan, log_payloads):
                return
            mono = time.monotonic_ns()
            if mono >= next_stats:
                self._publish_stats()
                self._forget_gone()
                next_stats = max(next_stats + period_ns, mono)
            timeout_ns = next_stats - mono
            if log_pending:
                timeout_ns = min(timeout_ns, max(0, next_log - mono))
            if nxt is not None:
                timeout_ns = min(timeout_ns, nxt - clock.wall_ns())
                if timed_out and not deliveries and not events:
                    # The wire is busy with attempts that deliver nothing (a lone node
                    # retrying for want of an ACK, a stuck bus): step it every
                    # FRUITLESS_STEP_NS instead of every frame time. Bus times stay exact.
                    timeout_ns = max(timeout_ns, FRUITLESS_STEP_NS)
                if timeout_ns <= 0:
                    timed_out = True
                    continue  # due already: advance again without sleeping
            timed_out = not self.wake.wait(timeout_ns / 1e9)

    def _behind(self) -> list[str]:
        """Attached nodes that owe an answer: not yet caught up with what they were sent
        (or, just attached, not yet heard from). Under the lock."""
        idle, paused = self.idle, self.paused
        return [name for name, r in self.attached.items() if name not in paused
                and ((i := idle.get(name)) is None or i[0] <= r.last_seq)]

    def _owed(self, deliveries: list[Delivery]) -> bool:
        """Whether any attached node takes one of ``deliveries`` (and so must answer; a
        stopped one does not)."""
        for name, r in self.attached.items():
            if name in self.paused:
                continue
            if not r.own:
                return True
            for d in deliveries:
                if r.takes(d, name):
                    return True
        return False

    def _lockstep_loop(self) -> None:
        """Lockstep: the round runs where its inputs arrive (:meth:`_step`, called by the
        tx, token, fault and clock handlers on zenoh's threads); this thread only checks
        the barrier deadline and publishes the stats."""
        while not self._stop.is_set():
            self._step()
            self._forget_gone()
            self.wake.wait(0.05)

    def _kick(self) -> None:
        """Something changed: lockstep, run a round if the wire may move; else wake the
        realtime scheduler."""
        if self.clock.mode is Mode.LOCKSTEP:
            self._step()
        else:
            self.wake.set()

    def _step(self) -> None:
        """One lockstep round: if every node is caught up, deliver up to one quantum of bus
        time (never past any node's promise or the current world frame) and publish it;
        then the nodes that were sent something answer, and their Idle runs the next
        round. Deliveries nobody takes need no answer, so the wire runs on through them in
        the same round, and when nothing is owed up to where it may go, a ``TIME`` event
        says so.

        Every node answers the deliveries it took at their bus time, and the wire only
        moves once all answers are in, so the order and timing on the bus follow from the
        inputs alone: same scenario and seed, same bits. Rounds are serialised (one at a
        time, published in order) whichever thread runs them.
        """
        if self._stop.is_set():
            return
        model = self.model
        clock = self.clock
        cfg = self.arbiter.config
        with self._step_lock:
            with self.lock:
                events, self.events = self.events, []
                deliveries: list[Delivery] = []
                time_event = None
                behind = self._behind()
                waiting_since = self._waiting_since
                if behind and waiting_since is not None and (
                        time.monotonic() - waiting_since > cfg.barrier_deadline_s):
                    # A node that does not answer (stopped, or never calls recv()) must not
                    # wedge the bus: count it, log it, and go on as if it had answered.
                    self.missed_barriers += 1
                    log.warning("%s: lockstep barrier missed by %s", self.channel, behind)
                    for name in behind:
                        self.idle[name] = (self.attached[name].last_seq + 1, NEVER_NS)
                    behind = []
                if not behind and waiting_since is not None:
                    self.round_wait_s += time.monotonic() - waiting_since
                    self.slowest[self.last_idle_node] += 1
                    self._waiting_since = None
                if not behind:
                    horizon = clock.tick_ns + cfg.frame_ns if clock.ticks else 0
                    safe = min([horizon, *(p for n, (_, p) in self.idle.items()
                                           if n not in self.paused)])
                    owed = run_wire(model, safe, cfg.quantum_ns, deliveries, self._owed)
                    if deliveries:
                        self.rounds += 1
                    if not owed and clock.ticks and safe > self.last_time_ns:
                        # Nothing left to deliver up to safe and nobody to answer: every
                        # delivery up to there is out.
                        time_event = self.last_time_ns = safe
                ticks: list[int] = []
                if clock.tick_ns > self.last_tick_ns and self.last_time_ns > self.last_tick_ns:
                    # The world's ticks whose time the wire has reached: relayed to the nodes
                    # that asked, behind every delivery before them.
                    ticks, self._tick_index, lost = clock.ticks_from(self._tick_index,
                                                                     self.last_time_ns)
                    if lost:  # the wire fell more than TICKS_KEPT ticks behind the world
                        self.ticks_not_relayed += lost
                        log.warning("%s: %d world ticks were not relayed (the bus fell more "
                                    "than %d ticks behind)", self.channel, lost, TICKS_KEPT)
                    if ticks:
                        self.last_tick_ns = ticks[-1]
                        self.ticks_relayed += len(ticks)
                plan = self._plan(events, deliveries, time_event, ticks) if (
                    events or deliveries or time_event is not None or ticks) else []
                if deliveries and self._behind():
                    self._waiting_since = self.published_at = time.monotonic()
                flush = time_event is not None or self.log_deliveries >= LOG_FLUSH_DELIVERIES
                log_payloads = self._take_log() if flush and self.log_items else []
            if plan or log_payloads:
                self._publish(plan, log_payloads)
            mono = time.monotonic_ns()
            if mono >= self._next_stats:
                self._publish_stats()
                self._next_stats = max(self._next_stats + self._stats_period_ns, mono)

    # -- stats ------------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """A JSON-ready snapshot of this bus's counters (see the module docstring)."""
        with self.lock:
            m = self.model
            s = m.stats
            nodes: dict[str, Any] = {}
            for name, c in sorted(self.counters.items()):
                entry: dict[str, Any] = {
                    "id": self.node_ids.get(name, 0),
                    "attached": name in self.attached,
                    "submitted": c.submitted,
                    "rejected": dict(c.rejected),
                }
                if name in self.attached:
                    state, tec, rec = m.node_counters(name)
                    entry.update(state=state.value, tec=tec, rec=rec,
                                 time_events=self.attached[name].time_events)
                nodes[name] = entry
            return {
                "run": self.run,
                "channel": self.channel,
                "mode": self.clock.mode.name.lower(),
                "bitrate_bps": self.arbiter.config.bitrate_bps,
                "data_bitrate_bps": self.arbiter.config.data_bitrate_bps,
                "bus_time_ns": m.now_ns,
                "clock_origin_monotonic_ns": self.clock.origin_monotonic_ns,
                "ticks": self.clock.ticks,
                "ticks_rejected": self.clock.ticks_rejected,
                "ticks_relayed": self.ticks_relayed,
                "ticks_not_relayed": self.ticks_not_relayed,
                "frames_delivered": s.frames_delivered,
                "frames_dropped": s.frames_dropped,
                "deliveries_published": self.deliveries_published,
                "rx_messages_published": self.rx_messages_published,
                "frames_submitted": sum(c.submitted for c in self.counters.values()),
                "malformed_payloads": self.malformed_payloads,
                "rejected": dict(s.rejected),
                "rejected_total": sum(sum(c.rejected.values()) for c in self.counters.values()),
                "refused_nodes": self.refused,
                # nodes attached over a local link (hil.vcan.local), and links refused
                "local_links": sum(1 for r in self.attached.values() if r.key in self.links),
                "local_links_refused": self.local_links_refused,
                "tokens_lapsed": self.tokens_lapsed,
                "fault_rules": self.fault_rules,
                "fault_rules_rejected": self.faults_rejected,
                "failed_attempts": s.failed_attempts,
                "error_frames": s.error_frames,
                "state_changes": s.state_changes,
                "detach_dropped": s.detach_dropped,
                "busy_ns": s.busy_ns,
                "load_max": s.max_load(),
                "load_seconds": s.seconds(),
                "load_per_second": s.load_per_second()[-RECENT_LOAD_SECONDS:],
                "missed_barriers": self.missed_barriers,
                "paused_nodes": sorted(self.paused),
                "lockstep_rounds": self.rounds,
                "lockstep_round_wait_s": self.round_wait_s,
                "lockstep_last_to_catch_up": dict(self.slowest),
                "fault_log_length": len(m.fault_log),
                "fault_log": m.fault_log[-RECENT_FAULTS:],
                "nodes": nodes,
            }

    def _publish_stats(self) -> None:
        try:
            self.arbiter.session.put(stats_key(self.run, self.channel), pack_stats(self.stats()))
        except zenoh.ZError as exc:  # only while shutting down
            log.debug("stats publish failed: %s", exc)

    def _on_stats_query(self, query: zenoh.Query) -> None:
        query.reply(stats_key(self.run, self.channel), pack_stats(self.stats()))


class Arbiter:
    """The arbiter of one run: a zenoh router on 127.0.0.1 and one :class:`_Bus` per channel.

    ``start()`` returns the endpoint nodes connect to; ``close()`` stops everything.
    """

    def __init__(self, config: ArbiterConfig) -> None:
        self.config = config
        self.clock = _Clock(Mode.REALTIME if config.mode == "realtime" else Mode.LOCKSTEP)
        self.stopping = threading.Event()
        self.hub = LinkHub()  # every bus's local links, one thread
        self.buses = {ch: _Bus(self, ch) for ch in config.channels}
        self.endpoint = ""
        self._clock_sub: Any = None

    def start(self) -> str:
        """Open the router, declare every bus and start their threads; return the endpoint.

        :raises ConfigError: when the requested port cannot be bound (or, with no port
            given, when no free port could be bound after a few attempts).
        """
        bits.warm_up()  # compile/load the bit-count kernel before the first frame, not on it
        if self.clock.mode is Mode.REALTIME:
            _tighten_timer_slack()
        self.session = self._open_router()
        if self.config.mode == "lockstep":
            # Not on the router's thread: zenoh forwards the world's messages after it, and
            # a Python round there (waiting for the GIL) would hold up the tick and the
            # sensor images on their way to the devices. Our own thread takes it instead.
            self._clock_sub = self.session.declare_subscriber(
                clock_key(self.config.run), zenoh.handlers.FifoChannel(CLOCK_QUEUE_SAMPLES))
            self._clock_thread = threading.Thread(
                target=self._clock_loop, name="arbiter-clock", daemon=True)
            self._clock_thread.start()
        for bus in self.buses.values():
            bus.declare(self.session)
        for rule in self.config.faults:
            channel, fault = rule
            self.buses[channel].model.add_fault(fault)
            self.buses[channel].fault_rules += 1
        for bus in self.buses.values():
            bus.start()
        if self.config.local_links:
            self.hub.start()
        return self.endpoint

    def _open_router(self) -> zenoh.Session:
        fixed = self.config.port is not None
        last: Exception | None = None
        for _ in range(1 if fixed else _PORT_ATTEMPTS):
            port = self.config.port if self.config.port is not None else free_tcp_port()
            endpoint = loopback_endpoint(port)
            try:
                session = zenoh.open(zenoh_config(listen=[endpoint], mode="router"))
            except zenoh.ZError as exc:  # port taken between pick and bind
                last = exc
                continue
            self.endpoint = endpoint
            return session
        raise ConfigError(
            f"cannot listen on {'port ' + str(self.config.port) if fixed else 'a free port'} "
            f"of 127.0.0.1 ({last}); pick another with --port or leave it out"
        )

    def _clock_loop(self) -> None:
        handler = self._clock_sub.handler
        while True:
            try:
                sample = handler.recv()
            except zenoh.ZError:
                return  # undeclared: shutting down
            self._on_clock(sample)

    def _on_clock(self, sample: zenoh.Sample) -> None:
        try:
            tick = ClockTick.unpack(sample.payload.to_bytes())
        except EnvsimWireFormatError:
            with self.clock._lock:
                self.clock.ticks_rejected += 1
            return
        if self.clock.on_tick(tick.sim_time_ns):
            if self.config.local_links:
                self.hub.call_soon(self._kick_all)  # where the links' rounds run
            else:
                self._kick_all()

    def _kick_all(self) -> None:
        for bus in self.buses.values():
            bus._kick()

    def ready_line(self) -> str:
        """The machine-readable line printed once the arbiter serves its buses."""
        c = self.config
        return (f"READY {self.endpoint} run={c.run} channels={','.join(c.channels)} "
                f"mode={c.mode} bitrate={c.bitrate_bps}")

    def stats(self) -> dict[str, dict[str, Any]]:
        """Stats of every bus, by channel."""
        return {ch: bus.stats() for ch, bus in self.buses.items()}

    def close(self) -> None:
        """Stop the buses and close the router (idempotent)."""
        if self.stopping.is_set():
            return
        self.stopping.set()
        self.hub.close()  # the local links first: no round runs on their thread from now
        for bus in self.buses.values():
            bus.close()
        if self._clock_sub is not None:
            with contextlib.suppress(zenoh.ZError):
                self._clock_sub.undeclare()
        if hasattr(self, "session"):
            self.session.close()


def _tighten_timer_slack() -> None:
    """Ask Linux for 1 µs timer slack (default 50 µs) for this process's threads.

    The realtime scheduler sleeps until each frame's end; the default slack adds up to
    50 µs to every one of those waits. Threads inherit the setting, so call it before
    starting them. Best effort: elsewhere it does nothing.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_TIMERSLACK, 1000, 0, 0, 0)
    except (OSError, AttributeError):
        log.debug("could not set the timer slack")


def main(
    config: ArbiterConfig,
    *,
    ready: TextIO | None = None,
    stop: threading.Event | None = None,
    on_ready: Callable[[Arbiter], None] | None = None,
) -> int:
    """Run an arbiter until SIGTERM/SIGINT (or ``stop`` is set); return the exit status.

    :param ready: stream for the READY line (default stdout), printed once serving.
    :param stop: an Event to end the run from another thread (tests, launcher).
    :param on_ready: called with the arbiter right after the READY line (e.g. to print hints).
    """
    zenoh.try_init_log_from_env()
    # Its tx, scheduler and zenoh threads hand work to each other all the time; CPython's
    # default 5 ms switch interval would make each handoff wait (see hil.vcan.interface).
    sys.setswitchinterval(float(os.environ.get("HIL_SWITCH_US", "100")) / 1e6)
    stop = stop if stop is not None else threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    arbiter = Arbiter(config)
    try:
        arbiter.start()
        out = ready if ready is not None else sys.stdout
        print(arbiter.ready_line(), file=out, flush=True)
        if on_ready is not None:
            on_ready(arbiter)
        while not stop.wait(1.0):  # wakes at once on set(); the timeout only bounds a wait
            pass
    finally:
        arbiter.close()
        if _TRACE:
            import collections

            by: dict[str, list[float]] = collections.defaultdict(list)
            for node, _, dt in _TRACE[1:]:
                by[node].append(dt * 1e3)
            for node, xs in sorted(by.items()):
                xs.sort()
                print(f"TRACE {node}: n={len(xs)} p50={xs[len(xs) // 2]:.2f} ms "
                      f"p90={xs[int(len(xs) * 0.9)]:.2f} ms", file=sys.stderr)
    return 0
