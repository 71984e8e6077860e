"""Keys and binary messages between CAN nodes and their bus arbiter, over zenoh.

Key space of one bus ``<ch>`` in run ``<run>`` (all built with :func:`envsim.wire.key`)::

    ants/<run>/can/<ch>/tx/<node>          node → arbiter   TxBatch: frames to send
    ants/<run>/can/<ch>/rx                 arbiter → nodes  RxBatch (deliveries, wire
                                                            order) and BusEvent, one stream
                                                            (nodes on the "all" route)
    ants/<run>/can/<ch>/rx/<node>/<zid>    arbiter → node   the same, only what that node
                                                            takes (nodes on the "own" route)
    ants/<run>/can/<ch>/log                arbiter → tools  every delivery and event, for
                                                            recorders (lockstep: once a
                                                            frame, with its TIME event, in
                                                            one Bundle)
    ants/<run>/can/<ch>/node/<node>/<zid>/<route>
                                           liveliness token of an attached node
    ants/<run>/can/<ch>/arbiter            liveliness token: the arbiter serves <ch>
    ants/<run>/can/<ch>/stats              JSON counters, published every second and
                                           answered on query
    ants/<run>/can/<ch>/fault              JSON FaultRule to install (fault injection)
    ants/<run>/can/<ch>/local              answered on query: the address of the bus's
                                           local link (see below)

Local links: a node on the arbiter's host sends what it would put on its ``tx`` key, and
receives what would come on its ``rx`` stream (either route), over one Unix socket to the
arbiter instead (:mod:`hil.vcan.local`); the messages are the same, one per datagram.

Every binary message starts with ``u8 kind, u8 schema_version``; integers are
little-endian; times are integer nanoseconds of bus time (see :mod:`hil.vcan.arbiter`).

``TxBatch`` (kind 1): ``u16 count``, then per frame ``u32 arbitration_id, u8 flags,
u8 dlc, u8 data_length, data``. ``dlc`` 255 means "not given" (``Frame.dlc = None``).

``RxBatch`` (kind 2): ``u16 count``, then per delivery ``u64 seq, i64 t_start_ns,
i64 t_end_ns, u16 sender_id, u16 to_id, u32 arbitration_id, u8 flags, u8 dlc,
u8 data_length, data``. Node ids are given out by the arbiter (see ``BusEvent``); sender 0
is the wire itself (error frames), ``to_id`` 0 means every node, the sender's echo
included.

``BusEvent`` (kind 3): ``u8 event, u16 node_id, i64 bus_time_ns, u32 bitrate_bps,
u32 data_bitrate_bps, u8 mode, i64 origin_ns, u8 name_length, name, u8 detail_length,
detail``. ``origin_ns`` (``ATTACHED``, realtime): CLOCK_MONOTONIC at bus time 0; else 0.

``Barrier`` (kind 4, node → arbiter on the node's ``tx`` key): ``u32 token``. The arbiter
handles a node's tx messages in order, so when it answers with a ``BARRIER`` event carrying
the token, everything the node sent before has been taken (and counted).

Node → arbiter on the ``tx`` key: ``TxAt`` (kind 5) is one frame with the bus time at
which it enters arbitration (:func:`pack_tx_at`; realtime: the bus time of the ``send()``
call); lockstep only, ``Idle`` (kind 6) says the node has handled every delivery before a
seq and what it promises (:class:`Idle`), and ``WantTime`` (kind 9) asks for the ``TIME``
event of a bus time (:class:`WantTime`).

``Bundle`` (kind 8, node → arbiter): ``u16 count``, then per message ``u16 length``
and the message (a ``TxAt``, ``Idle``, ``Subscribe``…), taken in order as if sent one by
one. A lockstep node sends the frames it answers a delivery with and the ``Idle`` that
follows them as one bundle: one message instead of one per frame. The arbiter's ``log``
stream bundles its messages the same way (``RxBatch`` and ``BusEvent``; read them with
:func:`iter_unbundled`).

Routes. A node on the ``all`` route (:data:`ROUTE_ALL`: no filters, own echo wanted)
takes the bus's one ``rx`` stream, every delivery of the wire. A node on the ``own`` route
(:data:`ROUTE_OWN`) tells the arbiter its acceptance filters and whether it wants its own
echo (``Subscribe``, kind 7, on its ``tx`` key) and gets, on its own key, only the
deliveries it would keep, the events addressed to it and, if it asks, the lockstep
``TIME`` events (every one, or those it asks for with ``WantTime``) and the world's ticks
(``TICK`` events: the arbiter relays each ``ClockTick`` it takes once the wire has
delivered everything up to the tick's time — so a ``TICK`` says as much as a ``TIME``
event of its time — and a device that sends on the world's frames gets them in bus order,
on its link, instead of from zenoh). The wire order is the same for everyone: each
node's stream is a subsequence of the wire's. A node the arbiter sends nothing is not
woken, and in lockstep the arbiter waits for the answers of the nodes it delivered to only.

Flag bits (``FLAG_*``) are the same in both directions. The packers do not validate CAN
rules (that is the wire model's job, so a bad frame gets a counted rejection, never an
exception in the arbiter); the unpackers raise :class:`hil.WireFormatError` on anything
that is not a well-formed message.

The hot paths (:func:`pack_tx_frame`, :meth:`TxBatch.unpack`, :func:`pack_rx_batch`,
:func:`iter_rx_records`) work on tuples and the wire model's own :class:`Frame`, so a frame
costs a few struct calls, not a tree of objects.
"""

