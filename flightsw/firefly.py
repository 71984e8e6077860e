"""Firefly communication: messages as LED on-off patterns read by other sails' sun sensors.

A pure kernel: no I/O, no wall clock, no module state. Every time is an integer nanosecond
count of *this sail's own clock* (the beacon's sail time); the only inputs are the flash
records the sun sensor reports (SUN_FlashFrame + SUN_Flash) and calls from the flight
software; the only output is what the LED array should do (LED_Cmd) and the messages
received. The flight software (``flightsw.app``) calls, per flash record and per step::

    ff = Firefly(FireflyConfig(node_id=3, frame_period_ns=100_000_000))
    ff.on_flash_frame(frame_time_ns, [Flash(alpha_deg, beta_deg, dbw_m2), ...],
                      exposure_ns=exposure_us * 1000)       # one call per SUN_FlashFrame
    ff.send(Message(src=3, dst=7, type=MsgType.REQUEST, payload=b"pos?"))
    ff.poll(now_ns)                                         # each step / at next_wakeup_ns()
    cmd = ff.next_led_command(now_ns)   # LedCommand(t_ns, mode, duration_us) due now, or None
    seq = ff.next_led_sequence()        # with led_sequences: a whole transmission, or None
    ff.received()                       # messages for this sail (and broadcasts), drained
    ff.neighbours()                     # id → bearing, calibrated irradiance, range, last seen

Physical layer (what the optics allow)
--------------------------------------
The receiver samples the light only through its CCD frames: FrameRate_Hz of *its* clock,
each exposing min(1/f − 1 ms, 65.535 ms) (65.5 ms of every 100 ms at the power-on 10 Hz),
and the sensor reports each flash's bearing and calibrated irradiance, i.e. the fluence
collected during the exposure divided by the exposure. So a symbol must be longer than a
frame, and a frame straddling an edge reports a *partial* irradiance: the share of its
exposure that was lit. Symbols are on-off keyed, ``frames_per_symbol`` (≥ 2, default 3)
nominal frame periods long on the sender's clock: with 3, every symbol holds at least two
whole exposures of any receiver (3P ≥ 2P + E), so a "1" is missed only if both are (the
decision is an OR of the whole exposures inside the symbol). That is 1/3 of the
FrameRate/2 ceiling of a camera-read LED (ICD: "bounds the LED link at FrameRate/2 bit/s").

The frame on the light::

    preamble 101010101010 | sync 1111100110101 | stuffed: header 24 b, payload 8n b, CRC-16 |1

- preamble: six rising and six falling edges, from which the receiver finds the sender's
  symbol clock (phase and rate) in its own frame times;
- sync: the 13-bit Barker word; its run of five 1s can never occur in stuffed data or in
  the preamble, so its first exact match is the frame's start;
- header: source id, destination id (0xFF = broadcast), then type (2 bits: DATA, REQUEST,
  ANSWER), sequence (2 bits), payload length (4 bits, 0 … 15 bytes);
- CRC-16/IBM-3740 (CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final XOR;
  check value 0x29B1 for ``b"123456789"``) over header and payload: every 1-, 2- and
  3-bit error and every burst ≤ 16 bits in frames this short is caught, and other patterns
  pass with chance 2^-16;
- bit stuffing after every run of 4 equal bits (the complement is inserted, as CAN does
  after 5): a transition at least every 5 symbols keeps the receiver's clock locked; a
  received run of 5 inside the frame is a framing error;
- a final "1": the last light marks the end of the frame for everyone who watches.

Symbol timing recovery
----------------------
No two sails share a clock and each CCD's frames run at the receiver's rate and phase.
The decoder works in the receiver's frame times only. Per transmitter (a *track*: flashes
associated by bearing within ``gate_deg``, so several transmitters at different bearings
are decoded side by side) it measures each edge of the light: from a frame that straddles
it (the partial irradiance over the track's full-exposure level gives where in the
exposure the light started or stopped), or, when the edge fell in the dead time between
two exposures, at the middle of that gap (with a weight for its larger error). The edges'
times against their symbol index are fitted by weighted least squares, τ = a + b·k, with a
weak prior b ≈ nominal symbol period: a is the phase, b the sender's symbol period in the
receiver's clock (so b / nominal − 1 is the two clocks' relative drift, reported). Each
new edge gets its index from the fit so far and is dropped if it lies more than a quarter
symbol off (a missed or false detection inside a symbol makes such a spurious edge).
Because the fit follows the rate, drift does not accumulate: the tests decode at ±1000 ppm
on each side (2000 ppm relative, the scenario schema's limit) with random frame phases.

Medium access (the paper's §6.2 flashing protocol)
--------------------------------------------------
1. If a sail transmits, the others stop and observe: a sail that sees light defers; its
   back-off counter freezes and resumes after the next quiet (802.11's DCF rule, so a sail
   that lost a round keeps its earlier place).
2.-3. A sail the message concerns (addressed to it) gives up its option to transmit in the
   contention that follows, 4. but answers a service request addressed to it: the answer
   goes out in a reserved answer slot right after the request, before anyone may contend.
5. When the channel falls silent the others contend: after the contention offset (long
   enough for an answer to have started and been seen; only the quiet's if the light
   that ended was a whole message, decoded or its own, that asks no answer) each draws a
   slot uniformly in [0, CW − 1] and transmits in it unless it saw light first. A slot
   lasts the reporting latency plus a few frames, so a transmission in slot j is seen by
   every sail before slot j + 1 begins: only equal draws collide.
   The law is binary exponential back-off (CW doubles after a collision, from ``cw_min``
   to ``cw_max``, and returns to ``cw_min`` after a success) rather than p-persistence,
   because the number of contenders is not known in advance (sails come in and out of
   range) and BEB adapts to it without an estimate; with n fresh contenders the first
   round is clean with probability Σ_k n/W · ((W−1−k)/W)^(n−1) (the tests count it).
6. Collision detection: the sender keeps observing while it sends (its sun sensor does not
   see its own LEDs). Light from another bearing that began before its own first symbol
   (within one frame's uncertainty) means the other was first: it aborts (LED off) and
   backs off with a doubled window; light that began clearly after it lets it continue.

Distances: each track's full-exposure irradiance E and, with the senders' calibrated
intensity I (``led_intensity_w_sr``), the inverse-square range sqrt(I / E) (ICD sensor
conventions; an LED seen off its axis by ψ sends I cosⁿψ, and the range comes out long by
1/√cosⁿψ).

Not done here: pulse-coupled (Mirollo–Strogatz / reachback firefly) synchronisation of
slots. The slot grid is instead aligned by every sail on the same observed event, the last
light of the previous frame, to within a frame period.
"""

