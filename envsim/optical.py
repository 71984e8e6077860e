"""The optical (firefly) channel: which LED flashes reach a sail's sun sensor, from where,
how bright, and for how long of an exposure.

Frames
------
Positions are heliocentric inertial (``pos_m``, :mod:`envsim.physics`). A sail's attitude
``R`` (:mod:`envsim.attitude`) has its body axes as columns in the sail's local orbital
frame (ŝ, t̂, ĥ of :func:`envsim.physics.local_frame`), so a body vector goes to inertial
as ``M · R · v`` with ``M = [ŝ t̂ ĥ]`` of that sail. The sun sensor's frame is given on the
body by ``rotation_body_from_sensor`` (default: the body frame itself, z along the sail
normal e3) and its bearing convention is the ICD's: tan α = x/z, tan β = y/z.

Emitters
--------
Each sail carries up to 8 LEDs (:class:`LedLayout`): a position on the body and a face
normal. The default layout puts LEDs 0–3 on the front face (+e3, the sun side) and 4–7 on
the back face (−e3), at the corners of a 10 cm square on the central hub. Each LED is a
generalised Lambertian emitter: in a direction ψ off its face normal its radiant intensity
is ``I(ψ) = I₀ cosⁿψ`` for ψ < 90° and 0 behind its face (the sail hides it); n = 1 is
Lambertian. I₀ is the emission's calibrated on-axis intensity at its percent
(:class:`envsim.messages_optical.LedEmission`).

The receiver
------------
A flash reaches the receiver's aperture with irradiance E = I(ψ)/d² normal to the line of
sight, d/c after it left (light time is kept: 3.3 µs per km). Over an exposure
[t₀, t₀ + T) it deposits the fluence E · (overlap of its on-intervals with the exposure),
J/m². A flash is in the field of view when its direction is within ``fov_deg`` of the
sensor's boresight (the baffle blocks the rest). Its angular distance to the sun is given
for the renderer's glare model. Sails do not occult one another here, and the LED's own
sail is not modelled as an obstacle beyond its face (cosⁿ = 0 behind it).

Everything here is a pure function of its arguments: no I/O, no clock, no state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from envsim import EnvsimError

__all__ = [
    "SPEED_OF_LIGHT_M_S",
    "EmissionLike",
    "Emitter",
    "FlashGeometry",
    "LedLayout",
    "OnInterval",
    "OpticalBody",
    "OpticalConfigError",
    "SeenFlash",
    "SensorPose",
    "flashes_seen",
    "inertial_from_body",
    "on_intervals",
    "sun_direction_sensor",
]

SPEED_OF_LIGHT_M_S = 299_792_458.0
_UNTIL_FURTHER_NOTICE = -1
_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)

FloatArray = NDArray[np.float64]


class OpticalConfigError(EnvsimError, ValueError):
    """An optical-channel input is out of range; the message names it and what is expected."""


class EmissionLike(Protocol):
    """What the channel needs of an LED emission (e.g. ``LedEmission``)."""

    @property
    def sim_time_ns(self) -> int: ...
    @property
    def duration_ns(self) -> int: ...
    @property
    def mask(self) -> int: ...
    @property
    def intensity_pct(self) -> float: ...
    @property
    def intensity_100_w_sr(self) -> tuple[float, ...]: ...


def _default_positions() -> tuple[tuple[float, float, float], ...]:
    corners = ((0.05, 0.05), (-0.05, 0.05), (-0.05, -0.05), (0.05, -0.05))
    front = tuple((x, y, 0.01) for x, y in corners)
    back = tuple((x, y, -0.01) for x, y in corners)
    return front + back


@dataclass(frozen=True, slots=True)
class LedLayout:
    """Where a sail's LEDs sit and face: body-frame positions (m) and face normals.

    ``beam_exponent`` n of the cosⁿψ beam (1 = Lambertian; larger is narrower).
    """

    positions_body_m: tuple[tuple[float, float, float], ...] = field(
        default_factory=_default_positions)
    normals_body: tuple[tuple[float, float, float], ...] = (
        (0.0, 0.0, 1.0),) * 4 + ((0.0, 0.0, -1.0),) * 4
    beam_exponent: float = 1.0

    def __post_init__(self) -> None:
        if len(self.positions_body_m) != len(self.normals_body) or not (
                1 <= len(self.normals_body) <= 8):
            raise OpticalConfigError(
                f"LedLayout: {len(self.positions_body_m)} positions and "
                f"{len(self.normals_body)} normals: expected the same number, 1 … 8")
        for n in self.normals_body:
            if len(n) != 3 or abs(math.sqrt(sum(c * c for c in n)) - 1.0) > 1e-9:
                raise OpticalConfigError(f"LedLayout: normal {n!r} is not a unit 3-vector")
        for p in self.positions_body_m:
            if len(p) != 3 or not all(map(math.isfinite, p)):
                raise OpticalConfigError(f"LedLayout: position {p!r}: expected 3 numbers (m)")
        if not (math.isfinite(self.beam_exponent) and self.beam_exponent >= 0.0):
            raise OpticalConfigError(
                f"LedLayout.beam_exponent = {self.beam_exponent!r}: expected ≥ 0 (1 = Lambertian)")


@dataclass(frozen=True, slots=True)
class OpticalBody:
    """A sail's place and attitude: heliocentric inertial position (m); attitude (3 × 3),
    body axes as columns in the sail's local orbital frame."""

    pos_m: tuple[float, float, float]
    attitude: tuple[float, ...] = _IDENTITY

    def __post_init__(self) -> None:
        if len(self.pos_m) != 3 or not all(map(math.isfinite, self.pos_m)) or not any(
                self.pos_m):
            raise OpticalConfigError(f"OpticalBody.pos_m = {self.pos_m!r}: expected a finite, "
                                     "non-zero 3-vector (m, heliocentric)")
        r = np.asarray(self.attitude, dtype=np.float64)
        if r.shape != (9,) or not np.allclose(r.reshape(3, 3) @ r.reshape(3, 3).T, np.eye(3),
                                              atol=1e-9):
            raise OpticalConfigError("OpticalBody.attitude: expected 9 numbers, a row-major "
                                     "rotation (body axes as columns, local frame)")

    @classmethod
    def from_arrays(cls, pos_m: np.ndarray, attitude: np.ndarray) -> OpticalBody:
        """From the simulation's arrays (position (3,), attitude (3, 3))."""
        return cls(tuple(float(x) for x in pos_m),  # type: ignore[arg-type]
                   tuple(float(x) for x in np.asarray(attitude).reshape(9)))