from __future__ import annotations

import enum
import json
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from envsim.wire import key
from hil import WireFormatError
from hil.vcan.wire_model import Delivery, FaultRule, Frame

__all__ = [
    "FLAG_BRS",
    "FLAG_ERROR",
    "FLAG_ESI",
    "FLAG_EXTENDED",
    "FLAG_FD",
    "FLAG_REMOTE",
    "KIND_BARRIER",
    "KIND_BUNDLE",
    "KIND_EVENT",
    "KIND_IDLE",
    "KIND_RX",
    "KIND_SUBSCRIBE",
    "KIND_TX",
    "KIND_TX_AT",
    "KIND_WANT_TIME",
    "NEVER_NS",
    "ROUTES",
    "ROUTE_ALL",
    "ROUTE_OWN",
    "SCHEMA_VERSION",
    "Barrier",
    "BusEvent",
    "CanFilter",
    "EventKind",
    "Idle",
    "Mode",
    "RxBatch",
    "RxRecord",
    "Subscribe",
    "TxBatch",
    "WantTime",
    "arbiter_token_key",
    "arbiter_token_wildcard",
    "bundle_all",
    "fault_key",
    "filters_from_python_can",
    "filters_match",
    "frame_flags",
    "iter_bundle",
    "iter_rx_records",
    "iter_unbundled",
    "local_key",
    "log_key",
    "node_rx_key",
    "node_token_key",
    "node_token_wildcard",
    "pack_bundle",
    "pack_fault_rule",
    "pack_pause",
    "pack_rx_batch",
    "pack_stats",
    "pack_tx_at",
    "pack_tx_frame",
    "parse_node_token",
    "pause_key",
    "rx_key",
    "stats_key",
    "tx_key",
    "tx_wildcard",
    "unpack_fault_rule",
    "unpack_pause",
    "unpack_stats",
    "unpack_tx_at",
]

SCHEMA_VERSION = 2  # of the binary messages (2: BusEvent carries origin_ns)
PAUSE_SCHEMA = 1  # of the JSON pause notice

KIND_TX = 1
KIND_RX = 2
KIND_EVENT = 3
KIND_BARRIER = 4
KIND_TX_AT = 5  # lockstep: one frame with the bus time it is to enter arbitration
KIND_IDLE = 6  # lockstep: "I have handled every delivery before seq, and promise …"
KIND_SUBSCRIBE = 7  # "own" route: what this node takes from the wire
KIND_BUNDLE = 8  # several messages in one (a node's answers and Idle; a frame's log)
KIND_WANT_TIME = 9  # lockstep, "own" route: "send me a TIME event once the bus reaches t"

ROUTE_ALL = "all"  # the node reads the bus's rx stream (every delivery)
ROUTE_OWN = "own"  # the node reads its own stream (what its filters pass)
ROUTES = (ROUTE_ALL, ROUTE_OWN)

NEVER_NS = 2**63 - 1  # an Idle promise of "nothing unprompted, ever"

FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_FD = 0x04
FLAG_BRS = 0x08
FLAG_ESI = 0x10
FLAG_ERROR = 0x20
_FLAGS_KNOWN = 0x3F

DLC_NOT_GIVEN = 0xFF
MAX_RX_BATCH = 1024  # deliveries per RxBatch message: bounds message size (~100 kB)

_HEAD = struct.Struct("<BBH")  # kind, version, count
_TX_REC = struct.Struct("<IBBB")  # arbitration_id, flags, dlc, data_length
_RX_REC = struct.Struct("<QqqHHIBBB")  # seq, t_start, t_end, sender, to, id, flags, dlc, len
# kind, version, event, node_id, bus_time, br, dbr, mode, origin
_EVENT = struct.Struct("<BBBHqIIBq")
_BARRIER = struct.Struct("<BBI")  # kind, version, token
_TX_AT = struct.Struct("<BBqIBBB")  # kind, version, at_ns, arbitration_id, flags, dlc, len
_IDLE = struct.Struct("<BBQq")  # kind, version, next_seq, promise_ns
_SUBSCRIBE = struct.Struct("<BBBH")  # kind, version, flags, filter count
_WANT_TIME = struct.Struct("<BBq")  # kind, version, bus_time_ns
_FILTER = struct.Struct("<IIB")  # can_id, can_mask, extended (0 no, 1 yes, 2 either)
_PART = struct.Struct("<H")  # bundle: length of the next message
SUB_RECEIVE_OWN = 0x01
SUB_WANT_TIME = 0x02
SUB_WANT_TICKS = 0x04
SUB_TIME_ON_REQUEST = 0x08


# -- keys -----------------------------------------------------------------------------------


def tx_key(run: str, channel: str, node: str) -> str:
    """Key a node publishes its :class:`TxBatch` messages on."""
    return key(run, "can", channel, "tx", node)


def tx_wildcard(run: str, channel: str) -> str:
    """Key expression the arbiter subscribes to for every node's transmissions."""
    return key(run, "can", channel, "tx", "*")