from __future__ import annotations

import enum
import math
import random
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

__all__ = [
    "BROADCAST",
    "MAX_PAYLOAD",
    "PREAMBLE",
    "SYNC",
    "DecoderCounters",
    "Firefly",
    "FireflyConfig",
    "FireflyCounters",
    "Flash",
    "FlashDecoder",
    "LedCommand",
    "LedMode",
    "LedSequence",
    "MacState",
    "Message",
    "MsgType",
    "Neighbour",
    "Received",
    "SentRecord",
    "TxLog",
    "crc16",
    "destuff",
    "encode_symbols",
    "frame_bits",
    "on_intervals",
    "stuff",
]

NS = 1_000_000_000
BROADCAST = 0xFF
MAX_PAYLOAD = 15
PREAMBLE: tuple[int, ...] = (1, 0) * 6
SYNC: tuple[int, ...] = (1, 1, 1, 1, 1, 0, 0, 1, 1, 0, 1, 0, 1)  # Barker 13
TAIL: tuple[int, ...] = (1,)
STUFF_RUN = 4
HEADER_BITS = 24
CRC_BITS = 16
DEAD_TIME_NS = 1_000_000  # the CCD's readout dead time (datasheet)
MAX_EXPOSURE_NS = 65_535_000  # SUN_FlashFrame.Exposure_us is 16 bits
_FULL = 0.85  # a frame above this share of the track's level counts as wholly lit
_SLOPE_PRIOR = 20.0  # weight of the nominal symbol period, in (edge weight × symbols²)
_SOFT_EDGE_SIGMA_NS = 3.0e6


class MsgType(enum.IntEnum):
    """What a message is (2 bits of the header)."""

    DATA = 0
    REQUEST = 1  # a service request: the destination answers at once
    ANSWER = 2


@dataclass(frozen=True, slots=True)
class Message:
    """One firefly message: ``src`` and ``dst`` node ids (0 … 254; dst 255 = broadcast),
    its type, a 2-bit sequence number (answers copy the request's) and 0 … 15 bytes."""

    src: int
    dst: int
    type: MsgType
    payload: bytes = b""
    seq: int = 0

    def __post_init__(self) -> None:
        if not (0 <= self.src < BROADCAST and 0 <= self.dst <= BROADCAST):
            raise ValueError(f"Message src {self.src!r}, dst {self.dst!r}: expected src "
                             "0 … 254 and dst 0 … 255 (255 = broadcast)")
        if len(self.payload) > MAX_PAYLOAD:
            raise ValueError(f"Message payload of {len(self.payload)} bytes: expected ≤ "
                             f"{MAX_PAYLOAD}")
        if not 0 <= self.seq <= 3:
            raise ValueError(f"Message seq {self.seq!r}: expected 0 … 3")

    def pack(self) -> bytes:
        """Header and payload, the bytes the CRC covers."""
        return bytes([self.src, self.dst,
                      (int(self.type) << 6) | (self.seq << 4) | len(self.payload)]
                     ) + self.payload

    @classmethod
    def unpack(cls, data: bytes) -> Message | None:
        """The message of ``pack()``'s bytes, or None if they are not one."""
        if len(data) < 3:
            return None
        n = data[2] & 0x0F
        kind = data[2] >> 6
        if len(data) != 3 + n or kind > int(MsgType.ANSWER) or data[0] == BROADCAST:
            return None
        return cls(data[0], data[1], MsgType(kind), bytes(data[3:]), (data[2] >> 4) & 3)

    @property
    def bits(self) -> int:
        """Payload bits (what throughput counts)."""
        return 8 * len(self.payload)


def crc16(data: bytes) -> int:
    """CRC-16/IBM-3740 (CCITT-FALSE): poly 0x1021, init 0xFFFF, MSB first, no final XOR."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _to_bits(data: bytes) -> list[int]:
    return [(b >> (7 - i)) & 1 for b in data for i in range(8)]


def _to_bytes(bits: Sequence[int]) -> bytes:
    return bytes(sum(bits[8 * i + j] << (7 - j) for j in range(8)) for i in range(len(bits) // 8))


def frame_bits(msg: Message) -> list[int]:
    """Header, payload and CRC-16 as bits, MSB first (before stuffing)."""
    body = msg.pack()
    return _to_bits(body + crc16(body).to_bytes(2, "big"))


def stuff(bits: Iterable[int]) -> list[int]:
    """Insert the complement after every run of 4 equal bits."""
    out: list[int] = []
    run_bit, run = -1, 0
    for b in bits:
        out.append(b)
        run = run + 1 if b == run_bit else 1
        run_bit = b
        if run == STUFF_RUN:
            out.append(1 - b)
            run_bit, run = 1 - b, 1
    return out


def destuff(symbols: Iterable[int]) -> list[int] | None:
    """Remove stuff bits; None on a stuffing violation (5 equal symbols)."""
    out: list[int] = []
    run_bit, run = -1, 0
    for s in symbols:
        if run == STUFF_RUN:
            if s == run_bit:
                return None
            run_bit, run = s, 1
            continue
        out.append(s)
        run = run + 1 if s == run_bit else 1
        run_bit = s
    return out


def encode_symbols(msg: Message) -> tuple[int, ...]:
    """The whole on-off symbol sequence of a message (1 = LED lit for one symbol)."""
    return PREAMBLE + SYNC + tuple(stuff(frame_bits(msg))) + TAIL


def on_intervals(symbols: Sequence[int], t0_ns: int, symbol_ns: int) -> list[tuple[int, int]]:
    """The LED's lit intervals (start, duration) in ns for ``symbols`` sent from ``t0_ns``:
    runs of 1s merged into one pulse each."""
    out: list[tuple[int, int]] = []
    k = 0
    while k < len(symbols):
        if symbols[k]:
            j = k
            while j < len(symbols) and symbols[j]:
                j += 1
            out.append((t0_ns + k * symbol_ns, (j - k) * symbol_ns))
            k = j
        else:
            k += 1
    return out


# ---------------------------------------------------------------------------------------
# Receiving
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Flash:
    """One detected flash as SUN_Flash gives it: bearing (ICD sensor frame) and calibrated
    irradiance in dBW/m²; ``face`` 1 for a sensor's back head (SUN_BackFlash: bearing in
    that head's frame), whose flashes form tracks of their own."""

    alpha_deg: float
    beta_deg: float
    irradiance_dbw_m2: float
    face: int = 0

    @property
    def irradiance_w_m2(self) -> float:
        """Irradiance in W/m²."""
        return 10.0 ** (self.irradiance_dbw_m2 / 10.0)