@dataclass(frozen=True, slots=True)
class SensorPose:
    """The sun sensor on its sail: rotation (row-major 3 × 3, sensor axes as columns in body
    components), position on the body (m) and field-of-view half-angle (degrees)."""

    rotation_body_from_sensor: tuple[float, ...] = _IDENTITY
    position_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fov_deg: float = 60.0

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation_body_from_sensor, dtype=np.float64)
        if r.shape != (9,) or not np.allclose(r.reshape(3, 3) @ r.reshape(3, 3).T, np.eye(3),
                                              atol=1e-9):
            raise OpticalConfigError("SensorPose.rotation_body_from_sensor: expected 9 "
                                     "numbers, a row-major rotation")
        if not 0.0 < self.fov_deg <= 90.0:
            raise OpticalConfigError(f"SensorPose.fov_deg = {self.fov_deg!r}: expected 0 … 90")


@dataclass(frozen=True, slots=True)
class Emitter:
    """A sail that may flash: where it is, its LEDs, and its emissions in time order."""

    body: OpticalBody
    emissions: Sequence[EmissionLike]
    layout: LedLayout = field(default_factory=LedLayout)


@dataclass(frozen=True, slots=True)
class OnInterval:
    """LEDs lit over [start_ns, end_ns) (sim ns, at the emitter), with their intensities at
    that emission's percent (W/sr on axis, 0 for unlit LEDs)."""

    start_ns: int
    end_ns: int
    intensity_w_sr: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class SeenFlash:
    """One LED as the receiver's sun sensor sees it during one exposure.

    ``direction_sensor``: unit vector from the sensor to the LED, sensor frame;
    ``tan_alpha``/``tan_beta`` its bearing (x/z, y/z; NaN behind the sensor);
    ``incidence_rad`` its angle off the boresight; ``beam_angle_rad`` ψ, the angle off the
    LED's face normal towards the receiver; ``intensity_w_sr`` I₀cosⁿψ, the most it sends
    the receiver's way while on (the largest of its on-intervals in the exposure);
    ``irradiance_w_m2`` that over d²; ``on_time_s`` the exposure time it was lit;
    ``fluence_j_m2`` ∫E dt over the exposure; ``sun_angle_rad`` its angular distance to
    the sun's centre; ``in_fov`` within the field of view.
    """

    emitter: int
    led: int
    direction_sensor: tuple[float, float, float]
    tan_alpha: float
    tan_beta: float
    distance_m: float
    incidence_rad: float
    beam_angle_rad: float
    intensity_w_sr: float
    irradiance_w_m2: float
    on_time_s: float
    fluence_j_m2: float
    sun_angle_rad: float
    in_fov: bool