def rx_key(run: str, channel: str) -> str:
    """Key of the arbiter's ordered stream of :class:`RxBatch` and :class:`BusEvent`."""
    return key(run, "can", channel, "rx")


def node_rx_key(run: str, channel: str, node: str, session_id: str) -> str:
    """Key of one node's own stream (the ``own`` route; see the module docstring)."""
    return key(run, "can", channel, "rx", node, session_id)


def log_key(run: str, channel: str) -> str:
    """Key of the bus's record of every delivery and event, for recorders."""
    return key(run, "can", channel, "log")


def node_token_key(run: str, channel: str, node: str, session_id: str,
                   route: str = ROUTE_ALL) -> str:
    """Liveliness token of an attached node; ``session_id`` (the zenoh session id) tells
    apart two processes that claim the same node name; ``route`` is where it reads."""
    if route not in ROUTES:
        raise WireFormatError(f"route must be one of {ROUTES}, got {route!r}")
    return key(run, "can", channel, "node", node, session_id, route)


def node_token_wildcard(run: str, channel: str) -> str:
    """Key expression matching every node token of a bus."""
    return key(run, "can", channel, "node", "*", "*", "*")


def parse_node_token(key_expr: str) -> tuple[str, str, str]:
    """(node, session id, route) of a node token key."""
    node, session_id, route = key_expr.split("/")[-3:]
    return node, session_id, route


def arbiter_token_key(run: str, channel: str) -> str:
    """Liveliness token the arbiter holds while it serves ``channel``."""
    return key(run, "can", channel, "arbiter")


def arbiter_token_wildcard(run: str) -> str:
    """Key expression matching the arbiter tokens of every channel of a run."""
    return key(run, "can", "*", "arbiter")


def stats_key(run: str, channel: str) -> str:
    """Key of the bus statistics (JSON, see :func:`pack_stats`)."""
    return key(run, "can", channel, "stats")


def fault_key(run: str, channel: str) -> str:
    """Key the arbiter takes fault rules on (see :func:`pack_fault_rule`)."""
    return key(run, "can", channel, "fault")


def local_key(run: str, channel: str) -> str:
    """Key of the queryable that gives the address of the bus's local link (the arbiter's
    Unix socket for nodes on its host, see :mod:`hil.vcan.local`)."""
    return key(run, "can", channel, "local")


def pause_key(run: str, channel: str) -> str:
    """Key on which the bench tells a lockstep arbiter that it has stopped (SIGSTOP) or
    continued one of the bus's nodes (see :func:`pack_pause`)."""
    return key(run, "can", channel, "pause")


def pack_pause(node: str, paused: bool) -> bytes:
    """``{"schema": 1, "node": …, "paused": …}`` as JSON: a stopped node answers nothing, so
    the arbiter neither waits for its answers nor holds the wire to its last promise until
    it goes on."""
    return json.dumps({"schema": PAUSE_SCHEMA, "node": node, "paused": paused}).encode()


def unpack_pause(payload: bytes) -> tuple[str, bool]:
    """Decode :func:`pack_pause`'s JSON; raises :class:`hil.WireFormatError` otherwise."""
    try:
        d = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise WireFormatError(f"pause notice is not JSON: {exc}") from None
    if not (isinstance(d, dict) and d.get("schema") == PAUSE_SCHEMA
            and isinstance(d.get("node"), str) and d["node"]
            and isinstance(d.get("paused"), bool)):
        raise WireFormatError(f'pause notice needs {{"schema": {PAUSE_SCHEMA}, '
                              '"node": <name>, "paused": true|false}')
    return d["node"], d["paused"]


# -- helpers --------------------------------------------------------------------------------


def frame_flags(
    *,
    is_extended: bool = False,
    is_remote: bool = False,
    is_fd: bool = False,
    bitrate_switch: bool = False,
    error_state_indicator: bool = False,
    is_error_frame: bool = False,
) -> int:
    """The ``FLAG_*`` byte for a frame's booleans."""
    return (
        (FLAG_EXTENDED if is_extended else 0)
        | (FLAG_REMOTE if is_remote else 0)
        | (FLAG_FD if is_fd else 0)
        | (FLAG_BRS if bitrate_switch else 0)
        | (FLAG_ESI if error_state_indicator else 0)
        | (FLAG_ERROR if is_error_frame else 0)
    )


def _frame_from(ident: int, flags: int, dlc: int, data: bytes) -> Frame:
    return Frame(
        ident,
        data,
        None if dlc == DLC_NOT_GIVEN else dlc,
        bool(flags & FLAG_EXTENDED),
        bool(flags & FLAG_REMOTE),
        bool(flags & FLAG_FD),
        bool(flags & FLAG_BRS),
        bool(flags & FLAG_ESI),
        bool(flags & FLAG_ERROR),
    )


def _flags_of(frame: Frame) -> int:
    return frame_flags(
        is_extended=frame.is_extended,
        is_remote=frame.is_remote,
        is_fd=frame.is_fd,
        bitrate_switch=frame.bitrate_switch,
        error_state_indicator=frame.error_state_indicator,
        is_error_frame=frame.is_error_frame,
    )


# -- node → arbiter -------------------------------------------------------------------------


