"""Typed zenoh messages of the optical (firefly) channel: LED emissions, the sun sensor's
flash-mode configuration and its flash-mode readout (re-exported by :mod:`envsim.wire`).

Conventions of :mod:`envsim.messages`: frozen dataclasses, little-endian binary layouts
that start with a KIND byte (0x40–0x4F are this module's) and a schema VERSION, sim time in
integer nanoseconds, and ``unpack`` raising :class:`WireFormatError` on anything malformed
and never another exception.

Keys (under ``ants/<run>/``)::

    act/<sail>/led              LedEmission        LED device → world: what the array emits
    act/<sail>/sunsensor        FlashSensorConfig  sun-sensor device → world: flash frames
    sense/<sail>/sunsensor      FlashImage         world → the sail's sun-sensor device
                                                   (before that frame's SunSensorImage)
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from envsim import WireFormatError

__all__ = [
    "N_LEDS",
    "UNTIL_FURTHER_NOTICE",
    "BackFlashImage",
    "FlashImage",
    "FlashSensorConfig",
    "LedEmission",
]

N_LEDS = 8
UNTIL_FURTHER_NOTICE = -1  # LedEmission.duration_ns: lit until the next emission


def _check_header(payload: bytes, kind: int, version: int, name: str, size: int) -> None:
    if len(payload) < 2:
        raise WireFormatError(f"{name}: payload of {len(payload)} bytes is too short")
    if payload[0] != kind:
        raise WireFormatError(f"{name}: message kind 0x{payload[0]:02X}, expected 0x{kind:02X}")
    if payload[1] != version:
        raise WireFormatError(f"{name}: schema version {payload[1]}, this code reads {version}")
    if len(payload) < size:
        raise WireFormatError(f"{name}: {len(payload)} bytes, the header alone is {size}")


@dataclass(frozen=True)
class LedEmission:
    """What a sail's LED array emits from ``sim_time_ns`` on, until the next emission.

    Each emission replaces the array's state: the LEDs whose bit is set in ``mask`` are lit
    at ``intensity_pct`` percent of their calibrated on-axis radiant intensity
    ``intensity_100_w_sr[i]`` (W/sr at 100 %) for ``duration_ns`` (sim ns), then dark;
    ``duration_ns`` = :data:`UNTIL_FURTHER_NOTICE` keeps them lit until the next emission,
    and ``mask`` 0 is "all off". Failed LEDs are left out of ``mask`` by the device.
    Layout (95 bytes): ``<BBqqBd8d``.
    """

    KIND: ClassVar[int] = 0x40
    VERSION: ClassVar[int] = 1
    _S: ClassVar[struct.Struct] = struct.Struct("<BBqqBd8d")

    sim_time_ns: int
    duration_ns: int
    mask: int
    intensity_pct: float
    intensity_100_w_sr: tuple[float, ...]

    def __post_init__(self) -> None:
        problem = _emission_problem(self)
        if problem:
            raise WireFormatError(f"LedEmission: {problem}")

    def intensity_w_sr(self, led: int) -> float:
        """On-axis radiant intensity of LED ``led`` while this emission lasts (W/sr)."""
        if not (self.mask >> led) & 1:
            return 0.0
        return self.intensity_100_w_sr[led] * self.intensity_pct / 100.0

    def pack(self) -> bytes:
        """Encode (95 bytes)."""
        return self._S.pack(self.KIND, self.VERSION, self.sim_time_ns, self.duration_ns,
                            self.mask, self.intensity_pct, *self.intensity_100_w_sr)

    @classmethod
    def unpack(cls, payload: bytes) -> LedEmission:
        """Decode :meth:`pack`'s bytes."""
        _check_header(payload, cls.KIND, cls.VERSION, "LedEmission", cls._S.size)
        if len(payload) != cls._S.size:
            raise WireFormatError(f"LedEmission is {cls._S.size} bytes, got {len(payload)}")
        _, _, t, dur, mask, pct, *intensity = cls._S.unpack(payload)
        return cls(t, dur, mask, pct, tuple(intensity))


