"""The shutter bank's optical link: framing, coding and the on-board receiver, as pure logic.

The ICD leaves the optical framing to the devices ("Bulk transfer"); this module is that
framing, shared by the sending shutter bank and the messenger's receive camera. Nothing here
touches a bus, zenoh, a clock or envsim's renderer: bytes and arrays in, bytes, arrays and
counts out.

Slots
-----
The sender changes its shutters at slot boundaries, ``ToggleRate_Hz`` slots per second of
its own clock; in slot m shutter i is open (1) or closed (0). Shutters ``0 … n − 1`` are in
use (``Shutters`` = n ≤ 64), the rest stay closed. A transfer is a run of optical frames,
back to back on one slot clock; between transfers the shutters are closed.

Optical frame (slots, in order)
-------------------------------
========== =============== ===========================================================
preamble   24              all n shutters open, closed, open, … (slot clock, levels)
sync       13              Barker-13 1111100110101, all n shutters alike (frame start)
training   N_T             shutter i carries row i + 1 of the Sylvester Hadamard matrix of
                           order N_T (the smallest power of two > n), 1 = open: every
                           code balanced and orthogonal to every other one
body       see below       header, payload and CRC-32, SECDED-coded, whitened
========== =============== ===========================================================

Why: the receiver has no shared clock, so the preamble gives the slot clock a strong line
to lock to and the sync a sharp correlation peak in the array's *total* light (all n
shutters alike), which needs no knowledge of where each shutter images. The training lets
the receiver measure, from the data alone, each shutter's footprint on its detector
(correlating each pixel with code i gives shutter i's image exactly: the codes are
orthogonal and balanced, so the background and the other shutters cancel) and each
shutter's decision threshold (a balanced code is open half the time, so the mean of its
training samples is the midpoint of its two levels with its neighbours' average light).

Body: ``header (16 B) ‖ payload ‖ CRC-32 (4 B)``, zero-padded to a multiple of 8 bytes.

- Header, little-endian: magic 0xA1 (framing version 1), transfer id, total length L
  (3 bytes), frame sequence number (2), frame count (2), the transfer's CRC-32 (4, what
  SHU_RxEnd carries), one reserved byte, then CRC-16/CCITT-FALSE of those 14 bytes. The
  header's own CRC lets the receiver trust the length before the body has arrived and
  tells a false sync from a lost frame.
- Payload: transfer bytes ``P·seq … P·seq + P − 1`` with ``P = 128 n − 20`` bytes (8172
  at 64 shutters; the last frame shorter), so that a full frame is exactly 16 interleaver
  blocks and every frame lasts about 0.12 s at 10 kHz, whatever n.
- CRC-32/ISO-HDLC (zlib.crc32) over header and payload: a frame is accepted only if it
  checks.
- FEC: each 8-byte block becomes an extended Hamming (72, 64) SECDED codeword (as ECC
  memory): one bit error per codeword is corrected, two are detected. Bits are taken MSB
  first from each byte.
- Interleaving: blocks of 72 rows hold n codewords each; bit j of the block's codeword c
  goes to row j, shutter (c + j) mod n. Each codeword thus sees 72 different slots and
  cycles through the shutters. Why: the receiver's least-squares photometry makes the
  noise of neighbouring shutters in one camera frame correlated, so errors come in pairs
  within a slot (measured at 4.2 km: most uncorrectable words); written row by row, such
  pairs fell into one codeword and were uncorrectable.
- Whitening: the laid-out rows (row-major, unused cells included) are XORed with PRBS-15
  (x¹⁵ + x¹⁴ + 1, all-ones seed, restarted each frame), so that zero-filled data still
  toggles about half the shutters every slot — the receiver's clock recovery feeds on
  those transitions.
- Line coding: NRZ sends each row as one slot (shutter i carries column i); MANCHESTER
  sends it as two slots, the row then its complement (half the rate, no threshold needed:
  the receiver compares the two halves).

The receiver (:class:`OpticalReceiver`)
---------------------------------------
Input is a stream of receive-camera frames (uint16 windows), or per-shutter intensity
samples (one row per camera frame, e.g. from envsim's sample-level channel model), or slot
decisions (envsim's bit-level channel model). For frames and samples, per camera frame k:

1. Features: total light T[k] (sum of the window, or of the samples) and activity
   a[k] = Σ (v[k] − v[k − 1])² over pixels (or samples).
2. Coarse sync: the normalised cross-correlation of T with the expected total light of the
   last 16 preamble slots and the Barker word, for 8 sub-frame phases; a peak ≥ 0.85 marks
   slot 0 of a frame to within 1/8 camera frame.
3. Slot clock (no shared clock; the sender's rate may be off by ±100 ppm on either side,
   phase arbitrary): the transitions give the activity a spectral line at the slot rate.
   Over blocks of 32 slots, Z_b = Σ (a[k] − ā) exp(−2πi k / R₀) (R₀ = nominal camera frames
   per slot) gives each block's phase; a weighted straight-line fit of the phases against
   k gives the slot period R̂ (in camera frames) and the boundaries. The activity of one
   boundary is a trapezoid in the boundary's position, symmetric about the gap between two
   exposures, so the phase is unbiased. Needs R₀ ≥ 2 and away from exactly 2 (at R₀ = 2
   the line sits at the Nyquist frequency and its phase is lost): the default camera runs
   at 25 kHz for 10 kHz slots.
4. Each slot is read from the one camera frame whose exposure is centred nearest the slot's
   centre; with exposure e ≤ T_slot − T_frame it lies wholly inside the slot, so it holds
   one state, not a mix.
5. Frames only: shutter footprints Ĝ from the training (above), the pixels where the
   footprints' sum exceeds ``SUPPORT_FRACTION`` of its peak, and per-shutter intensities
   by least squares, y = Ĝ⁺ x (zero-forcing: it undoes the optical crosstalk between
   neighbouring shutters that the PSF and a small image cause, at the price of noise).
6. Thresholds (adaptive, per shutter, per frame): the mean of that shutter's training
   samples. NRZ: open if y > θ; Manchester: 1 if the first half is brighter.
7. De-whiten, SECDED, header CRC-16, CRC-32; a good frame goes to the
   :class:`TransferAssembler`, which joins the frames of a transfer (and fills gaps from
   repetitions).

Frames are handled one optical frame at a time, each with its own slot clock, footprints
and thresholds, so a transfer that starts with a new phase or a shifted image is fine.

Errors: :class:`ShutterLinkError` (a ``DeviceError`` and ``ValueError``) for bad arguments;
bad *data* never raises — it is counted in :class:`LinkStats`.
"""