def pack_tx_frame(arbitration_id: int, flags: int, dlc: int, data: bytes) -> bytes:
    """A one-frame :class:`TxBatch` payload (the plugin's per-``send()`` fast path).

    ``dlc`` is the payload length in bytes as python-can's ``Message.dlc`` (0–255 packable;
    the arbiter decides what is valid). Raises ``struct.error`` only for values that do not
    fit the field widths (id ≥ 2³², dlc or data longer than 255).
    """
    return (
        _HEAD.pack(KIND_TX, SCHEMA_VERSION, 1)
        + _TX_REC.pack(arbitration_id, flags, dlc, len(data))
        + data
    )


@dataclass(frozen=True)
class TxBatch:
    """Frames one node hands to the arbiter, in the node's transmit order."""

    KIND: ClassVar[int] = KIND_TX
    frames: tuple[Frame, ...]

    def pack(self) -> bytes:
        """Encode (layout in the module docstring)."""
        parts = [_HEAD.pack(KIND_TX, SCHEMA_VERSION, len(self.frames))]
        for f in self.frames:
            dlc = DLC_NOT_GIVEN if f.dlc is None else f.dlc
            parts.append(_TX_REC.pack(f.arbitration_id, _flags_of(f), dlc, len(f.data)))
            parts.append(bytes(f.data))
        return b"".join(parts)

    @classmethod
    def unpack(cls, payload: bytes) -> TxBatch:
        """Decode; raises :class:`hil.WireFormatError` on any malformed payload."""
        try:
            kind, version, count = _HEAD.unpack_from(payload, 0)
        except struct.error:
            raise WireFormatError(f"TxBatch header needs 4 bytes, got {len(payload)}") from None
        if kind != KIND_TX or version != SCHEMA_VERSION:
            raise WireFormatError(
                f"expected TxBatch (kind {KIND_TX}, schema {SCHEMA_VERSION}), "
                f"got kind {kind}, schema {version}"
            )
        frames: list[Frame] = []
        offset = _HEAD.size
        rec = _TX_REC
        size = rec.size
        end = len(payload)
        for _ in range(count):
            if offset + size > end:
                raise WireFormatError("TxBatch truncated in a frame header")
            ident, flags, dlc, length = rec.unpack_from(payload, offset)
            offset += size
            if flags & ~_FLAGS_KNOWN:
                raise WireFormatError(f"TxBatch frame has unknown flag bits 0x{flags:02X}")
            if offset + length > end:
                raise WireFormatError("TxBatch truncated in frame data")
            frames.append(_frame_from(ident, flags, dlc, payload[offset : offset + length]))
            offset += length
        if offset != end:
            raise WireFormatError(f"TxBatch has {end - offset} trailing bytes")
        return cls(tuple(frames))


def pack_tx_at(at_ns: int, arbitration_id: int, flags: int, dlc: int, data: bytes) -> bytes:
    """One frame that enters arbitration at bus time ``at_ns`` (lockstep: as SO_TXTIME;
    realtime: the bus time of the send).

    Layout: ``u8 kind (5), u8 version, i64 at_ns, u32 id, u8 flags, u8 dlc, u8 len, data``.
    """
    return _TX_AT.pack(KIND_TX_AT, SCHEMA_VERSION, at_ns, arbitration_id, flags, dlc,
                       len(data)) + data


def unpack_tx_at(payload: bytes) -> tuple[int, Frame]:
    """Decode :func:`pack_tx_at`; raises :class:`hil.WireFormatError` when malformed."""
    try:
        kind, version, at_ns, ident, flags, dlc, length = _TX_AT.unpack_from(payload, 0)
    except struct.error:
        raise WireFormatError(f"TxAt needs {_TX_AT.size} bytes, got {len(payload)}") from None
    if kind != KIND_TX_AT or version != SCHEMA_VERSION:
        raise WireFormatError(f"expected TxAt (kind {KIND_TX_AT}), got kind {kind} v{version}")
    if flags & ~_FLAGS_KNOWN:
        raise WireFormatError(f"TxAt frame has unknown flag bits 0x{flags:02X}")
    if len(payload) != _TX_AT.size + length or at_ns < 0:
        raise WireFormatError("TxAt length or time does not add up")
    return at_ns, _frame_from(ident, flags, dlc, payload[_TX_AT.size:])


def _unpack_fixed(payload: bytes, st: struct.Struct, kind: int, name: str) -> tuple[Any, ...]:
    """The fields after ``kind, version`` of a fixed-size message; raises
    :class:`hil.WireFormatError` for a wrong length, kind or schema version."""
    if len(payload) != st.size:
        raise WireFormatError(f"{name} is {st.size} bytes, got {len(payload)}")
    got_kind, version, *fields = st.unpack(payload)
    if got_kind != kind or version != SCHEMA_VERSION:
        raise WireFormatError(f"expected {name} (kind {kind}, schema {SCHEMA_VERSION}), "
                              f"got kind {got_kind}, schema {version}")
    return tuple(fields)