def _local_axes(pos_m: FloatArray) -> FloatArray:
    # M = [ŝ t̂ ĥ] of envsim.physics.local_frame, for one position.
    x, y, z = pos_m
    r = math.sqrt(x * x + y * y + z * z)
    rho = math.sqrt(x * x + y * y)
    s = pos_m / r
    if rho == 0.0:  # over a pole the local frame has no t̂ (as in physics.local_frame)
        raise OpticalConfigError("a sail over the sun's pole has no local frame")
    t = np.array([-y, x, 0.0]) / rho
    h = np.array([-z * x, -z * y, rho * rho]) / (r * rho)
    return np.column_stack([s, t, h])


def inertial_from_body(body: OpticalBody) -> FloatArray:
    """The rotation (3 × 3) taking body vectors to heliocentric inertial: M · R."""
    pos = np.asarray(body.pos_m, dtype=np.float64)
    return np.asarray(_local_axes(pos) @ np.asarray(body.attitude).reshape(3, 3))


def _sensor_from_inertial(receiver: OpticalBody, pose: SensorPose) -> FloatArray:
    r_sensor = np.asarray(pose.rotation_body_from_sensor, dtype=np.float64).reshape(3, 3)
    return np.asarray((inertial_from_body(receiver) @ r_sensor).T)


def sun_direction_sensor(receiver: OpticalBody, pose: SensorPose | None = None) -> FloatArray:
    """Unit vector from the receiver to the sun's centre, in its sun sensor's frame."""
    pose = pose if pose is not None else SensorPose()
    pos = np.asarray(receiver.pos_m, dtype=np.float64)
    return np.asarray(_sensor_from_inertial(receiver, pose) @ (-pos / np.linalg.norm(pos)))