from __future__ import annotations

import binascii
import enum
import math
import struct
import zlib
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from devices import DeviceError

__all__ = [
    "BARKER13",
    "HEADER_BYTES",
    "MAX_SHUTTERS",
    "MAX_TOGGLE_RATE_HZ",
    "PREAMBLE_SLOTS",
    "SUPPORT_FRACTION",
    "Coding",
    "FrameHeader",
    "FrameResult",
    "LinkConfig",
    "LinkStats",
    "OpticalReceiver",
    "ReceivedTransfer",
    "ReceiverConfig",
    "ShutterLinkError",
    "TransferAssembler",
    "body_line_bits",
    "body_slot_count",
    "decode_slot_bits",
    "encode_frame",
    "encode_transfer",
    "frame_count",
    "frame_layout",
    "frame_payload_bytes",
    "hadamard_training",
    "net_efficiency",
    "secded_decode",
    "secded_encode",
    "sync_pattern",
    "training_slots",
]

MAX_SHUTTERS = 64
MAX_TOGGLE_RATE_HZ = 10_000
MAX_TRANSFER_BYTES = 65_536 * 56
PREAMBLE_SLOTS = 24
BARKER13 = (1, 1, 1, 1, 1, 0, 0, 1, 1, 0, 1, 0, 1)
HEADER_BYTES = 16
CRC_BYTES = 4
BLOCKS_PER_FRAME = 16
MAGIC = 0xA1
#: Footprint support: pixels whose summed training footprint exceeds this fraction of its
#: peak enter the least-squares photometry (envsim's channel model uses the same rule).
SUPPORT_FRACTION = 0.02
SYNC_MIN_CORRELATION = 0.85
_SYNC_TAIL = 16  # preamble slots in the sync template (the rest may follow another frame)
_SYNC_PHASES = 8
_BLOCK_SLOTS = 32
_CW_DATA = 64
_CW_BITS = 72
_GUARD_SLOTS = 2  # slots read past a frame's end before it is decided (timing fit margin)


class ShutterLinkError(DeviceError, ValueError):
    """An argument of the optical link is out of range; the message names it."""


class Coding(enum.IntEnum):
    """SHU_ControlCmd Coding."""

    NRZ = 0
    MANCHESTER = 1


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """What sender and receiver agree on (SHU_ControlCmd): slots/s, shutters in use, coding."""

    toggle_rate_hz: int = MAX_TOGGLE_RATE_HZ
    shutters: int = MAX_SHUTTERS
    coding: Coding = Coding.NRZ

    def __post_init__(self) -> None:
        if not (isinstance(self.toggle_rate_hz, int) and
                1 <= self.toggle_rate_hz <= MAX_TOGGLE_RATE_HZ):
            raise ShutterLinkError(f"LinkConfig.toggle_rate_hz = {self.toggle_rate_hz!r}: "
                                   f"expected an integer 1 … {MAX_TOGGLE_RATE_HZ}")
        if not (isinstance(self.shutters, int) and 1 <= self.shutters <= MAX_SHUTTERS):
            raise ShutterLinkError(f"LinkConfig.shutters = {self.shutters!r}: expected 1 … 64")
        try:
            object.__setattr__(self, "coding", Coding(self.coding))
        except ValueError:
            raise ShutterLinkError(f"LinkConfig.coding = {self.coding!r}: expected 0 (NRZ) "
                                   "or 1 (MANCHESTER)") from None

    @property
    def slot_s(self) -> float:
        """Slot length (s) in the sender's clock."""
        return 1.0 / self.toggle_rate_hz

    @property
    def raw_bit_rate(self) -> float:
        """Line rate (bit/s): shutters × rate, halved by Manchester (ICD)."""
        r = self.shutters * self.toggle_rate_hz
        return r / 2 if self.coding is Coding.MANCHESTER else float(r)


@dataclass(frozen=True, slots=True)
class ReceiverConfig:
    """The receive camera as the receiver's processing knows it (its own clock).

    ``frame_rate_hz`` camera frames per second and ``exposure_s`` per frame; the slot clock
    is recovered from the data, so these are nominal values. ``diagnostic_payload_len``
    (tests and link budgets with known frames only): a frame whose header fails is still
    decided as if it carried that many payload bytes, so that its line bits can be counted.
    """

    link: LinkConfig
    frame_rate_hz: float = 25_000.0
    exposure_s: float = 30e-6
    diagnostic_payload_len: int | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.frame_rate_hz) and self.frame_rate_hz > 0):
            raise ShutterLinkError(f"ReceiverConfig.frame_rate_hz = {self.frame_rate_hz!r}: "
                                   "expected > 0")
        if not (math.isfinite(self.exposure_s) and 0 < self.exposure_s * self.frame_rate_hz
                <= 1.0):
            raise ShutterLinkError(f"ReceiverConfig.exposure_s = {self.exposure_s!r}: "
                                   "expected 0 … one frame period")
        r = self.frames_per_slot
        if r < 2.0:
            raise ShutterLinkError(
                f"camera frame rate {self.frame_rate_hz:g} Hz is {r:.3f} × the slot rate "
                f"{self.link.toggle_rate_hz} Hz: the receiver needs ≥ 2 frames per slot")
        if abs(r - 2.0) < 0.05:
            raise ShutterLinkError(
                f"camera frame rate {self.frame_rate_hz:g} Hz is {r:.3f} × the slot rate: "
                "at exactly 2 frames per slot the slot clock's phase is unobservable; use "
                "≥ 2.05 (the default camera runs at 2.5)")

    @property
    def frames_per_slot(self) -> float:
        """R₀: nominal camera frames per slot."""
        return self.frame_rate_hz / self.link.toggle_rate_hz

    @property
    def exposure_frames(self) -> float:
        """ε: exposure as a fraction of the frame period."""
        return self.exposure_s * self.frame_rate_hz


@dataclass(frozen=True, slots=True)
class FrameHeader:
    """The header of one optical frame."""

    transfer_id: int
    total_length: int
    seq: int
    count: int
    transfer_crc32: int

    def pack(self) -> bytes:
        """The 16 header bytes, CRC-16 included."""
        head = struct.pack("<BB", MAGIC, self.transfer_id) + self.total_length.to_bytes(3, "little")
        head += struct.pack("<HHIB", self.seq, self.count, self.transfer_crc32, 0)
        return head + struct.pack("<H", binascii.crc_hqx(head, 0xFFFF))

    @classmethod
    def unpack(cls, data: bytes) -> FrameHeader | None:
        """The header in ``data[:16]``, or None if its magic or CRC-16 is wrong."""
        if len(data) < HEADER_BYTES or data[0] != MAGIC:
            return None
        if binascii.crc_hqx(data[:14], 0xFFFF) != struct.unpack_from("<H", data, 14)[0]:
            return None
        seq, count, crc = struct.unpack_from("<HHI", data, 5)
        length = int.from_bytes(data[2:5], "little")
        if not (1 <= length <= MAX_TRANSFER_BYTES and seq < count):
            return None
        return cls(data[1], length, seq, count, crc)