@dataclass(frozen=True)
class Idle:
    """Lockstep: a node has handled every delivery with seq < ``next_seq`` and is waiting.

    ``promise_ns``: until a new delivery reaches it, the node sends nothing that enters the
    wire before this bus time (:data:`NEVER_NS`: nothing at all). The arbiter commits the
    wire only up to the smallest promise of nodes that are all caught up.
    """

    KIND: ClassVar[int] = KIND_IDLE
    next_seq: int
    promise_ns: int = NEVER_NS

    def pack(self) -> bytes:
        """Encode: ``u8 kind (6), u8 version, u64 next_seq, i64 promise_ns``."""
        return _IDLE.pack(KIND_IDLE, SCHEMA_VERSION, self.next_seq, self.promise_ns)

    @classmethod
    def unpack(cls, payload: bytes) -> Idle:
        """Decode; raises :class:`hil.WireFormatError` on a malformed payload."""
        next_seq, promise = _unpack_fixed(payload, _IDLE, KIND_IDLE, "Idle")
        return cls(next_seq, promise)


CanFilter = tuple[int, int, int]
"""(can_id, can_mask, extended) with extended 0 (standard only), 1 (extended only), 2 (both)."""


def filters_from_python_can(filters: Sequence[Any] | None
                            ) -> tuple[CanFilter, ...] | None:
    """python-can's filter dicts as :data:`CanFilter` tuples; None (or empty): every frame.

    Returns None also for filters that do not fit the wire's fields (the node then takes
    everything and filters on its own, which is never wrong).
    """
    if not filters:
        return None
    out: list[CanFilter] = []
    for f in filters:
        try:
            can_id, can_mask = int(f["can_id"]), int(f["can_mask"])
        except (KeyError, TypeError, ValueError):
            return None
        if not (0 <= can_id < 2**32 and 0 <= can_mask < 2**32):
            return None
        ext = 2 if "extended" not in f else int(bool(f["extended"]))
        out.append((can_id, can_mask, ext))
    return tuple(out)


def filters_match(filters: tuple[CanFilter, ...] | None, arbitration_id: int,
                  is_extended: bool) -> bool:
    """python-can's matching rule (``BusABC._matches_filters``) on :data:`CanFilter`s."""
    if filters is None:
        return True
    for can_id, can_mask, ext in filters:
        if ext != 2 and ext != is_extended:
            continue
        if (can_id ^ arbitration_id) & can_mask == 0:
            return True
    return False


@dataclass(frozen=True)
class Subscribe:
    """"Own" route: what this node takes from the wire (node → arbiter, on its tx key).

    ``filters`` None: every frame. Error frames always pass, as SocketCAN's error mask
    lets them. ``want_time``: also send me the lockstep ``TIME`` events — with
    ``time_on_request``, only those I ask for (:class:`WantTime`); ``want_ticks``: and the
    world's ticks as ``TICK`` events (lockstep).
    """

    KIND: ClassVar[int] = KIND_SUBSCRIBE
    filters: tuple[CanFilter, ...] | None = None
    receive_own: bool = False
    want_time: bool = False
    want_ticks: bool = False
    time_on_request: bool = False

    def pack(self) -> bytes:
        """Encode: ``u8 kind (7), u8 version, u8 flags, u16 count``, then per filter
        ``u32 can_id, u32 can_mask, u8 extended``."""
        filters = self.filters or ()
        flags = ((SUB_RECEIVE_OWN if self.receive_own else 0)
                 | (SUB_WANT_TIME if self.want_time else 0)
                 | (SUB_WANT_TICKS if self.want_ticks else 0)
                 | (SUB_TIME_ON_REQUEST if self.time_on_request else 0))
        return _SUBSCRIBE.pack(KIND_SUBSCRIBE, SCHEMA_VERSION, flags, len(filters)) + b"".join(
            _FILTER.pack(*f) for f in filters)

    @classmethod
    def unpack(cls, payload: bytes) -> Subscribe:
        """Decode; raises :class:`hil.WireFormatError` on a malformed payload."""
        try:
            kind, version, flags, count = _SUBSCRIBE.unpack_from(payload, 0)
        except struct.error:
            raise WireFormatError(f"Subscribe needs {_SUBSCRIBE.size} bytes") from None
        if kind != KIND_SUBSCRIBE or version != SCHEMA_VERSION:
            raise WireFormatError(
                f"expected Subscribe (kind {KIND_SUBSCRIBE}), got kind {kind} v{version}")
        if len(payload) != _SUBSCRIBE.size + count * _FILTER.size:
            raise WireFormatError("Subscribe length does not match its filter count")
        filters = tuple(_FILTER.unpack_from(payload, _SUBSCRIBE.size + i * _FILTER.size)
                        for i in range(count))
        if any(ext > 2 for _, _, ext in filters):
            raise WireFormatError("Subscribe filter has an unknown extended value")
        return cls(filters or None, bool(flags & SUB_RECEIVE_OWN), bool(flags & SUB_WANT_TIME),
                   bool(flags & SUB_WANT_TICKS), bool(flags & SUB_TIME_ON_REQUEST))


