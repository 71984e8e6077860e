"""Typed zenoh messages between the world, the devices and the bench (re-exported by
:mod:`envsim.wire`, which devices import).

Every message is a frozen dataclass with ``pack``/``unpack``, a schema version, and sim
time as integer nanoseconds. Binary layouts are little-endian; the variable-size ones end
with their blob. ``unpack`` raises :class:`WireFormatError` on anything malformed, never
another exception, so every process can count and drop bad payloads.

Keys (all under ``ants/<run>/``, see :func:`envsim.wire.key`)::

    clock                      ClockTick       world → all    lockstep "now"
    sense/<sail>/sunsensor     SunSensorImage  world → the sail's sun-sensor device (its
                               FlashImage readouts, if any, just before it)
    act/<sail>/actuator        Actuation       actuator → world: the turning of a frame
    act/<sail>/<device>        (per device)    other effects on the world (rig pose, LEDs…),
                               then EffectsDone: they are complete up to t (one key, so
                               zenoh keeps their order)
    truth                      Truth           world → recorder: every body, every frame
                                               (binary: it is per frame, not low-rate)
    world/status               WorldStatus     world → launcher: progress, missed deadlines
    ctl/start                  (empty)         launcher → world: every process is up
    proc/<name>                liveliness token of a running process
"""

from __future__ import annotations

import json
import struct
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from envsim import WireFormatError


def _check_header(payload: bytes, kind: int, version: int, name: str) -> None:
    if len(payload) < 2:
        raise WireFormatError(f"{name}: payload of {len(payload)} bytes is too short")
    if payload[0] != kind:
        raise WireFormatError(f"{name}: message kind {payload[0]}, expected {kind}")
    if payload[1] != version:
        raise WireFormatError(f"{name}: schema version {payload[1]}, this code reads {version}")


@dataclass(frozen=True)
class SunSensorImage:
    """One exposure of a sail's sun-sensor CCD, as its windowed readout gives it.

    ``pixels`` is the ROI, row-major uint16 digital numbers, ``height × width``; its corner
    is detector pixel (``roi_x0``, ``roi_y0``). No truth travels with it. A 0 × 0 image
    without pixels is an exposure lost on its way (the ``dropped_frame`` image fault): the
    device reports nothing for it but knows the frame has passed.
    """

    KIND: ClassVar[int] = 0x21
    VERSION: ClassVar[int] = 1
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<BBqqiiHHH")

    sim_time_ns: int  # start of the exposure
    exposure_ns: int
    roi_x0: int
    roi_y0: int
    width: int
    height: int
    saturated_px: int
    pixels: bytes = field(repr=False)

    def image(self) -> NDArray[np.uint16]:
        """The ROI as a (height, width) uint16 array (a view on the payload)."""
        return np.frombuffer(self.pixels, dtype="<u2").reshape(self.height, self.width)

    def pack(self) -> bytes:
        """Encode: header, then the pixels."""
        return self._HEAD.pack(self.KIND, self.VERSION, self.sim_time_ns, self.exposure_ns,
                               self.roi_x0, self.roi_y0, self.width, self.height,
                               min(self.saturated_px, 0xFFFF)) + self.pixels

    @classmethod
    def unpack(cls, payload: bytes) -> SunSensorImage:
        """Decode :meth:`pack`'s bytes."""
        _check_header(payload, cls.KIND, cls.VERSION, "SunSensorImage")
        if len(payload) < cls._HEAD.size:
            raise WireFormatError(f"SunSensorImage: {len(payload)} bytes is too short")
        _, _, t, exp, x0, y0, w, h, sat = cls._HEAD.unpack_from(payload)
        pixels = bytes(payload[cls._HEAD.size:])
        if len(pixels) != 2 * w * h or (w == 0) != (h == 0):
            raise WireFormatError(f"SunSensorImage: {len(pixels)} pixel bytes for {w}×{h}")
        return cls(t, exp, x0, y0, w, h, sat, pixels)


@dataclass(frozen=True)
class Actuation:
    """The turning the actuator executes for the frame that starts at ``sim_time_ns``."""

    KIND: ClassVar[int] = 0x22
    VERSION: ClassVar[int] = 1
    _S: ClassVar[struct.Struct] = struct.Struct("<BBqBd")

    sim_time_ns: int
    turning: int  # 0 NONE, 1 CC, 2 CW, 3 UP, 4 DOWN (envsim.attitude.Turning)
    step_deg: float

    def pack(self) -> bytes:
        """Encode (19 bytes)."""
        return self._S.pack(self.KIND, self.VERSION, self.sim_time_ns, self.turning,
                            self.step_deg)

    @classmethod
    def unpack(cls, payload: bytes) -> Actuation:
        """Decode :meth:`pack`'s bytes."""
        _check_header(payload, cls.KIND, cls.VERSION, "Actuation")
        if len(payload) != cls._S.size:
            raise WireFormatError(f"Actuation is {cls._S.size} bytes, got {len(payload)}")
        _, _, t, turning, step = cls._S.unpack(payload)
        if not 0 <= turning <= 4 or not 0.0 <= step <= 180.0:
            raise WireFormatError(f"Actuation: turning {turning}, step {step}° out of range")
        return cls(t, turning, step)


