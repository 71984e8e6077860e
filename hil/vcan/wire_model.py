"""The wire of one CAN bus as a pure model: arbitration, bit timing, errors and faults.

No clock and no I/O: the caller (the arbiter process) says what time it is, in integer
nanoseconds, when it submits a frame and when it asks for deliveries. Same calls and seed
give the same deliveries, whatever the tick size the caller advances in.

How the wire behaves:

* Each node has a transmit queue ordered by the time each frame is due (FIFO among
  equal times, as Linux's ETF qdisc orders SO_TXTIME frames); only its head contends.
  When the bus goes idle, the heads ready at that instant arbitrate by
  :func:`arbitration_key` (lowest wins; equal keys: earlier submission). Losers try
  again at the next idle.
* A frame holds the bus for its exact length (:func:`frame_bits`, stuff bits and the 3-bit
  intermission included) at the nominal and data bit rates. Its delivery time ``t_end_ns``
  is the end of its intermission, so back-to-back frames tile the time line.
* A transmission is started at SOF: :meth:`WireModel.advance` to ``t`` commits every
  transmission starting before ``t`` and returns the deliveries ending at or before ``t``;
  the rest come out of later calls. Nothing is dropped for want of a tick.
  :meth:`WireModel.advance_started` returns the same deliveries as soon as their
  transmission has started (a realtime arbiter publishes them then; receivers hold each
  until its end).
* A frame is acknowledged when another attached node that is not bus-off and whose
  transceiver is on is present; else it is an ACK error and the controller retransmits it,
  as real ones do (a lone node climbs to error-passive, then stays there). Every failed
  attempt takes bus time, so no call loops without moving time forward.
* Fault confinement per node (:mod:`.confinement`); state changes reach the node as
  SocketCAN error frames (``Delivery.to`` = that node). With ``berr_reporting`` the node also
  gets one per bus error, as SocketCAN's berr-reporting option gives.

Deliveries go to every node (``to=None``: all attached nodes, the sender's echo included)
or, when some attached nodes must not see a frame (bus-off, transceiver off, a ``drop``
fault), as one delivery per recipient, with the same wire order for all.
"""

from __future__ import annotations

import enum
import heapq
import random
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import can

from hil.vcan.arbitration import arbitration_key
from hil.vcan.bits import (
    CAN_FD_LENGTHS,
    MAX_EXT_ID,
    MAX_STD_ID,
    FrameBits,
    frame_bits,
    frame_duration_ns,
    length_to_dlc,
)
from hil.vcan.confinement import (
    CAN_ERR_ACK,
    CAN_ERR_BUSERROR,
    CAN_ERR_PROT_BIT,
    CAN_ERR_PROT_FORM,
    CAN_ERR_PROT_LOC_ACK,
    CAN_ERR_PROT_LOC_ACK_DEL,
    CAN_ERR_PROT_LOC_EOF,
    CAN_ERR_PROT_TX,
    FaultConfinement,
    NodeState,
    StateChange,
    error_frame,
    state_error_frame,
)

__all__ = [
    "FAULT_KINDS",
    "Delivery",
    "FaultRule",
    "Frame",
    "SubmitStatus",
    "WireModel",
    "WireStats",
]

FAULT_KINDS = frozenset(
    {"drop", "corrupt", "delay", "duplicate", "babble", "stuck_dominant", "transceiver_off"}
)
_FRAME_FAULTS = ("drop", "corrupt", "duplicate")  # decided when a transmission starts

# Bit counts of the error machinery (ISO 11898-1), nominal rate.
_FLAG = 6  # error flag
_DELIM = 8  # error delimiter
_IFS = 3  # intermission
_SUSPEND = 8  # suspend transmission of an error-passive transmitter
_TAIL = 11  # ACK delimiter + EOF + intermission: the recessive end of every frame
_STUCK_FIRST = 14  # dominant bits tolerated after an active error flag (rule f)
_STUCK_EACH = 8  # then + 8 per further 8 dominant bits


@dataclass(frozen=True, slots=True)
class Frame:
    """One CAN frame as the wire carries it.

    ``dlc`` is the payload length in bytes, as python-can's ``Message.dlc``: classical
    0..8, FD one of 0..8, 12, 16, 20, 24, 32, 48, 64; ``None`` means ``len(data)``
    (FD: rounded up to the next valid length, padded with zero bytes). For a remote frame
    it is the requested length and ``data`` is empty. Accepted frames are delivered with
    ``dlc`` filled in and ``data`` padded to it.
    """

    arbitration_id: int
    data: bytes = b""
    dlc: int | None = None
    is_extended: bool = False
    is_remote: bool = False
    is_fd: bool = False
    bitrate_switch: bool = False
    error_state_indicator: bool = False
    is_error_frame: bool = False


@dataclass(frozen=True, slots=True)
class Delivery:
    """A frame (or wire-generated error frame) handed to nodes at ``t_end_ns``."""

    seq: int  # bus-wide, strictly increasing from 0 in wire order
    t_start_ns: int  # SOF on the wire (for state-change error frames: the change instant)
    t_end_ns: int  # end of frame: the delivery time
    sender: str  # node name; "" for frames the wire itself generates (error frames)
    frame: Frame
    to: str | None = None  # None: every node incl. the sender's echo; else only that node


