"""Typed zenoh messages of the shutter bank's optical link (kinds 0x50 – 0x5F).

Binary, little-endian, header ``u8 kind, u8 schema version`` as in :mod:`envsim.messages`;
sim time in integer nanoseconds, periods in integer picoseconds (a ±100 ppm clock offset is
10 ns per 100 µs slot, finer than a nanosecond period could say). ``unpack`` raises
:class:`envsim.WireFormatError` on anything malformed, never another exception.

Keys (proposed, under ``ants/<run>/``)::

    act/<sail>/shutter        ShutterPattern  sender's SHUTTER device → world
    sense/<sail>/shutter      ShutterFrames   world → the messenger's SHUTTER device
                              ShutterSamples  (sample-level channel model instead)
                              ShutterBits     (bit-level channel model instead)

A pattern's slots are the states of shutters ``0 … shutters − 1`` (1 = open), packed row
by row, MSB first (``numpy.packbits`` of the (slots, shutters) array). A ShutterPattern
with no slots means "all shutters closed from ``sim_time_ns`` on" (STOP_TX, SAFE). The
sender publishes each optical frame as one pattern, ahead of time; the world holds them
until their slots have passed.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from envsim import WireFormatError

__all__ = ["ShutterBits", "ShutterFrames", "ShutterPattern", "ShutterSamples"]

MAX_SHUTTERS = 64


def _check(payload: bytes, kind: int, version: int, head: struct.Struct, name: str) -> tuple:
    if len(payload) < head.size:
        raise WireFormatError(f"{name}: payload of {len(payload)} bytes, header is {head.size}")
    if payload[0] != kind:
        raise WireFormatError(f"{name}: message kind 0x{payload[0]:02X}, expected 0x{kind:02X}")
    if payload[1] != version:
        raise WireFormatError(f"{name}: schema version {payload[1]}, this code reads {version}")
    return head.unpack_from(payload)


def _pack_bits(slots: NDArray[np.uint8]) -> bytes:
    return np.packbits(np.asarray(slots, np.uint8).reshape(-1) != 0).tobytes()


def _unpack_bits(blob: bytes, rows: int, cols: int) -> NDArray[np.uint8]:
    bits = np.unpackbits(np.frombuffer(blob, np.uint8), count=rows * cols)
    return bits.reshape(rows, cols)


def _bits_len(rows: int, cols: int) -> int:
    return -(-rows * cols // 8)


@dataclass(frozen=True)
class ShutterPattern:
    """One run of the sender's shutter states: slot m spans sim time
    [``sim_time_ns`` + m T, … + (m + 1) T), T = ``slot_period_ps`` (in sim time: the sending
    sail's clock rate is already applied). ``coding`` 0 NRZ, 1 Manchester; ``transfer_id``
    and ``seq`` (optical frame number) for the recorder; ``bits`` packed (see module)."""

    KIND: ClassVar[int] = 0x50
    VERSION: ClassVar[int] = 1
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<BBqqBBBHI")

    sim_time_ns: int
    slot_period_ps: int
    shutters: int
    coding: int
    transfer_id: int
    seq: int
    n_slots: int
    bits: bytes = field(repr=False)

    @classmethod
    def from_slots(cls, sim_time_ns: int, slot_period_ps: int, slots: NDArray[np.uint8],
                   coding: int = 0, transfer_id: int = 0, seq: int = 0) -> ShutterPattern:
        """A pattern of the (slots, shutters) 0/1 array ``slots``."""
        s = np.asarray(slots)
        return cls(sim_time_ns, slot_period_ps, int(s.shape[1]), coding, transfer_id, seq,
                   int(s.shape[0]), _pack_bits(s))

    @classmethod
    def stop(cls, sim_time_ns: int, shutters: int = MAX_SHUTTERS) -> ShutterPattern:
        """All shutters closed from ``sim_time_ns`` on."""
        return cls(sim_time_ns, 1, shutters, 0, 0, 0, 0, b"")

    def slots(self) -> NDArray[np.uint8]:
        """The states, uint8 0/1, shape (n_slots, shutters)."""
        return _unpack_bits(self.bits, self.n_slots, self.shutters)

    @property
    def end_ns(self) -> int:
        """Sim time just after the last slot (ns, rounded up)."""
        return self.sim_time_ns + -(-self.n_slots * self.slot_period_ps // 1000)

    def pack(self) -> bytes:
        """Encode: header, then the packed states."""
        return self._HEAD.pack(self.KIND, self.VERSION, self.sim_time_ns, self.slot_period_ps,
                               self.shutters, self.coding, self.transfer_id, self.seq,
                               self.n_slots) + self.bits

    @classmethod
    def unpack(cls, payload: bytes) -> ShutterPattern:
        """Decode :meth:`pack`'s bytes."""
        _, _, t, period, n, coding, tid, seq, m = _check(payload, cls.KIND, cls.VERSION,
                                                         cls._HEAD, "ShutterPattern")
        blob = bytes(payload[cls._HEAD.size:])
        if not 1 <= n <= MAX_SHUTTERS or coding not in (0, 1) or period <= 0:
            raise WireFormatError(f"ShutterPattern: {n} shutters, coding {coding}, slot period "
                                  f"{period} ps out of range")
        if len(blob) != _bits_len(m, n):
            raise WireFormatError(f"ShutterPattern: {len(blob)} bytes of states for {m} × {n}")
        return cls(t, period, n, coding, tid, seq, m, blob)


@dataclass(frozen=True)
class ShutterFrames:
    """A burst of consecutive receive-camera frames (the window, uint16 DN, row-major
    ``n_frames × height × width``): frame k's exposure starts at sim time
    ``sim_time_ns + k · frame_period_ps`` and lasts ``exposure_ns`` (the messenger's clock
    rate applied). No truth travels with it."""

    KIND: ClassVar[int] = 0x51
    VERSION: ClassVar[int] = 1
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<BBqqqIHHI")

    sim_time_ns: int
    frame_period_ps: int
    exposure_ns: int
    n_frames: int
    width: int
    height: int
    saturated_px: int
    pixels: bytes = field(repr=False)

    @classmethod
    def from_images(cls, sim_time_ns: int, frame_period_ps: int, exposure_ns: int,
                    images: NDArray[np.uint16], saturated_px: int = 0) -> ShutterFrames:
        """A burst of the (K, rows, cols) uint16 array ``images``."""
        im = np.ascontiguousarray(images, dtype="<u2")
        k, h, w = im.shape
        return cls(sim_time_ns, frame_period_ps, exposure_ns, k, w, h, saturated_px,
                   im.tobytes())

    def images(self) -> NDArray[np.uint16]:
        """The frames as a (n_frames, height, width) uint16 array (a view on the payload)."""
        return np.frombuffer(self.pixels, dtype="<u2").reshape(self.n_frames, self.height,
                                                               self.width)

    def pack(self) -> bytes:
        """Encode: header, then the pixels."""
        return self._HEAD.pack(self.KIND, self.VERSION, self.sim_time_ns, self.frame_period_ps,
                               self.exposure_ns, self.n_frames, self.width, self.height,
                               min(self.saturated_px, 0xFFFFFFFF)) + self.pixels

    @classmethod
    def unpack(cls, payload: bytes) -> ShutterFrames:
        """Decode :meth:`pack`'s bytes."""
        _, _, t, period, exp, k, w, h, sat = _check(payload, cls.KIND, cls.VERSION, cls._HEAD,
                                                    "ShutterFrames")
        pixels = bytes(payload[cls._HEAD.size:])
        if period <= 0 or exp <= 0 or k == 0 or w == 0 or h == 0:
            raise WireFormatError(f"ShutterFrames: period {period} ps, exposure {exp} ns, "
                                  f"{k} frames of {w}×{h}")
        if len(pixels) != 2 * k * w * h:
            raise WireFormatError(f"ShutterFrames: {len(pixels)} pixel bytes for {k}×{w}×{h}")
        return cls(t, period, exp, k, w, h, sat, pixels)


@dataclass(frozen=True)
class ShutterSamples:
    """Sample-level channel model: per-shutter intensity estimates, one row per camera
    frame (float32, ``n_frames × shutters``), timed as :class:`ShutterFrames`."""

    KIND: ClassVar[int] = 0x52
    VERSION: ClassVar[int] = 1
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<BBqqqIB")

    sim_time_ns: int
    frame_period_ps: int
    exposure_ns: int
    n_frames: int
    shutters: int
    values: bytes = field(repr=False)

    @classmethod
    def from_samples(cls, sim_time_ns: int, frame_period_ps: int, exposure_ns: int,
                     samples: NDArray[np.floating]) -> ShutterSamples:
        """Samples of the (K, n) array ``samples`` (stored as float32)."""
        y = np.ascontiguousarray(samples, dtype="<f4")
        return cls(sim_time_ns, frame_period_ps, exposure_ns, int(y.shape[0]), int(y.shape[1]),
                   y.tobytes())

    def samples(self) -> NDArray[np.float32]:
        """The samples, (n_frames, shutters) float32."""
        return np.frombuffer(self.values, dtype="<f4").reshape(self.n_frames, self.shutters)

    def pack(self) -> bytes:
        """Encode: header, then the samples."""
        return self._HEAD.pack(self.KIND, self.VERSION, self.sim_time_ns, self.frame_period_ps,
                               self.exposure_ns, self.n_frames, self.shutters) + self.values

    @classmethod
    def unpack(cls, payload: bytes) -> ShutterSamples:
        """Decode :meth:`pack`'s bytes."""
        _, _, t, period, exp, k, n = _check(payload, cls.KIND, cls.VERSION, cls._HEAD,
                                            "ShutterSamples")
        values = bytes(payload[cls._HEAD.size:])
        if period <= 0 or exp <= 0 or k == 0 or not 1 <= n <= MAX_SHUTTERS:
            raise WireFormatError(f"ShutterSamples: period {period} ps, exposure {exp} ns, "
                                  f"{k} frames of {n} shutters")
        if len(values) != 4 * k * n:
            raise WireFormatError(f"ShutterSamples: {len(values)} bytes for {k} × {n} floats")
        if not np.all(np.isfinite(np.frombuffer(values, dtype="<f4"))):
            raise WireFormatError("ShutterSamples: a sample is not finite")
        return cls(t, period, exp, k, n, values)


@dataclass(frozen=True)
class ShutterBits:
    """Bit-level channel model: the receiver's slot decisions (what an NRZ slicer on a
    perfectly timed receiver decides), packed like :class:`ShutterPattern`; slot 0 began at
    ``sim_time_ns`` at the sender, slots every ``slot_period_ps``."""

    KIND: ClassVar[int] = 0x53
    VERSION: ClassVar[int] = 1
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<BBqqBI")

    sim_time_ns: int
    slot_period_ps: int
    shutters: int
    n_slots: int
    bits: bytes = field(repr=False)

    @classmethod
    def from_slots(cls, sim_time_ns: int, slot_period_ps: int, slots: NDArray[np.uint8]
                   ) -> ShutterBits:
        """Decisions of the (slots, shutters) 0/1 array ``slots``."""
        s = np.asarray(slots)
        return cls(sim_time_ns, slot_period_ps, int(s.shape[1]), int(s.shape[0]),
                   _pack_bits(s))

    def slots(self) -> NDArray[np.uint8]:
        """The decisions, uint8 0/1, shape (n_slots, shutters)."""
        return _unpack_bits(self.bits, self.n_slots, self.shutters)

    def pack(self) -> bytes:
        """Encode: header, then the packed decisions."""
        return self._HEAD.pack(self.KIND, self.VERSION, self.sim_time_ns, self.slot_period_ps,
                               self.shutters, self.n_slots) + self.bits

    @classmethod
    def unpack(cls, payload: bytes) -> ShutterBits:
        """Decode :meth:`pack`'s bytes."""
        _, _, t, period, n, m = _check(payload, cls.KIND, cls.VERSION, cls._HEAD, "ShutterBits")
        blob = bytes(payload[cls._HEAD.size:])
        if not 1 <= n <= MAX_SHUTTERS or period <= 0 or m == 0:
            raise WireFormatError(f"ShutterBits: {n} shutters, {m} slots, period {period} ps")
        if len(blob) != _bits_len(m, n):
            raise WireFormatError(f"ShutterBits: {len(blob)} bytes of decisions for {m} × {n}")
        return cls(t, period, n, m, blob)
