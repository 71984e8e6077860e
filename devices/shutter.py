"""The SHUTTER node: the 64-shutter bank (send) and the high-speed receive camera (messenger).

Send (ICD "Bulk transfer")
--------------------------
The flight software loads a transfer with SHU_TxSegment frames (CAN FD, 56 bytes each) and
closes it with SHU_TxEnd (length, CRC-32). The node checks completeness, length and CRC-32
and reports SHU_Status State LOADED / TransferResult OK, or IDLE and the error
(SEGMENT_MISSING, LENGTH_MISMATCH, CRC_MISMATCH). A segment with a new TransferId (or a new
length) discards a partial load; a repeated SegmentIndex overwrites. SHU_ControlCmd
START_TX (the loaded TransferId, ToggleRate_Hz 1 … 10 000, Shutters 1 … 64, Coding,
Repeat) starts the optical frames of :mod:`devices.shutter_link` ``setup_ns`` later, on the
node's own clock (its slot period in sim time carries the sail clock's drift); they reach
the world as :class:`PatternOut` records, one per optical frame, each published before its
first slot (the process wrapper turns them into ``envsim.wire.ShutterPattern``). Repeat
r > 0 sends the transfer r more times, 15 until STOP_TX. When the last slot has passed:
LOADED, OK (the transfer stays loaded). STOP_TX closes the shutters at once (ABORTED, or OK
after a whole pass with Repeat 15). CLEAR drops the loaded transfer.

Receive (messenger)
-------------------
START_RX (rate, shutters, coding of the sender) starts the on-board receiver
(:class:`devices.shutter_link.OpticalReceiver`) on what envsim delivers: receive-camera
frames (:meth:`ShutterDevice.on_rx_frames`), sample-level channel-model samples
(:meth:`~ShutterDevice.on_rx_samples`) or bit-level slot decisions
(:meth:`~ShutterDevice.on_rx_bits`). Each transfer received whole goes to the FSW as
SHU_RxSegment frames, one every 500 µs, then SHU_RxEnd with the sending sail's CRC-32; the
node numbers received transfers (+1 mod 256), and TransferResult is OK or CRC_MISMATCH
(the FSW checks the CRC itself too). Frames that never arrive intact make a transfer
OPTICAL_LOSS: when frames of another transfer come, at STOP_RX, or ``rx_loss_timeout_ns``
after the last good frame; optical frames detected but unreadable while no transfer
completes also report OPTICAL_LOSS.

Housekeeping: heartbeat and SHU_Status each second (status also right after a command or a
load closes, so the FSW need not wait a second for its ack); NMT reset; SAFE (on NMT or
3 s without FSW_Heartbeat once one was seen) closes the shutters and rejects commands with
REJECTED_STATE. Malformed frames are counted (``e2e_errors``, ``rejected``), never raised.
"""

from __future__ import annotations

import enum
import math
import struct
import zlib
from dataclasses import dataclass, field

import can
import numpy as np
from numpy.typing import NDArray

from devices.node import NS, AckResult, Checked, DeviceNode, NodeState, Out
from devices.shutter_link import (
    Coding,
    LinkConfig,
    LinkStats,
    OpticalReceiver,
    ReceivedTransfer,
    ReceiverConfig,
    ShutterLinkError,
    encode_frame,
    frame_count,
    frame_payload_bytes,
)

__all__ = [
    "Action",
    "PatternOut",
    "ShutterDatasheet",
    "ShutterDevice",
    "ShutterState",
    "TransferResult",
    "rx_segments",
    "tx_segments",
]

STATUS_OFFSET_NS = 500_000_000
HEARTBEAT_OFFSET_NS = 500_000_000  # housekeeping together, mid-frame: one lockstep round
SEGMENT_BYTES = 56
SEGMENT_GAP_NS = 500_000  # ICD pacing: at most one bulk segment every 500 µs
MAX_TRANSFER_BYTES = 65_536 * SEGMENT_BYTES
FSW_WATCHDOG_NS = 3 * NS
REPEAT_FOREVER = 15


class ShutterState(enum.IntEnum):
    """SHU_Status State."""

    IDLE = 0
    LOADING = 1
    LOADED = 2
    TRANSMITTING = 3
    RECEIVING = 4
    FAULT = 5


class TransferResult(enum.IntEnum):
    """SHU_Status TransferResult."""

    NONE = 0
    OK = 1
    CRC_MISMATCH = 2
    LENGTH_MISMATCH = 3
    SEGMENT_MISSING = 4
    ABORTED = 5
    OPTICAL_LOSS = 6