class SubmitStatus(enum.Enum):
    """Outcome of :meth:`WireModel.submit`; every REJECTED_* is counted in the stats."""

    OK = "ok"
    REJECTED_UNKNOWN_NODE = "unknown_node"
    REJECTED_ID_RANGE = "id_range"
    REJECTED_DLC = "dlc"
    REJECTED_DATA_LENGTH = "data_length"
    REJECTED_FD_FLAGS = "fd_flags"  # BRS or ESI on a classical frame
    REJECTED_REMOTE_FD = "remote_fd"
    REJECTED_REMOTE_DATA = "remote_data"  # a remote frame carrying data bytes
    REJECTED_ERROR_FRAME = "error_frame"  # nodes cannot send error frames as frames
    REJECTED_QUEUE_FULL = "queue_full"
    REJECTED_MALFORMED = "malformed"  # wrong field types


@dataclass(frozen=True)
class FaultRule:
    """A fault to inject, active for ``start_ns <= t < end_ns`` (``end_ns`` None: forever).

    ``ids``/``node`` select frames by identifier and sending node (None: any); for
    ``babble`` and ``transceiver_off`` ``node`` is the faulty node (required).
    ``probability`` applies per frame for drop, corrupt, delay and duplicate.

    Kinds: ``drop`` receivers never see the frame, the sender is told it went;
    ``corrupt`` an error destroys the frame (sender TEC + 8, receivers REC + 1) and it is
    retransmitted; ``delay`` the frame waits ``delay_ns`` before entering arbitration
    (the node's queue is ordered by due time, so its later frames due sooner go first);
    ``duplicate`` receivers get it twice, as when the last EOF bit is hit (they accept,
    the sender retransmits);
    ``babble`` ``node`` sends ``babble_id``/``babble_data`` back to back (it needs not be
    attached: an unknown device); ``stuck_dominant`` the bus is held dominant: counters
    climb, transmitting nodes go bus-off, traffic resumes after ``end_ns`` and recovery;
    ``transceiver_off`` the node neither sends nor receives (its queue waits).
    """

    kind: str
    ids: frozenset[int] | None = None
    node: str | None = None
    probability: float = 1.0
    start_ns: int = 0
    end_ns: int | None = None
    delay_ns: int = 0
    babble_id: int = 0
    babble_data: bytes = b""

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(
                f"FaultRule.kind {self.kind!r} is not one of {', '.join(sorted(FAULT_KINDS))}"
            )
        if not isinstance(self.probability, (int, float)) or not 0.0 <= self.probability <= 1:
            raise ValueError(f"FaultRule.probability must be in [0, 1], got {self.probability!r}")
        if self.start_ns < 0:
            raise ValueError(f"FaultRule.start_ns must be >= 0, got {self.start_ns}")
        if self.end_ns is not None and self.end_ns <= self.start_ns:
            raise ValueError(
                f"FaultRule.end_ns ({self.end_ns}) must be after start_ns ({self.start_ns})"
            )
        if self.delay_ns < 0:
            raise ValueError(f"FaultRule.delay_ns must be >= 0, got {self.delay_ns}")
        if self.kind in ("babble", "transceiver_off") and not self.node:
            raise ValueError(f"FaultRule kind {self.kind!r} needs node='<node name>'")
        if self.kind == "babble":
            limit = MAX_EXT_ID if self.babble_id > MAX_STD_ID else MAX_STD_ID
            if not 0 <= self.babble_id <= limit:
                raise ValueError(f"FaultRule.babble_id 0x{self.babble_id:X} out of range")
            if len(self.babble_data) > 8:
                raise ValueError("FaultRule.babble_data holds at most 8 bytes")
        if self.ids is not None and not isinstance(self.ids, frozenset):
            object.__setattr__(self, "ids", frozenset(self.ids))

    def active(self, t_ns: int) -> bool:
        """Whether the rule is in force at ``t_ns``."""
        return self.start_ns <= t_ns and (self.end_ns is None or t_ns < self.end_ns)

    def matches(self, sender: str, arbitration_id: int) -> bool:
        """Whether a frame from ``sender`` with ``arbitration_id`` is selected."""
        return (self.node is None or self.node == sender) and (
            self.ids is None or arbitration_id in self.ids
        )


LOAD_SECONDS_KEPT = 300  # per-second bus load kept by WireStats (the rest: its maximum)


@dataclass
class WireStats:
    """Counters of one wire. Bits count both rates; ``busy_ns`` is the bus-busy time."""

    frames_delivered: int = 0  # transmissions that completed (incl. dropped, babble)
    frames_dropped: int = 0  # hidden from receivers by a drop fault
    frames_duplicated: int = 0
    failed_attempts: int = 0  # transmissions destroyed by an error (then retransmitted)
    error_frames: int = 0  # error frames on the wire
    state_changes: int = 0
    bits_busy: int = 0
    busy_ns: int = 0
    detach_dropped: int = 0  # queued frames discarded by detach()
    rejected: dict[str, int] = field(default_factory=dict)  # by SubmitStatus name
    # Busy ns of the last LOAD_SECONDS_KEPT seconds with traffic, and the busiest second
    # that fell out of them: a month-long run must not keep one entry per second (a soak
    # found the arbiter growing 3.4 MiB per simulated hour).
    _busy_by_second: dict[int, int] = field(default_factory=dict, repr=False)
    _max_dropped_ns: int = field(default=0, repr=False)

    def load_per_second(self) -> list[tuple[int, float]]:
        """Bus load per whole second of wire time, the last ``LOAD_SECONDS_KEPT`` seconds
        that had traffic: (second index, busy fraction 0..1)."""
        return [(s, ns / 1e9) for s, ns in sorted(self._busy_by_second.items())]

    def seconds(self) -> int:
        """Whole seconds of wire time up to the last one with traffic (the mean load's
        denominator: busy_ns / (seconds · 1 s))."""
        return max(self._busy_by_second, default=-1) + 1

    def max_load(self) -> float:
        """The busiest whole second of the whole run, as a fraction (0..1)."""
        return max(self._max_dropped_ns, *self._busy_by_second.values(), 0) / 1e9

    def _add_busy(self, a: int, b: int) -> None:
        self.busy_ns += b - a
        by = self._busy_by_second
        while a < b:
            sec = a // 1_000_000_000
            cut = min(b, (sec + 1) * 1_000_000_000)
            by[sec] = by.get(sec, 0) + cut - a
            a = cut
        while len(by) > LOAD_SECONDS_KEPT:
            self._max_dropped_ns = max(self._max_dropped_ns, by.pop(min(by)))