@dataclass(frozen=True, slots=True)
class Received:
    """A decoded message and what the light told of its sender (receiver's clock, ns).

    ``end_ns`` is the end of its last symbol; ``symbol_ns`` the sender's symbol period
    measured in the receiver's clock; ``irradiance_w_m2`` the track's full-exposure level;
    ``face`` the head that saw it (0 front, 1 back: α, β are in that head's frame).
    """

    msg: Message
    start_ns: int
    end_ns: int
    symbol_ns: float
    alpha_deg: float
    beta_deg: float
    irradiance_w_m2: float
    track: int
    face: int = 0


@dataclass
class DecoderCounters:
    """What the decoder saw: frames, messages, checksum failures, framing errors (a
    preamble seen but no frame completed: no sync, a stuffing violation, a bad header, or
    the light stopped), spurious tracks (light that never looked like a preamble), and
    edges dropped as off the symbol grid."""

    frames: int = 0
    flashes: int = 0
    decoded: int = 0
    checksum_failures: int = 0
    framing_errors: int = 0
    spurious: int = 0
    edges_rejected: int = 0


class _State(enum.Enum):
    IDLE = 0
    HUNT = 1
    DATA = 2
    WAIT = 3  # frame done or failed: wait for the light to stop


class _Track:
    """One transmitter, known by its bearing."""

    def __init__(self, ident: int, alpha: float, beta: float, dec: FlashDecoder,
                 face: int = 0) -> None:
        self.ident = ident
        self.alpha, self.beta = alpha, beta
        self.face = face
        self.dec = dec
        self.state = _State.IDLE
        self.lit: dict[int, float] = {}
        self.levels: deque[float] = deque(maxlen=32)
        self.last_lit_j = -1
        self.last_lit_end_ns = -(2**62)
        self.burst_first: tuple[int, int] | None = None
        self.level_w_m2 = 0.0
        self._reset_burst()

    def _reset_burst(self) -> None:
        self.j0 = -1
        self.edges: list[tuple[bool, int]] = []  # (rising, frame index)
        self.n_edges_ok = 0
        self.t0 = 0
        self.a = 0.0
        self.b = float(self.dec.symbol_ns)
        self.fit_key: tuple[int, float] | None = None
        self.rejected = 0
        self.k = 0
        self.p = -1
        self.bits: list[int] = []
        self.data: list[int] = []
        self.k_sync_end = 0
        self.run_bit, self.run = -1, 0

    # -- input ------------------------------------------------------------------------
    def light(self, j: int, irr: float, alpha: float, beta: float) -> None:
        """The track is lit in frame j."""
        self.lit[j] = irr
        self.levels.append(irr)
        # Mostly the latest bearing (its noise is ~0.002°): a receiver that turns while a
        # message comes moves it by whole steps, and a slow average would lag out of gate.
        self.alpha += 0.75 * (alpha - self.alpha)
        self.beta += 0.75 * (beta - self.beta)
        self.last_lit_j = j
        self.last_lit_end_ns = self.dec.fe(j)
        if self.state is _State.IDLE:
            self.state = _State.HUNT
            self._reset_burst()
            self.j0 = j
            self.p = j - 1
            self.burst_first = (self.dec.fs(j), self.dec.fe(j))
            self.dec.burst_starts.append(self.burst_first)

    def _ref(self) -> float:
        v = sorted(self.levels)
        return v[min(len(v) - 1, (7 * len(v)) // 10)] if v else 0.0

    def step(self, j: int) -> list[Received]:
        """Frame j has been seen (lit or not): edges, symbols, frames."""
        dec = self.dec
        latest = dec.fe(j)
        idle_ns = dec.idle_ns
        if self.state is _State.WAIT:
            if latest - self.last_lit_end_ns >= idle_ns:
                self._to_idle()
            return []
        if j >= self.j0 and dec.has(j - 1):
            now_lit, was_lit = j in self.lit, (j - 1) in self.lit
            if now_lit != was_lit and dec.contiguous(j - 1, j):
                self.edges.append((now_lit, j))
        self.level_w_m2 = self._ref()
        out: list[Received] = []
        while self.state in (_State.HUNT, _State.DATA) and self.edges:
            self._fit()
            ws = self.t0 + self.a + self.b * self.k
            we = ws + self.b
            if latest < we:
                break
            bit = self._decide(ws, we)
            self.k += 1
            got = self._symbol(bit)
            if got is not None:
                out.append(got)
        if self.state in (_State.HUNT, _State.DATA) and latest - self.last_lit_end_ns >= idle_ns:
            self._fail()  # the light stopped before a frame completed
        return out

    def _to_idle(self) -> None:
        self.dec.counters.edges_rejected += self.rejected
        self.state = _State.IDLE
        self.lit.clear()
        self._reset_burst()

    def _fail(self) -> None:
        c = self.dec.counters
        if self.n_edges_ok >= 4:
            c.framing_errors += 1
        else:
            c.spurious += 1
        self.state = _State.WAIT
        if self.last_lit_end_ns <= self.dec.latest_fe - self.dec.idle_ns:
            self._to_idle()

    # -- timing -------------------------------------------------------------------------
    def _edge_time(self, rising: bool, j: int, ref: float) -> tuple[float, float]:
        dec = self.dec
        fs0, fe0, fs1, fe1 = dec.fs(j - 1), dec.fe(j - 1), dec.fs(j), dec.fe(j)
        if ref > 0.0:
            if rising:
                lvl = self.lit[j] / ref
                if lvl < _FULL:
                    return fe1 - lvl * (fe1 - fs1), 1.0
            else:
                lvl = self.lit[j - 1] / ref
                if lvl < _FULL:
                    return fs0 + lvl * (fe0 - fs0), 1.0
        gap = max(fs1 - fe0, 1)
        return 0.5 * (fe0 + fs1), min(1.0, 12.0 * _SOFT_EDGE_SIGMA_NS**2 / gap**2)

    def _fit(self) -> None:
        ref = self.level_w_m2
        key = (len(self.edges), ref)
        if key == self.fit_key or not self.edges:
            return
        self.fit_key = key
        nominal = float(self.dec.symbol_ns)
        sw = swk = swkk = swt = swkt = 0.0
        a, b = 0.0, nominal
        t0: float | None = None
        ok = rejected = 0
        for rising, j in self.edges:
            tau, w = self._edge_time(rising, j, ref)
            if t0 is None:
                t0 = tau
                sw, swt = w, 0.0
                ok = 1
                continue
            t = tau - t0
            k = round((t - a) / b)
            if abs(t - a - b * k) > 0.25 * b:
                rejected += 1
                continue
            sw += w
            swk += w * k
            swkk += w * k * k
            swt += w * t
            swkt += w * k * t
            ok += 1
            det = sw * (swkk + _SLOPE_PRIOR) - swk * swk
            if det > 0.0:
                a = (swt * (swkk + _SLOPE_PRIOR) - swk * (swkt + _SLOPE_PRIOR * nominal)) / det
                b = (sw * (swkt + _SLOPE_PRIOR * nominal) - swk * swt) / det
        assert t0 is not None
        if not self.bits:
            self.t0 = round(t0)
        self.a = a + (t0 - self.t0)
        self.b = b
        self.n_edges_ok = ok
        self.rejected = rejected

    def _decide(self, ws: float, we: float) -> int:
        dec = self.dec
        m = 0.05 * self.b
        j = max(self.p, dec.base)
        while dec.has(j + 1) and dec.fe(j) <= ws - self.b:
            j += 1
        self.p = j
        best, best_ov = 0, -1.0
        inside = False
        lit_inside = False
        while dec.has(j):
            fs, fe = dec.fs(j), dec.fe(j)
            if fs >= we:
                break
            if fs >= ws + m and fe <= we - m:
                inside = True
                lit_inside = lit_inside or j in self.lit
            ov = (min(fe, we) - max(fs, ws)) / max(fe - fs, 1)
            if ov > best_ov:
                best_ov, best = ov, int(j in self.lit)
            j += 1
        return int(lit_inside) if inside else best

    # -- framing ------------------------------------------------------------------------
    def _symbol(self, bit: int) -> Received | None:
        c = self.dec.counters
        if self.state is _State.HUNT:
            self.bits.append(bit)
            if tuple(self.bits[-len(SYNC):]) == SYNC:
                self.state = _State.DATA
                self.k_sync_end = self.k
                self.data = []
                self.run_bit, self.run = -1, 0
            elif len(self.bits) > len(PREAMBLE) + len(SYNC) + 8:
                self._fail()
            return None
        if self.run == STUFF_RUN:
            if bit == self.run_bit:
                self._fail()
                return None
            self.run_bit, self.run = bit, 1
            return None
        self.data.append(bit)
        self.run = self.run + 1 if bit == self.run_bit else 1
        self.run_bit = bit
        n = len(self.data)
        if n < HEADER_BITS:
            return None
        length = HEADER_BITS + 8 * (_to_bytes(self.data[:HEADER_BITS])[2] & 0x0F) + CRC_BITS
        if n < length:
            return None
        raw = _to_bytes(self.data)
        body, crc = raw[:-2], int.from_bytes(raw[-2:], "big")
        self.state = _State.WAIT
        if crc16(body) != crc:
            c.checksum_failures += 1
            return None
        msg = Message.unpack(body)
        if msg is None:
            c.framing_errors += 1
            return None
        c.decoded += 1
        k_end = self.k + (1 if self.run == STUFF_RUN else 0) + len(TAIL)
        k_start = self.k_sync_end - len(SYNC) - len(PREAMBLE)
        return Received(msg, round(self.t0 + self.a + self.b * k_start),
                        round(self.t0 + self.a + self.b * k_end), self.b, self.alpha,
                        self.beta, self.level_w_m2, self.ident, self.face)


class FlashDecoder:
    """Decodes every transmitter it sees from the flash records of one sun sensor.

    ``symbol_ns`` is the nominal symbol period; ``gate_deg`` how close (in α and β) a flash
    must be to a track's bearing to belong to it; ``frame_period_ns`` the receiver's own
    frame period (default a third of a symbol), to tell a lost frame.
    """

    def __init__(self, symbol_ns: int, gate_deg: float = 0.6,
                 frame_period_ns: int | None = None) -> None:
        if symbol_ns <= 0 or not gate_deg > 0.0:
            raise ValueError(f"FlashDecoder symbol_ns = {symbol_ns!r}, gate_deg = "
                             f"{gate_deg!r}: expected both > 0")
        self.symbol_ns = int(symbol_ns)
        self.frame_period_ns = int(frame_period_ns) if frame_period_ns else self.symbol_ns // 3
        self.gate_deg = float(gate_deg)
        self.idle_ns = 6 * self.symbol_ns  # longer than any dark run inside a frame (4)
        self.counters = DecoderCounters()
        self.tracks: list[_Track] = []
        self.burst_starts: deque[tuple[int, int]] = deque(maxlen=64)
        self._fs: list[int] = []
        self._fe: list[int] = []
        self.base = 0
        self._next_track = 0
        self.latest_fe = -(2**62)
        self.last_light_end_ns = -(2**62)

    # frames by global index
    def fs(self, j: int) -> int:
        """Exposure start of frame j (ns)."""
        return self._fs[j - self.base]

    def fe(self, j: int) -> int:
        """Exposure end of frame j (ns)."""
        return self._fe[j - self.base]

    def has(self, j: int) -> bool:
        """Whether frame j is still held."""
        return 0 <= j - self.base < len(self._fs)

    def contiguous(self, i: int, j: int) -> bool:
        """Frames i and j follow each other without a lost frame between them."""
        return self.fs(j) - self.fe(i) < self.frame_period_ns

    def on_frame(self, frame_time_ns: int, exposure_ns: int,
                 flashes: Sequence[Flash]) -> list[Received]:
        """One flash record: ``frame_time_ns`` the sail time at mid-exposure (the receiver's
        own clock), ``exposure_ns`` its exposure. Returns the messages completed."""
        fs = int(frame_time_ns) - int(exposure_ns) // 2
        fe = fs + int(exposure_ns)
        if self._fe and fe <= self._fe[-1]:
            return []  # a frame never comes twice or out of order; ignore it
        self._fs.append(fs)
        self._fe.append(fe)
        j = self.base + len(self._fs) - 1
        self.latest_fe = fe
        c = self.counters
        c.frames += 1
        c.flashes += len(flashes)
        taken: set[int] = set()
        for f in sorted(flashes, key=lambda f: -f.irradiance_dbw_m2):
            best, best_d = None, self.gate_deg
            for t in self.tracks:
                if t.ident in taken or t.face != f.face:
                    continue
                d = max(abs(t.alpha - f.alpha_deg), abs(t.beta - f.beta_deg))
                if d <= best_d:
                    best, best_d = t, d
            if best is None:
                best = _Track(self._next_track, f.alpha_deg, f.beta_deg, self, f.face)
                self._next_track += 1
                self.tracks.append(best)
            taken.add(best.ident)
            # Where the light ended, if it ends here: inside this exposure when the frame
            # is partly lit after a lit one, else possibly as late as the next exposure.
            ref = best.level_w_m2
            end = fe + self.frame_period_ns - int(exposure_ns)
            if (j - 1) in best.lit and ref > 0.0 and f.irradiance_w_m2 < _FULL * ref:
                end = fs + round(f.irradiance_w_m2 / ref * int(exposure_ns))
            best.light(j, f.irradiance_w_m2, f.alpha_deg, f.beta_deg)
            self.last_light_end_ns = max(self.last_light_end_ns, end)
        out: list[Received] = []
        for t in self.tracks:
            if t.state is not _State.IDLE:
                out += t.step(j)
        self._trim(fe)
        return out

    def _trim(self, now_ns: int) -> None:
        if len(self._fs) > 8192:
            active = [t.j0 - 2 for t in self.tracks if t.state is not _State.IDLE]
            drop = min([len(self._fs) - 4096, *[a - self.base for a in active]])
            if drop > 0:
                del self._fs[:drop]
                del self._fe[:drop]
                self.base += drop
        if len(self.tracks) > 64:  # forget transmitters long dark
            self.tracks = [t for t in self.tracks if t.state is not _State.IDLE
                           or now_ns - t.last_lit_end_ns < 600 * NS]

    def active_bursts(self, since_ns: int) -> list[tuple[int, int, int]]:
        """Transmitters lit after ``since_ns``: (first lit frame's start, its end, track)."""
        return [(t.burst_first[0], t.burst_first[1], t.ident) for t in self.tracks
                if t.burst_first is not None and t.last_lit_end_ns > since_ns]

    def first_light_after(self, t_ns: int) -> int | None:
        """Start of the first lit exposure of a burst that began after ``t_ns``."""
        starts = [fs for fs, fe in self.burst_starts if fe > t_ns]
        return min(starts) if starts else None


# ---------------------------------------------------------------------------------------
# The protocol
# ---------------------------------------------------------------------------------------


class LedMode(enum.IntEnum):
    """LED_Cmd Mode."""

    OFF = 0
    ON = 1
    PULSE = 2


@dataclass(frozen=True, slots=True)
class LedCommand:
    """An LED_Cmd to send at sail time ``t_ns``: PULSE for ``duration_us`` or OFF."""

    t_ns: int
    mode: LedMode
    duration_us: int = 0
    pattern: int = 0xFF
    intensity_pct: float = 100.0


@dataclass(frozen=True, slots=True)
class LedSequence:
    """A whole transmission for the LED array to play on its own clock (LED_Sequence):
    ``symbols`` (1 = lit) of ``symbol_us`` each from sail time ``t_ns``."""

    t_ns: int
    symbol_us: int
    symbols: tuple[int, ...]
    pattern: int = 0xFF
    intensity_pct: float = 100.0

    def chunks(self, max_symbols: int = 320) -> list[tuple[int, ...]]:
        """The symbols cut into frames of at most ``max_symbols`` (the first replaces what
        the array does, the others append to it)."""
        if max_symbols < 1:
            raise ValueError(f"LedSequence.chunks max_symbols = {max_symbols!r}: expected ≥ 1")
        return [self.symbols[k:k + max_symbols]
                for k in range(0, len(self.symbols), max_symbols)]


@dataclass(frozen=True)
class FireflyConfig:
    """Settings of one sail's firefly link (times in ns of the sail's own clock).

    ``frame_period_ns`` is the sun sensor's flash-frame period (1 / FrameRate_Hz; every
    sail of a swarm uses the same nominal rate); ``report_latency_ns`` the longest time from
    a frame's exposure end to its record reaching this kernel (on the bench: the rest of the
    world's 1 s frame, then the sensor's 10 ms, then 2.5 ms per queued record);
    ``led_intensity_w_sr`` the senders' calibrated intensity towards this sail, for ranges.

    Lockstep bench: a frame [t − 1 s, t)'s flash records reach the flight software just
    after t, so a record is up to 1 s + 10 ms + 2.5 ms × FrameRate_Hz (+ bus time) old; and
    the flight software, which acts only on frames and knows only the beacon's time, starts
    what the kernel asks on the next beacon or record, up to one beacon period late, and
    its light begins ``lead_symbols`` later. A slot (latency + 4 frames) must cover all of
    them for a start in slot j to be seen before slot j + 1: 1 s + 1.035 s + 0.3 s + 0.1 s
    ≤ latency + 0.4 s, so ``report_latency_ns`` = 2 s on the bench at 10 Hz.

    ``led_sequences``: hand each transmission to the LED as one :class:`LedSequence`
    (:meth:`Firefly.next_led_sequence`) instead of one PULSE per lit run; an abort then
    always gives an OFF (an LED_Cmd cancels the rest of a sequence).

    ``lead_symbols``: dark symbols before the preamble, so the light begins that long after
    the kernel decides (the transmission's start is its first light; light from others in
    the lead is a collision this sail loses). On the lockstep bench one is needed: the
    world renders an exposure that straddles its 1 s frame boundary when the frame ends,
    before the commands the flight software sends on that boundary's beacon are in, so a
    first symbol begun there would lose its first partial frame, and the symbol clock the
    receivers fit from the first edge would be a frame off.

    ``contend_at_boot``: until it has seen light, a sail counts the channel busy up to its
    first poll or frame, so its first message waits the contention offset and a drawn
    back-off like any other (sails that boot together do not then all send at once);
    without it the first message goes at once.
    """

    node_id: int
    frame_period_ns: int = 100_000_000
    frames_per_symbol: int = 3
    report_latency_ns: int = 1_300_000_000
    cw_min: int = 8
    cw_max: int = 64
    seed: int = 0
    gate_deg: float = 0.6
    led_intensity_w_sr: float | None = None
    led_pattern: int = 0xFF
    led_intensity_pct: float = 100.0
    led_sequences: bool = False
    lead_symbols: int = 0
    contend_at_boot: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.node_id < BROADCAST:
            raise ValueError(f"FireflyConfig.node_id = {self.node_id!r}: expected 0 … 254")
        if not 2 * DEAD_TIME_NS <= self.frame_period_ns <= NS:
            raise ValueError(f"FireflyConfig.frame_period_ns = {self.frame_period_ns!r}: "
                             "expected 2 ms … 1 s (FrameRate_Hz 1 … 500)")
        if self.frames_per_symbol < 2:
            raise ValueError(f"FireflyConfig.frames_per_symbol = {self.frames_per_symbol!r}: "
                             "expected ≥ 2 (a symbol must hold a whole exposure)")
        if not 1 <= self.cw_min <= self.cw_max:
            raise ValueError(f"FireflyConfig cw_min = {self.cw_min!r}, cw_max = "
                             f"{self.cw_max!r}: expected 1 ≤ cw_min ≤ cw_max")
        if self.report_latency_ns < 0:
            raise ValueError("FireflyConfig.report_latency_ns: expected ≥ 0")
        if not 0 <= self.lead_symbols <= 16:
            raise ValueError(f"FireflyConfig.lead_symbols = {self.lead_symbols!r}: "
                             "expected 0 … 16")
        if self.led_sequences and self.symbol_ns % 1000:
            raise ValueError(f"FireflyConfig: symbol of {self.symbol_ns} ns with led_sequences"
                             ": expected a whole number of µs (LED_Sequence SymbolPeriod_us)")

    @property
    def symbol_ns(self) -> int:
        """The symbol period (ns)."""
        return self.frames_per_symbol * self.frame_period_ns

    @property
    def exposure_ns(self) -> int:
        """The flash exposure at this frame period: min(P − 1 ms, 65.535 ms)."""
        return min(self.frame_period_ns - DEAD_TIME_NS, MAX_EXPOSURE_NS)

    @property
    def guard_ns(self) -> int:
        """Slack for frame quantisation of every observed instant: two frame periods."""
        return 2 * self.frame_period_ns

    @property
    def slot_ns(self) -> int:
        """A back-off slot: a transmission begun at a slot's start is seen by every sail
        before the next slot (report latency, one frame to catch it, alignment slack)."""
        return self.report_latency_ns + 4 * self.frame_period_ns

    @property
    def contention_offset_ns(self) -> int:
        """From the last light to the first contention slot: the quiet must be seen
        (6 symbols of darkness, reported) and an answer must have had its slot and been
        seen."""
        answer = 2 * self.report_latency_ns + 3 * self.frame_period_ns + self.guard_ns
        return max(self.quiet_offset_ns, answer + self.guard_ns)

    @property
    def quiet_offset_ns(self) -> int:
        """The same after a light known to have ended a message that asks no answer (one
        decoded whole, not a service request, or this sail's own): only the quiet."""
        return 6 * self.symbol_ns + self.report_latency_ns + self.guard_ns


@dataclass(frozen=True, slots=True)
class Neighbour:
    """What this sail knows of another from its light (its own clock, ns)."""

    node_id: int
    alpha_deg: float
    beta_deg: float
    irradiance_w_m2: float
    last_seen_ns: int
    range_m: float | None
    drift_ppm: float
    face: int = 0  # the head that saw it last (α, β are in that head's frame)


@dataclass
class SentRecord:
    """One message this sail sent: when it was queued, each attempt's start, its end."""

    msg: Message
    queued_ns: int
    attempts: list[int] = field(default_factory=list)
    end_ns: int | None = None


@dataclass
class TxLog:
    """One transmission: its message, start and end (sail ns; the abort time if aborted)."""

    msg: Message
    start_ns: int
    end_ns: int
    answer: bool
    aborted: bool = False


class MacState(enum.Enum):
    """What the protocol is doing."""

    IDLE = "idle"
    DEFER = "defer"  # the channel is busy or not yet known quiet: stop and observe
    BACKOFF = "backoff"
    YIELD = "yield"  # concerned by the last message: gives up this contention
    TRANSMIT = "transmit"


@dataclass
class FireflyCounters:
    """The protocol's events."""

    transmissions: int = 0
    completed: int = 0
    aborted: int = 0  # collisions detected while sending
    continued_over: int = 0  # another sail began after this one: it kept the channel
    answers_sent: int = 0
    yields: int = 0
    deferrals: int = 0  # back-offs frozen by someone else's light


@dataclass
class _Tx:
    msg: Message
    record: SentRecord
    start_ns: int
    end_ns: int
    intervals: list[tuple[int, int]]
    answer: bool
    seen: set[int] = field(default_factory=set)


class Firefly:
    """One sail's firefly link: decoder, medium access, neighbour table."""

    def __init__(self, config: FireflyConfig,
                 responder: Callable[[Message], bytes] | None = None,
                 stamp: Callable[[Message], Message] | None = None) -> None:
        """``responder``: a service request's answer payload; ``stamp``: called with each
        message (answers aside) as its transmission starts, it may return the message with
        its payload brought up to date (a hello's attitude, say, which must describe the
        emitter while it flashes, not when the message was queued)."""
        self.config = config
        self.stamp = stamp
        self.decoder = FlashDecoder(config.symbol_ns, config.gate_deg, config.frame_period_ns)
        self.counters = FireflyCounters()
        self.responder = responder if responder is not None else (lambda m: m.payload)
        self._rng = random.Random(config.seed)
        self._queue: deque[SentRecord] = deque()
        self._answers: list[tuple[int, SentRecord]] = []
        self._inbox: list[Received] = []
        self._neighbours: dict[int, Neighbour] = {}
        self._tx: _Tx | None = None
        self._commands: deque[LedCommand] = deque()
        self._sequences: deque[LedSequence] = deque()
        self._own_last_light = -(2**62)
        # The end of the last whole message known (heard or sent) and whether it was a
        # service request (an answer slot follows it): the contention offset after it.
        self._last_message: tuple[int, bool] = (-(2**62), True)
        self._cw = config.cw_min
        self._backoff: int | None = None
        self._epoch: int | None = None
        self._yield_busy: int | None = None
        self._now = -(2**62)
        self._listen_from = -(2**62)  # contend_at_boot: busy up to the first poll or frame
        self.sent: list[SentRecord] = []
        self.log: list[TxLog] = []
        self.state = MacState.IDLE

    # -- application side ----------------------------------------------------------------
    def send(self, msg: Message, now_ns: int | None = None) -> SentRecord:
        """Queue a message (its ``src`` must be this sail); returns its record."""
        if msg.src != self.config.node_id:
            raise ValueError(f"Message src {msg.src} is not this sail ({self.config.node_id})")
        rec = SentRecord(msg, self._now if now_ns is None else now_ns)
        self._queue.append(rec)
        self.sent.append(rec)
        return rec

    def received(self) -> list[Received]:
        """Messages addressed to this sail or broadcast, since the last call."""
        out, self._inbox = self._inbox, []
        return out

    def neighbours(self) -> dict[int, Neighbour]:
        """Every sail heard from, by id."""
        return dict(self._neighbours)

    @property
    def transmitting(self) -> bool:
        """A transmission of this sail's is under way (its LEDs are flashing a message)."""
        return self._tx is not None

    @property
    def queued(self) -> int:
        """Messages waiting to be sent (answers included)."""
        return len(self._queue) + len(self._answers)

    # -- sensor side ---------------------------------------------------------------------
    def on_flash_frame(self, frame_time_ns: int, detections: Sequence[Flash],
                       exposure_ns: int | None = None) -> list[Received]:
        """One SUN_FlashFrame record with its SUN_Flash detections; returns every message
        decoded in it (for anyone), and acts on them."""
        exp = self.config.exposure_ns if exposure_ns is None else int(exposure_ns)
        if self.config.contend_at_boot and self._listen_from == -(2**62):
            self._listen_from = int(frame_time_ns) - exp // 2
        got = self.decoder.on_frame(frame_time_ns, exp, detections)
        for r in got:
            self._on_message(r)
        if self._tx is not None:
            self._check_collision()
        return got

    def _on_message(self, r: Received) -> None:
        m, me, cfg = r.msg, self.config.node_id, self.config
        if m.src == me:
            return
        if r.end_ns >= self._last_message[0]:
            self._last_message = (r.end_ns, m.type is MsgType.REQUEST)
        rng = None
        if cfg.led_intensity_w_sr is not None and r.irradiance_w_m2 > 0.0:
            rng = math.sqrt(cfg.led_intensity_w_sr / r.irradiance_w_m2)
        self._neighbours[m.src] = Neighbour(
            m.src, r.alpha_deg, r.beta_deg, r.irradiance_w_m2, r.end_ns, rng,
            (r.symbol_ns / cfg.symbol_ns - 1.0) * 1e6, r.face)
        if m.dst not in (me, BROADCAST):
            return
        self._inbox.append(r)
        if m.type is MsgType.REQUEST:
            answer = Message(me, m.src, MsgType.ANSWER, self.responder(m)[:MAX_PAYLOAD], m.seq)
            rec = SentRecord(answer, self._now)
            self.sent.append(rec)
            if m.dst == me:
                self._answers.append((r.end_ns + cfg.report_latency_ns + cfg.guard_ns, rec))
            else:
                self._queue.appendleft(rec)  # a broadcast request: answers contend
        if m.dst == me:
            self._yield_busy = r.end_ns  # concerned: give up the next contention
            self.counters.yields += 1

    # -- the protocol ----------------------------------------------------------------------
    def _busy_until(self) -> int:
        """The last light anyone is known to have made (this sail's included)."""
        return max(self.decoder.last_light_end_ns, self._own_last_light, self._listen_from)

    def _epoch_after(self, busy: int) -> int:
        """The first contention slot after the last light, ``busy``: the quiet alone if
        that light ended a whole message that asks no answer (within the frames' slack:
        the decoder places a light's end to a frame), else room for an answer too. Sails
        that did not decode it wait the longer offset; they only lose the round."""
        cfg = self.config
        end, request = self._last_message
        if not request and abs(busy - end) <= cfg.guard_ns:
            return busy + cfg.quiet_offset_ns
        return busy + cfg.contention_offset_ns

    def _check_collision(self) -> None:
        tx = self._tx
        assert tx is not None
        dead = self.config.frame_period_ns - self.config.exposure_ns
        for fs, _fe, track in self.decoder.active_bursts(tx.start_ns):
            if fs - dead > tx.start_ns:
                if track not in tx.seen:  # it began after this sail: it yields
                    tx.seen.add(track)
                    self.counters.continued_over += 1
                continue
            self._abort()
            return

    def _abort(self) -> None:
        tx = self._tx
        assert tx is not None
        now = self._now
        lit_now = any(t <= now < t + d for t, d in tx.intervals)
        self._commands.clear()
        if self.config.led_sequences:
            # Handed to the array: it may still be playing, and an LED_Cmd OFF cancels the
            # rest; never handed: nothing was lit, nothing to cancel.
            lit_now = not self._sequences
            self._sequences.clear()
        if lit_now:
            self._commands.append(LedCommand(now, LedMode.OFF, 0, self.config.led_pattern))
            self._own_last_light = now
        else:
            past = [t + d for t, d in tx.intervals if t + d <= now]
            self._own_last_light = max([self._own_last_light, *past])
        tx.intervals = [(t, min(d, now - t)) for t, d in tx.intervals if t < now]
        self._tx = None
        self.log[-1].end_ns = now
        self.log[-1].aborted = True
        self.counters.aborted += 1
        self._queue.appendleft(tx.record)  # an aborted answer contends like the rest
        self._cw = min(2 * self._cw, self.config.cw_max)
        self._backoff = None
        self._epoch = None
        self.state = MacState.DEFER

    def _start(self, rec: SentRecord, now: int, answer: bool) -> None:
        cfg = self.config
        if self.stamp is not None and not answer:
            rec.msg = self.stamp(rec.msg)
        symbols = (0,) * cfg.lead_symbols + encode_symbols(rec.msg)
        intervals = on_intervals(symbols, now, cfg.symbol_ns)
        first = now + cfg.lead_symbols * cfg.symbol_ns
        end = now + len(symbols) * cfg.symbol_ns
        self._tx = _Tx(rec.msg, rec, first, end, intervals, answer)
        self.log.append(TxLog(rec.msg, first, end, answer))
        rec.attempts.append(first)
        if cfg.led_sequences:
            self._commands = deque()
            self._sequences.append(LedSequence(now, cfg.symbol_ns // 1000, symbols,
                                               cfg.led_pattern, cfg.led_intensity_pct))
        else:
            self._commands = deque(
                LedCommand(t, LedMode.PULSE, d // 1000, cfg.led_pattern, cfg.led_intensity_pct)
                for t, d in intervals)
        self._own_last_light = max(self._own_last_light, end)
        self.counters.transmissions += 1
        if answer:
            self.counters.answers_sent += 1
        self.state = MacState.TRANSMIT

    def poll(self, now_ns: int) -> MacState:
        """Advance the protocol to sail time ``now_ns``; returns what it is doing."""
        self._now = now = int(now_ns)
        cfg = self.config
        if cfg.contend_at_boot and self._listen_from == -(2**62):
            self._listen_from = now
        tx = self._tx
        if tx is not None:
            if now < tx.end_ns:
                return MacState.TRANSMIT
            tx.record.end_ns = tx.end_ns
            self._tx = None
            self.counters.completed += 1
            self._last_message = (tx.end_ns, tx.msg.type is MsgType.REQUEST)
            if not tx.answer:
                self._cw = cfg.cw_min
            self._backoff = None
            self._epoch = None
        if self._answers:
            self._answers.sort(key=lambda a: a[0])
            at, rec = self._answers[0]
            if now >= at:
                self._answers.pop(0)
                if self._busy_until() > at - cfg.report_latency_ns:
                    self._queue.appendleft(rec)  # someone lit since the request: contend
                else:
                    self._start(rec, now, answer=True)
                    return MacState.TRANSMIT
        if not self._queue:
            self.state = MacState.IDLE
            return self.state
        busy = self._busy_until()
        epoch = self._epoch_after(busy)
        if self._epoch is not None and epoch != self._epoch:
            # Someone else's light: freeze the back-off, keep the idle slots that passed.
            first = self.decoder.first_light_after(self._epoch)
            if self._backoff is not None and first is not None and first >= self._epoch:
                self._backoff = max(0, self._backoff - (first - self._epoch) // cfg.slot_ns)
            self.counters.deferrals += 1
            self._epoch = None
        if self.decoder.latest_fe < busy + self.decoder.idle_ns or now < epoch:
            self.state = MacState.DEFER
            return self.state
        if self._yield_busy is not None:
            if busy <= self._yield_busy + cfg.guard_ns \
                    and now < epoch + cfg.cw_min * cfg.slot_ns:
                self.state = MacState.YIELD
                return self.state
            self._yield_busy = None
        if self._backoff is None:
            self._backoff = self._rng.randrange(self._cw)
        self._epoch = epoch
        if now >= epoch + self._backoff * cfg.slot_ns:
            self._start(self._queue.popleft(), now, answer=False)
            return MacState.TRANSMIT
        self.state = MacState.BACKOFF
        return self.state

    def next_wakeup_ns(self) -> int | None:
        """The next sail time at which :meth:`poll` (or an LED command) has work, if known
        without new frames."""
        cfg = self.config
        times: list[int] = []
        if self._commands:
            times.append(self._commands[0].t_ns)
        if self._tx is not None:
            times.append(self._tx.end_ns)
            return min(times)
        if self._answers:
            times.append(min(a for a, _ in self._answers))
        if self._queue:
            epoch = self._epoch_after(self._busy_until())
            if self._epoch == epoch and self._backoff is not None:
                times.append(epoch + self._backoff * cfg.slot_ns)
            else:
                times.append(epoch)
                if self._yield_busy is not None:
                    times.append(epoch + cfg.cw_min * cfg.slot_ns)
        later = [t for t in times if t > self._now]
        return min(later) if later else None

    # -- the LED side ----------------------------------------------------------------------
    def next_led_command(self, now_ns: int) -> LedCommand | None:
        """The LED_Cmd due at or before ``now_ns`` (oldest first), or None."""
        if self._commands and self._commands[0].t_ns <= now_ns:
            return self._commands.popleft()
        return None

    def next_led_sequence(self) -> LedSequence | None:
        """With ``led_sequences``: the transmission just started, to hand to the LED array
        whole (oldest first), or None."""
        return self._sequences.popleft() if self._sequences else None

    def led_schedule(self, now_ns: int) -> list[tuple[int, int]]:
        """The lit intervals (start, duration) of the current transmission from ``now_ns``
        on, the one under way included."""
        if self._tx is None:
            return []
        return [(t, d) for t, d in self._tx.intervals if t + d > now_ns]