@dataclass(frozen=True)
class EffectsDone:
    """A device has published all it does to the world before ``sim_time_ns``.

    Devices that act on the world other than by turning (the stereo rig's pose, the LEDs'
    flashes, the shutters' patterns) publish their effects on ``act/<sail>/<device>``, then
    this mark on the same key (one publisher: zenoh keeps the order) once their bus has
    delivered every frame before that time (lockstep): in lockstep the world renders
    frame k only after each such device's mark reached the frame's start, so what it
    renders does not depend on timing.
    """

    KIND: ClassVar[int] = 0x24
    VERSION: ClassVar[int] = 1
    _S: ClassVar[struct.Struct] = struct.Struct("<BBq")

    sim_time_ns: int

    def pack(self) -> bytes:
        """Encode (10 bytes)."""
        return self._S.pack(self.KIND, self.VERSION, self.sim_time_ns)

    @classmethod
    def unpack(cls, payload: bytes) -> EffectsDone:
        """Decode :meth:`pack`'s bytes."""
        _check_header(payload, cls.KIND, cls.VERSION, "EffectsDone")
        if len(payload) != cls._S.size:
            raise WireFormatError(f"EffectsDone is {cls._S.size} bytes, got {len(payload)}")
        return cls(cls._S.unpack(payload)[2])


class _JsonMessage:
    """Low-rate messages travel as JSON with a kind and a schema version."""

    KIND: ClassVar[str]
    VERSION: ClassVar[int] = 1

    def pack(self) -> bytes:
        """Encode as compact JSON."""
        return json.dumps({"kind": self.KIND, "v": self.VERSION, **asdict(self)},  # type: ignore[call-overload]
                          separators=(",", ":")).encode()

    @classmethod
    def _fields(cls, payload: bytes) -> dict[str, Any]:
        try:
            d = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise WireFormatError(f"{cls.__name__}: not JSON ({exc})") from None
        if not isinstance(d, dict) or d.get("kind") != cls.KIND or d.get("v") != cls.VERSION:
            raise WireFormatError(f"{cls.__name__}: wrong kind or schema version")
        d.pop("kind")
        d.pop("v")
        return d


@dataclass(frozen=True)
class BodyTruth:
    """One body's true state at one frame (SI units; angles in degrees)."""

    name: str
    pos_m: tuple[float, float, float]
    vel_m_s: tuple[float, float, float]
    normal_local: tuple[float, float, float]
    theta_deg: float
    cone_deg: float
    drag_m_s2: float
    lift_m_s2: float
    turning: int
    sun_visible: bool
    sun_alpha_deg: float
    sun_beta_deg: float
    irradiance_w_m2: float


@dataclass(frozen=True)
class Truth:
    """Every body at the start of the frame at ``sim_time_ns``, for the recorder only.

    Binary, little-endian: ``u8 kind (0x23), u8 version, i64 sim_time_ns,
    u32 missed_deadlines, u16 body count``, then per body ``u8 name length, name (UTF-8),
    13 × f64 (pos_m, vel_m_s, normal_local, theta_deg, cone_deg, drag_m_s2, lift_m_s2),
    u8 turning, u8 sun_visible, 3 × f64 (sun_alpha_deg, sun_beta_deg, irradiance_w_m2)``.
    Doubles travel as they are, so the recorder writes the same digits the world computed.
    """

    KIND: ClassVar[int] = 0x23
    VERSION: ClassVar[int] = 1
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<BBqIH")
    _BODY: ClassVar[struct.Struct] = struct.Struct("<13dBB3d")

    sim_time_ns: int
    bodies: tuple[BodyTruth, ...]
    missed_deadlines: int = 0

    def pack(self) -> bytes:
        """Encode (layout in the class docstring)."""
        parts = [self._HEAD.pack(self.KIND, self.VERSION, self.sim_time_ns,
                                 self.missed_deadlines, len(self.bodies))]
        body = self._BODY.pack
        for b in self.bodies:
            name = b.name.encode()
            parts.append(bytes((len(name),)) + name)
            parts.append(body(*b.pos_m, *b.vel_m_s, *b.normal_local, b.theta_deg, b.cone_deg,
                              b.drag_m_s2, b.lift_m_s2, b.turning, b.sun_visible,
                              b.sun_alpha_deg, b.sun_beta_deg, b.irradiance_w_m2))
        return b"".join(parts)

    @classmethod
    def unpack(cls, payload: bytes) -> Truth:
        """Decode :meth:`pack`'s bytes."""
        _check_header(payload, cls.KIND, cls.VERSION, "Truth")
        try:
            _, _, t, missed, n = cls._HEAD.unpack_from(payload)
            offset = cls._HEAD.size
            bodies = []
            for _ in range(n):
                k = payload[offset]
                name = bytes(payload[offset + 1:offset + 1 + k]).decode()
                offset += 1 + k
                v = cls._BODY.unpack_from(payload, offset)
                offset += cls._BODY.size
                bodies.append(BodyTruth(name, (v[0], v[1], v[2]), (v[3], v[4], v[5]),
                                        (v[6], v[7], v[8]), v[9], v[10], v[11], v[12], v[13],
                                        bool(v[14]), v[15], v[16], v[17]))
        except (struct.error, IndexError, UnicodeDecodeError) as exc:
            raise WireFormatError(f"Truth: truncated or malformed ({exc})") from None
        if offset != len(payload):
            raise WireFormatError(f"Truth: {len(payload) - offset} trailing bytes")
        return cls(t, tuple(bodies), missed)


@dataclass(frozen=True)
class WorldStatus(_JsonMessage):
    """The world's progress: frames done, deadlines missed, and whether it has finished."""

    KIND: ClassVar[str] = "world-status"

    sim_time_ns: int
    frames: int
    missed_deadlines: int
    done: bool
    detail: str = ""

    @classmethod
    def unpack(cls, payload: bytes) -> WorldStatus:
        """Decode :meth:`pack`'s bytes."""
        d = cls._fields(payload)
        try:
            return cls(**d)
        except TypeError as exc:
            raise WireFormatError(f"WorldStatus: bad fields ({exc})") from None