def _emission_problem(e: LedEmission) -> str:
    if not isinstance(e.sim_time_ns, int) or not isinstance(e.duration_ns, int):
        return "sim_time_ns and duration_ns must be integers (ns)"
    if e.duration_ns < UNTIL_FURTHER_NOTICE:
        return f"duration_ns {e.duration_ns}: expected ≥ 0 or UNTIL_FURTHER_NOTICE (-1)"
    if not isinstance(e.mask, int) or not 0 <= e.mask <= 0xFF:
        return f"mask {e.mask!r}: expected 0 … 255 (bit i = LED i)"
    if not (math.isfinite(e.intensity_pct) and 0.0 <= e.intensity_pct <= 100.0):
        return f"intensity_pct {e.intensity_pct!r}: expected 0 … 100"
    if len(e.intensity_100_w_sr) != N_LEDS:
        return f"{len(e.intensity_100_w_sr)} intensities: expected {N_LEDS}"
    if not all(math.isfinite(i) and i >= 0.0 for i in e.intensity_100_w_sr):
        return f"intensity_100_w_sr {e.intensity_100_w_sr!r}: expected finite values ≥ 0 W/sr"
    return ""


@dataclass(frozen=True)
class FlashSensorConfig:
    """The sun sensor's CCD timing as its device sets it (SUN_ConfigCmd), for the world.

    ``mode`` is the ICD's (0 STANDBY, 1 SUN, 2 SUN_AND_FLASH). In SUN_AND_FLASH mode the world
    renders flash frames with exposures starting at ``first_exposure_ns + k · period_ns``
    (sim ns; the device has turned its sail clock's frame period into sim time), each
    ``exposure_ns`` long, read out with events above ``threshold_sigma`` × the pixel noise.
    Layout (38 bytes): ``<BBqBqqqd`` (the byte before the times is the mode).
    """

    KIND: ClassVar[int] = 0x41
    VERSION: ClassVar[int] = 1
    _S: ClassVar[struct.Struct] = struct.Struct("<BBqBqqqd")

    sim_time_ns: int
    mode: int
    first_exposure_ns: int
    period_ns: int
    exposure_ns: int
    threshold_sigma: float

    def __post_init__(self) -> None:
        if self.mode not in (0, 1, 2):
            raise WireFormatError(f"FlashSensorConfig: mode {self.mode!r}: expected 0, 1 or 2")
        if self.mode == 2 and not (0 < self.exposure_ns <= self.period_ns):
            raise WireFormatError(
                f"FlashSensorConfig: exposure {self.exposure_ns} ns, period {self.period_ns} ns:"
                " expected 0 < exposure ≤ period")
        if not (math.isfinite(self.threshold_sigma) and self.threshold_sigma > 0.0):
            raise WireFormatError(
                f"FlashSensorConfig: threshold_sigma {self.threshold_sigma!r}: expected > 0")

    def pack(self) -> bytes:
        """Encode (38 bytes)."""
        return self._S.pack(self.KIND, self.VERSION, self.sim_time_ns, self.mode,
                            self.first_exposure_ns, self.period_ns, self.exposure_ns,
                            self.threshold_sigma)

    @classmethod
    def unpack(cls, payload: bytes) -> FlashSensorConfig:
        """Decode :meth:`pack`'s bytes."""
        _check_header(payload, cls.KIND, cls.VERSION, "FlashSensorConfig", cls._S.size)
        if len(payload) != cls._S.size:
            raise WireFormatError(
                f"FlashSensorConfig is {cls._S.size} bytes, got {len(payload)}")
        _, _, t, mode, first, period, exposure, k = cls._S.unpack(payload)
        return cls(t, mode, first, period, exposure, k)


