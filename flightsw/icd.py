"""The ICD as flight code implements it: DBC as data, CRC-8 and rolling counters (E2E).

Implemented from the text of ``devices/ICD.md`` ("E2E protection"), not by importing the
devices' code: flight software and device emulators are separate implementations of one
interface, so a mistake in either shows up as a counted E2E error on the bus.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools

from flightsw import ConfigError

E2E_LIMIT_ID = 0x500  # ids below carry Crc (byte 0) and Counter (low nibble of byte 1)
HEARTBEAT_BASE = 0x700


def _crc8_step(crc: int) -> int:
    for _ in range(8):
        crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


_CRC8_TABLE = bytes(_crc8_step(i) for i in range(256))  # one lookup per byte, not 8 shifts


def crc8(data: bytes | bytearray) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, final XOR 0xFF."""
    crc = 0xFF
    table = _CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


def frame_crc(frame_id: int, payload: bytes | bytearray) -> int:
    """The Crc of a frame: over the id (low byte, high byte) then payload bytes 1…DLC−1."""
    return crc8(bytes([frame_id & 0xFF, frame_id >> 8]) + bytes(payload[1:]))


class RxStatus(enum.Enum):
    """What the receiver made of a frame."""

    OK = "ok"
    LOST_BEFORE = "ok, frames were lost before it"
    UNKNOWN_ID = "unknown id"
    BAD_DLC = "wrong DLC"
    BAD_CRC = "wrong CRC"
    REPEAT = "repeated counter"
    UNDECODABLE = "undecodable"


@dataclass(frozen=True)
class Rx:
    """A received frame after the E2E checks: its message name and signals (raw numbers)."""

    status: RxStatus
    name: str = ""
    signals: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """The frame is accepted."""
        return self.status in (RxStatus.OK, RxStatus.LOST_BEFORE)


@functools.lru_cache(maxsize=4)
def _load_dbc(path: str) -> cantools.database.can.Database:
    # Parsing takes a fifth of a second; a database is never modified, so share it.
    try:
        db = cantools.database.load_file(path, strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise ConfigError(f"cannot load the DBC {path}: {exc}") from None
    if not isinstance(db, cantools.database.can.Database):
        raise ConfigError(f"{path} is not a CAN database (DBC)")
    return db


SUN_FLASH_ID = 0x243  # SUN_Flash
SUN_BACK_FLASH_ID = 0x245  # SUN_BackFlash
_FLASH_IDS = (SUN_FLASH_ID, SUN_BACK_FLASH_ID)  # keyed by (Counter, FlashIndex)
# a record's header (SUN_FlashFrame, SUN_BackFlashFrame) → the id of its flashes
_FLASH_OF_HEADER = {0x242: SUN_FLASH_ID, 0x244: SUN_BACK_FLASH_ID}


class Codec:
    """Encode and check frames per the ICD; keeps per-id counters for both directions."""

    def __init__(self, dbc_path: str | Path) -> None:
        self.db = _load_dbc(str(Path(dbc_path).resolve()))
        self._tx_counter: dict[int, int] = {}
        self._rx_counter: dict[int, int] = {}
        self.e2e_errors = 0
        self.lost_frames = 0

    def encode(self, name: str, counter: int | None = None, **signals: Any) -> can.Message:
        """A frame of message ``name``; Counter (next, or ``counter``) and Crc filled in."""
        m = self.db.get_message_by_name(name)
        values = {s.name: 0 for s in m.signals}
        values.update(signals)
        has_counter = "Counter" in values
        if has_counter:
            if counter is None:
                counter = self._tx_counter.get(m.frame_id, -1) + 1 & 0xF
                self._tx_counter[m.frame_id] = counter
            values["Counter"] = counter
        payload = bytearray(m.encode(values, scaling=True, strict=False, padding=False))
        if m.frame_id < E2E_LIMIT_ID and "Crc" in values:
            payload[0] = frame_crc(m.frame_id, payload)
        return can.Message(
            arbitration_id=m.frame_id,
            data=bytes(payload),
            is_extended_id=False,
            is_fd=m.is_fd,
            bitrate_switch=m.is_fd,
        )

    def rx_filters(self, node: str = "FSW") -> can.typechecking.CanFilters:
        """python-can acceptance filters for the messages the DBC addresses to ``node``:
        what its controller lets in (error frames always pass)."""
        return [{"can_id": m.frame_id, "can_mask": 0x7FF, "extended": False}
                for m in self.db.messages if node in m.receivers]

    def decode(self, msg: can.Message) -> Rx:
        """Check DLC, Crc and Counter (ICD receiver rules 1–4), then decode the signals."""
        try:
            m = self.db.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            return Rx(RxStatus.UNKNOWN_ID)
        data = bytes(msg.data)
        if len(data) != m.length or msg.is_extended_id:
            self.e2e_errors += 1
            return Rx(RxStatus.BAD_DLC, m.name)
        lost = False
        if m.frame_id < E2E_LIMIT_ID:
            if data[0] != frame_crc(m.frame_id, data):
                self.e2e_errors += 1
                return Rx(RxStatus.BAD_CRC, m.name)
            # The Counter, or for SUN_Flash (SUN_BackFlash) the pair (Counter, FlashIndex):
            # the flashes of one record share their header's Counter (ICD, receiver rule 2).
            counter = data[1] if m.frame_id in _FLASH_IDS else data[1] & 0xF
            last = self._rx_counter.get(m.frame_id)
            if last is not None:
                if counter == last:
                    self.e2e_errors += 1
                    return Rx(RxStatus.REPEAT, m.name)
                if m.frame_id not in _FLASH_IDS and (counter - last) % 16 > 1:
                    self.lost_frames += 1
                    lost = True
            self._rx_counter[m.frame_id] = counter
            if m.frame_id in _FLASH_OF_HEADER:
                # a new record: its flashes are new whatever key the last flash had (16
                # records back, with none between, a flash's (Counter, FlashIndex) recurs)
                self._rx_counter.pop(_FLASH_OF_HEADER[m.frame_id], None)
        try:
            signals = m.decode(data, decode_choices=False, scaling=True)
        except (cantools.database.DecodeError, ValueError):
            signals = None
        if not isinstance(signals, dict):
            self.e2e_errors += 1
            return Rx(RxStatus.UNDECODABLE, m.name)
        return Rx(RxStatus.LOST_BEFORE if lost else RxStatus.OK, m.name, dict(signals))

    def forget_counters(self) -> None:
        """After a device reset its counters restart at 0: accept that without a repeat."""
        self._rx_counter.clear()
