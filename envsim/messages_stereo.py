"""Typed zenoh messages of the stereo camera rig (re-exported by :mod:`envsim.wire`, which
devices import).

Keys (all under ``ants/<run>/``, see :func:`envsim.wire.key`)::

    sense/<sail>/stereo        StereoImage     world → the rig: one camera's exposure
    act/<sail>/stereo          StereoRigState  rig → world: its pose and capture request
    act/<sail>/stereo/done     EffectsDone     rig → world: effects complete up to t

Binary, little-endian, a kind byte (0x30–0x3F are the rig's) and a schema version first;
sim time in integer nanoseconds. ``unpack`` raises :class:`envsim.WireFormatError` on
anything malformed, never another exception.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from envsim import WireFormatError
from envsim.messages import _check_header

__all__ = ["StereoImage", "StereoRigState"]


@dataclass(frozen=True)
class StereoImage:
    """One exposure of one rig camera, as its readout gives it (no truth travels with it).

    ``camera`` is 0 for A, 1 for B; ``frame_counter`` numbers exposure pairs (both cameras
    of a pair carry the same one); ``pixels`` is the readout window, row-major uint16 DN,
    ``height × width``, whose corner is detector pixel (``roi_x0``, ``roi_y0``).
    """

    KIND: ClassVar[int] = 0x30
    VERSION: ClassVar[int] = 1
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<BBqBqIHHHHI")

    sim_time_ns: int  # start of the exposure
    camera: int
    exposure_ns: int
    frame_counter: int
    roi_x0: int
    roi_y0: int
    width: int
    height: int
    saturated_px: int
    pixels: bytes = field(repr=False)

    def image(self) -> NDArray[np.uint16]:
        """The window as a (height, width) uint16 array (a view on the payload)."""
        return np.frombuffer(self.pixels, dtype="<u2").reshape(self.height, self.width)

    def pack(self) -> bytes:
        """Encode: header, then the pixels."""
        if self.camera not in (0, 1) or len(self.pixels) != 2 * self.width * self.height:
            raise WireFormatError(
                f"StereoImage: camera {self.camera}, {len(self.pixels)} pixel bytes for "
                f"{self.width}×{self.height}")
        return self._HEAD.pack(self.KIND, self.VERSION, self.sim_time_ns, self.camera,
                               self.exposure_ns, self.frame_counter & 0xFFFFFFFF,
                               self.roi_x0, self.roi_y0, self.width, self.height,
                               min(self.saturated_px, 0xFFFFFFFF)) + self.pixels

    @classmethod
    def unpack(cls, payload: bytes) -> StereoImage:
        """Decode :meth:`pack`'s bytes."""
        _check_header(payload, cls.KIND, cls.VERSION, "StereoImage")
        if len(payload) < cls._HEAD.size:
            raise WireFormatError(f"StereoImage: {len(payload)} bytes is too short")
        _, _, t, cam, exp, counter, x0, y0, w, h, sat = cls._HEAD.unpack_from(payload)
        pixels = bytes(payload[cls._HEAD.size:])
        if cam not in (0, 1):
            raise WireFormatError(f"StereoImage: camera {cam}, expected 0 (A) or 1 (B)")
        if exp <= 0:
            raise WireFormatError(f"StereoImage: exposure {exp} ns, expected > 0")
        if w == 0 or h == 0 or len(pixels) != 2 * w * h:
            raise WireFormatError(f"StereoImage: {len(pixels)} pixel bytes for {w}×{h}")
        return cls(t, cam, exp, counter, x0, y0, w, h, sat, pixels)


@dataclass(frozen=True)
class StereoRigState:
    """The rig's pose for the frame that starts at ``sim_time_ns`` and what it asks of
    the world: pans of cameras A and B (degrees, positive towards the board's centre line),
    board angle about the sail normal (degrees) and length (m), as the mechanics stand;
    ``capture`` asks for an exposure pair in that frame, of ``exposure_ns`` each, read out
    through ``window_a``/``window_b`` = (column, row, width, height), or the full frame
    where the width is 0."""

    KIND: ClassVar[int] = 0x31
    VERSION: ClassVar[int] = 1
    _S: ClassVar[struct.Struct] = struct.Struct("<BBqddddBq8H")

    sim_time_ns: int
    pan_a_deg: float
    pan_b_deg: float
    board_angle_deg: float
    board_length_m: float
    capture: bool = False
    exposure_ns: int = 200_000
    window_a: tuple[int, int, int, int] = (0, 0, 0, 0)
    window_b: tuple[int, int, int, int] = (0, 0, 0, 0)

    def __post_init__(self) -> None:
        _check_pose(self.pan_a_deg, self.pan_b_deg, self.board_angle_deg, self.board_length_m,
                    self.exposure_ns, self.window_a, self.window_b)

    def pack(self) -> bytes:
        """Encode (71 bytes)."""
        return self._S.pack(self.KIND, self.VERSION, self.sim_time_ns, self.pan_a_deg,
                            self.pan_b_deg, self.board_angle_deg, self.board_length_m,
                            int(self.capture), self.exposure_ns, *self.window_a,
                            *self.window_b)

    @classmethod
    def unpack(cls, payload: bytes) -> StereoRigState:
        """Decode :meth:`pack`'s bytes."""
        _check_header(payload, cls.KIND, cls.VERSION, "StereoRigState")
        if len(payload) != cls._S.size:
            raise WireFormatError(f"StereoRigState is {cls._S.size} bytes, got {len(payload)}")
        v = cls._S.unpack(payload)
        if v[7] not in (0, 1):
            raise WireFormatError(f"StereoRigState: capture flag {v[7]}, expected 0 or 1")
        try:
            return cls(v[2], v[3], v[4], v[5], v[6], bool(v[7]), v[8], tuple(v[9:13]),
                       tuple(v[13:17]))
        except ValueError as exc:
            raise WireFormatError(f"StereoRigState: {exc}") from None


def _check_pose(pan_a: float, pan_b: float, board_deg: float, length_m: float,
                exposure_ns: int, *windows: tuple[int, ...]) -> None:
    for name, value in (("pan_a_deg", pan_a), ("pan_b_deg", pan_b)):
        if not (math.isfinite(value) and abs(value) < 90.0):
            raise WireFormatError(f"StereoRigState.{name} = {value!r}: expected −90 … 90")
    if not (math.isfinite(board_deg) and abs(board_deg) <= 360.0):
        raise WireFormatError(f"StereoRigState.board_angle_deg = {board_deg!r}: expected "
                              "−360 … 360")
    if not (math.isfinite(length_m) and 0.0 < length_m <= 100.0):
        raise WireFormatError(f"StereoRigState.board_length_m = {length_m!r}: expected "
                              "0 … 100 m")
    if not 0 < exposure_ns < 10**10:
        raise WireFormatError(f"StereoRigState.exposure_ns = {exposure_ns!r}: expected "
                              "0 … 10 s")
    for w in windows:
        if len(w) != 4 or not all(isinstance(x, int) and 0 <= x <= 0xFFFF for x in w):
            raise WireFormatError(f"StereoRigState window {w!r}: expected 4 integers "
                                  "0 … 65535")