@dataclass(frozen=True)
class WantTime:
    """Lockstep, "own" route with ``Subscribe.time_on_request``: "send me one ``TIME``
    event once the bus reaches ``bus_time_ns``" (node → arbiter). The node sends it when it
    starts to wait for that bus time; a node that waits for none is sent no ``TIME``
    event, and so not woken by them. If the bus is there already, the event comes at once;
    :data:`NEVER_NS` withdraws the last ask (the node no longer waits).
    """

    KIND: ClassVar[int] = KIND_WANT_TIME
    bus_time_ns: int

    def pack(self) -> bytes:
        """Encode: ``u8 kind (9), u8 version, i64 bus_time_ns``."""
        return _WANT_TIME.pack(KIND_WANT_TIME, SCHEMA_VERSION, self.bus_time_ns)

    @classmethod
    def unpack(cls, payload: bytes) -> WantTime:
        """Decode; raises :class:`hil.WireFormatError` on a malformed payload."""
        (t,) = _unpack_fixed(payload, _WANT_TIME, KIND_WANT_TIME, "WantTime")
        return cls(t)


def pack_bundle(messages: Sequence[bytes]) -> bytes:
    """Several messages (node → arbiter, or the arbiter's log) as one :data:`KIND_BUNDLE`
    payload."""
    return _HEAD.pack(KIND_BUNDLE, SCHEMA_VERSION, len(messages)) + b"".join(
        _PART.pack(len(m)) + m for m in messages)


def iter_bundle(payload: bytes) -> Iterator[bytes]:
    """The messages of a bundle, in order; raises :class:`hil.WireFormatError` when it is
    malformed (possibly after yielding the messages before the defect)."""
    try:
        kind, version, count = _HEAD.unpack_from(payload, 0)
    except struct.error:
        raise WireFormatError(f"Bundle header needs 4 bytes, got {len(payload)}") from None
    if kind != KIND_BUNDLE or version != SCHEMA_VERSION:
        raise WireFormatError(f"expected Bundle (kind {KIND_BUNDLE}), got kind {kind} v{version}")
    offset, end = _HEAD.size, len(payload)
    for _ in range(count):
        if offset + _PART.size > end:
            raise WireFormatError("Bundle truncated in a length")
        (n,) = _PART.unpack_from(payload, offset)
        offset += _PART.size
        if offset + n > end:
            raise WireFormatError("Bundle truncated in a message")
        yield payload[offset:offset + n]
        offset += n
    if offset != end:
        raise WireFormatError(f"Bundle has {end - offset} trailing bytes")


BUNDLE_PART_MAX = 0xFFFF  # a bundled message's length is a u16


def bundle_all(messages: Sequence[bytes]) -> list[bytes]:
    """``messages`` as few payloads as a bundle's limits allow, in order: runs of two or
    more that fit go in one :data:`KIND_BUNDLE`, the rest as they are (the arbiter's log
    stream: a lockstep frame's deliveries and its ``TIME`` event in one sample)."""
    out: list[bytes] = []
    run: list[bytes] = []

    def close_run() -> None:
        if run:
            out.append(pack_bundle(run) if len(run) > 1 else run[0])
            run.clear()

    for m in messages:
        if len(m) > BUNDLE_PART_MAX:
            close_run()
            out.append(m)
            continue
        run.append(m)
        if len(run) == BUNDLE_PART_MAX:  # the count is a u16 too
            close_run()
    close_run()
    return out


def iter_unbundled(payload: bytes) -> Iterator[bytes]:
    """A payload's messages: a bundle's, in order, or the payload itself. Raises
    :class:`hil.WireFormatError` for a malformed bundle or one inside a bundle."""
    if payload[:1] != bytes((KIND_BUNDLE,)):
        yield payload
        return
    for part in iter_bundle(payload):
        if part[:1] == bytes((KIND_BUNDLE,)):
            raise WireFormatError("a bundle inside a bundle")
        yield part


@dataclass(frozen=True)
class Barrier:
    """"Tell me when you have taken everything I sent before this" (node → arbiter)."""

    KIND: ClassVar[int] = KIND_BARRIER
    token: int

    def pack(self) -> bytes:
        """Encode (layout in the module docstring)."""
        return _BARRIER.pack(KIND_BARRIER, SCHEMA_VERSION, self.token)

    @classmethod
    def unpack(cls, payload: bytes) -> Barrier:
        """Decode; raises :class:`hil.WireFormatError` on a malformed payload."""
        (token,) = _unpack_fixed(payload, _BARRIER, KIND_BARRIER, "Barrier")
        return cls(token)


# -- arbiter → nodes ------------------------------------------------------------------------


@dataclass(frozen=True)
class RxRecord:
    """One delivery as it travels to the nodes (node names replaced by ids)."""

    seq: int
    t_start_ns: int
    t_end_ns: int
    sender_id: int  # 0: generated by the wire (error frames)
    to_id: int  # 0: every node, the sender's echo included
    frame: Frame


