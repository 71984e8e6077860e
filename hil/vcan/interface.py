"""``HilBus``: the python-can interface ``hil`` — a node on the bench's virtual CAN bus.

Open it the python-can way, from any process::

    bus = can.Bus(interface="hil", channel="sail0",
                  endpoint="tcp/127.0.0.1:7447", run="dev", node="fsw")

or with the settings in ``CAN_CONFIG``
(``export CAN_CONFIG='{"interface": "hil", "endpoint": "tcp/127.0.0.1:7447", "run": "dev"}'``)
or a python-can config file (``~/.canrc``, section ``[default]``: ``interface = hil``,
``endpoint = tcp/127.0.0.1:7447``, ``run = dev``). Fallbacks: ``ANTS_HIL_ENDPOINT`` and
``ANTS_HIL_RUN`` in the environment; ``port=7447`` is short for that endpoint; the run
defaults to ``dev``; the node name defaults to a unique ``node-<pid>-<hex>``. ``hil canbus``
prints the exact ``CAN_CONFIG`` to export.

The bus connects as a zenoh client to the arbiter's router (:mod:`hil.vcan.arbiter`),
opens a local link to it where it can (a Unix socket, :mod:`hil.vcan.local`; then its frames
and deliveries travel there, the rest on zenoh), declares a liveliness token and returns
once the arbiter has attached it, so every frame sent after the constructor returns is on
the wire's queue and every delivery from then on is received.

Semantics, as close to SocketCAN as the model allows:

* Received frames come in the arbiter's single wire order, the same at every node.
* ``Message.timestamp`` is the frame's **start of frame in bus time, seconds**
  (``t_start_ns / 1e9``), as controllers that timestamp at SOF give it (what the two-step
  time beacon needs): in realtime mode seconds since the arbiter started, in lockstep mode
  simulated seconds. It is not ``time.time()``.
* Lockstep: every frame sent enters the wire at the bus time just after the delivery the
  app last received (its answer), or at ``msg.timestamp`` if that lies later — the frame's
  transmit time, as SocketCAN's SO_TXTIME. When the app waits in ``recv()`` with nothing
  queued, the bus tells the arbiter it is caught up (an ``Idle`` message); a device that
  also sends on the world's ticks opens the bus with ``lockstep_ticked=True`` and calls
  :meth:`HilBus.lockstep_ready` after each tick; it takes the ticks from the bus itself
  with :meth:`HilBus.lockstep_on_tick` (the arbiter relays each world tick once the wire
  has delivered everything before it). The arbiter moves the wire on only when
  every node it delivered to is caught up, so runs are repeatable to the bit. A node that
  never calls ``recv()`` holds the bus until the arbiter's barrier deadline. Frames sent in
  answer to a delivery (and a ticked node's frames before its ``lockstep_ready``) travel
  with the ``Idle`` that follows them, in one message; their bus times are those of the
  ``send()`` calls.
* Realtime: a frame enters arbitration at the bus time of its ``send()`` call (stamped by
  the node on CLOCK_MONOTONIC, which the arbiter's origin relates to bus time), and every
  node, the sender's echo included, gets it when the wall clock reaches its end of frame,
  or as soon after as zenoh brings it: the arbiter sends each frame at its start and the
  bus holds it until its end.
* ``receive_own_messages=True``: the sender's echo arrives in wire order (``is_rx`` False),
  as with SocketCAN's ``CAN_RAW_RECV_OWN_MSGS``.
* Filters (``can_filters`` / ``set_filters``, python-can's matching rules) are applied by
  the arbiter, which sends the node only what they pass (a node with filters, or without
  its own echo, reads its own stream), and again as frames arrive: a frame no filter
  passes never reaches the process, and in lockstep the node owes no answer for it. Error
  frames always pass, as SocketCAN's error mask would let them.
* ``fileno()`` is the read end of a pipe that holds a byte exactly while received frames
  are queued, so ``select``, ``can.Notifier`` with an asyncio loop and ``loop.add_reader``
  all work. Lockstep on a local link, no thread reads the link for the app: the threads
  that wait on the bus (``recv``, ``wait_bus_time``…) read it, and ``fileno()`` is an
  epoll set of that pipe and the link, readable also while the link holds news that
  ``recv`` then reads (so ``recv(timeout=0)`` after a wake-up may return None).
* Error states: the wire's fault confinement reaches this node as SocketCAN error frames
  (``is_error_frame``; ``CAN_ERR_*`` bits in the id, counters in data[6:8]); ``state``
  follows them (``ACTIVE``, ``PASSIVE``, ``ERROR`` for bus-off). If the arbiter goes away,
  ``state`` becomes ``ERROR``, one ``CAN_ERR_BUSOFF`` error frame is queued and ``send``
  raises.
* ``send()`` raises :class:`VcanOperationError` (a ``can.CanOperationError``) for a frame it
  can tell is invalid (id range, DLC, FD flags, remote with data, error frames, FD on a bus
  opened with ``fd=False``); otherwise the frame goes to the arbiter, which may still
  reject and count it. ``timeout`` is ignored: the transport blocks rather than drops.
* A node that shuts down leaves its not-yet-sent frames unsent (the arbiter discards a
  detached node's queue), as a controller that powers off.
* ``send_periodic`` is python-can's generic thread-based one.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import secrets
import select
import socket
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import can
import zenoh

from envsim.wire import NetworkRuleError, direct_callback, key, loopback_endpoint, zenoh_config
from hil import ConfigError, VcanError, WireFormatError
from hil.vcan import local
from hil.vcan.bits import CAN_FD_LENGTHS
from hil.vcan.confinement import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_RESTARTED,
)
from hil.vcan.wire import (
    FLAG_BRS,
    FLAG_ERROR,
    FLAG_ESI,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    KIND_EVENT,
    KIND_RX,
    NEVER_NS,
    ROUTE_ALL,
    ROUTE_OWN,
    Barrier,
    BusEvent,
    EventKind,
    Idle,
    Mode,
    Subscribe,
    WantTime,
    arbiter_token_key,
    arbiter_token_wildcard,
    filters_from_python_can,
    iter_rx_records,
    local_key,
    node_rx_key,
    node_token_key,
    pack_bundle,
    pack_tx_at,
    pack_tx_frame,
    rx_key,
    stats_key,
    tx_key,
    unpack_stats,
)

__all__ = ["HilBus", "VcanInitializationError", "VcanOperationError", "VcanUnknownChannelError"]

log = logging.getLogger(__name__)

ENV_ENDPOINT = "ANTS_HIL_ENDPOINT"
ENV_RUN = "ANTS_HIL_RUN"
ENV_TRANSPORT = "HIL_VCAN_TRANSPORT"
TRANSPORTS = ("auto", "local", "zenoh")
DEFAULT_RUN = "dev"
_FD_LENGTHS = frozenset(CAN_FD_LENGTHS)
_MAX_STD_ID = 0x7FF
_MAX_EXT_ID = 0x1FFFFFFF


_open_buses: weakref.WeakSet[HilBus] = weakref.WeakSet()

# zenoh's receiving thread hands frames to the app thread; with CPython's default 5 ms
# switch interval either can wait that long for the GIL, which caps a lockstep bench at a
# few hundred rounds a second. 0.1 ms (or $HIL_SWITCH_US) once a bus is opened.
_SWITCH_INTERVAL_S = float(os.environ.get("HIL_SWITCH_US", "100")) / 1e6


# Realtime: a frame is held at most this long for its end of frame (a CAN FD frame of
# 64 bytes at 10 kbit/s lasts about 60 ms).
HOLD_LIMIT_NS = 200_000_000
# Pull mode (lockstep, local link): a waiting thread that finds another one reading the
# link re-checks this often (that reader wakes it at once for frames and bus time).
PULL_RETRY_S = 0.002


@atexit.register
def _shutdown_open_buses() -> None:
    # A bus left open at exit still has zenoh threads that call into Python; if the
    # interpreter finalised first, one could be killed mid-callback and abort the process.
    # atexit runs before finalisation, so close what the user did not.
    for bus in list(_open_buses):
        bus.shutdown()


class VcanInitializationError(VcanError, can.CanInitializationError):
    """The bus could not be opened: no arbiter, no such channel, name taken, timeout."""


class VcanUnknownChannelError(VcanInitializationError, ConfigError):
    """The arbiter serves no channel of that name (in that run): a bad setting."""


class VcanOperationError(VcanError, can.CanOperationError):
    """An operation on an open bus failed: invalid frame, bus shut down, arbiter gone."""


def _invalid_reason(msg: can.Message, fd_enabled: bool) -> str | None:
    """Why the arbiter would reject ``msg`` (None: it looks valid)."""
    if msg.is_error_frame:
        return "error frames are generated by the wire, nodes cannot send them"
    limit = _MAX_EXT_ID if msg.is_extended_id else _MAX_STD_ID
    if not 0 <= msg.arbitration_id <= limit:
        kind = "extended" if msg.is_extended_id else "standard"
        return f"{kind} identifier 0x{msg.arbitration_id:X} is out of range (max 0x{limit:X})"
    length = len(msg.data) if msg.data is not None else 0
    if msg.is_fd:
        if not fd_enabled:
            return "CAN FD frame on a bus opened with fd=False"
        if msg.is_remote_frame:
            return "CAN FD has no remote frames"
        if msg.dlc not in _FD_LENGTHS:
            return f"CAN FD length {msg.dlc} is not one of {sorted(_FD_LENGTHS)}"
    else:
        if msg.bitrate_switch or msg.error_state_indicator:
            return "bitrate_switch / error_state_indicator need is_fd=True"
        if not 0 <= msg.dlc <= 8:
            return f"classical CAN dlc {msg.dlc} is out of range 0..8"
    if msg.is_remote_frame and length:
        return "a remote frame carries no data"
    if length > msg.dlc:
        return f"{length} data bytes do not fit dlc {msg.dlc}"
    return None


class HilBus(can.BusABC):
    """A node on a bench CAN bus (see the module docstring for semantics)."""

    def __init__(
        self,
        channel: Any,
        can_filters: can.typechecking.CanFilters | None = None,
        *,
        endpoint: str | None = None,
        port: int | None = None,
        run: str | None = None,
        node: str | None = None,
        receive_own_messages: bool = False,
        fd: bool = True,
        bitrate: int | None = None,
        data_bitrate: int | None = None,
        attach_timeout: float = 10.0,
        rx_queue_size: int = 1_000_000,
        lockstep_ticked: bool = False,
        transport: str | None = None,
        **kwargs: Any,
    ) -> None:
        """Connect to the arbiter and attach as ``node`` on bus ``channel``.

        :param channel: bus name, e.g. ``"sail0"``.
        :param endpoint: the arbiter's router, ``tcp/127.0.0.1:<port>`` (else ``port``, else
            ``$ANTS_HIL_ENDPOINT``).
        :param port: short for ``endpoint="tcp/127.0.0.1:<port>"``.
        :param run: run id (else ``$ANTS_HIL_RUN``, else ``dev``).
        :param node: this node's name on the bus, unique per bus (default: generated).
        :param receive_own_messages: also receive this node's own frames, in wire order.
        :param fd: allow CAN FD frames.
        :param bitrate: if given, must equal the bus's nominal bit rate (bit/s), as a real
            controller configured for another rate could not join the bus.
        :param data_bitrate: if given, must equal the bus's FD data bit rate (bit/s).
        :param attach_timeout: seconds to wait for the arbiter to attach this node.
        :param rx_queue_size: frames held for ``recv``; beyond that the newest are dropped
            and counted in ``rx_dropped`` (like a full socket buffer).
        :param lockstep_ticked: this node also sends on its own, driven by the world's
            ticks (a device), and calls :meth:`lockstep_ready` after each tick; until then
            the lockstep arbiter holds the wire at the node's last promise.
        :param transport: how frames travel (else ``$HIL_VCAN_TRANSPORT``, else ``auto``):
            ``local``, over the arbiter's Unix socket (:mod:`hil.vcan.local`; the arbiter
            must be on this host); ``zenoh``, over the zenoh session; ``auto``, local where
            the arbiter offers it and it can be reached, else zenoh. ``self.transport``
            says which one the bus uses.
        :raises VcanInitializationError: see the class docstring of that error.
        """
        if kwargs:
            # python-can passes along whatever the config holds (e.g. single_handle).
            log.debug("HilBus ignores %s", sorted(kwargs))
        self.channel = str(channel)
        self.run = str(run if run is not None else os.environ.get(ENV_RUN, DEFAULT_RUN))
        self.node = str(node) if node is not None else f"node-{os.getpid()}-{secrets.token_hex(3)}"
        try:
            if endpoint is None and port is not None:
                endpoint = loopback_endpoint(int(port))
            endpoint = endpoint if endpoint is not None else os.environ.get(ENV_ENDPOINT)
            if endpoint is None:
                raise VcanInitializationError(
                    "HilBus needs the arbiter's endpoint: pass endpoint='tcp/127.0.0.1:<port>' "
                    f"(or port=<port>), or set it in CAN_CONFIG or ${ENV_ENDPOINT}; start an "
                    f"arbiter with `hil canbus {self.channel}`, which prints it"
                )
            self.endpoint = str(endpoint)
            self._want_transport = str(transport if transport is not None
                                       else os.environ.get(ENV_TRANSPORT, "auto"))
            if self._want_transport not in TRANSPORTS:
                raise VcanInitializationError(
                    f"HilBus: transport={self._want_transport!r} is not one of "
                    f"{', '.join(TRANSPORTS)}")
            key(self.run, "can", self.channel, "tx", self.node)  # validates the names
            config = zenoh_config(connect=[self.endpoint], mode="client")
        except NetworkRuleError as exc:
            raise VcanInitializationError(f"HilBus: {exc}") from None
        self.channel_info = f"hil {self.channel} node {self.node} ({self.endpoint}, run {self.run})"
        self._receive_own = bool(receive_own_messages)
        # A node that takes every frame, its echo included, reads the bus's one rx stream;
        # any other reads its own, which carries only what it keeps (it is not woken for
        # the rest, and a lockstep arbiter does not wait on it for frames it never sees).
        self._route = ROUTE_ALL if self._receive_own and not can_filters else ROUTE_OWN
        self._subscribed: Subscribe | None = None
        self._sub_filters = filters_from_python_can(can_filters)
        self._fd = bool(fd)
        self._can_protocol = can.CanProtocol.CAN_FD if self._fd else can.CanProtocol.CAN_20
        self._rx_limit = int(rx_queue_size)
        self.rx_dropped = 0  # frames lost because nobody called recv() for a long time
        self._my_id = 0
        self._state = can.BusState.ACTIVE
        self._arbiter_alive = True
        self._closed = False
        self.mode: Mode = Mode.REALTIME
        self.bitrate_bps = 0
        self.data_bitrate_bps: int | None = None
        self.bus_time_ns = 0  # latest bus time seen (deliveries' t_end, lockstep TIME), ns
        self._time_event_ns = -1  # latest lockstep TIME event (or TICK: as much)
        self._time_asked_ns = -1  # the bus time of our last WantTime
        self._attached = threading.Event()
        self._barrier_lock = threading.Lock()
        self._barrier_token = 0
        self._barriers: dict[str, threading.Event] = {}
        self._refused = False
        self._time_cond = threading.Condition()
        self._rx_waiters = 0  # threads in wait_bus_time_or_rx(): frames queued wake them
        self._rx_lock = threading.Lock()
        # (message, t_end_ns); (None, t) marks a relayed world tick at t (lockstep_on_tick)
        self._rx_queue: deque[tuple[can.Message | None, int]] = deque()
        self._tick_handler: Callable[[int], None] | None = None
        # Lockstep bookkeeping (see lockstep_ready and the module docstring).
        self._seen_seq = 0  # next seq after the last rx record this bus has taken in
        self._consumed_t_end = 0  # t_end of the last delivery recv() handed to the app
        self._promise = 0 if lockstep_ticked else NEVER_NS
        self._app_waiting = False
        self._idle_sent: tuple[int, int] | None = None
        # Lockstep: frames sent while an Idle is sure to follow (in answer to a delivery,
        # or by a ticked node before its lockstep_ready) travel with it, in one message.
        self._ticked = bool(lockstep_ticked)
        self._in_reaction = False  # recv() handed the app a delivery; no Idle since
        # Realtime: CLOCK_MONOTONIC at bus time 0 (from ATTACHED): stamps and holds frames.
        self._origin_ns = 0
        self._held: list[bytes] = []
        self._rfd, self._wfd = os.pipe()
        os.set_blocking(self._rfd, False)
        os.set_blocking(self._wfd, False)
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._sock: Any = None  # the local link's socket (transport "local")
        self._reader: threading.Thread | None = None
        self._pull = False  # lockstep local link: waiting threads read it (_start_local)
        self._pump_lock = threading.Lock()
        self._link_closed = False
        self._epoll: Any = None
        self.transport = "zenoh"
        try:
            self._open(config, attach_timeout)
            if bitrate is not None and int(bitrate) != self.bitrate_bps:
                raise VcanInitializationError(
                    f"bitrate={bitrate} but bus {self.channel} runs at {self.bitrate_bps} bit/s"
                )
            if data_bitrate is not None and int(data_bitrate) != (self.data_bitrate_bps or 0):
                raise VcanInitializationError(
                    f"data_bitrate={data_bitrate} but bus {self.channel} has "
                    f"{self.data_bitrate_bps or 'no separate'} data bit rate"
                )
        except BaseException:
            self._teardown()
            raise
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)
        _open_buses.add(self)
        if sys.getswitchinterval() > _SWITCH_INTERVAL_S:
            sys.setswitchinterval(_SWITCH_INTERVAL_S)

    # -- opening ----------------------------------------------------------------------------

    def _open(self, config: zenoh.Config, attach_timeout: float) -> None:
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise VcanInitializationError(
                f"no arbiter answers at {self.endpoint} ({exc}); start one with "
                f"`hil canbus {self.channel} --run {self.run}` and use the endpoint it prints"
            ) from None
        self._session = session
        served = self._served_channels(session, attach_timeout)
        if self.channel not in served:
            if served:
                where = f"in run {self.run!r} it serves {', '.join(sorted(served))}"
            else:
                runs = self._served_runs(session, attach_timeout)
                where = (f"it serves runs {', '.join(sorted(runs))} (pass run=...)" if runs
                         else "it serves no channel at all")
            raise VcanUnknownChannelError(
                f"the arbiter at {self.endpoint} serves no channel {self.channel!r} in run "
                f"{self.run!r}; {where}"
            )
        self._session_id = str(session.zid())
        if self._want_transport != "zenoh":
            self._sock = self._open_local(session, attach_timeout)
        if self._sock is not None:
            self.transport = "local"
            self._put = self._sock.send
        else:
            self._pub = session.declare_publisher(
                tx_key(self.run, self.channel, self.node),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                express=True,  # send at once, not batched with what follows: latency first
            )
            self._entities.append(self._pub)
            self._put = self._pub.put
            # Batches are handled on zenoh's own receiving thread, as they arrive: a Python
            # thread in between would cost every delivery one more thread wake-up (the slow
            # part of a lockstep round trip). The handler only parses, queues and signals.
            self._entities.append(session.declare_subscriber(
                rx_key(self.run, self.channel) if self._route == ROUTE_ALL
                else node_rx_key(self.run, self.channel, self.node, self._session_id),
                direct_callback(self._on_sample),
            ))
        self._entities.append(session.liveliness().declare_subscriber(
            arbiter_token_key(self.run, self.channel),
            direct_callback(self._on_arbiter_token),
        ))
        # Subscribed first, token second: the ATTACHED event cannot pass us by.
        self._entities.append(session.liveliness().declare_token(
            node_token_key(self.run, self.channel, self.node, self._session_id, self._route)
        ))
        if self._sock is not None:
            # Read the link here until attached: ATTACHED says the bus's mode.
            give_up = time.monotonic() + attach_timeout
            while not self._attached.is_set() and (left := give_up - time.monotonic()) > 0:
                self._pump(left)
            if self._attached.is_set() and not self._refused:
                self._start_local()
        if not self._attached.wait(attach_timeout if self._sock is None else 0):
            raise VcanInitializationError(
                f"the arbiter of {self.channel} did not attach node {self.node!r} within "
                f"{attach_timeout} s"
            )
        if self._refused:
            raise VcanInitializationError(
                f"node name {self.node!r} is already attached to {self.channel}; pick another "
                "node= (or leave it out for a generated one)"
            )
        # What we take, before anything else we say: the arbiter applies it first.
        self._subscribe(self._sub_filters)
        if self.mode is Mode.LOCKSTEP:
            # Announce our promise at once: 0 for a ticked node (hold the wire until its
            # first lockstep_ready), "never" for a node that only answers frames.
            with self._rx_lock:
                self._idle_sent = (self._seen_seq, self._promise)
                self._put(Idle(*self._idle_sent).pack())

    def _open_local(self, session: zenoh.Session, timeout: float) -> Any:
        """The local link's socket, or None where there is none to reach (transport
        ``auto``; ``local`` raises instead)."""
        address = None
        for reply in session.get(local_key(self.run, self.channel), timeout=timeout):
            if reply.ok is not None:
                address = reply.ok.payload.to_bytes().decode(errors="replace")
        why = "the arbiter offers none (it runs with local links off)"
        if address is not None:
            hello = local.pack_hello(self.run, self.channel, self.node, self._session_id,
                                     self._route)
            try:
                return local.connect(address, hello, timeout)
            except (OSError, ValueError) as exc:
                why = f"{address} cannot be reached from here ({exc})"
        if self._want_transport == "local":
            raise VcanInitializationError(
                f"HilBus: no local link to the arbiter of {self.channel}: {why}; use "
                "transport='zenoh' (or 'auto') for an arbiter on another host")
        log.debug("%s: frames go over zenoh: %s", self.channel, why)
        return None

    def _start_local(self) -> None:
        """Lockstep: the threads that wait on the bus read the link themselves (a thread
        between the socket and the app would cost every delivery one more wake-up, and
        lockstep is made of such round trips); ``fileno()`` is then an epoll set of the
        queue's pipe and the socket. Realtime: a reader thread holds each frame until its
        end of frame, whatever the app does."""
        if self.mode is Mode.LOCKSTEP:
            self._pull = True
            ep = select.epoll()
            ep.register(self._rfd, select.EPOLLIN)
            ep.register(self._sock.fileno(), select.EPOLLIN)
            self._epoll = ep
            return
        self._reader = threading.Thread(target=self._read_local, daemon=True,
                                        name=f"hilbus-{self.channel}-{self.node}")
        self._reader.start()

    def _pump(self, timeout: float | None) -> bool:
        """Read and handle what the link holds, waiting up to ``timeout`` s for the first
        message; False if another thread is reading it (wait for what it finds instead)."""
        if not self._pump_lock.acquire(blocking=False):
            return False
        try:
            sock = self._sock
            if self._link_closed or self._closed:
                return True
            try:
                ready, _, _ = select.select([sock], [], [], timeout)
            except (OSError, ValueError):
                return True
            if not ready:
                return True
            while True:
                try:
                    payload = sock.recv(local.LOCAL_MAX_MESSAGE, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    return True
                except OSError:
                    payload = b""
                if not payload:
                    self._link_closed = True
                    if not self._closed:
                        self._arbiter_gone()
                    return True
                self._on_payload(payload)
        finally:
            self._pump_lock.release()

    def _wait_pulling(self, done: Any, timeout: float | None) -> bool:
        """Pull mode: read the link until ``done()`` or ``timeout``; ``done()``'s last
        value. A thread that finds the link taken waits briefly for the reader's news."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not (ok := done()):
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            if self._closed or self._link_closed or not self._pump(left):
                with self._time_cond:  # another thread reads (or none can): its news
                    self._time_cond.wait(PULL_RETRY_S if left is None else min(left, PULL_RETRY_S))
        return bool(ok)

    def _read_local(self) -> None:
        """The local link's reader: every message from the arbiter, in order."""
        sock = self._sock
        while True:
            try:
                payload = sock.recv(local.LOCAL_MAX_MESSAGE)
            except OSError:
                payload = b""
            if not payload:
                if not self._closed:
                    self._arbiter_gone()
                return
            self._on_payload(payload)

    def _subscribe(self, filters: Any, want_time: bool = False, want_ticks: bool = False
                   ) -> None:
        """Own route: tell the arbiter what this node takes (only when it changes)."""
        if self._route != ROUTE_OWN or self._closed:
            return
        prev = self._subscribed
        wants_time = want_time or (prev is not None and prev.want_time)
        sub = Subscribe(filters, self._receive_own, wants_time,
                        want_ticks or (prev is not None and prev.want_ticks),
                        time_on_request=wants_time)
        if sub == prev:
            return
        self._subscribed = sub
        with contextlib.suppress(zenoh.ZError, OSError):
            self._put(sub.pack())

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        # python-can's hook for set_filters (and the constructor's can_filters): the arbiter
        # sends only what they pass; recv() applies them as well, so a change in flight
        # never lets through what the new filters refuse.
        self._sub_filters = filters_from_python_can(filters)
        if self._my_id:
            self._subscribe(self._sub_filters)

    def _served_channels(self, session: zenoh.Session, timeout: float) -> set[str]:
        served: set[str] = set()
        replies = session.liveliness().get(arbiter_token_wildcard(self.run), timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                served.add(str(reply.ok.key_expr).split("/")[-2])
        return served

    @staticmethod
    def _served_runs(session: zenoh.Session, timeout: float) -> set[str]:
        runs: set[str] = set()
        for reply in session.liveliness().get("ants/*/can/*/arbiter", timeout=timeout):
            if reply.ok is not None:
                runs.add(str(reply.ok.key_expr).split("/")[1])
        return runs

    # -- receiving --------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Turn an rx batch into Messages, or follow a bus event (on zenoh's thread)."""
        self._on_payload(sample.payload.to_bytes())

    def _on_payload(self, payload: bytes) -> None:
        """A message from the arbiter (zenoh's thread, or the local link's reader)."""
        try:
            kind = payload[0] if payload else 0
            if kind == KIND_RX:
                if self._my_id:
                    self._on_rx(payload)
            elif kind == KIND_EVENT:
                self._on_event(BusEvent.unpack(payload))
            else:
                raise WireFormatError(f"unknown message kind {kind}")
        except WireFormatError as exc:
            log.warning("%s: dropped a bad message from the arbiter: %s", self.channel, exc)

    def _on_rx(self, payload: bytes) -> None:
        me = self._my_id
        own = self._receive_own
        channel = self.channel
        msgs: list[tuple[can.Message, int]] = []
        t_end = 0
        seq = -1
        Message = can.Message
        filters = getattr(self, "_filters", None)  # set by BusABC once the bus is open
        matches = self._matches_filters
        for rec in iter_rx_records(payload):
            seq, t0, t_end, sender, to, ident, flags, dlc, data = rec
            if to and to != me:
                continue
            if sender == me and not own:
                continue
            msg = Message(
                timestamp=t0 / 1e9,
                arbitration_id=ident,
                is_extended_id=bool(flags & FLAG_EXTENDED),
                is_remote_frame=bool(flags & FLAG_REMOTE),
                is_error_frame=bool(flags & FLAG_ERROR),
                channel=channel,
                dlc=dlc,
                data=data,
                is_fd=bool(flags & FLAG_FD),
                is_rx=sender != me,
                bitrate_switch=bool(flags & FLAG_BRS),
                error_state_indicator=bool(flags & FLAG_ESI),
                check=False,
            )
            if flags & FLAG_ERROR:
                self._follow_state(msg)
            elif filters and not matches(msg):
                continue  # filtered here, on arrival: the app is not even woken
            msgs.append((msg, t_end))
        if self._origin_ns and msgs:
            self._enqueue_at_ends(msgs)  # realtime: each at its end of frame
            msgs = []
        if t_end:
            self.bus_time_ns = t_end
        with self._rx_lock:
            if seq >= 0:
                self._seen_seq = seq + 1
            if msgs:
                self._enqueue_locked(msgs)
            else:
                # Nothing in this batch for the app, and nothing left from before: there is
                # nothing it could answer, so it is caught up whatever it is doing.
                self._report_idle_locked(nothing_new=True)

    def _enqueue_at_ends(self, msgs: list[tuple[can.Message, int]]) -> None:
        """Realtime: queue each frame when the wall clock reaches its end of frame (the
        arbiter sends it at its start). Waits here, on zenoh's thread for this bus: the
        frames after it on the bus end later anyway, and nothing else waits on it."""
        origin = self._origin_ns
        i = 0
        while i < len(msgs):
            due_ns = msgs[i][1] + origin - time.monotonic_ns()
            if due_ns > HOLD_LIMIT_NS:
                # Longer than any frame lasts: the arbiter's clock is not ours (another
                # host). Deliver on arrival from now on, as a bus without the origin does.
                log.warning("%s: a frame ends %.3f s from now on our clock; the arbiter's "
                            "clock origin does not apply here, frames are no longer held",
                            self.channel, due_ns / 1e9)
                self._origin_ns = origin = 0
                due_ns = 0
            if due_ns > 0:
                time.sleep(due_ns / 1e9)
            now_bus = time.monotonic_ns() - origin
            j = i + 1
            while j < len(msgs) and msgs[j][1] <= now_bus:
                j += 1
            with self._rx_lock:
                self._enqueue_locked(msgs[i:j])
            i = j

    def _report_idle_locked(self, nothing_new: bool = False) -> None:
        """Lockstep: tell the arbiter we are caught up — the app waits in recv() with
        nothing queued, or a batch brought it nothing while its queue was empty — with
        the frames held for this moment in the same message."""
        if self.mode is not Mode.LOCKSTEP or self._rx_queue:
            return
        if not (self._app_waiting or nothing_new):
            return
        if self._app_waiting:
            self._in_reaction = False
        state = (self._seen_seq, self._promise)
        if state != self._idle_sent and not self._closed:
            self._idle_sent = state
            self._held.append(Idle(*state).pack())
        self._flush_locked()

    def _flush_locked(self) -> None:
        """Send the held messages, as one (a bundle) if there are several."""
        held, self._held = self._held, []
        if not held or self._closed:
            return
        with contextlib.suppress(zenoh.ZError, OSError):
            self._put(held[0] if len(held) == 1 else pack_bundle(held))

    def lockstep_ready(self, until_ns: int) -> None:
        """Promise the lockstep arbiter: unprompted, this node sends nothing that enters
        the wire before bus time ``until_ns`` (a device after handling a world tick).

        Frames sent in answer to later deliveries are not bound by it. On a realtime bus
        this does nothing. Other python-can buses have no such method; callers use
        ``getattr(bus, "lockstep_ready", None)``.
        """
        with self._rx_lock:
            self._promise = max(self._promise if self._promise != NEVER_NS else 0, int(until_ns))
            self._report_idle_locked(nothing_new=True)

    def lockstep_on_tick(self, handler: Callable[[int], None]) -> bool:
        """Lockstep: have the world's ticks relayed by the arbiter, ``handler(t_ns)`` called
        for each (the frame that starts at sim time ``t_ns``), from ``recv()`` and the waits
        for bus time, in bus order: after every delivery before ``t_ns`` has been taken.
        The node then needs no zenoh subscription to the world's clock.

        Returns False, and changes nothing, where the bus cannot: in real time, or a node
        on the ``all`` route (no filters, own echo wanted). Other python-can buses have no
        such method; callers use ``getattr(bus, "lockstep_on_tick", None)``. Call it before
        the world's first tick matters (and ``barrier()`` to be sure the arbiter has it):
        ticks before the call are not relayed.
        """
        if self.mode is not Mode.LOCKSTEP or self._route != ROUTE_OWN or self._closed:
            return False
        self._tick_handler = handler
        self._subscribe(self._sub_filters, want_ticks=True)
        return True

    def _follow_state(self, msg: can.Message) -> None:
        ident = msg.arbitration_id
        crtl = msg.data[1] if len(msg.data) > 1 else 0
        if ident & CAN_ERR_BUSOFF:
            self._state = can.BusState.ERROR
        elif ident & CAN_ERR_RESTARTED:
            self._state = can.BusState.ACTIVE
        elif ident & CAN_ERR_CRTL:
            if crtl & (CAN_ERR_CRTL_TX_PASSIVE | CAN_ERR_CRTL_RX_PASSIVE):
                self._state = can.BusState.PASSIVE
            elif crtl & CAN_ERR_CRTL_ACTIVE or self._state is can.BusState.PASSIVE:
                # ACTIVE, or a WARNING reported on the way down from passive
                self._state = can.BusState.ACTIVE

    def _on_event(self, ev: BusEvent) -> None:
        if ev.event is EventKind.TICK:
            if self._tick_handler is not None:
                with self._rx_lock:  # in bus order, behind the deliveries before it
                    self._enqueue_locked([(None, ev.bus_time_ns)], keep=True)
            # Sent once every delivery up to its time is out: as good as a TIME event.
            with self._time_cond:
                if ev.bus_time_ns > self._time_event_ns:
                    self._time_event_ns = ev.bus_time_ns
                    self.bus_time_ns = max(self.bus_time_ns, ev.bus_time_ns)
                    self._time_cond.notify_all()
        elif ev.event is EventKind.TIME:
            with self._time_cond:
                self._time_event_ns = max(self._time_event_ns, ev.bus_time_ns)
                self.bus_time_ns = max(self.bus_time_ns, ev.bus_time_ns)
                self._time_cond.notify_all()
        elif ev.event is EventKind.BARRIER:
            if ev.node == self.node:
                with self._barrier_lock:
                    done = self._barriers.get(ev.detail)
                if done is not None:
                    done.set()
        elif ev.node == self.node and ev.detail == self._session_id and not self._my_id:
            if ev.event is EventKind.ATTACHED:
                self.bitrate_bps = ev.bitrate_bps
                self.data_bitrate_bps = ev.data_bitrate_bps or None
                self.mode = ev.mode
                self._origin_ns = ev.origin_ns if ev.mode is Mode.REALTIME else 0
                self.bus_time_ns = ev.bus_time_ns
                self._my_id = ev.node_id
                self._attached.set()
            elif ev.event is EventKind.REFUSED:
                self._refused = True
                self._attached.set()

    def _enqueue(self, msgs: Sequence[tuple[can.Message | None, int]]) -> None:
        with self._rx_lock:
            self._enqueue_locked(msgs)

    def _enqueue_locked(self, msgs: Sequence[tuple[can.Message | None, int]],
                        keep: bool = False) -> None:
        """Queue for recv(); past the queue's limit frames are dropped and counted, unless
        ``keep`` (a tick mark: never lost)."""
        q = self._rx_queue
        room = self._rx_limit - len(q)
        if room < len(msgs) and not keep:
            self.rx_dropped += len(msgs) - max(room, 0)
            msgs = msgs[: max(room, 0)]
            if not msgs:
                return
        was_empty = not q
        q.extend(msgs)
        if was_empty and not self._closed:
            os.write(self._wfd, b"\x01")  # the pipe holds one byte while q is non-empty
            if self._rx_waiters:
                with self._time_cond:
                    self._time_cond.notify_all()

    def _on_arbiter_token(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        self._arbiter_gone()

    def _arbiter_gone(self) -> None:
        """The arbiter's token went, or its local link closed: the bus is off."""
        with self._rx_lock:
            if not self._arbiter_alive or self._closed:
                return  # (closing our own session withdraws every token we knew of)
            self._arbiter_alive = False
        self._state = can.BusState.ERROR
        log.warning("%s: the arbiter at %s is gone", self.channel, self.endpoint)
        self._enqueue([(can.Message(
            timestamp=self.bus_time_ns / 1e9, arbitration_id=CAN_ERR_BUSOFF,
            is_error_frame=True, dlc=8, data=bytes(8), channel=self.channel, check=False,
        ), self.bus_time_ns)])

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        polled = False
        while True:
            tick = None
            with self._rx_lock:
                q = self._rx_queue
                if q:
                    msg, t_end = q.popleft()
                    if not q:
                        with contextlib.suppress(OSError):  # EAGAIN; EBADF once closed
                            os.read(self._rfd, 64)
                    if msg is not None:
                        self._consumed_t_end = t_end
                        self._app_waiting = False
                        self._in_reaction = True
                        return msg, True  # filters were applied on arrival
                    tick = t_end
                else:
                    # Nothing queued: the app waits here, so in lockstep it is caught up.
                    self._app_waiting = True
                    self._report_idle_locked()
            if tick is not None:
                handler = self._tick_handler
                if handler is not None:
                    handler(tick)  # on the app's thread, every earlier delivery taken
                continue
            if self._closed:
                raise VcanOperationError(f"bus {self.channel} (node {self.node}) is shut down")
            wait = None if deadline is None else deadline - time.monotonic()
            if self._pull and not self._link_closed:
                if wait is not None and wait <= 0:
                    if polled:
                        return None, False
                    polled = True  # timeout 0 still reads what the link holds
                    self._pump(0)
                    continue
                if self._pump(wait):
                    continue
                wait = PULL_RETRY_S if wait is None else min(wait, PULL_RETRY_S)
            elif wait is not None and wait <= 0:
                return None, False
            try:
                select.select([self._rfd], [], [], wait)
            except (OSError, ValueError):
                raise VcanOperationError(
                    f"bus {self.channel} (node {self.node}) is shut down"
                ) from None

    def fileno(self) -> int:
        """A file descriptor that is readable while received frames are queued (lockstep
        on a local link: also while the link has news, which ``recv`` reads; it may then
        return None with ``timeout=0``)."""
        return self._epoll.fileno() if self._epoll is not None else self._rfd

    # -- sending ----------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Hand ``msg`` to the arbiter (``timeout`` is ignored; see the module docstring).

        :raises VcanOperationError: invalid frame, shut-down bus, or arbiter gone.
        """
        if self._closed:
            raise VcanOperationError(f"bus {self.channel} (node {self.node}) is shut down")
        if not self._arbiter_alive:
            raise VcanOperationError(f"the arbiter of {self.channel} at {self.endpoint} is gone")
        reason = _invalid_reason(msg, self._fd)
        if reason is not None:
            raise VcanOperationError(f"cannot send on {self.channel}: {reason}")
        flags = (
            (FLAG_EXTENDED if msg.is_extended_id else 0)
            | (FLAG_REMOTE if msg.is_remote_frame else 0)
            | (FLAG_FD if msg.is_fd else 0)
            | (FLAG_BRS if msg.bitrate_switch else 0)
            | (FLAG_ESI if msg.error_state_indicator else 0)
        )
        data = bytes(msg.data) if msg.data else b""
        try:
            if self.mode is Mode.LOCKSTEP:
                # Bus time of the send: just after the delivery the app last took (what it
                # answers), or the frame's own timestamp if that lies later (SO_TXTIME).
                # Both are deterministic; the wall clock never enters.
                at = max(self._consumed_t_end, round(msg.timestamp * 1e9))
                payload = pack_tx_at(at, msg.arbitration_id, flags, msg.dlc, data)
                with self._rx_lock:
                    self._held.append(payload)
                    # An Idle is sure to follow an answer (the app's next recv()) and a
                    # ticked node's frames (its lockstep_ready()): they go with it. Any
                    # other frame goes now.
                    if not (self._in_reaction or self._ticked):
                        self._flush_locked()
            elif self._origin_ns:
                # Stamped with the bus time of this call: on an idle bus the frame starts
                # now, however long it takes to reach the arbiter.
                self._put(pack_tx_at(time.monotonic_ns() - self._origin_ns,
                                     msg.arbitration_id, flags, msg.dlc, data))
            else:
                self._put(pack_tx_frame(msg.arbitration_id, flags, msg.dlc, data))
        except (zenoh.ZError, OSError) as exc:
            raise VcanOperationError(f"send on {self.channel} failed: {exc}") from None

    def send_raw(self, payload: bytes) -> None:
        """Send an arbitrary payload to the arbiter, as a message of this node (for
        robustness tests)."""
        self._put(payload)

    # -- state and tools --------------------------------------------------------------------

    @property
    def state(self) -> can.BusState:
        """ACTIVE, PASSIVE (error-passive) or ERROR (bus-off, or the arbiter is gone)."""
        return self._state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        raise NotImplementedError("the hil bus state follows the wire; it cannot be set")

    @property
    def node_id(self) -> int:
        """The id the arbiter gave this node (sender ids in the rx stream)."""
        return self._my_id

    def barrier(self, timeout: float = 5.0) -> None:
        """Return once the arbiter has taken (queued or rejected, and counted) every frame
        and payload this bus sent before the call.

        :raises VcanOperationError: if the arbiter does not confirm within ``timeout`` s.
        """
        if self._closed:
            raise VcanOperationError(f"bus {self.channel} (node {self.node}) is shut down")
        done = threading.Event()
        with self._barrier_lock:
            self._barrier_token += 1
            token = self._barrier_token
            self._barriers[str(token)] = done
        try:
            with self._rx_lock:
                self._held.append(Barrier(token).pack())  # behind everything sent before
                self._flush_locked()
            if self._pull:
                self._wait_pulling(done.is_set, timeout)
            if not done.wait(0 if self._pull else timeout):
                raise VcanOperationError(
                    f"the arbiter of {self.channel} did not confirm a barrier in {timeout} s")
        finally:
            with self._barrier_lock:
                self._barriers.pop(str(token), None)

    def query_stats(self, timeout: float = 5.0) -> dict[str, Any]:
        """The arbiter's stats for this bus (JSON dict, see :mod:`hil.vcan.arbiter`), taken
        after a :meth:`barrier`, so they count every frame this bus sent before the call.

        :raises VcanOperationError: if the arbiter does not answer within ``timeout`` s.
        """
        self.barrier(timeout)
        if self._session is None or self._closed:
            raise VcanOperationError(f"bus {self.channel} (node {self.node}) is shut down")
        replies = self._session.get(stats_key(self.run, self.channel), timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                return unpack_stats(reply.ok.payload.to_bytes())
        raise VcanOperationError(f"the arbiter of {self.channel} did not answer a stats query")

    def _want_time_events(self) -> None:
        """A node on its own route gets TIME events only once it asks: from now on, those
        of the bus times it waits for (:meth:`_ask_time_locked`)."""
        if self._route == ROUTE_OWN and not (self._subscribed and self._subscribed.want_time):
            self._subscribe(self._sub_filters, want_time=True)

    def _ask_time_locked(self, t_ns: int) -> bool:
        """About to wait for bus time ``t_ns``: on the own route, ask the arbiter for its
        TIME event (held: the caller sends it, with the Idle that follows if one does);
        True if asked. Under ``_rx_lock``."""
        if (self._route != ROUTE_OWN or self.mode is not Mode.LOCKSTEP
                or self._time_event_ns >= t_ns or self._time_asked_ns == t_ns):
            return False
        self._time_asked_ns = t_ns
        self._held.append(WantTime(t_ns).pack())
        return True

    def forget_bus_time(self) -> None:
        """Lockstep: this node no longer waits for the bus time it last waited for (in
        ``wait_bus_time…``), so the arbiter need not wake it with that ``TIME`` event. The
        word goes with the node's next message (its ``Idle``, when it next waits). Other
        python-can buses have no such method; callers use ``getattr``."""
        with self._rx_lock:
            if self._time_asked_ns > self._time_event_ns:
                self._held.append(WantTime(NEVER_NS).pack())
            self._time_asked_ns = -1

    def wait_bus_time(self, t_ns: int, timeout: float | None = None) -> bool:
        """Block until a lockstep ``TIME`` event says bus time reached ``t_ns``; True if so.

        When it returns True, every delivery up to ``t_ns`` is already queued for ``recv``.
        """
        self._want_time_events()
        if self._time_event_ns < t_ns:  # a poll (timeout 0) asks too: it will look again
            with self._rx_lock:
                if self._ask_time_locked(t_ns):
                    self._flush_locked()
        if self._pull:
            return self._wait_pulling(lambda: self._time_event_ns >= t_ns, timeout)
        with self._time_cond:
            return self._time_cond.wait_for(lambda: self._time_event_ns >= t_ns, timeout)

    def wait_bus_time_or_rx(self, t_ns: int, timeout: float | None = None) -> bool:
        """Block until frames are queued for ``recv`` or a lockstep ``TIME`` event says bus
        time reached ``t_ns``; True if bus time did.

        For a node catching up to a bus time: it must take the frames delivered on the way
        there, and wait with no wake-up between them. Waiting with nothing queued, it is
        caught up, as in ``recv()``.
        """
        self._want_time_events()
        with self._rx_lock:
            if not self._rx_queue:
                self._app_waiting = True
                asked = self._ask_time_locked(t_ns)
                self._report_idle_locked()  # sends what is held (the ask) in lockstep
                if asked:
                    self._flush_locked()
        q = self._rx_queue
        if self._pull:
            self._wait_pulling(lambda: self._time_event_ns >= t_ns or bool(q) or self._closed,
                               timeout)
            return self._time_event_ns >= t_ns
        with self._time_cond:
            self._rx_waiters += 1
            try:
                self._time_cond.wait_for(
                    lambda: self._time_event_ns >= t_ns or bool(q) or self._closed, timeout)
            finally:
                self._rx_waiters -= 1
            return self._time_event_ns >= t_ns

    def shutdown(self) -> None:
        """Detach from the bus, close the zenoh session and the pipe (idempotent)."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._teardown()

    def _teardown(self) -> None:
        if self._closed:
            return
        with self._rx_lock:
            self._flush_locked()  # what the app has sent goes out before the node leaves
            self._closed = True
            with contextlib.suppress(OSError):
                os.write(self._wfd, b"\x01")  # wake any recv() blocked in select
            with self._time_cond:
                self._time_cond.notify_all()  # and any wait for bus time
        if self._sock is not None:
            # The link first: it closes after everything sent on it, and the arbiter
            # detaches us there (the token, withdrawn below, could overtake our frames).
            with contextlib.suppress(OSError):
                self._sock.shutdown(socket.SHUT_RDWR)
            if self._reader is not None and self._reader is not threading.current_thread():
                self._reader.join(timeout=5)
            with self._pump_lock:  # no thread reads it any more (closed: none starts)
                self._sock.close()
            if self._epoll is not None:
                self._epoll.close()
        for ent in reversed(self._entities):  # token first: the arbiter detaches us
            with contextlib.suppress(zenoh.ZError):
                ent.undeclare()
        self._entities.clear()
        if self._session is not None:
            with contextlib.suppress(zenoh.ZError):
                self._session.close()
        for fd in (self._rfd, self._wfd):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._rfd = self._wfd = -1  # a closed fd number may be reused: never select on it