# ------------------------------------------------------------------------------------------
# Layout
# ------------------------------------------------------------------------------------------

def frame_payload_bytes(shutters: int) -> int:
    """Largest payload of one optical frame (bytes): 16 interleaver blocks of ``shutters``
    codewords, less header and CRC-32 (8172 at 64 shutters)."""
    return 8 * BLOCKS_PER_FRAME * shutters - HEADER_BYTES - CRC_BYTES


def frame_count(length: int, shutters: int) -> int:
    """Optical frames that carry a transfer of ``length`` bytes."""
    return max(1, -(-length // frame_payload_bytes(shutters)))


def training_slots(shutters: int) -> int:
    """N_T: training length, the smallest power of two greater than ``shutters``."""
    return 1 << shutters.bit_length()


def _codewords(payload_len: int) -> int:
    return -(-(HEADER_BYTES + payload_len + CRC_BYTES) // 8)


def _body_rows(payload_len: int, shutters: int) -> int:
    return _CW_BITS * -(-_codewords(payload_len) // shutters)


def _coded_bits(payload_len: int) -> int:
    return _codewords(payload_len) * _CW_BITS


@lru_cache(maxsize=32)
def _interleave_index(n_codewords: int, shutters: int) -> tuple[NDArray[np.int64],
                                                                 NDArray[np.int64]]:
    """(row, column) of every coded bit, in codeword order: block b holds codewords
    b·n … b·n + n − 1 in 72 rows; bit j of its codeword c sits in row j, column
    (c + j) mod n."""
    k = np.arange(n_codewords * _CW_BITS, dtype=np.int64)
    cw, j = np.divmod(k, _CW_BITS)
    b, c = np.divmod(cw, shutters)
    rows, cols = b * _CW_BITS + j, (c + j) % shutters
    rows.setflags(write=False)
    cols.setflags(write=False)
    return rows, cols


def body_slot_count(payload_len: int, cfg: LinkConfig) -> int:
    """Slots of a frame's body carrying ``payload_len`` payload bytes."""
    rows = _body_rows(payload_len, cfg.shutters)
    return 2 * rows if cfg.coding is Coding.MANCHESTER else rows


def frame_layout(payload_len: int, cfg: LinkConfig) -> tuple[int, int, int, int]:
    """(preamble, sync, training, body) slot counts of one frame."""
    return (PREAMBLE_SLOTS, len(BARKER13), training_slots(cfg.shutters),
            body_slot_count(payload_len, cfg))


def net_efficiency(cfg: LinkConfig, payload_len: int | None = None) -> float:
    """Payload bits per line bit of a frame (all overheads: preamble, sync, training,
    header, CRC, SECDED, padding); a full frame unless ``payload_len`` is given."""
    p = frame_payload_bytes(cfg.shutters) if payload_len is None else payload_len
    slots = sum(frame_layout(p, cfg))
    return 8 * p / (slots * cfg.shutters)


def sync_pattern() -> NDArray[np.uint8]:
    """Preamble then Barker word, one value per slot (every shutter in use alike)."""
    pre = np.arange(PREAMBLE_SLOTS) % 2 == 0
    return np.concatenate([pre.astype(np.uint8), np.array(BARKER13, np.uint8)])


@lru_cache(maxsize=8)
def _hadamard(order: int) -> NDArray[np.int8]:
    h = np.ones((1, 1), np.int8)
    while h.shape[0] < order:
        h = np.block([[h, h], [h, -h]])
    h.setflags(write=False)
    return h


def hadamard_training(shutters: int) -> NDArray[np.int8]:
    """The training codes, ±1, shape (N_T, shutters): column i is shutter i's code (row
    i + 1 of the Hadamard matrix); the shutter is open where the code is +1."""
    return _hadamard(training_slots(shutters))[1:shutters + 1].T


@lru_cache(maxsize=1)
def _prbs15_period() -> NDArray[np.uint8]:
    state = 0x7FFF
    out = np.empty(32767, np.uint8)
    for k in range(32767):
        bit = ((state >> 14) ^ (state >> 13)) & 1
        out[k] = bit
        state = ((state << 1) | bit) & 0x7FFF
    out.setflags(write=False)
    return out


def _prbs(n: int) -> NDArray[np.uint8]:
    """The first ``n`` whitening bits (a fresh array)."""
    return _prbs_cached(n).copy()


@lru_cache(maxsize=32)
def _prbs_cached(n: int) -> NDArray[np.uint8]:
    p = np.resize(_prbs15_period(), n)
    p.setflags(write=False)
    return p


# ------------------------------------------------------------------------------------------
# SECDED (72, 64): extended Hamming code
# ------------------------------------------------------------------------------------------

@lru_cache(maxsize=1)
def _secded_tables() -> tuple[NDArray[np.int64], NDArray[np.uint8], NDArray[np.uint8]]:
    data_pos = np.array([p for p in range(1, 72) if p & (p - 1)], np.int64)  # not powers of 2
    assert data_pos.size == _CW_DATA
    bits = np.arange(7)
    m_data = ((data_pos[:, None] >> bits) & 1).astype(np.uint8)  # (64, 7)
    m_all = ((np.arange(1, 72)[:, None] >> bits) & 1).astype(np.uint8)  # (71, 7)
    return data_pos, m_data, m_all


def secded_encode(data_bits: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Codewords (N, 72) of data words (N, 64) of bits: index 0 is the overall parity,
    index p = 1 … 71 the Hamming position p (parity bits at the powers of two)."""
    d = np.asarray(data_bits, np.uint8).reshape(-1, _CW_DATA)
    data_pos, m_data, _ = _secded_tables()
    cw = np.zeros((d.shape[0], _CW_BITS), np.uint8)
    cw[:, data_pos] = d
    par = (d.astype(np.int64) @ m_data) & 1
    for k in range(7):
        cw[:, 1 << k] = par[:, k]
    cw[:, 0] = cw[:, 1:].sum(axis=1) & 1
    return cw


def secded_decode(codewords: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], int, int]:
    """Data words (N, 64) from received codewords (N, 72), with the number of codewords
    corrected (one bit error) and detected uncorrectable (two, or a syndrome past the end)."""
    cw = np.array(codewords, np.uint8).reshape(-1, _CW_BITS)
    data_pos, _, m_all = _secded_tables()
    syn = ((cw[:, 1:].astype(np.int64) @ m_all) & 1) @ (1 << np.arange(7))
    overall = cw.sum(axis=1) & 1
    single = overall == 1
    fix = single & (syn <= 71)
    rows = np.flatnonzero(fix)
    cw[rows, syn[rows]] ^= 1  # syn 0: the overall parity bit itself
    bad = (~single & (syn != 0)) | (single & (syn > 71))
    return cw[:, data_pos], int(fix.sum()), int(bad.sum())


# ------------------------------------------------------------------------------------------
# Sender
# ------------------------------------------------------------------------------------------

def encode_frame(data: bytes, transfer_id: int, seq: int, cfg: LinkConfig,
                 transfer_crc32: int | None = None) -> NDArray[np.uint8]:
    """Slot states of optical frame ``seq`` of a transfer: uint8 0/1, shape (slots, n).

    :param data: the whole transfer (1 … 3 670 016 bytes).
    :param transfer_id: 0 … 255, carried in every header.
    :param transfer_crc32: zlib.crc32 of ``data`` (computed when None).
    """
    length = len(data)
    if not 1 <= length <= MAX_TRANSFER_BYTES:
        raise ShutterLinkError(f"transfer of {length} bytes: expected 1 … {MAX_TRANSFER_BYTES}")
    if not 0 <= transfer_id <= 255:
        raise ShutterLinkError(f"transfer_id = {transfer_id!r}: expected 0 … 255")
    count = frame_count(length, cfg.shutters)
    if not 0 <= seq < count:
        raise ShutterLinkError(f"frame seq {seq} of a {count}-frame transfer")
    crc = zlib.crc32(data) if transfer_crc32 is None else transfer_crc32
    p = frame_payload_bytes(cfg.shutters)
    payload = data[seq * p:(seq + 1) * p]
    header = FrameHeader(transfer_id, length, seq, count, crc).pack()
    body = header + payload
    body += struct.pack("<I", zlib.crc32(body))
    body += bytes(-len(body) % 8)
    bits = np.unpackbits(np.frombuffer(body, np.uint8))
    coded = secded_encode(bits).reshape(-1)
    n = cfg.shutters
    rows = _body_rows(len(payload), n)
    body_rows = _prbs(rows * n).reshape(rows, n)  # unused cells carry whitening alone
    r, c = _interleave_index(coded.size // _CW_BITS, n)
    body_rows[r, c] ^= coded
    if cfg.coding is Coding.MANCHESTER:
        body_slots = np.empty((2 * rows, n), np.uint8)
        body_slots[0::2] = body_rows
        body_slots[1::2] = 1 - body_rows
    else:
        body_slots = body_rows
    head = np.repeat(sync_pattern()[:, None], n, axis=1)
    train = (hadamard_training(n) > 0).astype(np.uint8)
    return np.concatenate([head, train, body_slots])


def body_line_bits(slots: NDArray[np.uint8], cfg: LinkConfig) -> NDArray[np.uint8]:
    """The line bits (rows, n) of a frame's body from its slot states (what
    :attr:`FrameResult.decisions` estimates): NRZ every body slot, Manchester the first
    slot of each pair."""
    body = slots[sum(frame_layout(0, cfg)[:3]):]
    return body[0::2] if cfg.coding is Coding.MANCHESTER else body


def encode_transfer(data: bytes, transfer_id: int, cfg: LinkConfig) -> list[NDArray[np.uint8]]:
    """All optical frames of a transfer, in order (see :func:`encode_frame`)."""
    crc = zlib.crc32(data)
    return [encode_frame(data, transfer_id, s, cfg, crc)
            for s in range(frame_count(len(data), cfg.shutters))]


# ------------------------------------------------------------------------------------------
# Receiver: results and counts
# ------------------------------------------------------------------------------------------

@dataclass
class LinkStats:
    """What the receiver counted (never an exception for bad data)."""

    frames_ok: int = 0
    frames_crc_failed: int = 0  # header good, CRC-32 bad: a lost frame, detected
    headers_failed: int = 0  # sync found but header unreadable: a lost frame, detected
    frames_missing: int = 0  # frames of transfers given up without them
    bits_corrected: int = 0  # SECDED single-error corrections
    codewords_uncorrectable: int = 0  # SECDED double errors (detected)
    transfers_ok: int = 0
    transfers_lost: int = 0

    @property
    def frames_lost(self) -> int:
        """Frames that did not arrive intact: failed CRC or header, or never seen."""
        return self.frames_crc_failed + self.headers_failed + self.frames_missing


@dataclass(frozen=True)
class FrameResult:
    """One optical frame as the receiver found it.

    ``start`` is where its slot 0 begins: camera-frame index (fractional) for frames and
    samples, slot index for slot decisions. ``decisions`` are the decided line bits of the
    body, uint8 (rows, n), before de-whitening and FEC (NRZ: one row per slot; Manchester:
    one per slot pair), for diagnostics and bit-error counts against :func:`body_line_bits`.
    ``frames_per_slot`` is the recovered slot period in camera frames (NaN for slot input).
    """

    start: float
    header: FrameHeader | None
    payload: bytes | None
    crc_ok: bool
    bits_corrected: int
    codewords_uncorrectable: int
    decisions: NDArray[np.uint8] = field(repr=False)
    frames_per_slot: float = math.nan


@dataclass(frozen=True)
class ReceivedTransfer:
    """A whole transfer received: its bytes, the sender's CRC-32, and whether they agree."""

    transfer_id: int
    data: bytes
    sender_crc32: int
    frames: int

    @property
    def crc_ok(self) -> bool:
        """zlib.crc32 of the bytes equals the sender's."""
        return zlib.crc32(self.data) == self.sender_crc32


class TransferAssembler:
    """Joins the good frames of a transfer (keyed by id, length and CRC-32); repeats fill
    gaps. A transfer still incomplete when frames of another one arrive, or at
    :meth:`flush`, is given up and its missing frames counted."""

    def __init__(self, stats: LinkStats) -> None:
        self.stats = stats
        self._key: tuple[int, int, int] | None = None
        self._parts: dict[int, bytes] = {}
        self._count = 0
        self._last_done: tuple[int, int, int] | None = None
        self.done: list[ReceivedTransfer] = []

    @property
    def bytes_received(self) -> int:
        """Payload bytes held of the transfer in progress."""
        return sum(len(p) for p in self._parts.values())

    @property
    def in_progress(self) -> int | None:
        """Transfer id being assembled, if any."""
        return None if self._key is None else self._key[0]

    def add(self, header: FrameHeader, payload: bytes) -> ReceivedTransfer | None:
        """A good frame; returns the transfer when it is complete."""
        key = (header.transfer_id, header.total_length, header.transfer_crc32)
        if key == self._last_done and self._key is None:
            return None  # a repetition of what was already delivered
        if self._key is not None and key != self._key:
            self.flush()
        if self._key is None:
            self._key, self._parts, self._count = key, {}, header.count
        self._parts[header.seq] = payload
        if len(self._parts) < self._count:
            return None
        data = b"".join(self._parts[s] for s in range(self._count))
        t = ReceivedTransfer(header.transfer_id, data, header.transfer_crc32, self._count)
        self._last_done, self._key, self._parts = key, None, {}
        self.stats.transfers_ok += 1
        self.done.append(t)
        return t

    def flush(self) -> None:
        """Give up the transfer in progress (counting its missing frames)."""
        if self._key is not None:
            self.stats.frames_missing += self._count - len(self._parts)
            self.stats.transfers_lost += 1
        self._key, self._parts = None, {}


def _decode_body(rows: NDArray[np.uint8], payload_len: int | None,
                 shutters: int) -> tuple[bytes, int, int]:
    """Body bytes from the decided line rows (whitened, interleaved); payload_len None: the
    header's two codewords only."""
    n_cw = _codewords(payload_len) if payload_len is not None else 2
    r, c = _interleave_index(n_cw, shutters)
    if rows.shape[0] <= int(r.max()):
        return b"", 0, 0
    white = _prbs_cached(rows.shape[0] * shutters).reshape(rows.shape[0], shutters)
    coded = rows[r, c] ^ white[r, c]
    data, fixed, bad = secded_decode(coded.reshape(-1, _CW_BITS))
    return np.packbits(data.reshape(-1)).tobytes(), fixed, bad


def _payload_len(h: FrameHeader, shutters: int) -> int:
    p = frame_payload_bytes(shutters)
    return min(p, h.total_length - h.seq * p)


def _check_frame(h: FrameHeader, body: bytes, payload_len: int) -> tuple[bytes | None, bool]:
    end = HEADER_BYTES + payload_len
    if len(body) < end + CRC_BYTES:
        return None, False
    ok = zlib.crc32(body[:end]) == struct.unpack_from("<I", body, end)[0]
    return (body[HEADER_BYTES:end] if ok else None), ok


def _rows_from_decisions(dec: NDArray[np.uint8], coding: Coding) -> NDArray[np.uint8]:
    if coding is Coding.MANCHESTER:
        m = dec.shape[0] // 2
        # Hard slot decisions: (1, 0) is 1 and (0, 1) is 0; an invalid pair takes its
        # first half, and SECDED sees the error.
        return np.ascontiguousarray(dec[0:2 * m:2])
    return dec


def decode_slot_bits(bits: NDArray[np.uint8], cfg: LinkConfig) -> list[FrameResult]:
    """All optical frames in a run of slot decisions (uint8/bool, shape (slots, n)).

    Frames are found by correlating each slot's count of open shutters with the preamble
    and Barker word, so the run may start anywhere. The one-shot form of
    :meth:`OpticalReceiver.push_slot_bits`.
    """
    rx = OpticalReceiver(ReceiverConfig(cfg, frame_rate_hz=2.5 * cfg.toggle_rate_hz,
                                        exposure_s=1.0 / (2.5 * cfg.toggle_rate_hz)))
    out = rx.push_slot_bits(bits)
    out += rx.finish()
    return out


# ------------------------------------------------------------------------------------------
# Receiver: signal processing kernels (pure functions)
# ------------------------------------------------------------------------------------------

def _normalised_xcorr(signal: NDArray[np.float64], template: NDArray[np.float64]
                      ) -> NDArray[np.float64]:
    """Pearson correlation of ``template`` with every window of ``signal`` ('valid')."""
    L = template.size
    if signal.size < L:
        return np.empty(0)
    t = template - template.mean()
    tn = math.sqrt(float(t @ t))
    num = np.correlate(signal, t, mode="valid")
    c1 = np.concatenate([[0.0], np.cumsum(signal)])
    c2 = np.concatenate([[0.0], np.cumsum(signal * signal)])
    s1 = c1[L:] - c1[:-L]
    s2 = c2[L:] - c2[:-L]
    var = np.maximum(s2 - s1 * s1 / L, 0.0)
    den = np.sqrt(var) * tn
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(den > 1e-12 * max(1.0, float(np.max(den, initial=0.0))), num / den, 0.0)
    return np.asarray(r, np.float64)


def _box_template(q: NDArray[np.uint8], r0: float, eps: float, phase: float
                  ) -> NDArray[np.float64]:
    """Expected total light per camera frame for slot values ``q`` whose first boundary is
    at ``phase`` (camera-frame units): each exposure [k, k + ε] averages the slots."""
    n_frames = math.floor(phase + q.size * r0 - eps) + 1
    k = np.arange(n_frames, dtype=np.float64)
    edges = phase + r0 * np.arange(q.size + 1)
    cum = np.concatenate([[0.0], np.cumsum(q.astype(np.float64) * r0)])

    def open_time(t: NDArray[np.float64]) -> NDArray[np.float64]:
        m = np.clip(np.floor((t - phase) / r0).astype(np.int64), 0, q.size - 1)
        inside = np.clip(t - edges[m], 0.0, r0)
        v = cum[m] + inside * q[m]
        return np.where(t <= phase, 0.0, np.where(t >= edges[-1], cum[-1], v))

    return (open_time(k + eps) - open_time(k)) / eps


@dataclass(frozen=True, slots=True)
class _SlotClock:
    """Slot m of a frame begins at camera frame ``b0 + m · period`` (fractional)."""

    b0: float
    period: float

    def boundary(self, m: NDArray[np.int64] | int) -> NDArray[np.float64]:
        return np.asarray(self.b0 + np.asarray(m, np.float64) * self.period)


def _fit_slot_clock(activity: NDArray[np.float64], k0: int, b0_coarse: float, r0: float,
                    eps: float) -> _SlotClock:
    """Refine a frame's slot clock from the activity line (see module docstring, step 3).

    ``activity[j]`` belongs to camera frame ``k0 + j``; ``b0_coarse`` (absolute frame
    units) is the coarse position of slot 0's leading boundary.
    """
    offset = 0.5 * (1.0 - eps)  # activity centre lies this far after its boundary
    c0 = b0_coarse + offset
    block = max(8, round(_BLOCK_SLOTS * r0))
    n_blocks = activity.size // block
    if n_blocks == 0:
        return _SlotClock(b0_coarse, r0)
    a = activity[:n_blocks * block].reshape(n_blocks, block)
    a = a - a.mean(axis=1, keepdims=True)
    k = (k0 + np.arange(n_blocks * block, dtype=np.float64)).reshape(n_blocks, block)
    z = (a * np.exp(-2j * np.pi * (k - c0) / r0)).sum(axis=1)
    w = np.abs(z)
    if not np.any(w > 0):
        return _SlotClock(b0_coarse, r0)
    resid = -np.angle(z) / (2 * np.pi)  # phase of the boundaries against the coarse clock
    xb = k.mean(axis=1) - c0
    if n_blocks >= 3:
        sw = w.sum()
        xm, rm = (w * xb).sum() / sw, (w * resid).sum() / sw
        var = (w * (xb - xm) ** 2).sum()
        v = (w * (xb - xm) * (resid - rm)).sum() / var if var > 0 else 0.0
        # ±200 ppm between the two clocks at most (±100 ppm each); clamp a wild fit.
        v = float(np.clip(v, -3e-4 / r0, 3e-4 / r0))
        u = rm - v * xm
    else:
        u, v = float((w * resid).sum() / w.sum()), 0.0
    period = r0 / (1.0 - v * r0)
    c = c0 + u * period
    return _SlotClock(c - offset, period)


def _slot_frames(clock: _SlotClock, m: NDArray[np.int64], eps: float) -> NDArray[np.int64]:
    """The camera frame read for each slot: exposure centred nearest the slot's centre."""
    centre = clock.boundary(m) + 0.5 * clock.period
    return np.rint(centre - 0.5 * eps).astype(np.int64)


def _footprints(train_px: NDArray[np.float64], codes: NDArray[np.int8]) -> NDArray[np.float64]:
    """Ĝ (n, P): each shutter's open-minus-closed image, from the training slots' pixels
    (N_T, P) and the ±1 codes (N_T, n): Ĝ = (2 / N_T) codesᵀ · x."""
    return (2.0 / codes.shape[0]) * (codes.T.astype(np.float64) @ train_px)


def _zf_photometry(g: NDArray[np.float64]) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Support pixels S and the zero-forcing matrix (|S|, n) for footprints ``g`` (n, P):
    a frame's states by least squares are x_S · G_S⁺."""
    total = g.sum(axis=0)
    peak = float(total.max(initial=0.0))
    support = np.flatnonzero(total >= SUPPORT_FRACTION * peak) if peak > 0 else np.arange(
        g.shape[1])
    gs = g[:, support]
    # G⁺ = Gᵀ (G Gᵀ)⁻¹ through the n × n Gram matrix: the same least squares as an SVD of
    # the n × |S| footprints, a hundred times cheaper; the SVD only when G is near singular.
    gram = gs @ gs.T
    eig = np.linalg.eigvalsh(gram)
    if eig[0] > 1e-10 * eig[-1] > 0:
        return support, np.asarray(np.linalg.solve(gram, gs).T, np.float64)
    return support, np.asarray(np.linalg.pinv(gs), np.float64)


# ------------------------------------------------------------------------------------------
# Receiver: the streaming state machine
# ------------------------------------------------------------------------------------------

@dataclass
class _FrameCtx:
    b0: float  # coarse slot-0 boundary (absolute camera-frame units)
    clock: _SlotClock | None = None
    header: FrameHeader | None = None
    payload_len: int | None = None
    theta: NDArray[np.float64] | None = None


class OpticalReceiver:
    """The messenger's on-board optical receiver: a stream in, decoded frames out.

    Feed it with exactly one of :meth:`push_frames`, :meth:`push_samples` or
    :meth:`push_slot_bits` (contiguous chunks; :meth:`reset` after a gap). Each push returns
    the optical frames completed by it; good frames also go to :attr:`assembler`, whose
    :attr:`TransferAssembler.done` lists the whole transfers. Pure: no I/O, no clock.
    """

    def __init__(self, cfg: ReceiverConfig, chunk_frames: int = 2048) -> None:
        self.cfg = cfg
        self.link = cfg.link
        self.stats = LinkStats()
        self.assembler = TransferAssembler(self.stats)
        self._chunk = chunk_frames
        n = self.link.shutters
        self._codes = hadamard_training(n)
        self._pattern = sync_pattern()
        r0, eps = cfg.frames_per_slot, cfg.exposure_frames
        self._templates = [
            _box_template(self._pattern[PREAMBLE_SLOTS - _SYNC_TAIL:], r0, eps, j / _SYNC_PHASES)
            for j in range(_SYNC_PHASES)
        ]
        pre, sync, train, _ = frame_layout(0, self.link)
        self._head_slots = pre + sync + train
        # Rows that hold the header's two codewords (block 0, or blocks 0 and 1 if n = 1).
        hdr_rows = _CW_BITS * -(-2 // n)
        self._hdr_slots = 2 * hdr_rows if self.link.coding is Coding.MANCHESTER else hdr_rows
        # Pixels are kept long enough to reach back to a training found late.
        self._ring_len = math.ceil((self._head_slots + self._hdr_slots + 8) * r0) + \
            chunk_frames
        self.reset()

    # -- state -----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the stream (after a gap); counts and assembled transfers are kept."""
        self._mode: str | None = None
        self._base = 0  # absolute index of history[0]
        self._n = 0  # frames (or slots) received so far
        self._T = np.empty(0)
        self._A = np.empty(0)
        self._Y = np.empty((0, self.link.shutters))
        self._ring = np.empty((0, 0))
        self._ring_base = 0
        self._last_px: NDArray[np.float64] | None = None
        self._last_y: NDArray[np.float64] | None = None
        self._zf: tuple[NDArray[np.intp], NDArray[np.float64]] | None = None
        self._y_valid_from = 0  # Y rows before this absolute index are stale
        self._search_from = 0
        self._ctx: _FrameCtx | None = None
        self._bits = np.empty((0, self.link.shutters), np.uint8)

    def finish(self) -> list[FrameResult]:
        """End of the stream: decide what can be decided, give up incomplete transfers."""
        out = self._process(final=True) if self._mode in ("frames", "samples") else (
            self._process_bits(final=True) if self._mode == "bits" else [])
        self.assembler.flush()
        return out

    # -- inputs ----------------------------------------------------------------------------
    def push_frames(self, frames: NDArray[np.uint16]) -> list[FrameResult]:
        """Receive-camera frames, shape (K, rows, columns), consecutive camera frames."""
        f = np.asarray(frames)
        if f.ndim != 3 or f.shape[0] == 0:
            raise ShutterLinkError(f"frames of shape {f.shape}: expected (K ≥ 1, rows, cols)")
        self._set_mode("frames")
        out: list[FrameResult] = []
        for s in range(0, f.shape[0], self._chunk):
            px = f[s:s + self._chunk].reshape(min(self._chunk, f.shape[0] - s), -1).astype(
                np.float64)
            self._append_pixels(px)
            out += self._process(final=False)
        return out

    def push_samples(self, samples: NDArray[np.floating]) -> list[FrameResult]:
        """Per-shutter intensity samples, shape (K, n): one row per camera frame."""
        y = np.asarray(samples, np.float64)
        if y.ndim != 2 or y.shape[1] != self.link.shutters or y.shape[0] == 0:
            raise ShutterLinkError(f"samples of shape {y.shape}: expected (K ≥ 1, "
                                   f"{self.link.shutters})")
        self._set_mode("samples")
        out: list[FrameResult] = []
        for s in range(0, y.shape[0], self._chunk):
            self._append_samples(y[s:s + self._chunk])
            out += self._process(final=False)
        return out

    def push_slot_bits(self, bits: NDArray[np.uint8] | NDArray[np.bool_]) -> list[FrameResult]:
        """Slot decisions, shape (M, n), 0/1: one row per slot (bit-level channel)."""
        b = np.asarray(bits)
        if b.ndim != 2 or b.shape[1] != self.link.shutters:
            raise ShutterLinkError(f"slot bits of shape {b.shape}: expected (M, "
                                   f"{self.link.shutters})")
        self._set_mode("bits")
        self._bits = np.concatenate([self._bits, (b != 0).astype(np.uint8)])
        self._n += b.shape[0]
        return self._process_bits(final=False)

    def _set_mode(self, mode: str) -> None:
        if self._mode is None:
            self._mode = mode
        elif self._mode != mode:
            raise ShutterLinkError(f"this receiver is fed {self._mode}; reset() before {mode}")

    # -- features --------------------------------------------------------------------------
    def _append_pixels(self, px: NDArray[np.float64]) -> None:
        prev = self._last_px if self._last_px is not None else px[:1]
        d = np.diff(np.concatenate([prev, px]), axis=0)
        act = np.einsum("ij,ij->i", d, d)
        if self._last_px is None:
            act[0] = 0.0
        self._last_px = px[-1:].copy()
        if self._ring.size == 0:
            self._ring, self._ring_base = px, self._n
        else:
            self._ring = np.concatenate([self._ring, px])
        drop = self._ring.shape[0] - self._ring_len
        if drop > 0:
            self._ring = self._ring[drop:]
            self._ring_base += drop
        y = np.full((px.shape[0], self.link.shutters), np.nan)
        if self._zf is not None:
            support, pinv = self._zf
            y = px[:, support] @ pinv
        self._extend(px.sum(axis=1), act, y)

    def _append_samples(self, y: NDArray[np.float64]) -> None:
        prev = self._last_y if self._last_y is not None else y[:1]
        d = np.diff(np.concatenate([prev, y]), axis=0)
        act = np.einsum("ij,ij->i", d, d)
        if self._last_y is None:
            act[0] = 0.0
        self._last_y = y[-1:].copy()
        self._extend(y.sum(axis=1), act, y)

    def _extend(self, t: NDArray[np.float64], a: NDArray[np.float64],
                y: NDArray[np.float64]) -> None:
        self._T = np.concatenate([self._T, t])
        self._A = np.concatenate([self._A, a])
        self._Y = np.concatenate([self._Y, y])
        self._n += t.size

    def _trim(self, keep_from: int) -> None:
        cut = min(max(0, keep_from - self._base), self._T.size)
        if cut > 0:
            self._T, self._A, self._Y = self._T[cut:], self._A[cut:], self._Y[cut:]
            self._base += cut

    # -- frames and samples ----------------------------------------------------------------
    def _process(self, final: bool) -> list[FrameResult]:
        out: list[FrameResult] = []
        r0, _eps = self.cfg.frames_per_slot, self.cfg.exposure_frames
        while True:
            if self._ctx is None:
                b0 = self._find_sync()
                if b0 is None:
                    keep = self._n - len(self._templates[0]) - math.ceil(
                        (PREAMBLE_SLOTS + 2) * r0)
                    self._search_from = max(self._search_from, keep)
                    break
                self._ctx = _FrameCtx(b0)
            ctx = self._ctx
            # Training and header must have arrived (plus a margin for the fit).
            need = ctx.b0 + (self._head_slots + self._hdr_slots + _GUARD_SLOTS) * r0 + 2
            if ctx.payload_len is None and self._n < need:
                if final:
                    self._ctx = None
                    self.stats.headers_failed += 1
                break
            if ctx.payload_len is None and not self._start_frame(ctx):
                self.stats.headers_failed += 1
                diag = self.cfg.diagnostic_payload_len
                if diag is None or ctx.clock is None or ctx.theta is None:
                    self._search_from = int(ctx.b0 + len(self._pattern) * r0)
                    self._ctx = None
                    continue
                ctx.payload_len = diag
            assert ctx.payload_len is not None
            total = self._head_slots + body_slot_count(ctx.payload_len, self.link)
            # The last slot's frame must be in: its exposure ends within a slot of the
            # frame's end at any clock offset the fit allows (±300 ppm).
            end = ctx.b0 + total * r0 * 1.0003 + 2
            if self._n < end and not final:
                break
            out.append(self._finish_frame(ctx, total))
            self._search_from = int(ctx.b0 + (total - 1) * r0)
            self._ctx = None
        keep = self._search_from if self._ctx is None else int(self._ctx.b0)
        self._trim(keep - int(PREAMBLE_SLOTS * r0) - 8)
        return out

    def _find_sync(self) -> float | None:
        start = max(self._search_from, self._base)
        sig = self._T[start - self._base:]
        r0 = self.cfg.frames_per_slot
        length = min(t.size for t in self._templates)
        rows = [_normalised_xcorr(sig, t[:length]) for t in self._templates]
        if rows[0].size == 0:
            return None
        r = np.stack(rows)  # (phase, position)
        hits = np.flatnonzero(r.max(axis=0) >= SYNC_MIN_CORRELATION)
        if hits.size == 0:
            return None
        # The preamble is periodic, so shifts by whole slot pairs correlate too: the frame
        # start is the best score within a sync word's length of the first hit.
        span = math.ceil(len(BARKER13) * r0)
        if hits[0] + span + length + 2 > sig.size:
            return None  # the peak may still be ahead: wait for more frames
        win = r[:, hits[0]:hits[0] + span + 1]
        j, i = np.unravel_index(int(np.argmax(win)), win.shape)
        k = int(hits[0] + i)
        return start + k + j / _SYNC_PHASES - (PREAMBLE_SLOTS - _SYNC_TAIL) * r0

    def _clock(self, ctx: _FrameCtx, slots: int) -> _SlotClock:
        r0, eps = self.cfg.frames_per_slot, self.cfg.exposure_frames
        k0 = max(self._base, math.floor(ctx.b0))
        k1 = min(self._n, math.ceil(ctx.b0 + slots * r0 * 1.0003) + 1)
        return _fit_slot_clock(self._A[k0 - self._base:k1 - self._base], k0, ctx.b0, r0, eps)

    def _slot_values(self, clock: _SlotClock, m: NDArray[np.int64]) -> NDArray[np.float64]:
        k = _slot_frames(clock, m, self.cfg.exposure_frames)
        idx = np.clip(k - self._base, 0, self._Y.shape[0] - 1)
        return self._Y[idx]

    def _start_frame(self, ctx: _FrameCtx) -> bool:
        n = self.link.shutters
        pre, sync, train, _ = frame_layout(0, self.link)
        clock = self._clock(ctx, self._head_slots + self._hdr_slots)
        m_train = np.arange(pre + sync, pre + sync + train)
        if self._mode == "frames":
            k = _slot_frames(clock, m_train, self.cfg.exposure_frames)
            if k.min() < self._ring_base or k.max() >= self._n:
                return False
            px = self._ring[k - self._ring_base]
            g = _footprints(px, self._codes)
            self._zf = _zf_photometry(g)
            support, pinv = self._zf
            # Re-read every frame from the training on with this frame's footprints.
            k_from = max(int(k.min()), self._ring_base, self._base)
            rows = self._ring[k_from - self._ring_base:self._n - self._ring_base]
            self._Y[k_from - self._base:] = rows[:, support] @ pinv
        y_train = self._slot_values(clock, m_train)
        if not np.all(np.isfinite(y_train)):
            return False
        ctx.clock, ctx.theta = clock, y_train.mean(axis=0)
        m_hdr = np.arange(self._head_slots, self._head_slots + self._hdr_slots)
        dec = self._decide(self._slot_values(clock, m_hdr), ctx.theta)
        head, _, _ = _decode_body(dec, None, n)
        h = FrameHeader.unpack(head)
        if h is None or h.count != frame_count(h.total_length, n):
            return False
        ctx.header, ctx.payload_len = h, _payload_len(h, n)
        return True

    def _decide(self, y: NDArray[np.float64], theta: NDArray[np.float64]) -> NDArray[np.uint8]:
        """NRZ: slot decisions; Manchester: decided rows (first half brighter = 1)."""
        if self.link.coding is Coding.MANCHESTER:
            m = y.shape[0] // 2
            return (y[0:2 * m:2] > y[1:2 * m:2]).astype(np.uint8)
        return (y > theta).astype(np.uint8)

    def _finish_frame(self, ctx: _FrameCtx, total: int) -> FrameResult:
        assert ctx.payload_len is not None and ctx.theta is not None
        n = self.link.shutters
        clock = self._clock(ctx, total)
        m_body = np.arange(self._head_slots, total)
        rows = self._decide(self._slot_values(clock, m_body), ctx.theta)
        if ctx.header is None:  # diagnostic decisions of a frame whose header failed
            return FrameResult(clock.b0, None, None, False, 0, 0, rows, clock.period)
        body, fixed, bad = _decode_body(rows, ctx.payload_len, n)
        payload, ok = _check_frame(ctx.header, body, ctx.payload_len)
        return self._account(FrameResult(clock.b0, ctx.header, payload, ok, fixed, bad, rows,
                                         clock.period))

    def _account(self, res: FrameResult) -> FrameResult:
        self.stats.bits_corrected += res.bits_corrected
        self.stats.codewords_uncorrectable += res.codewords_uncorrectable
        if res.crc_ok and res.header is not None and res.payload is not None:
            self.stats.frames_ok += 1
            self.assembler.add(res.header, res.payload)
        else:
            self.stats.frames_crc_failed += 1
        return res

    # -- slot decisions --------------------------------------------------------------------
    def _process_bits(self, final: bool) -> list[FrameResult]:
        out: list[FrameResult] = []
        n = self.link.shutters
        q = self._pattern.astype(np.float64)
        while True:
            counts = self._bits.sum(axis=1).astype(np.float64)
            r = _normalised_xcorr(counts, q)
            hits = np.flatnonzero(r >= SYNC_MIN_CORRELATION)
            if hits.size == 0:
                keep = max(0, self._bits.shape[0] - q.size)
                self._bits = self._bits[keep:]
                self._base += keep
                break
            span = len(BARKER13)  # as in _find_sync: the best score near the first hit
            if hits[0] + span >= r.size and not final:
                self._drop_bits(int(hits[0]))
                break
            k = int(hits[0] + np.argmax(r[hits[0]:hits[0] + span + 1]))
            hdr_end = k + self._head_slots + self._hdr_slots
            if hdr_end > self._bits.shape[0]:
                self._drop_bits(k)
                break
            rows = _rows_from_decisions(self._bits[k + self._head_slots:hdr_end],
                                        self.link.coding)
            head, _, _ = _decode_body(rows, None, n)
            h = FrameHeader.unpack(head)
            if h is None or h.count != frame_count(h.total_length, n):
                self.stats.headers_failed += 1
                self._drop_bits(k + q.size)
                continue
            plen = _payload_len(h, n)
            total = self._head_slots + body_slot_count(plen, self.link)
            if k + total > self._bits.shape[0]:
                self._drop_bits(k)
                if final:
                    self.stats.frames_crc_failed += 1
                break
            dec = _rows_from_decisions(self._bits[k + self._head_slots:k + total],
                                       self.link.coding)
            body, fixed, bad = _decode_body(dec, plen, n)
            payload, ok = _check_frame(h, body, plen)
            out.append(self._account(FrameResult(float(self._base + k), h, payload, ok, fixed,
                                                 bad, dec.copy())))
            self._drop_bits(k + total)
        return out

    def _drop_bits(self, k: int) -> None:
        self._bits = self._bits[k:]
        self._base += k