class Action(enum.IntEnum):
    """SHU_ControlCmd Action."""

    NONE = 0
    START_TX = 1
    STOP_TX = 2
    START_RX = 3
    STOP_RX = 4
    CLEAR = 5


@dataclass(frozen=True)
class ShutterDatasheet:
    """The node's hardware: the receive camera as its processing knows it (nominal, own
    clock), the delay from START_TX to the first slot, and how long a partly received
    transfer waits for its missing frames."""

    frame_rate_hz: float = 25_000.0
    exposure_s: float = 30e-6
    setup_ns: int = 1_000_000
    rx_loss_timeout_ns: int = 2 * NS


@dataclass(frozen=True)
class PatternOut:
    """One optical frame's shutter states for the world: slot m spans sim time
    [``sim_time_ns`` + m T, …), T = ``slot_period_ps``; ``slots`` (M, shutters) 0/1. No
    slots: all shutters closed from ``sim_time_ns`` on. Fields as
    ``envsim.wire.ShutterPattern``."""

    sim_time_ns: int
    slot_period_ps: int
    shutters: int
    coding: int
    transfer_id: int
    seq: int
    slots: NDArray[np.uint8] = field(repr=False)


@dataclass
class _Load:
    transfer_id: int
    length: int
    segments: dict[int, bytes] = field(default_factory=dict)


@dataclass
class _Tx:
    data: bytes
    transfer_id: int
    crc32: int
    link: LinkConfig
    frames_total: float  # math.inf for "until STOP_TX"
    start_ps: int  # sim time of slot 0, picoseconds
    slot_ps: int
    next_frame: int = 0
    next_slot: int = 0
    ends_ps: list[int] = field(default_factory=list)  # end of each emitted frame


def _segment_payload(transfer_id: int, index: int, data: bytes) -> bytes:
    chunk = data[SEGMENT_BYTES * index:SEGMENT_BYTES * (index + 1)]
    head = struct.pack("<BH", transfer_id, index) + len(data).to_bytes(3, "little") + b"\0\0"
    return head + chunk + bytes(SEGMENT_BYTES - len(chunk))