class _Pending:
    __slots__ = ("duplicated", "dur_ns", "fb", "frame", "key", "order", "ready_ns")

    def __init__(self, frame: Frame, ready_ns: int, order: int, key: int, fb: FrameBits,
                 dur_ns: int) -> None:
        self.frame = frame
        self.ready_ns = ready_ns
        self.order = order
        self.key = key
        self.fb = fb
        self.dur_ns = dur_ns
        self.duplicated = False  # a duplicate fault hits a frame once, not each retry


class _Node:
    __slots__ = ("attached", "babble", "fc", "name", "queue", "suspend_until", "xcvr_off")

    def __init__(self, name: str, attached: bool) -> None:
        self.name = name
        self.attached = attached
        self.queue: deque[_Pending] = deque()
        self.fc = FaultConfinement()
        self.suspend_until = 0
        self.babble: list[tuple[FaultRule, _Pending]] = []
        self.xcvr_off: list[FaultRule] = []


class _Stuck:
    """Progress through one stuck_dominant window."""

    __slots__ = ("applied", "begun", "end", "processed", "rule", "start", "start_eff")

    def __init__(self, rule: FaultRule) -> None:
        self.rule = rule
        self.start = rule.start_ns
        self.end = rule.end_ns
        self.begun = False
        self.start_eff = rule.start_ns  # when the bus actually stuck (not mid-frame)
        self.processed = 0  # ns up to which the window's bus time is accounted
        self.applied: dict[str, int] = {}  # dominant sequences counted per node