@dataclass(frozen=True)
class FlashImage:
    """One flash-mode exposure as the sun sensor's event readout gives it (no truth).

    Every pixel that stands more than ``threshold_sigma`` × its noise above its local
    background (the mean of the ring of pixels around it, ``cutout_px`` wide) and is a local
    maximum is an event; each comes as a ``cutout_px`` square cutout (uint16 DN) centred on
    it, its corner at detector (``cutout_x0[i]``, ``cutout_y0[i]``), the highest in SNR
    first. ``dropped`` events did not fit in the readout. Pixels within ``guard_r_px`` of
    (``guard_x_px``, ``guard_y_px``) — the saturated sun and its glare — yield no events
    (radius 0: no guard). Layout: ``<BBqqdHHHfff``, then the corners (int16 columns, int16
    rows) and the cutouts, row-major.
    """

    KIND: ClassVar[int] = 0x42
    VERSION: ClassVar[int] = 1
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<BBqqdHHHfff")

    sim_time_ns: int
    exposure_ns: int
    threshold_sigma: float
    cutout_px: int
    dropped: int
    guard_x_px: float
    guard_y_px: float
    guard_r_px: float
    cutout_x0: bytes = field(repr=False)
    cutout_y0: bytes = field(repr=False)
    pixels: bytes = field(repr=False)

    @property
    def n_cutouts(self) -> int:
        """Number of events (cutouts) in this readout."""
        return len(self.cutout_x0) // 2

    @property
    def exposure_s(self) -> float:
        """The exposure (s)."""
        return self.exposure_ns * 1e-9

    def cutouts(self) -> tuple[NDArray[np.uint16], NDArray[np.int16], NDArray[np.int16]]:
        """(cutouts (n, c, c) uint16, corner columns (n,), corner rows (n,))."""
        c = self.cutout_px
        return (np.frombuffer(self.pixels, "<u2").reshape(self.n_cutouts, c, c),
                np.frombuffer(self.cutout_x0, "<i2"), np.frombuffer(self.cutout_y0, "<i2"))

    @classmethod
    def from_arrays(cls, sim_time_ns: int, exposure_ns: int, threshold_sigma: float,
                    cutouts: np.ndarray, cutout_x0: np.ndarray, cutout_y0: np.ndarray,
                    dropped: int = 0, guard: tuple[float, float, float] = (0.0, 0.0, 0.0),
                    cutout_px: int = 7) -> FlashImage:
        """Build from arrays (as the renderer's readout holds them)."""
        c = np.ascontiguousarray(cutouts, "<u2")
        n = c.shape[0]
        size = c.shape[1] if c.ndim == 3 and n else cutout_px
        gx, gy, gr = (float(np.float32(g)) for g in guard)  # as the wire carries them
        return cls(sim_time_ns, exposure_ns, float(threshold_sigma), size,
                   min(int(dropped), 0xFFFF), gx, gy, gr,
                   np.ascontiguousarray(cutout_x0[:n], "<i2").tobytes(),
                   np.ascontiguousarray(cutout_y0[:n], "<i2").tobytes(), c.tobytes())

    def pack(self) -> bytes:
        """Encode: header, corners, cutouts."""
        head = self._HEAD.pack(self.KIND, self.VERSION, self.sim_time_ns, self.exposure_ns,
                               self.threshold_sigma, self.cutout_px, self.n_cutouts,
                               self.dropped, self.guard_x_px, self.guard_y_px, self.guard_r_px)
        return b"".join((head, self.cutout_x0, self.cutout_y0, self.pixels))

    @classmethod
    def unpack(cls, payload: bytes) -> FlashImage:
        """Decode :meth:`pack`'s bytes."""
        _check_header(payload, cls.KIND, cls.VERSION, "FlashImage", cls._HEAD.size)
        _, _, t, exposure, k, c, n, dropped, gx, gy, gr = cls._HEAD.unpack_from(payload)
        sizes = (2 * n, 2 * n, 2 * n * c * c)
        if len(payload) != cls._HEAD.size + sum(sizes):
            raise WireFormatError(
                f"FlashImage: {len(payload)} bytes for {n} cutouts of {c}×{c} "
                f"(expected {cls._HEAD.size + sum(sizes)})")
        if exposure <= 0 or c < 3 or c % 2 == 0:
            raise WireFormatError(
                f"FlashImage: exposure {exposure} ns, cutout {c} px: expected an exposure > 0 "
                "and an odd cutout ≥ 3 px")
        if not (math.isfinite(k) and k > 0.0 and math.isfinite(gx + gy + gr) and gr >= 0.0):
            raise WireFormatError("FlashImage: threshold or guard not finite and positive")
        parts = []
        at = cls._HEAD.size
        for s in sizes:
            parts.append(bytes(payload[at:at + s]))
            at += s
        return cls(t, exposure, k, c, dropped, gx, gy, gr, *parts)


@dataclass(frozen=True)
class BackFlashImage(FlashImage):
    """A flash readout of the sun sensor's back head (its flash-only CCD on −e3): the same
    layout as :class:`FlashImage`, its own kind, so that the device knows the head."""

    KIND: ClassVar[int] = 0x43