def tx_segments(data: bytes, transfer_id: int) -> list[bytes]:
    """The SHU_TxSegment payloads (64 bytes each, ICD layout) of a transfer."""
    return [_segment_payload(transfer_id, i, data)
            for i in range(-(-len(data) // SEGMENT_BYTES))]


def rx_segments(frames: list[can.Message]) -> tuple[int, int, bytes] | None:
    """(TransferId, length, bytes) from a complete run of SHU_RxSegment frames, else None."""
    parts: dict[int, bytes] = {}
    tid = length = -1
    for m in frames:
        d = bytes(m.data)
        if m.arbitration_id != ShutterDevice.RX_SEGMENT_ID or len(d) != 64:
            continue
        tid, length = d[0], int.from_bytes(d[3:6], "little")
        parts[struct.unpack_from("<H", d, 1)[0]] = d[8:]
    n = -(-length // SEGMENT_BYTES) if length > 0 else 0
    if n == 0 or any(i not in parts for i in range(n)):
        return None
    return tid, length, b"".join(parts[i] for i in range(n))[:length]


class ShutterDevice(DeviceNode):
    """Logic of the SHUTTER node (see the module docstring)."""

    NAME = "SHUTTER"
    NODE_ID = 7
    HEARTBEAT = "SHU_Heartbeat"
    CONTROL_ID = 0x0F0
    TX_SEGMENT_ID = 0x570
    TX_END_ID = 0x571
    RX_SEGMENT_ID = 0x578
    RX_END_ID = 0x579
    FSW_HEARTBEAT_ID = 0x701

    def __init__(self, *args: object, datasheet: ShutterDatasheet | None = None,
                 **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.datasheet = datasheet if datasheet is not None else ShutterDatasheet()
        self._clear_application()
        self.rx_transfers = 0  # received transfers delivered (their TransferId is this mod 256)

    def _clear_application(self) -> None:
        self.shutter_state = ShutterState.IDLE
        self.transfer_id = 0
        self.progress_b = 0
        self.result = TransferResult.NONE
        self.ack_counter = 0
        self.ack_result = AckResult.NONE
        self._load: _Load | None = None
        self._loaded: tuple[int, bytes, int] | None = None  # id, data, crc32
        self._tx: _Tx | None = None
        self._rx: OpticalReceiver | None = None
        self._rx_next_ns: int | None = None  # expected start of the next delivered camera frame
        self._rx_last_good_ns = 0
        self._rx_lost_seen = 0
        self._rx_ok_seen = 0
        self._out_free_ns = 0  # earliest time the next bulk segment may start
        self._tick_end_ns: int | None = None
        self._fsw_seen_ns: int | None = None

    # -- time ------------------------------------------------------------------------------
    def on_tick(self, sim_ns: int, frame_ns: int) -> tuple[list[Out], list[PatternOut]]:
        """A world frame starts: patterns due in it, transmit completion, receive
        timeouts, heartbeat and status."""
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
        self._tick_end_ns = sim_ns + frame_ns
        if (self._fsw_seen_ns is not None and self.state is NodeState.OPERATIONAL
                and sim_ns - self._fsw_seen_ns > FSW_WATCHDOG_NS):
            self.state = NodeState.SAFE
        patterns: list[PatternOut] = []
        if self.state is not NodeState.OPERATIONAL and self._tx is not None:
            patterns += self._stop_tx(sim_ns, TransferResult.ABORTED)
        patterns += self._emit_patterns(sim_ns)
        out = self._rx_housekeeping(sim_ns)
        out += [Out(self.heartbeat(sim_ns), sim_ns + HEARTBEAT_OFFSET_NS),
                Out(self._status(), sim_ns + STATUS_OFFSET_NS)]
        return out, patterns

    # -- CAN -------------------------------------------------------------------------------
    def on_frame(self, msg: can.Message, sim_ns: int) -> tuple[list[Out], list[PatternOut]]:
        """A frame from the bus; returns frames to send and patterns for the world."""
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
        fid = msg.arbitration_id
        if fid not in (0x000, self.CONTROL_ID, self.TX_SEGMENT_ID, self.TX_END_ID,
                       self.FSW_HEARTBEAT_ID):
            return [], []
        c = self.check(msg)
        if c is None:
            return [], []
        if fid == self.FSW_HEARTBEAT_ID:
            if c.result is AckResult.ACCEPTED:
                self._fsw_seen_ns = sim_ns
            return [], []
        if fid == 0x000:
            return [], self._on_nmt(c, sim_ns)
        if c.result is not AckResult.ACCEPTED:
            self.rejected += 1
            if fid == self.CONTROL_ID:
                self.ack_counter, self.ack_result = max(c.counter, 0), c.result
                return [Out(self._status())], []
            return [], []
        if fid == self.TX_SEGMENT_ID:
            self._on_segment(bytes(msg.data))
            return [], []
        if fid == self.TX_END_ID:
            self._on_tx_end(c)
            return [Out(self._status())], []
        self.ack_counter = c.counter
        result, patterns, outs = self._on_control(c, sim_ns)
        self.ack_result = result
        if result is not AckResult.ACCEPTED:
            self.rejected += 1
        return [*outs, Out(self._status())], patterns

    def _on_nmt(self, c: Checked, sim_ns: int) -> list[PatternOut]:
        if not self.on_nmt(c, sim_ns) or c.result is not AckResult.ACCEPTED:
            return []
        s = c.signals
        if int(s["Magic"]) != 0xA55A or int(s["TargetNodeId"]) not in (0, self.NODE_ID):
            return []
        command = int(s["Command"])
        # RESET_NODE and ENTER_SAFE close the shutters; RESET_COMMUNICATION only resets the
        # bus-side counters (DeviceNode.boot) and ENTER_OPERATIONAL changes nothing here.
        patterns = self._stop_tx(sim_ns, TransferResult.ABORTED) if command in (1, 3) else []
        if command == 1:  # RESET_NODE: the application starts afresh
            self._clear_application()
        return patterns

    def _on_segment(self, data: bytes) -> None:
        if self.state is not NodeState.OPERATIONAL or self.shutter_state in (
                ShutterState.TRANSMITTING, ShutterState.FAULT):
            self.rejected += 1
            return
        tid, index = data[0], struct.unpack_from("<H", data, 1)[0]
        length = int.from_bytes(data[3:6], "little")
        if not 1 <= length <= MAX_TRANSFER_BYTES or index >= -(-length // SEGMENT_BYTES):
            self.rejected += 1
            return
        if self._load is None or (tid, length) != (self._load.transfer_id, self._load.length):
            self._load = _Load(tid, length)  # a new transfer discards a partial one
            self._loaded = None
        self._load.segments[index] = data[8:64]
        self.transfer_id = tid
        self.progress_b = min(length, SEGMENT_BYTES * len(self._load.segments))
        if self.shutter_state is not ShutterState.RECEIVING:
            self.shutter_state = ShutterState.LOADING

    def _on_tx_end(self, c: Checked) -> None:
        tid, length, crc = (int(c.signals[k]) for k in ("TransferId", "TotalLength_B", "Crc32"))
        if self.state is not NodeState.OPERATIONAL or self.shutter_state is \
                ShutterState.TRANSMITTING:
            self.rejected += 1
            return
        load, self._load = self._load, None
        if load is None or load.transfer_id != tid:
            result = TransferResult.SEGMENT_MISSING
        elif load.length != length:
            result = TransferResult.LENGTH_MISMATCH
        elif len(load.segments) < -(-length // SEGMENT_BYTES):
            result = TransferResult.SEGMENT_MISSING
        else:
            data = b"".join(load.segments[i] for i in range(len(load.segments)))[:length]
            result = TransferResult.OK if zlib.crc32(data) == crc else \
                TransferResult.CRC_MISMATCH
            if result is TransferResult.OK:
                self._loaded = (tid, data, crc)
        self.result, self.transfer_id = result, tid
        if self.shutter_state is not ShutterState.RECEIVING:
            self.shutter_state = ShutterState.LOADED if self._loaded else ShutterState.IDLE
        self.progress_b = length if result is TransferResult.OK else 0

    def _on_control(self, c: Checked, sim_ns: int
                    ) -> tuple[AckResult, list[PatternOut], list[Out]]:
        s = c.signals
        action = int(s["Action"])
        if self.state is not NodeState.OPERATIONAL:
            return AckResult.REJECTED_STATE, [], []
        if action not in tuple(Action):
            return AckResult.REJECTED_RANGE, [], []
        act = Action(action)
        if act in (Action.START_TX, Action.START_RX):
            try:
                link = LinkConfig(int(s["ToggleRate_Hz"]), int(s["Shutters"]),
                                  Coding(int(s["Coding"])))
                rx_cfg = ReceiverConfig(link, self.datasheet.frame_rate_hz,
                                        self.datasheet.exposure_s)
            except (ShutterLinkError, ValueError):
                return AckResult.REJECTED_RANGE, [], []
            if act is Action.START_TX:
                return self._start_tx(int(s["TransferId"]), link, int(s["Repeat"]), sim_ns)
            if self.shutter_state is ShutterState.TRANSMITTING:
                return AckResult.REJECTED_STATE, [], []
            outs = self._stop_rx(sim_ns) if self._rx is not None else []
            self._rx = OpticalReceiver(rx_cfg)
            self._rx_next_ns, self._rx_lost_seen, self._rx_ok_seen = None, 0, 0
            self._rx_last_good_ns = sim_ns
            self.shutter_state = ShutterState.RECEIVING
            return AckResult.ACCEPTED, [], outs
        if act is Action.STOP_TX:
            if self._tx is None:
                return AckResult.REJECTED_STATE, [], []
            tx = self._tx
            whole = tx.frames_total == math.inf and self._done_frames(sim_ns) >= frame_count(
                len(tx.data), tx.link.shutters)
            return AckResult.ACCEPTED, self._stop_tx(
                sim_ns, TransferResult.OK if whole else TransferResult.ABORTED), []
        if act is Action.STOP_RX:
            if self._rx is None:
                return AckResult.REJECTED_STATE, [], []
            return AckResult.ACCEPTED, [], self._stop_rx(sim_ns)
        if act is Action.CLEAR:
            if self.shutter_state is ShutterState.TRANSMITTING:
                return AckResult.REJECTED_STATE, [], []
            self._loaded = self._load = None
            if self.shutter_state is not ShutterState.RECEIVING:
                self.shutter_state = ShutterState.IDLE
            return AckResult.ACCEPTED, [], []
        return AckResult.ACCEPTED, [], []  # NONE

    # -- sending ---------------------------------------------------------------------------
    def _start_tx(self, tid: int, link: LinkConfig, repeat: int, sim_ns: int
                  ) -> tuple[AckResult, list[PatternOut], list[Out]]:
        if self.shutter_state is not ShutterState.LOADED or self._loaded is None or \
                self._loaded[0] != tid:
            return AckResult.REJECTED_STATE, [], []
        _, data, crc = self._loaded
        count = frame_count(len(data), link.shutters)
        total = math.inf if repeat == REPEAT_FOREVER else float(count * (repeat + 1))
        # The slot clock runs on the sail's oscillator: a sail second is 1 + drift sim s.
        slot_ps = round(1e12 / link.toggle_rate_hz / (1.0 + self.clock.drift_ppm * 1e-6))
        start_ps = (sim_ns + self.datasheet.setup_ns) * 1000
        self._tx = _Tx(data, tid, crc, link, total, start_ps, slot_ps)
        self.shutter_state, self.transfer_id = ShutterState.TRANSMITTING, tid
        self.progress_b, self.result = 0, TransferResult.NONE
        return AckResult.ACCEPTED, self._emit_patterns(sim_ns), []

    def _emit_patterns(self, sim_ns: int) -> list[PatternOut]:
        """Optical frames that start before the end of the current world frame."""
        tx = self._tx
        if tx is None:
            return []
        horizon_ps = (self._tick_end_ns if self._tick_end_ns is not None and
                      self._tick_end_ns > sim_ns else sim_ns + NS) * 1000
        out: list[PatternOut] = []
        count = frame_count(len(tx.data), tx.link.shutters)
        while tx.next_frame < tx.frames_total:
            begin_ps = tx.start_ps + tx.next_slot * tx.slot_ps
            if begin_ps >= horizon_ps:
                break
            seq = tx.next_frame % count
            slots = encode_frame(tx.data, tx.transfer_id, seq, tx.link, tx.crc32)
            out.append(PatternOut(begin_ps // 1000, tx.slot_ps, tx.link.shutters,
                                  int(tx.link.coding), tx.transfer_id, seq, slots))
            tx.next_frame += 1
            tx.next_slot += slots.shape[0]
            tx.ends_ps.append(tx.start_ps + tx.next_slot * tx.slot_ps)
        self._update_tx_progress(sim_ns)
        return out

    def _done_frames(self, sim_ns: int) -> int:
        tx = self._tx
        return 0 if tx is None else sum(1 for e in tx.ends_ps if e <= sim_ns * 1000)

    def _update_tx_progress(self, sim_ns: int) -> None:
        tx = self._tx
        if tx is None:
            return
        done = self._done_frames(sim_ns)
        count = frame_count(len(tx.data), tx.link.shutters)
        p = frame_payload_bytes(tx.link.shutters)
        self.progress_b = min(len(tx.data), p * done) if done < count else len(tx.data)
        if tx.next_frame >= tx.frames_total and done >= tx.frames_total:
            self._tx = None
            self.shutter_state, self.result = ShutterState.LOADED, TransferResult.OK
            self.progress_b = len(tx.data)

    def _stop_tx(self, sim_ns: int, result: TransferResult) -> list[PatternOut]:
        tx, self._tx = self._tx, None
        if tx is None:
            return []
        self.result = result
        self.shutter_state = ShutterState.LOADED if self._loaded else ShutterState.IDLE
        return [PatternOut(sim_ns, 1, tx.link.shutters, int(tx.link.coding), tx.transfer_id, 0,
                           np.zeros((0, tx.link.shutters), np.uint8))]

    # -- receiving -------------------------------------------------------------------------
    def on_rx_frames(self, sim_ns: int, images: NDArray[np.uint16], frame_period_ps: int
                     ) -> list[Out]:
        """A burst of receive-camera frames (K, rows, cols) whose first exposure starts at
        ``sim_ns``; frames follow every ``frame_period_ps``."""
        rx = self._rx_for(sim_ns, int(np.shape(images)[0]) if np.ndim(images) == 3 else 0,
                          frame_period_ps)
        if rx is None:
            return []
        try:
            rx.push_frames(images)
        except ShutterLinkError:
            self.rejected += 1
            return []
        return self._deliver(sim_ns + np.shape(images)[0] * frame_period_ps // 1000)

    def on_rx_samples(self, sim_ns: int, samples: NDArray[np.floating], frame_period_ps: int
                      ) -> list[Out]:
        """Sample-level channel: per-shutter samples (K, shutters), one row per frame."""
        rx = self._rx_for(sim_ns, int(np.shape(samples)[0]) if np.ndim(samples) == 2 else 0,
                          frame_period_ps)
        if rx is None:
            return []
        try:
            rx.push_samples(samples)
        except ShutterLinkError:
            self.rejected += 1
            return []
        return self._deliver(sim_ns + np.shape(samples)[0] * frame_period_ps // 1000)

    def on_rx_bits(self, sim_ns: int, slots: NDArray[np.uint8], slot_period_ps: int
                   ) -> list[Out]:
        """Bit-level channel: slot decisions (M, shutters), slot 0 starting at ``sim_ns``."""
        rx = self._rx_for(sim_ns, int(np.shape(slots)[0]) if np.ndim(slots) == 2 else 0,
                          slot_period_ps)
        if rx is None:
            return []
        try:
            rx.push_slot_bits(slots)
        except ShutterLinkError:
            self.rejected += 1
            return []
        return self._deliver(sim_ns + np.shape(slots)[0] * slot_period_ps // 1000)

    def _rx_for(self, sim_ns: int, n: int, period_ps: int) -> OpticalReceiver | None:
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
        rx = self._rx
        if rx is None or n == 0 or period_ps <= 0:
            return None
        # A gap in what envsim delivers (or an overlap) breaks the stream: start afresh,
        # keeping the frames of a transfer already received (a repetition may complete it).
        if self._rx_next_ns is not None and abs(sim_ns - self._rx_next_ns) * 1000 > \
                period_ps // 2:
            rx.reset()
        self._rx_next_ns = sim_ns + n * period_ps // 1000
        return rx

    def _deliver(self, now_ns: int) -> list[Out]:
        """SHU_RxSegment frames and SHU_RxEnd of every transfer completed, paced."""
        rx = self._rx
        if rx is None:
            return []
        out: list[Out] = []
        done, rx.assembler.done = rx.assembler.done, []
        for t in done:
            out += self._deliver_one(t, now_ns)
            self._rx_last_good_ns = now_ns
        if rx.stats.frames_ok > self._rx_ok_seen:  # a good frame: the loss timer restarts
            self._rx_last_good_ns = now_ns
        self._rx_ok_seen = rx.stats.frames_ok
        if rx.assembler.in_progress is not None:
            self.progress_b = rx.assembler.bytes_received
        self._note_losses(bool(done))
        return out

    def _deliver_one(self, t: ReceivedTransfer, now_ns: int) -> list[Out]:
        tid = self.rx_transfers % 256
        self.rx_transfers += 1
        out: list[Out] = []
        at = max(now_ns, self._out_free_ns)
        for payload in tx_segments(t.data, tid):
            msg = can.Message(arbitration_id=self.RX_SEGMENT_ID, data=payload, is_fd=True,
                              bitrate_switch=True, is_extended_id=False)
            out.append(Out(msg, at))
            at += SEGMENT_GAP_NS
        end = self.encode("SHU_RxEnd", TransferId=tid, TotalLength_B=len(t.data),
                          Crc32=t.sender_crc32)
        out.append(Out(end, at))
        self._out_free_ns = at + SEGMENT_GAP_NS
        self.transfer_id, self.progress_b = tid, len(t.data)
        self.result = TransferResult.OK if t.crc_ok else TransferResult.CRC_MISMATCH
        return out

    def _note_losses(self, delivered: bool) -> None:
        rx = self._rx
        if rx is None:
            return
        lost = rx.stats.frames_lost
        if lost > self._rx_lost_seen and not delivered:
            self.result = TransferResult.OPTICAL_LOSS
        self._rx_lost_seen = lost

    def _rx_housekeeping(self, sim_ns: int) -> list[Out]:
        rx = self._rx
        if rx is None:
            return []
        if rx.assembler.in_progress is not None and \
                sim_ns - self._rx_last_good_ns > self.datasheet.rx_loss_timeout_ns:
            rx.assembler.flush()
            self.result = TransferResult.OPTICAL_LOSS
        self._note_losses(False)
        return []

    def _stop_rx(self, sim_ns: int) -> list[Out]:
        rx = self._rx
        if rx is None:
            return []
        lost = rx.stats.transfers_lost
        rx.finish()
        out = self._deliver(max(sim_ns, self._rx_next_ns or sim_ns))
        if rx.stats.transfers_lost > lost and not out:
            self.result = TransferResult.OPTICAL_LOSS
        self._rx = None
        self.shutter_state = ShutterState.LOADED if self._loaded else ShutterState.IDLE
        return out

    # -- status ----------------------------------------------------------------------------
    def _status(self) -> can.Message:
        return self.encode("SHU_Status", State=int(self.shutter_state),
                           AckCounter=self.ack_counter, AckResult=int(self.ack_result),
                           TransferId=self.transfer_id,
                           Progress_B=min(self.progress_b, MAX_TRANSFER_BYTES),
                           TransferResult=int(self.result))

    @property
    def rx_stats(self) -> LinkStats | None:
        """The optical receiver's counts (None when not receiving)."""
        return None if self._rx is None else self._rx.stats
