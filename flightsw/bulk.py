"""Bulk data over the shutter bank: the worker's sender and the messenger's receiver.

Pure state machines over decoded frames (ICD "Bulk transfer"); :mod:`flightsw.app` feeds
them and sends what they return.

*Sender* (a worker): once its data are ready, it loads them into the shutter node as
SHU_TxSegment frames (CAN FD, 56 transfer bytes each), **one per frame it hears** — the
bus's own traffic paces the load far above the ICD's 500 µs minimum — then SHU_TxEnd with
the CRC-32, waits for SHU_Status LOADED / OK, and commands START_TX. The shutter's status
then follows the light: TRANSMITTING, and LOADED / OK when the last slot has passed.

*Receiver* (a messenger): START_RX at boot with the sender's rate, shutters and coding;
each transfer the shutter node delivers (SHU_RxSegment frames, then SHU_RxEnd) is put
together and checked end to end: its length, every segment present, and the CRC-32 of the
bytes against the one the sending sail computed (carried in SHU_RxEnd).
"""

from __future__ import annotations

import enum
import zlib
from dataclasses import dataclass, field

SEGMENT_BYTES = 56
MAX_TRANSFER_BYTES = 65_536 * SEGMENT_BYTES


class Action(enum.IntEnum):
    """SHU_ControlCmd.Action."""

    NONE = 0
    START_TX = 1
    STOP_TX = 2
    START_RX = 3
    STOP_RX = 4
    CLEAR = 5


class State(enum.IntEnum):
    """SHU_Status.State."""

    IDLE = 0
    LOADING = 1
    LOADED = 2
    TRANSMITTING = 3
    RECEIVING = 4
    FAULT = 5


TRANSFER_OK = 1  # SHU_Status.TransferResult OK


def segment_payload(transfer_id: int, index: int, data: bytes) -> bytes:
    """The 64 bytes of SHU_TxSegment ``index`` of a transfer (ICD layout)."""
    chunk = data[SEGMENT_BYTES * index:SEGMENT_BYTES * (index + 1)]
    head = (bytes([transfer_id]) + index.to_bytes(2, "little") + len(data).to_bytes(3, "little")
            + b"\0\0")
    return head + chunk + bytes(SEGMENT_BYTES - len(chunk))


@dataclass(frozen=True)
class LinkSettings:
    """The optical link both ends use (SHU_ControlCmd fields)."""

    toggle_rate_hz: int = 10_000
    shutters: int = 64
    coding: int = 0  # NRZ


class SenderPhase(enum.Enum):
    WAITING = "waiting"  # no data yet
    LOADING = "loading"
    CLOSING = "closing"  # TxEnd sent, waiting for LOADED / OK
    STARTING = "starting"  # START_TX sent
    SENT = "sent"  # the shutter reported the light done (LOADED / OK after TRANSMITTING)
    FAILED = "failed"


@dataclass
class BulkSender:
    """Loads one transfer and sends it (see the module docstring)."""

    link: LinkSettings = field(default_factory=LinkSettings)
    transfer_id: int = 1
    phase: SenderPhase = SenderPhase.WAITING
    data: bytes = b""
    next_segment: int = 0
    failure: str = ""
    seen_transmitting: bool = False

    def start(self, data: bytes) -> None:
        """Data to send; the load begins with the next frame heard."""
        if not 1 <= len(data) <= MAX_TRANSFER_BYTES:
            raise ValueError(f"a transfer is 1 … {MAX_TRANSFER_BYTES} bytes, got {len(data)}")
        self.data, self.phase, self.next_segment = data, SenderPhase.LOADING, 0

    @property
    def segments(self) -> int:
        return -(-len(self.data) // SEGMENT_BYTES)

    def crc32(self) -> int:
        return zlib.crc32(self.data)

    def pace(self) -> list[tuple[str, dict[str, int] | bytes]]:
        """What to send now that a frame was heard: one segment, or the TxEnd after the
        last one. Items are (message name, signals) or (message name, raw payload)."""
        if self.phase is not SenderPhase.LOADING:
            return []
        if self.next_segment < self.segments:
            payload = segment_payload(self.transfer_id, self.next_segment, self.data)
            self.next_segment += 1
            return [("SHU_TxSegment", payload)]
        self.phase = SenderPhase.CLOSING
        return [("SHU_TxEnd", {"TransferId": self.transfer_id,
                               "TotalLength_B": len(self.data), "Crc32": self.crc32()})]

    def on_status(self, state: int, transfer_id: int, result: int
                  ) -> list[tuple[str, dict[str, int] | bytes]]:
        """SHU_Status heard: start the light once loaded, note when it is done."""
        if self.phase is SenderPhase.CLOSING:
            if state == State.LOADED and transfer_id == self.transfer_id \
                    and result == TRANSFER_OK:
                self.phase = SenderPhase.STARTING
                return [("SHU_ControlCmd", {"Action": int(Action.START_TX),
                                            "TransferId": self.transfer_id,
                                            "ToggleRate_Hz": self.link.toggle_rate_hz,
                                            "Shutters": self.link.shutters,
                                            "Coding": self.link.coding, "Repeat": 0})]
            if state == State.IDLE and result not in (0, TRANSFER_OK):
                self.phase, self.failure = SenderPhase.FAILED, f"load refused ({result})"
        elif self.phase is SenderPhase.STARTING:
            if state == State.TRANSMITTING:
                self.seen_transmitting = True
            elif state == State.LOADED and self.seen_transmitting:
                if result == TRANSFER_OK:
                    self.phase = SenderPhase.SENT
                else:
                    self.phase, self.failure = SenderPhase.FAILED, f"send ended ({result})"
        return []


@dataclass(frozen=True)
class Received:
    """One transfer the messenger got: its id, length, and the end-to-end check."""

    transfer_id: int
    length: int
    crc_ok: bool
    complete: bool
    sender_crc32: int
    data: bytes = field(repr=False)


@dataclass
class BulkReceiver:
    """Puts delivered transfers together and checks them (see the module docstring)."""

    link: LinkSettings = field(default_factory=LinkSettings)
    received: list[Received] = field(default_factory=list)
    _parts: dict[int, bytes] = field(default_factory=dict)
    _tid: int = -1
    _length: int = 0

    def start_command(self) -> tuple[str, dict[str, int]]:
        """The START_RX command."""
        return ("SHU_ControlCmd", {"Action": int(Action.START_RX), "TransferId": 0,
                                   "ToggleRate_Hz": self.link.toggle_rate_hz,
                                   "Shutters": self.link.shutters, "Coding": self.link.coding,
                                   "Repeat": 0})

    def on_segment(self, payload: bytes) -> None:
        """An SHU_RxSegment frame's 64 bytes."""
        if len(payload) != 64:
            return
        tid, index = payload[0], int.from_bytes(payload[1:3], "little")
        length = int.from_bytes(payload[3:6], "little")
        if tid != self._tid or length != self._length:
            self._parts, self._tid, self._length = {}, tid, length
        self._parts[index] = payload[8:]

    def on_end(self, transfer_id: int, length: int, crc32: int) -> Received:
        """SHU_RxEnd: the transfer is whole (or not); check it end to end."""
        n = -(-length // SEGMENT_BYTES)
        complete = (transfer_id == self._tid and length == self._length
                    and all(i in self._parts for i in range(n)))
        data = b"".join(self._parts.get(i, b"") for i in range(n))[:length] if complete else b""
        r = Received(transfer_id, length, complete and zlib.crc32(data) == crc32, complete,
                     crc32, data)
        self.received.append(r)
        self._parts, self._tid, self._length = {}, -1, 0
        return r