def on_intervals(emissions: Sequence[EmissionLike], t0_ns: int, t1_ns: int) -> list[OnInterval]:
    """The lit intervals of an LED array within [t0_ns, t1_ns) (sim ns, at the emitter).

    ``emissions`` must be in time order; each lasts from its ``sim_time_ns`` until its own
    end (``sim_time_ns + duration_ns``) or the next emission, whichever is first.
    """
    out: list[OnInterval] = []
    n = len(emissions)
    # the last emission that starts at or before t0 (bisection: the list grows all run)
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) // 2
        if emissions[mid].sim_time_ns <= t0_ns:
            lo = mid + 1
        else:
            hi = mid
    for j in range(max(lo - 1, 0), n):
        e = emissions[j]
        start = e.sim_time_ns
        if start >= t1_ns:
            break
        end = emissions[j + 1].sim_time_ns if j + 1 < n else math.inf
        if j + 1 < n and end < start:
            raise OpticalConfigError(
                f"emissions out of time order: {start} ns before {end} ns")
        if e.duration_ns != _UNTIL_FURTHER_NOTICE:
            end = min(end, start + e.duration_ns)
        on_from, on_to = max(start, t0_ns), min(end, t1_ns)
        if on_to <= on_from or e.mask == 0 or e.intensity_pct <= 0.0:
            continue
        intensity = tuple(e.intensity_100_w_sr[i] * e.intensity_pct / 100.0
                          if (e.mask >> i) & 1 else 0.0
                          for i in range(len(e.intensity_100_w_sr)))
        out.append(OnInterval(int(on_from), int(on_to), intensity))
    return out


@dataclass(frozen=True, slots=True)
class _LedPath:
    """One LED's path to the receiver, fixed while the bodies hold still (a world frame)."""

    led: int
    delay_ns: int  # light time
    beam: float  # cos^n ψ
    dir_s: FloatArray
    distance_m: float
    cos_psi: float
    in_fov: bool


class FlashGeometry:
    """The geometry of every emitter's LEDs as the receiver's sensor sees them: what
    :func:`flashes_seen` computes once, kept for many exposures while the bodies hold
    still (``seen`` gives the same flashes as :func:`flashes_seen` would)."""

    def __init__(self, emitters: Sequence[Emitter], receiver: OpticalBody,
                 pose: SensorPose | None = None, *, include_outside_fov: bool = False) -> None:
        pose = pose if pose is not None else SensorPose()
        to_sensor = _sensor_from_inertial(receiver, pose)
        rx_pos = np.asarray(receiver.pos_m, dtype=np.float64) + inertial_from_body(receiver) @ \
            np.asarray(pose.position_body_m, dtype=np.float64)
        self._sun_s = to_sensor @ (-rx_pos / np.linalg.norm(rx_pos))
        cos_fov = math.cos(math.radians(pose.fov_deg))
        self._emitters: list[tuple[int, Emitter, list[_LedPath]]] = []
        for k, em in enumerate(emitters):
            m = inertial_from_body(em.body)
            layout = em.layout
            pos_b = np.asarray(layout.positions_body_m, dtype=np.float64)
            nrm_b = np.asarray(layout.normals_body, dtype=np.float64)
            led_pos = np.asarray(em.body.pos_m, dtype=np.float64) + pos_b @ m.T
            led_nrm = nrm_b @ m.T
            los = rx_pos - led_pos  # LED → receiver, inertial
            dist = np.sqrt(np.einsum("ij,ij->i", los, los))
            if np.any(dist <= 0.0):
                raise OpticalConfigError(f"emitter {k} has an LED at the receiver's sensor")
            u = los / dist[:, None]
            cos_psi = np.einsum("ij,ij->i", u, led_nrm)
            # The light left the LED d/c before it arrives: look back by the light time.
            delay_ns = np.rint(dist / SPEED_OF_LIGHT_M_S * 1e9).astype(np.int64)
            paths = []
            for i in range(len(dist)):
                if cos_psi[i] <= 0.0:
                    continue  # behind its face
                dir_s = to_sensor @ (-u[i])
                in_fov = float(dir_s[2]) >= cos_fov
                if not (in_fov or include_outside_fov):
                    continue
                paths.append(_LedPath(i, int(delay_ns[i]),
                                      float(cos_psi[i]) ** layout.beam_exponent, dir_s,
                                      float(dist[i]), float(cos_psi[i]), in_fov))
            if paths:
                self._emitters.append((k, em, paths))

    def seen(self, exposure_start_ns: int, exposure_ns: int) -> list[SeenFlash]:
        """The flashes of one exposure (sim ns at the receiver), as :func:`flashes_seen`."""
        if exposure_ns <= 0:
            raise OpticalConfigError(f"exposure_ns = {exposure_ns!r}: expected > 0")
        t0, t1 = int(exposure_start_ns), int(exposure_start_ns) + int(exposure_ns)
        seen: list[SeenFlash] = []
        for k, em, paths in self._emitters:
            by_delay: dict[int, list[OnInterval]] = {}
            for p in paths:
                i, d = p.led, p.delay_ns
                if d not in by_delay:
                    by_delay[d] = on_intervals(em.emissions, t0 - d, t1 - d)
                intervals = by_delay[d]
                if not intervals:
                    continue
                energy_s = 0.0  # ∫ I₀(t) dt over the exposure, W·s/sr (on axis)
                on_ns = 0
                peak = 0.0
                for iv in intervals:
                    if i >= len(iv.intensity_w_sr) or iv.intensity_w_sr[i] <= 0.0:
                        continue
                    dt = iv.end_ns - iv.start_ns
                    energy_s += iv.intensity_w_sr[i] * dt * 1e-9
                    on_ns += dt
                    peak = max(peak, iv.intensity_w_sr[i])
                if on_ns == 0:
                    continue
                dir_s, beam = p.dir_s, p.beam
                cos_inc = float(dir_s[2])
                d2 = p.distance_m ** 2
                ta = float(dir_s[0] / dir_s[2]) if cos_inc > 0.0 else math.nan
                tb = float(dir_s[1] / dir_s[2]) if cos_inc > 0.0 else math.nan
                seen.append(SeenFlash(
                    emitter=k,
                    led=i,
                    direction_sensor=(float(dir_s[0]), float(dir_s[1]), float(dir_s[2])),
                    tan_alpha=ta,
                    tan_beta=tb,
                    distance_m=p.distance_m,
                    incidence_rad=math.acos(max(-1.0, min(1.0, cos_inc))),
                    beam_angle_rad=math.acos(min(1.0, p.cos_psi)),
                    intensity_w_sr=peak * beam,
                    irradiance_w_m2=peak * beam / d2,
                    on_time_s=on_ns * 1e-9,
                    fluence_j_m2=energy_s * beam / d2,
                    sun_angle_rad=_angle(dir_s, self._sun_s),
                    in_fov=bool(p.in_fov),
                ))
        return seen