class WireModel:
    """One CAN bus. Time is given by the caller in integer ns and never goes backwards."""

    def __init__(
        self,
        *,
        bitrate: int = 1_000_000,
        data_bitrate: int | None = None,
        seed: int = 0,
        berr_reporting: bool = False,
        tx_queue_limit: int | None = None,
    ) -> None:
        """``bitrate``/``data_bitrate`` in bit/s (data rate for FD frames with BRS;
        defaults to ``bitrate``). ``seed`` drives probabilistic faults. ``berr_reporting``:
        an error frame to the affected nodes for every bus error, not only state changes.
        ``tx_queue_limit``: frames a node may have queued (None: unlimited).
        """
        if bitrate <= 0:
            raise ValueError(f"bitrate must be a positive bit/s value, got {bitrate}")
        if data_bitrate is not None and data_bitrate <= 0:
            raise ValueError(f"data_bitrate must be a positive bit/s value, got {data_bitrate}")
        if tx_queue_limit is not None and tx_queue_limit < 1:
            raise ValueError(f"tx_queue_limit must be >= 1 or None, got {tx_queue_limit}")
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate
        self.berr_reporting = berr_reporting
        self.tx_queue_limit = tx_queue_limit
        self._rng = random.Random(seed)
        self._nodes: dict[str, _Node] = {}  # attached nodes and phantom babblers
        self._order = 0  # submission counter: tie-break among equal keys
        self._now = 0  # last advance() time
        self._bus_free = 0  # bus idle from here
        self._idle_from = 0  # recessive from here (bus-off recovery counting)
        self._idle_credited = 0  # recessive bits since _idle_from already counted
        self._heap: list[tuple[int, int, int, str, Frame, str | None]] = []
        self._heap_n = 0
        self._seq = 0
        self._rules: list[FaultRule] = []
        self._frame_rules: list[FaultRule] = []
        self._delay_rules: list[FaultRule] = []
        self._stuck: list[_Stuck] = []
        self._logged_once: set[int] = set()  # id() of window rules already logged
        self.fault_log: list[dict[str, object]] = []
        self.stats = WireStats()

    # -- public API -------------------------------------------------------------------------

    @property
    def now_ns(self) -> int:
        """Time of the last :meth:`advance`."""
        return self._now

    def attach(self, node: str) -> None:
        """Connect a node (error-active, empty queue). Attaching twice changes nothing."""
        n = self._nodes.get(node)
        if n is None:
            n = _Node(node, attached=True)
            self._nodes[node] = n
            self._bind_rules(n)
        elif not n.attached:  # was a phantom babbler: now a real node
            n.attached = True

    def detach(self, node: str) -> None:
        """Disconnect a node and discard its queued frames; a frame on the wire completes."""
        n = self._nodes.get(node)
        if n is None or not n.attached:
            return
        self.stats.detach_dropped += len(n.queue)
        del self._nodes[node]
        if any(r.kind == "babble" and r.node == node for r in self._rules):
            self._nodes[node] = ph = _Node(node, attached=False)  # the fault outlives it
            self._bind_rules(ph)

    def submit(self, node: str, frame: Frame, t_ns: int) -> SubmitStatus:
        """Queue ``frame`` from ``node`` at time ``t_ns`` (clamped to the last advance).

        Never raises: a malformed frame returns a REJECTED_* status, counted in
        ``stats.rejected``.
        """
        try:
            status, pend = self._accept(node, frame, t_ns)
        except (TypeError, ValueError, AttributeError):
            status, pend = SubmitStatus.REJECTED_MALFORMED, None
        if pend is None:
            r = self.stats.rejected
            r[status.name] = r.get(status.name, 0) + 1
            return status
        q = self._nodes[node].queue
        if q and q[-1].ready_ns > pend.ready_ns:
            # Ordered by ready time, FIFO among equals (SO_TXTIME / Linux's ETF qdisc): a
            # frame due now does not wait behind one scheduled for later. Only heads not yet
            # ready can be passed, so no frame on the wire is ever overtaken.
            i = len(q)
            while i > 0 and q[i - 1].ready_ns > pend.ready_ns:
                i -= 1
            q.insert(i, pend)
        else:
            q.append(pend)
        return SubmitStatus.OK

    def advance(self, t_ns: int) -> list[Delivery]:
        """Run the wire to ``t_ns``; return every delivery with ``t_end_ns <= t_ns``.

        Deliveries come in wire order with consecutive ``seq``. Raises ValueError if
        ``t_ns`` is before the previous call's.
        """
        return self._advance(t_ns, t_ns)

    def advance_started(self, t_ns: int) -> list[Delivery]:
        """Run the wire to ``t_ns`` like :meth:`advance`, but return every delivery already
        decided: those of the transmissions that began before ``t_ns`` (decided at their
        SOF, see the module docstring), also those that end later.

        The same deliveries as :meth:`advance` gives, in the same order with the same
        ``seq``, only sooner: a realtime arbiter publishes a frame as it starts and each
        receiver holds it until its ``t_end_ns``. Mix the two calls only in that order of
        time (what one returned, the other never returns again).
        """
        return self._advance(t_ns, None)

    def _advance(self, t_ns: int, ends_by: int | None) -> list[Delivery]:
        """Run to ``t_ns``; pop the deliveries ending by ``ends_by`` (None: all decided)."""
        if t_ns < self._now:
            raise ValueError(f"time went backwards: advance to {t_ns} after {self._now}")
        self._run(t_ns)
        self._now = t_ns
        self._log_windows(t_ns)
        out: list[Delivery] = []
        heap = self._heap
        while heap and (ends_by is None or heap[0][0] <= ends_by):
            t_end, _, t_start, sender, frame, to = heapq.heappop(heap)
            out.append(Delivery(self._seq, t_start, t_end, sender, frame, to))
            self._seq += 1
        return out

    def next_event_ns(self) -> int | None:
        """When to call :meth:`advance` next, if nothing new is submitted.

        The earliest ``t_end_ns`` of a pending delivery; else the end of the wire's next
        transmission, a bus-off recovery, or a stuck-bus step: never later than the next
        delivery (when that step turns out to deliver nothing, e.g. a lone node's failed
        retry, ask again after advancing). None when the wire has nothing left to do.
        """
        if self._heap:
            return self._heap[0][0]
        return self._next_wire_event(at_start=False)

    def next_start_ns(self) -> int | None:
        """When to call :meth:`advance_started` next, if nothing new is submitted: at once
        (the last call's time) if a delivery is decided; else the start of the wire's next
        transmission, a bus-off recovery, or a stuck-bus step. Advance to just past it:
        a transmission that starts at ``t`` is decided by ``advance_started(t + 1)``.
        None when the wire has nothing left to do.
        """
        if self._heap:
            return self._now
        return self._next_wire_event(at_start=True)

    def _next_wire_event(self, *, at_start: bool) -> int | None:
        best: int | None = None

        def consider(t: int | None) -> None:
            nonlocal best
            if t is not None and (best is None or t < best):
                best = t

        stuck = self._current_stuck()
        if stuck is not None and stuck.begun:
            consider(self._stuck_next_step(stuck))
        else:
            if stuck is not None:
                consider(max(stuck.start, self._bus_free))
            s, contenders = self._next_transmission()
            if s is not None:
                if at_start:
                    consider(s)
                else:
                    _, pend, _ = min(contenders, key=lambda c: (c[1].key, c[1].order))
                    dup = any(r.kind == "duplicate" for r in self._frame_rules)
                    consider(s + pend.dur_ns - (self._bits_ns(4) if dup else 0))
            for n in self._nodes.values():
                if n.attached and n.fc.state is NodeState.BUS_OFF:
                    consider(self._recovery_time(n))
        if best is not None:
            best = max(best, self._now)
        return best

    def node_counters(self, node: str) -> tuple[NodeState, int, int]:
        """(state, TEC, REC) of an attached node. Raises KeyError for an unknown node."""
        n = self._nodes.get(node)
        if n is None:
            raise KeyError(f"no node {node!r} on this wire; attached: {sorted(self._nodes)}")
        return n.fc.state, n.fc.tec, n.fc.rec

    def add_fault(self, rule: FaultRule) -> None:
        """Install a fault rule (validated when the FaultRule was built)."""
        if not isinstance(rule, FaultRule):
            raise TypeError(f"add_fault takes a FaultRule, got {type(rule).__name__}")
        self._rules.append(rule)
        if rule.kind in _FRAME_FAULTS:
            self._frame_rules.append(rule)
        elif rule.kind == "delay":
            self._delay_rules.append(rule)
        elif rule.kind == "stuck_dominant":
            self._stuck.append(_Stuck(rule))
            self._stuck.sort(key=lambda s: s.start)
        else:
            assert rule.node is not None
            n = self._nodes.get(rule.node)
            if n is None:
                if rule.kind != "babble":
                    return None  # bound when the node attaches (_bind_rules)
                n = self._nodes[rule.node] = _Node(rule.node, attached=False)
            self._bind_rule(n, rule)
        return None

    # -- submission -------------------------------------------------------------------------

    def _accept(self, node: str, f: Frame, t_ns: int) -> tuple[SubmitStatus, _Pending | None]:
        S = SubmitStatus
        n = self._nodes.get(node)
        if n is None or not n.attached:
            return S.REJECTED_UNKNOWN_NODE, None
        if f.is_error_frame:
            return S.REJECTED_ERROR_FRAME, None
        ident = f.arbitration_id
        if not isinstance(ident, int) or not 0 <= ident <= (
            MAX_EXT_ID if f.is_extended else MAX_STD_ID
        ):
            return S.REJECTED_ID_RANGE, None
        if f.is_remote and f.is_fd:
            return S.REJECTED_REMOTE_FD, None
        if not f.is_fd and (f.bitrate_switch or f.error_state_indicator):
            return S.REJECTED_FD_FLAGS, None
        data = f.data
        if type(data) is not bytes:
            data = bytes(data)
        if f.is_remote and data:
            return S.REJECTED_REMOTE_DATA, None
        if f.dlc is None:
            length = len(data)
            if length > (64 if f.is_fd else 8):
                return S.REJECTED_DATA_LENGTH, None
            if f.is_fd and length > 8:
                length = CAN_FD_LENGTHS[length_to_dlc(length, is_fd=True)]
        else:
            length = f.dlc
            if f.is_fd:
                if length not in CAN_FD_LENGTHS:
                    return S.REJECTED_DLC, None
            elif not 0 <= length <= 8:
                return S.REJECTED_DLC, None
            if len(data) > length:
                return S.REJECTED_DATA_LENGTH, None
        if self.tx_queue_limit is not None and len(n.queue) >= self.tx_queue_limit:
            return S.REJECTED_QUEUE_FULL, None
        if not f.is_remote and len(data) < length:
            data += bytes(length - len(data))
        if f.dlc != length or data is not f.data:
            f = Frame(ident, data, length, f.is_extended, f.is_remote, f.is_fd,
                      f.bitrate_switch, f.error_state_indicator, False)
        code = length if length <= 8 else length_to_dlc(length, is_fd=True)
        fb = frame_bits(ident, is_extended=f.is_extended, is_remote=f.is_remote, dlc=code,
                        data=data, is_fd=f.is_fd, bitrate_switch=f.bitrate_switch,
                        error_state_indicator=f.error_state_indicator)
        dur = frame_duration_ns(fb, self.bitrate, self.data_bitrate)
        key = arbitration_key(ident, f.is_extended, f.is_remote, f.is_fd)
        ready = max(t_ns, self._now)
        for rule in self._delay_rules:
            if rule.active(ready) and rule.matches(node, ident) and self._fires(rule):
                self._log(ready, rule, node, ident)
                ready += rule.delay_ns
                break
        self._order += 1
        return S.OK, _Pending(f, ready, self._order, key, fb, dur)

    # -- fault bookkeeping ------------------------------------------------------------------

    def _fires(self, rule: FaultRule) -> bool:
        # Draw only for true probabilities, so adding a certain rule does not shift the
        # random stream of the others.
        if rule.probability >= 1.0:
            return True
        return self._rng.random() < rule.probability

    def _log(self, t_ns: int, rule: FaultRule, node: str | None, ident: int | None) -> None:
        self.fault_log.append(
            {"t_ns": t_ns, "kind": rule.kind, "node": node, "arbitration_id": ident}
        )

    def _bind_rules(self, n: _Node) -> None:
        for rule in self._rules:
            if rule.node == n.name and rule.kind in ("babble", "transceiver_off"):
                self._bind_rule(n, rule)

    def _bind_rule(self, n: _Node, rule: FaultRule) -> None:
        if rule.kind == "transceiver_off":
            n.xcvr_off.append(rule)
            return
        bf = Frame(rule.babble_id, rule.babble_data, len(rule.babble_data),
                   is_extended=rule.babble_id > MAX_STD_ID)
        fb = frame_bits(bf.arbitration_id, is_extended=bf.is_extended, is_remote=False,
                        dlc=len(bf.data), data=bf.data)
        key = arbitration_key(bf.arbitration_id, bf.is_extended, False)
        # order -1: the babbler's frame precedes anything it has queued
        n.babble.append((rule, _Pending(bf, rule.start_ns, -1, key, fb,
                                        frame_duration_ns(fb, self.bitrate))))

    def _log_windows(self, t_ns: int) -> None:
        for rule in self._rules:
            if (rule.kind == "transceiver_off" and id(rule) not in self._logged_once
                    and rule.start_ns <= t_ns):
                self._logged_once.add(id(rule))
                self._log(rule.start_ns, rule, rule.node, None)

    def _xcvr_off(self, n: _Node, t: int) -> bool:
        return any(r.active(t) for r in n.xcvr_off)

    # -- time helpers -----------------------------------------------------------------------

    def _bits_ns(self, nbits: int) -> int:
        return (nbits * 1_000_000_000 + self.bitrate // 2) // self.bitrate

    def _bits_ns_ceil(self, nbits: int) -> int:
        # Ceiling, so that at this instant _idle_until's floor count has reached nbits.
        return -(-nbits * 1_000_000_000 // self.bitrate)

    def _recovery_time(self, n: _Node) -> int:
        need = n.fc.recessive_bits_to_recover()
        return self._idle_from + self._bits_ns_ceil(self._idle_credited + need)

    def _idle_until(self, t: int) -> None:
        """Credit the recessive idle time up to ``t`` to bus-off nodes (recovery)."""
        if t <= self._idle_from:
            return
        elapsed = (t - self._idle_from) * self.bitrate // 1_000_000_000
        avail = elapsed - self._idle_credited
        if avail <= 0:
            return
        for n in [m for m in self._nodes.values() if m.fc.state is NodeState.BUS_OFF]:
            if self._xcvr_off(n, t):
                continue
            need = n.fc.recessive_bits_to_recover()
            if need <= avail:
                t_rec = self._idle_from + self._bits_ns_ceil(self._idle_credited + need)
                self._emit_state(n, n.fc.on_recessive_bits(need), t_rec)
            else:
                n.fc.on_recessive_bits(avail)
        self._idle_credited = elapsed

    # -- scheduling -------------------------------------------------------------------------

    def _earliest(self, n: _Node, t: int) -> int | None:
        """First instant ≥ ``t`` at which ``n`` may start a frame (None: never)."""
        t = max(t, n.suspend_until)
        if n.fc.state is NodeState.BUS_OFF:
            t = max(t, self._recovery_time(n))
        for _ in range(len(n.xcvr_off) + 1):  # windows may chain; each pass clears one
            blocking = [r.end_ns for r in n.xcvr_off if r.active(t)]
            if not blocking:
                return t
            if None in blocking:
                return None
            t = max(e for e in blocking if e is not None)
        return t

    def _candidate(self, n: _Node, bf: int) -> tuple[int, _Pending] | None:
        """Earliest SOF time ≥ ``bf`` for node ``n`` and the frame it would send then."""
        best: tuple[int, _Pending] | None = None
        if n.queue:
            head = n.queue[0]
            t = self._earliest(n, max(bf, head.ready_ns))
            if t is not None:
                best = (t, head)
        for rule, bp in n.babble:
            tb = self._earliest(n, max(bf, rule.start_ns))
            if tb is None or (rule.end_ns is not None and tb >= rule.end_ns):
                continue
            if best is None or tb <= best[0]:  # a babbling controller sends babble first
                best = (tb, bp)
        return best

    def _next_transmission(self) -> tuple[int | None, list[tuple[_Node, _Pending, int]]]:
        best: int | None = None
        contenders: list[tuple[_Node, _Pending, int]] = []
        bf = self._bus_free
        bus_off = NodeState.BUS_OFF
        for n in self._nodes.values():
            if n.babble or n.xcvr_off or n.fc.state is bus_off:
                c = self._candidate(n, bf)
                if c is None:
                    continue
                t, pend = c
            else:
                # The common case, _candidate and _earliest inlined (this runs for every
                # node at every wire event): no babble, no transceiver windows, not bus-off.
                q = n.queue
                if not q:
                    continue
                pend = q[0]
                t = max(bf, pend.ready_ns, n.suspend_until)
            if best is None or t < best:
                best = t
                contenders = [(n, pend, t)]
            elif t == best:
                contenders.append((n, pend, t))
        return best, contenders

    def _current_stuck(self) -> _Stuck | None:
        """The first stuck window not finished by the time the bus is free."""
        while self._stuck:
            st = self._stuck[0]
            if st.end is not None and st.end <= max(self._bus_free, st.start) and not st.begun:
                self._stuck.pop(0)  # entirely in the past when it was added
                continue
            return st
        return None

    # -- the simulation loop ----------------------------------------------------------------

    def _run(self, T: int) -> None:
        while True:
            st = self._current_stuck()
            a: int | None = None
            if st is not None:
                a = st.start_eff if st.begun else max(st.start, self._bus_free)
                if a < T and (st.begun or a <= self._bus_free):
                    if not self._process_stuck(st, T):
                        return
                    continue
            s, contenders = self._next_transmission()
            if a is not None and a < T and (s is None or a <= s):
                self._idle_until(a)  # the bus sticks before anyone starts
                self._bus_free = a
                continue
            if s is None or s >= T:
                self._idle_until(T)
                return
            self._idle_until(s)
            self._transmit(s, contenders, a)

    def _transmit(self, s: int, contenders: list[tuple[_Node, _Pending, int]],
                  stuck_at: int | None) -> None:
        n, pend, _ = min(contenders, key=lambda c: (c[1].key, c[1].order))
        frame = pend.frame
        end = s + pend.dur_ns
        nodes = self._nodes
        bus_off = [m for m in nodes.values() if m.fc.state is NodeState.BUS_OFF]
        for m in bus_off:
            m.fc.on_dominant_bit()  # SOF ends the recessive run
        if stuck_at is not None and stuck_at < end:
            # The bus sticks mid-frame: the frame is lost and stays queued; the stuck
            # window's processing charges the errors.
            self.stats.failed_attempts += 1
            self._busy(s, stuck_at, (stuck_at - s) * self.bitrate // 1_000_000_000)
            self._bus_free = stuck_at
            self._idle_from, self._idle_credited = stuck_at, 0
            return
        receivers = [m for m in nodes.values()
                     if m is not n and m.attached and m.fc.state is not NodeState.BUS_OFF
                     and not (m.xcvr_off and self._xcvr_off(m, s))]
        outcome = "ok"
        rule: FaultRule | None = None
        if not receivers:
            outcome = "ack_error"
        else:
            for r in self._frame_rules:
                if (r.active(s) and r.matches(n.name, frame.arbitration_id)
                        and not (r.kind == "duplicate" and pend.duplicated)
                        and self._fires(r)):
                    outcome, rule = r.kind, r
                    break
        if pend.order == -1:
            br = next(r for r, bp in n.babble if bp is pend)
            if id(br) not in self._logged_once:
                self._logged_once.add(id(br))
                self._log(s, br, n.name, frame.arbitration_id)
        if rule is not None:
            self._log(s, rule, n.name, frame.arbitration_id)
        bits = pend.fb.nominal_bits + pend.fb.data_bits
        sender_passive = n.fc.state is NodeState.ERROR_PASSIVE
        tail = _TAIL
        if outcome in ("ok", "drop"):
            t_free = end
            recipients = [n, *receivers] if outcome == "ok" else [n]
            self._deliver(s, end, n.name, frame, recipients)
            self._pop(n, pend)
            self.stats.frames_delivered += 1
            if outcome == "drop":
                self.stats.frames_dropped += 1
            self._emit_state(n, n.fc.on_tx_success(), end)
            for m in receivers:
                if m.fc.rec:
                    self._emit_state(m, m.fc.on_rx_success(), end)
        elif outcome == "duplicate":
            # Receivers accept at the 6th EOF bit; the sender sees its last EOF bit
            # overwritten, flags the error from the first intermission bit and retries.
            t_rx = end - self._bits_ns(4)
            for m in receivers:
                self._push(s, t_rx, n.name, frame, m.name)
                if m.fc.rec:
                    self._emit_state(m, m.fc.on_rx_success(), t_rx)
            pend.duplicated = True
            self.stats.frames_duplicated += 1
            t_free = end - self._bits_ns(_IFS) + self._bits_ns(_FLAG + _DELIM + _IFS)
            bits += _FLAG + _DELIM
            self._error_attempt(n, t_free, CAN_ERR_PROT_BIT | CAN_ERR_PROT_TX,
                                CAN_ERR_PROT_LOC_EOF, s, [])
            self._emit_state(n, n.fc.on_tx_error(), t_free)
        elif outcome == "corrupt":
            # Receivers find a CRC error and flag it after the ACK delimiter.
            t_free = end - self._bits_ns(_TAIL - 1) + self._bits_ns(_FLAG + _DELIM + _IFS)
            bits += _FLAG + _DELIM + _IFS - (_TAIL - 1)
            self._error_attempt(n, t_free, CAN_ERR_PROT_FORM | CAN_ERR_PROT_TX,
                                CAN_ERR_PROT_LOC_ACK_DEL, s, receivers)
            self._emit_state(n, n.fc.on_tx_error(), t_free)
            for m in receivers:
                self._emit_state(m, m.fc.on_rx_error(), t_free)
        else:  # ack_error: flag from the ACK delimiter on
            t_free = end - self._bits_ns(_TAIL) + self._bits_ns(_FLAG + _DELIM + _IFS)
            bits += _FLAG + _DELIM + _IFS - _TAIL
            if sender_passive:
                tail = 1 + 1 + _FLAG + _DELIM + _IFS  # CRC del, ACK slot, passive flag...
            self._error_attempt(n, t_free, CAN_ERR_PROT_TX, CAN_ERR_PROT_LOC_ACK, s, [],
                                err_class=CAN_ERR_ACK)
            self._emit_state(n, n.fc.on_tx_error(ack_error=True), t_free)
        self._busy(s, t_free, bits)
        for m in bus_off:  # the frame's recessive end counts toward their recovery
            if m.fc.state is NodeState.BUS_OFF and not self._xcvr_off(m, t_free):
                self._emit_state(m, m.fc.on_recessive_bits(tail), t_free)
        if n.fc.state is NodeState.ERROR_PASSIVE:
            n.suspend_until = t_free + self._bits_ns(_SUSPEND)
        self._bus_free = t_free
        self._idle_from, self._idle_credited = t_free, 0

    def _error_attempt(self, n: _Node, t_free: int, prot_type: int, loc: int, s: int,
                       receivers: list[_Node], err_class: int = 0) -> None:
        self.stats.failed_attempts += 1
        self.stats.error_frames += 1
        if not self.berr_reporting:
            return
        for m, ptype in [(n, prot_type), *((r, prot_type & ~CAN_ERR_PROT_TX) for r in receivers)]:
            if not m.attached:
                continue
            msg = error_frame(err_class=CAN_ERR_BUSERROR | (err_class if m is n else 0),
                              prot_type=ptype, prot_location=loc, tec=m.fc.tec, rec=m.fc.rec)
            self._push(s, t_free, "", _frame_of(msg), m.name)

    def _pop(self, n: _Node, pend: _Pending) -> None:
        if pend.order != -1:
            n.queue.popleft()

    def _busy(self, a: int, b: int, bits: int) -> None:
        self.stats.bits_busy += bits
        self.stats._add_busy(a, b)

    # -- stuck bus --------------------------------------------------------------------------

    def _stuck_next_step(self, st: _Stuck) -> int | None:
        a = st.start_eff
        nxt: int | None = None
        for n in self._nodes.values():
            if self._saturated(n):
                continue
            k = st.applied.get(n.name, 0) + 1
            t = a + self._bits_ns(_STUCK_FIRST + _STUCK_EACH * (k - 1))
            if nxt is None or t < nxt:
                nxt = t
        if st.end is not None:
            t_end = st.end + self._bits_ns(_TAIL)
            if nxt is None or t_end < nxt:
                nxt = t_end
        return nxt

    def _saturated(self, n: _Node) -> bool:
        fc = n.fc
        return fc.state is NodeState.BUS_OFF or (not self._transmitting(n, self._now)
                                                 and fc.rec >= 255)

    def _transmitting(self, n: _Node, t: int) -> bool:
        if n.queue and n.queue[0].ready_ns <= t:
            return True
        return any(r.active(t) for r, _ in n.babble)

    def _process_stuck(self, st: _Stuck, T: int) -> bool:
        """Account the stuck window up to ``T``; True when it is over."""
        if not st.begun:
            a = max(st.start, self._bus_free)
            st.begun = True
            st.start_eff = a
            st.processed = a
            self._log(a, st.rule, st.rule.node, None)
            self.stats.error_frames += 1
            for n in list(self._nodes.values()):
                n.fc.on_dominant_bit()
                if n.fc.state is NodeState.BUS_OFF or self._xcvr_off(n, a):
                    continue
                if self._transmitting(n, a):
                    self._emit_state(n, n.fc.on_tx_error(), a)
                else:
                    ev = n.fc.on_rx_error()
                    ev += n.fc.on_rx_error(after_error_flag=True)
                    self._emit_state(n, ev, a)
        a = st.start_eff
        stop = T if st.end is None else min(T, st.end)
        if stop > st.processed:
            bits = (stop - st.processed) * self.bitrate // 1_000_000_000
            self._busy(st.processed, stop, bits)
            st.processed = stop
        elapsed = (stop - a) * self.bitrate // 1_000_000_000
        due = 0 if elapsed < _STUCK_FIRST else (elapsed - _STUCK_FIRST) // _STUCK_EACH + 1
        # Apply the due steps in time order across nodes, so events interleave correctly.
        first = min((st.applied.get(n.name, 0) for n in self._nodes.values()), default=due)
        for k in range(first + 1, due + 1):
            t_k = a + self._bits_ns(_STUCK_FIRST + _STUCK_EACH * (k - 1))
            busy = False
            for n in list(self._nodes.values()):
                if st.applied.get(n.name, 0) >= k:
                    continue
                st.applied[n.name] = k
                if self._xcvr_off(n, t_k) or n.fc.state is NodeState.BUS_OFF:
                    continue
                tx = self._transmitting(n, t_k)
                if not tx and n.fc.rec >= 255:
                    continue
                busy = True
                self._emit_state(n, n.fc.on_dominant_sequences(1, transmitter=tx), t_k)
            if not busy:
                for n in self._nodes.values():
                    st.applied[n.name] = max(st.applied.get(n.name, 0), due)
                break
        if st.end is None or T < st.end:
            self._bus_free = max(self._bus_free, T)
            self._idle_from, self._idle_credited = T, 0
            return False
        # Over: 11 recessive bits (delimiter and intermission) before anyone may start.
        self._stuck.remove(st)
        self._idle_from, self._idle_credited = st.end, 0
        self._bus_free = st.end + self._bits_ns(_TAIL)
        return True

    # -- output -----------------------------------------------------------------------------

    def _push(self, t_start: int, t_end: int, sender: str, frame: Frame, to: str | None) -> None:
        self._heap_n += 1
        heapq.heappush(self._heap, (t_end, self._heap_n, t_start, sender, frame, to))

    def _deliver(self, s: int, end: int, sender: str, frame: Frame,
                 recipients: Iterable[_Node]) -> None:
        rec = [m for m in recipients if m.attached]
        attached = sum(1 for m in self._nodes.values() if m.attached)
        if len(rec) == attached and attached:
            self._push(s, end, sender, frame, None)
        else:
            for m in rec:
                self._push(s, end, sender, frame, m.name)

    def _emit_state(self, n: _Node, events: list[StateChange], t: int) -> None:
        if not events:
            return
        for ev in events:
            self.stats.state_changes += 1
            if n.attached:
                msg = state_error_frame(ev, timestamp_s=t / 1e9)
                self._push(t, t, "", _frame_of(msg), n.name)


def _frame_of(msg: can.Message) -> Frame:
    """A python-can error Message as a wire Frame."""
    return Frame(msg.arbitration_id, bytes(msg.data), len(msg.data), is_error_frame=True)