def pack_rx_batch(
    deliveries: Sequence[Delivery], node_ids: dict[str, int]
) -> list[bytes]:
    """Encode deliveries (in wire order) as one or more :class:`RxBatch` payloads.

    ``node_ids`` maps node names to the ids announced in ``ATTACHED`` events. A delivery
    addressed (``to``) to a node that is no longer attached is left out; an unknown sender
    (a detached node whose last frame completed) is sent with its id if still known, else 0.
    At most :data:`MAX_RX_BATCH` deliveries go in one payload.
    """
    out: list[bytes] = []
    parts: list[bytes] = []
    n = 0
    rec = _RX_REC.pack
    get = node_ids.get
    for d in deliveries:
        to_id = 0
        if d.to is not None:
            to_id = get(d.to, 0)
            if to_id == 0:
                continue
        f = d.frame
        data = f.data
        dlc = len(data) if f.dlc is None else f.dlc
        parts.append(
            rec(d.seq, d.t_start_ns, d.t_end_ns, get(d.sender, 0), to_id, f.arbitration_id,
                _flags_of(f), dlc, len(data))
        )
        parts.append(data)
        n += 1
        if n == MAX_RX_BATCH:
            out.append(_HEAD.pack(KIND_RX, SCHEMA_VERSION, n) + b"".join(parts))
            parts, n = [], 0
    if n:
        out.append(_HEAD.pack(KIND_RX, SCHEMA_VERSION, n) + b"".join(parts))
    return out


RawRx = tuple[int, int, int, int, int, int, int, int, bytes]
"""(seq, t_start_ns, t_end_ns, sender_id, to_id, arbitration_id, flags, dlc, data)."""


def on_the_wire(records: Iterable[RawRx], last_seq: int) -> Iterator[RawRx]:
    """The frames of a bus log's records as the wire carried them, for recorders: the
    per-recipient copies of one frame (one ``seq``) once, after ``last_seq`` (the seq of
    the last frame taken from this bus's log before), and no node's own controller state
    (an error frame addressed to one node is not on the wire)."""
    last = last_seq
    for rec in records:
        seq, to, flags = rec[0], rec[4], rec[6]
        if seq == last:
            continue
        last = seq
        if flags & FLAG_ERROR and to:
            continue
        yield rec


def iter_rx_records(payload: bytes) -> Iterator[RawRx]:
    """Decode an :class:`RxBatch` payload into raw tuples (the plugin's fast path).

    Raises :class:`hil.WireFormatError` on a malformed payload (possibly after yielding
    the records before the defect).
    """
    try:
        kind, version, count = _HEAD.unpack_from(payload, 0)
    except struct.error:
        raise WireFormatError(f"RxBatch header needs 4 bytes, got {len(payload)}") from None
    if kind != KIND_RX or version != SCHEMA_VERSION:
        raise WireFormatError(
            f"expected RxBatch (kind {KIND_RX}, schema {SCHEMA_VERSION}), "
            f"got kind {kind}, schema {version}"
        )
    offset = _HEAD.size
    unpack = _RX_REC.unpack_from
    size = _RX_REC.size
    end = len(payload)
    for _ in range(count):
        if offset + size > end:
            raise WireFormatError("RxBatch truncated in a record header")
        seq, t0, t1, sender, to, ident, flags, dlc, length = unpack(payload, offset)
        offset += size
        if offset + length > end:
            raise WireFormatError("RxBatch truncated in record data")
        yield seq, t0, t1, sender, to, ident, flags, dlc, payload[offset : offset + length]
        offset += length
    if offset != end:
        raise WireFormatError(f"RxBatch has {end - offset} trailing bytes")


@dataclass(frozen=True)
class RxBatch:
    """Deliveries in wire order, as the arbiter publishes them (typed view)."""

    KIND: ClassVar[int] = KIND_RX
    records: tuple[RxRecord, ...]

    def pack(self) -> bytes:
        """Encode as one payload (any length; :func:`pack_rx_batch` splits big batches)."""
        parts = [_HEAD.pack(KIND_RX, SCHEMA_VERSION, len(self.records))]
        for r in self.records:
            f = r.frame
            dlc = len(f.data) if f.dlc is None else f.dlc
            parts.append(
                _RX_REC.pack(r.seq, r.t_start_ns, r.t_end_ns, r.sender_id, r.to_id,
                             f.arbitration_id, _flags_of(f), dlc, len(f.data))
            )
            parts.append(bytes(f.data))
        return b"".join(parts)

    @classmethod
    def unpack(cls, payload: bytes) -> RxBatch:
        """Decode; raises :class:`hil.WireFormatError` on a malformed payload."""
        records = []
        for seq, t0, t1, sender, to, ident, flags, dlc, data in iter_rx_records(payload):
            records.append(RxRecord(seq, t0, t1, sender, to, _frame_from(ident, flags, dlc, data)))
        return cls(tuple(records))


class EventKind(enum.IntEnum):
    """What a :class:`BusEvent` reports."""

    ATTACHED = 1  # node_id now names node; deliveries after this event reach it
    DETACHED = 2  # node left (token gone: shut down or died)
    REFUSED = 3  # a second process claimed a node name in use; detail = its session id
    TIME = 4  # lockstep: bus time reached bus_time_ns; every delivery up to it was sent
    BARRIER = 5  # the node's Barrier (token in detail) was reached: earlier tx all taken
    TICK = 6  # lockstep: the world's frame at bus_time_ns began; every delivery up to it sent


class Mode(enum.IntEnum):
    """How the arbiter keeps bus time."""

    REALTIME = 0  # bus time = monotonic wall time since the arbiter started
    LOCKSTEP = 1  # bus time = the sim time of the last ClockTick