def flashes_seen(
    emitters: Sequence[Emitter],
    receiver: OpticalBody,
    exposure_start_ns: int,
    exposure_ns: int,
    pose: SensorPose | None = None,
    *,
    include_outside_fov: bool = False,
) -> list[SeenFlash]:
    """Every LED flash that reaches the receiver's sun sensor during one exposure.

    Args:
        emitters: the other sails (the receiver itself must not be among them).
        receiver: the receiving sail.
        exposure_start_ns, exposure_ns: the exposure, sim ns at the receiver.
        pose: the sun sensor on the receiver (default: body frame, ±60°).
        include_outside_fov: also return LEDs that are lit towards the receiver but outside
            its field of view (``in_fov`` False), for checks.

    Returns:
        One :class:`SeenFlash` per LED with non-zero fluence in the exposure (and in the
        field of view unless asked otherwise), ordered by emitter then LED. Many exposures
        of bodies that hold still: :class:`FlashGeometry` once, then its ``seen``.
    """
    return FlashGeometry(emitters, receiver, pose, include_outside_fov=include_outside_fov
                         ).seen(exposure_start_ns, exposure_ns)


def _angle(a: FloatArray, b: FloatArray) -> float:
    # atan2 of |a × b| and a·b: accurate for small angles too (glare is about small ones).
    ax, ay, az = float(a[0]), float(a[1]), float(a[2])
    bx, by, bz = float(b[0]), float(b[1]), float(b[2])
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), ax * bx + ay * by + az * bz)