@dataclass(frozen=True)
class BusEvent:
    """A control event on the ``rx`` stream, ordered with the deliveries.

    :ivar bus_time_ns: bus time when the arbiter emitted it.
    :ivar bitrate_bps: nominal bit rate of the bus (bit/s).
    :ivar data_bitrate_bps: CAN FD data-phase bit rate (bit/s), 0 when not set (FD data
        then goes at the nominal rate).
    :ivar detail: the zenoh session id of the node's process (``ATTACHED``/``REFUSED``).
    :ivar origin_ns: ``ATTACHED`` on a realtime bus: ``time.monotonic_ns()`` at bus time 0
        (the arbiter's clock, system-wide on this machine); else 0.
    """

    KIND: ClassVar[int] = KIND_EVENT
    event: EventKind
    node_id: int = 0
    node: str = ""
    bus_time_ns: int = 0
    bitrate_bps: int = 0
    data_bitrate_bps: int = 0
    mode: Mode = Mode.REALTIME
    detail: str = ""
    origin_ns: int = 0

    def pack(self) -> bytes:
        """Encode (layout in the module docstring)."""
        name = self.node.encode()
        detail = self.detail.encode()
        if len(name) > 255 or len(detail) > 255:
            raise WireFormatError("BusEvent node name and detail hold at most 255 bytes")
        return (
            _EVENT.pack(KIND_EVENT, SCHEMA_VERSION, int(self.event), self.node_id,
                        self.bus_time_ns, self.bitrate_bps, self.data_bitrate_bps,
                        int(self.mode), self.origin_ns)
            + bytes((len(name),)) + name + bytes((len(detail),)) + detail
        )

    @classmethod
    def unpack(cls, payload: bytes) -> BusEvent:
        """Decode; raises :class:`hil.WireFormatError` on a malformed payload."""
        try:
            kind, version, event, node_id, t, br, dbr, mode, origin = _EVENT.unpack_from(
                payload, 0)
            offset = _EVENT.size
            n = payload[offset]
            name = payload[offset + 1 : offset + 1 + n]
            offset += 1 + n
            m = payload[offset]
            detail = payload[offset + 1 : offset + 1 + m]
            offset += 1 + m
        except (struct.error, IndexError):
            raise WireFormatError("BusEvent truncated") from None
        if kind != KIND_EVENT or version != SCHEMA_VERSION:
            raise WireFormatError(
                f"expected BusEvent (kind {KIND_EVENT}, schema {SCHEMA_VERSION}), "
                f"got kind {kind}, schema {version}"
            )
        if offset != len(payload) or len(name) != n or len(detail) != m:
            raise WireFormatError("BusEvent length does not match its fields")
        try:
            return cls(EventKind(event), node_id, name.decode(), t, br, dbr, Mode(mode),
                       detail.decode(), origin)
        except (ValueError, UnicodeDecodeError) as exc:
            raise WireFormatError(f"BusEvent field out of range: {exc}") from None


# -- stats ----------------------------------------------------------------------------------


def pack_stats(stats: dict[str, Any]) -> bytes:
    """Encode the arbiter's stats dict as JSON with ``schema`` set."""
    return json.dumps({"schema": SCHEMA_VERSION, **stats}, separators=(",", ":")).encode()


def unpack_stats(payload: bytes) -> dict[str, Any]:
    """Decode a stats payload; raises :class:`hil.WireFormatError` if it is not ours."""
    try:
        stats = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise WireFormatError(f"stats payload is not JSON: {exc}") from None
    if not isinstance(stats, dict) or stats.get("schema") != SCHEMA_VERSION:
        raise WireFormatError(f"stats payload has no schema {SCHEMA_VERSION}")
    return stats


# -- fault injection ------------------------------------------------------------------------


def pack_fault_rule(rule: FaultRule) -> bytes:
    """Encode a :class:`~hil.vcan.wire_model.FaultRule` as JSON (times in bus ns, ids as a
    sorted list, ``babble_data`` as hex)."""
    fields = {
        "schema": SCHEMA_VERSION,
        "kind": rule.kind,
        "ids": None if rule.ids is None else sorted(rule.ids),
        "node": rule.node,
        "probability": rule.probability,
        "start_ns": rule.start_ns,
        "end_ns": rule.end_ns,
        "delay_ns": rule.delay_ns,
        "babble_id": rule.babble_id,
        "babble_data": rule.babble_data.hex(),
    }
    return json.dumps(fields, separators=(",", ":")).encode()


def unpack_fault_rule(payload: bytes) -> FaultRule:
    """Decode :func:`pack_fault_rule`'s JSON; raises :class:`hil.WireFormatError` for a payload
    that is not a valid rule (the message says which field)."""
    try:
        fields = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise WireFormatError(f"fault rule is not JSON: {exc}") from None
    if not isinstance(fields, dict) or fields.pop("schema", None) != SCHEMA_VERSION:
        raise WireFormatError(f"fault rule needs \"schema\": {SCHEMA_VERSION}")
    try:
        if fields.get("ids") is not None:
            fields["ids"] = frozenset(int(i) for i in fields["ids"])
        if "babble_data" in fields:
            fields["babble_data"] = bytes.fromhex(fields["babble_data"])
        return FaultRule(**fields)
    except (TypeError, ValueError) as exc:
        raise WireFormatError(f"fault rule rejected: {exc}") from None
