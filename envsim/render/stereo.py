"""The stereo camera rig (paper §6.2, Fig. 5): its geometry and what each camera sees.

Rig geometry
------------
Body frame: z is the sail normal (sun side, as the sun sensor's boresight); x and y lie in
the sail plane. The board is a fence standing on the sail: its long axis, the baseline,
lies in the sail plane at ``board_angle_deg`` from body x about the normal,
ê_B = (cos φ, sin φ, 0), pointing from camera A to camera B; the board normal, the line
both cameras look along at zero pan, is n̂ = ẑ × ê_B (in the sail plane). Camera A sits at
the board's centre − B/2 · ê_B, camera B at + B/2 · ê_B (B = ``board_length_m``). Each
camera's line is panned about ẑ by its angle, positive towards the board's centre line::

    line A = cos a · n̂ + sin a · ê_B        line B = cos b · n̂ − sin b · ê_B

so a target on the perpendicular bisector at height h is centred in both when
a = b = atan(B / 2h), hence h = B / (2 tan a); in general, for a target in the sail plane,
h = B / (tan a + tan b) (see :func:`rig_range_m`). The cameras are alike: image +y points
along −ẑ ("away from the sail normal", as the DBC's Y_px), image +x along the baseline
turned with the pan (towards camera B at zero pan). The device reports camera B's X_px with
its sign flipped (+x towards camera A), per the DBC; that is the device's business.

Scene
-----
All positions in metres in the body frame, directions as vectors in it; the world converts
from its inertial frame. What shines (W, sr, m², all SI):

- **Asteroid**: an ellipsoid (centre, semi-axes, orientation) lit by the sun, with the
  Lommel–Seeliger law, L = E (2p/π) μ₀/(μ₀ + μ) (single scattering, isotropic phase;
  w = 8p so that the disk at zero phase has geometric albedo p), or Lambert,
  L = E (3p/2) μ₀ / π (Lambert albedo 3p/2), with μ₀ and μ the cosines of incidence and
  emission. Only surface that is lit (μ₀ > 0) and seen (the ray's first hit) shines; on a
  convex body that is the whole of self-shadowing, so the terminator and the phase angle
  come out of the geometry. No opposition surge, no phase function beyond the law's own.
- **Sun**: a uniform disk of angular radius ρ and radiance E / (π sin²ρ) (saturates any
  sensible exposure), with a glare halo: 1e-4 of its collected flux spread as
  (1 + r²/r₀²)^(−3/2), r₀ = 3 px; out of the field but within 45° of the boresight, stray
  light of the same total fraction × (½ FOV / θ)² spread uniformly. Both are rough
  models of scatter, documented as such.
- **Other sails**: LEDs as isotropic point sources of radiant intensity I (W/sr), whose
  irradiance at the aperture is I/d²; and the sail's film, a flat square mirror (10 m side
  by default) whose sun-side face reflects the sun specularly (reflectance 0.9): a camera
  sees a glint where the mirror image of the sun (radiance 0.9 · E/(π sin²ρ), radius ρ)
  falls on the mirror's outline; elsewhere the film is dim: a Lambertian 2 % of the sun
  (its wrinkles and coating). The back face is black. Resolved mirrors (≥ 2 px) are ray
  cast with 4 × 4 to 16 × 16 rays per pixel (at least 40 across the film's narrower
  projected side: its area to about 1 %); smaller ones are point sources of the same
  intensity, the glint's share taken as the overlap of the sun's reflected disk with the
  film's angular extent.
- Occultation: point sources (LEDs, small mirrors) behind the asteroid are hidden; the
  asteroid does not hide the sun, and nothing casts shadows on anything else.

Rendering
---------
The asteroid is ray cast in the ellipsoid's own normalised frame (where it is the unit
sphere) over its outline's bounding box only: each pixel row is cut into 8 sub-rows whose
chords through the outline are solved exactly, so edge pixels get their covered fraction
and interior pixels are shaded once at their centre. The radiance image (e⁻ per pixel) is
blurred by the PSF (:func:`envsim.render.camera.blur`), point sources are integrated over
pixels with the PSF, and :func:`envsim.render.camera.expose_patches` reads the window out
through the noise chain. The outline of an ellipsoid seen in perspective is an ellipse
(dual conic C* = K (A⁻¹ − c cᵀ) Kᵀ), which gives the box and the truth's apparent size.

Every function is pure: scene in, (frame, truth) out; noise only from the caller's rng.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import cv2
import numpy as np
from numba import njit

from envsim import EnvsimError
from envsim.render.camera import (
    CameraFrame,
    CameraParams,
    ScenePatch,
    add_point_sources,
    expose_patches,
    point_electrons,
    radiance_electrons_per_px,
)

__all__ = [
    "STEREO_CAMERA",
    "Asteroid",
    "Led",
    "RigPose",
    "SailMirror",
    "StereoConfigError",
    "StereoScene",
    "StereoTruth",
    "bench_scene",
    "bench_stereo",
    "board_axes",
    "converged_pan_deg",
    "render_rig",
    "render_stereo_camera",
    "rig_cameras",
    "rig_range_m",
]

_jit = njit(cache=True, error_model="numpy", boundscheck=False, nogil=True)
_jit_fast = njit(cache=True, error_model="numpy", boundscheck=False, nogil=True,
                 fastmath={"contract", "arcp", "nsz"})
_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_SUBROWS = 8  # chords per pixel row through an outline
_HALO_FRACTION = 1e-4
_HALO_R0_PX = 3.0
_BAFFLE_DEG = 45.0
_MIRROR_SAMPLES = 4  # per pixel and axis, for resolved mirrors
_MIN_RESOLVED_PX = 2.0
_SOLAR_1AU_W_M2 = 1361.0
_SUN_RADIUS_1AU_RAD = 4.6524e-3

#: The rig's camera as built: the anchors' f = 1663 px at 5.5 µm (9.15 mm focal length),
#: f/2.8 (3.27 mm aperture), 640 × 480. At 2.5 AU a p = 0.15 asteroid fills a pixel with
#: about 5e7 e⁻/s, so exposures are a few hundred µs (the device sets them).
STEREO_CAMERA = CameraParams(aperture_diameter_m=3.27e-3, exposure_s=2e-4)


class StereoConfigError(EnvsimError, ValueError):
    """A rig or scene parameter is out of range; the message names it and what is expected."""


def _vec(name: str, value: Sequence[float], unit: bool = False) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise StereoConfigError(f"{name} = {value!r}: expected 3 finite numbers")
    if unit:
        n = float(np.linalg.norm(v))
        if n == 0.0:
            raise StereoConfigError(f"{name} = {value!r}: expected a non-zero direction")
        v = v / n
    return v


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # numpy's cross costs tens of µs on 3-vectors; this is plain arithmetic
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / math.sqrt(float(v @ v))


def _rotation(name: str, value: Sequence[float]) -> np.ndarray:
    r = np.asarray(value, dtype=np.float64)
    if r.shape != (9,) or not np.allclose(r.reshape(3, 3) @ r.reshape(3, 3).T, np.eye(3),
                                          atol=1e-9) or np.linalg.det(r.reshape(3, 3)) < 0:
        raise StereoConfigError(f"{name}: expected 9 numbers, a row-major rotation")
    return r.reshape(3, 3)


# ---------------------------------------------------------------------------------------
# Rig geometry
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RigPose:
    """The rig's pose: board angle about the sail normal (degrees, from body x), board
    length B (m, the baseline between the camera centres), the cameras' pans a and b
    (degrees, positive towards the board's centre line) and the board's centre on the
    body (m)."""

    board_angle_deg: float = 0.0
    board_length_m: float = 1.0
    pan_a_deg: float = 0.0
    pan_b_deg: float = 0.0
    board_centre_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.board_angle_deg) and abs(self.board_angle_deg) <= 360.0):
            raise StereoConfigError(
                f"RigPose.board_angle_deg = {self.board_angle_deg!r}: expected −360 … 360")
        if not (math.isfinite(self.board_length_m) and 0.0 < self.board_length_m <= 100.0):
            raise StereoConfigError(
                f"RigPose.board_length_m = {self.board_length_m!r}: expected 0 … 100 m")
        for name in ("pan_a_deg", "pan_b_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and abs(value) < 90.0):
                raise StereoConfigError(f"RigPose.{name} = {value!r}: expected −90 … 90 (open)")
        _vec("RigPose.board_centre_body_m", self.board_centre_body_m)


def board_axes(board_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(ê_B, n̂) in body components: the baseline from camera A to camera B and the board
    normal ẑ × ê_B, for a board at ``board_angle_deg`` about the sail normal."""
    phi = math.radians(board_angle_deg)
    e_b = np.array([math.cos(phi), math.sin(phi), 0.0])
    return e_b, np.array([-e_b[1], e_b[0], 0.0])  # ẑ × ê_B


def rig_cameras(pose: RigPose, base: CameraParams = STEREO_CAMERA
                ) -> tuple[CameraParams, CameraParams]:
    """Cameras A and B of the rig: ``base`` with each one's pose on the body set."""
    e_b, n = board_axes(pose.board_angle_deg)
    z = np.array([0.0, 0.0, 1.0])
    centre = np.asarray(pose.board_centre_body_m, dtype=np.float64)
    out = []
    for sign, pan in ((-1.0, pose.pan_a_deg), (1.0, pose.pan_b_deg)):
        a = math.radians(pan)
        # A turns towards +ê_B, B towards −ê_B: both towards the centre line
        line = math.cos(a) * n - sign * math.sin(a) * e_b
        y_cam = -z
        x_cam = _cross(y_cam, line)
        r = np.column_stack([x_cam, y_cam, line])
        pos = centre + sign * 0.5 * pose.board_length_m * e_b
        out.append(replace(base, rotation_body_from_cam=tuple(float(v) for v in r.ravel()),
                           position_body_m=(float(pos[0]), float(pos[1]), float(pos[2]))))
    return out[0], out[1]


def converged_pan_deg(board_length_m: float, range_m: float) -> float:
    """The pan a = b (degrees) that centres a target at height ``range_m`` on the
    perpendicular bisector: atan(B / 2h)."""
    return math.degrees(math.atan(board_length_m / (2.0 * range_m)))


def rig_range_m(board_length_m: float, a_deg: float, b_deg: float) -> float:
    """Height h of a target above the baseline (m) from the camera-line angles to it,
    a and b in the sail plane: B / (tan a + tan b) (B / (2 tan a) when a = b)."""
    s = math.tan(math.radians(a_deg)) + math.tan(math.radians(b_deg))
    return board_length_m / s if s > 0.0 else math.inf


# ---------------------------------------------------------------------------------------
# Scene
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Asteroid:
    """An ellipsoidal asteroid: centre (m, body frame), semi-axes along its own axes (m),
    ``rotation_body_from_asteroid`` (row-major; its columns are the asteroid's axes in
    body components), geometric albedo, and the scattering law."""

    centre_body_m: tuple[float, float, float]
    semi_axes_m: tuple[float, float, float]
    rotation_body_from_asteroid: tuple[float, ...] = field(default=_IDENTITY)
    geometric_albedo: float = 0.15
    law: Literal["lommel-seeliger", "lambert"] = "lommel-seeliger"

    def __post_init__(self) -> None:
        _vec("Asteroid.centre_body_m", self.centre_body_m)
        ax = _vec("Asteroid.semi_axes_m", self.semi_axes_m)
        if not np.all(ax > 0.0):
            raise StereoConfigError(
                f"Asteroid.semi_axes_m = {self.semi_axes_m!r}: expected three lengths > 0")
        _rotation("Asteroid.rotation_body_from_asteroid", self.rotation_body_from_asteroid)
        if not (math.isfinite(self.geometric_albedo) and 0.0 <= self.geometric_albedo <= 1.0):
            raise StereoConfigError(
                f"Asteroid.geometric_albedo = {self.geometric_albedo!r}: expected 0 … 1")
        if self.law not in ("lommel-seeliger", "lambert"):
            raise StereoConfigError(
                f"Asteroid.law = {self.law!r}: expected 'lommel-seeliger' or 'lambert'")


@dataclass(frozen=True, slots=True)
class Led:
    """An LED of another sail: position (m, body frame) and radiant intensity (W/sr,
    isotropic over the hemisphere the camera can be in)."""

    position_body_m: tuple[float, float, float]
    intensity_w_sr: float

    def __post_init__(self) -> None:
        _vec("Led.position_body_m", self.position_body_m)
        if not (math.isfinite(self.intensity_w_sr) and self.intensity_w_sr >= 0.0):
            raise StereoConfigError(
                f"Led.intensity_w_sr = {self.intensity_w_sr!r}: expected ≥ 0 W/sr")


@dataclass(frozen=True, slots=True)
class SailMirror:
    """Another sail's film: a flat square of side ``side_m`` (m) centred at
    ``centre_body_m`` with its sun-side normal ``normal_body`` (body frame); ``edge_body``
    gives one side's direction (default: any direction in its plane). Specular and
    diffuse reflectances of the sun-side face; the back is black."""

    centre_body_m: tuple[float, float, float]
    normal_body: tuple[float, float, float]
    side_m: float = 10.0
    specular_reflectance: float = 0.9
    diffuse_reflectance: float = 0.02
    edge_body: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        _vec("SailMirror.centre_body_m", self.centre_body_m)
        _vec("SailMirror.normal_body", self.normal_body, unit=True)
        if self.edge_body is not None:
            _vec("SailMirror.edge_body", self.edge_body, unit=True)
        if not (math.isfinite(self.side_m) and self.side_m > 0.0):
            raise StereoConfigError(f"SailMirror.side_m = {self.side_m!r}: expected > 0 m")
        for name in ("specular_reflectance", "diffuse_reflectance"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise StereoConfigError(f"SailMirror.{name} = {value!r}: expected 0 … 1")

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(normal, edge 1, edge 2): unit vectors in body components, right-handed."""
        n = _unit(np.asarray(self.normal_body, dtype=np.float64))
        e = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        if self.edge_body is not None:
            e = np.asarray(self.edge_body, dtype=np.float64)
        e1 = _unit(e - (e @ n) * n)
        return n, e1, _cross(n, e1)


@dataclass(frozen=True, slots=True)
class StereoScene:
    """What the rig looks at, in the body frame: the unit vector to the sun, the sun's
    irradiance at the sail (W/m², normal incidence) and angular radius (rad), and the
    asteroid, other sails' LEDs and films."""

    sun_dir_body: tuple[float, float, float]
    sun_irradiance_w_m2: float = _SOLAR_1AU_W_M2 / 2.5**2
    sun_angular_radius_rad: float = _SUN_RADIUS_1AU_RAD / 2.5
    asteroid: Asteroid | None = None
    leds: tuple[Led, ...] = ()
    mirrors: tuple[SailMirror, ...] = ()

    def __post_init__(self) -> None:
        _vec("StereoScene.sun_dir_body", self.sun_dir_body, unit=True)
        if not (math.isfinite(self.sun_irradiance_w_m2) and self.sun_irradiance_w_m2 >= 0.0):
            raise StereoConfigError(
                f"StereoScene.sun_irradiance_w_m2 = {self.sun_irradiance_w_m2!r}: expected "
                "≥ 0 (1361 W/m² at 1 AU)")
        if not 0.0 < self.sun_angular_radius_rad < 0.1:
            raise StereoConfigError(
                f"StereoScene.sun_angular_radius_rad = {self.sun_angular_radius_rad!r}: "
                "expected 0 … 0.1 (0.00465 rad at 1 AU)")

    @classmethod
    def at_distance(cls, sun_dir_body: tuple[float, float, float], distance_au: float,
                    **kwargs: Any) -> StereoScene:
        """A scene with the sun's irradiance and size at ``distance_au`` (1361 W/m² and
        0.2665° at 1 AU)."""
        if not (math.isfinite(distance_au) and distance_au > 0.05):
            raise StereoConfigError(f"distance_au = {distance_au!r}: expected > 0.05 AU")
        return cls(sun_dir_body, _SOLAR_1AU_W_M2 / distance_au**2,
                   math.asin(min(0.09, math.sin(_SUN_RADIUS_1AU_RAD) / distance_au)), **kwargs)


@dataclass(frozen=True, slots=True)
class StereoTruth:
    """One camera's truth sidecar (never shown to the device or the flight software).

    Pixel coordinates are detector (column u, row v); NaN where not applicable. The
    asteroid's signal figures (visible, photocentre, electrons, lit share) are of the part
    rendered for the readout window (with the PSF's margin); its geometry is all of it.

    - ``target_uv_px``: image of the asteroid's centre; ``outline_centre_uv_px``,
      ``outline_semi_axes_px`` (major, minor) and ``outline_angle_deg`` (major axis from +u
      towards +v): its outline ellipse; ``photocentre_uv_px``: the brightness-weighted
      centroid of its noise-free signal (what a centroid measures; off the centre at
      phase); ``target_electrons``: that signal's total.
    - ``range_m``: camera to asteroid centre; ``phase_angle_deg``: sun–asteroid–camera;
      ``terminator_uv_px``: the visible terminator where it crosses the plane of the
      sun, the asteroid's centre and the camera; ``sun_image_dir``: unit image vector
      from the centre towards the sun's side; ``lit_fraction``: lit share of the visible
      outline's area (resolved to a fraction of a pixel along the terminator).
    - ``sun_uv_px``/``sun_in_view``; ``led_uv_px``/``led_electrons`` and
      ``mirror_uv_px``/``mirror_electrons``/``mirror_glint``, one entry per scene object
      (NaN and 0 when hidden or out of view).
    """

    target_visible: bool = False
    target_uv_px: tuple[float, float] = (math.nan, math.nan)
    outline_centre_uv_px: tuple[float, float] = (math.nan, math.nan)
    outline_semi_axes_px: tuple[float, float] = (math.nan, math.nan)
    outline_angle_deg: float = math.nan
    photocentre_uv_px: tuple[float, float] = (math.nan, math.nan)
    target_electrons: float = 0.0
    range_m: float = math.nan
    phase_angle_deg: float = math.nan
    terminator_uv_px: tuple[float, float] = (math.nan, math.nan)
    sun_image_dir: tuple[float, float] = (math.nan, math.nan)
    lit_fraction: float = math.nan
    sun_uv_px: tuple[float, float] = (math.nan, math.nan)
    sun_in_view: bool = False
    led_uv_px: tuple[tuple[float, float], ...] = ()
    led_electrons: tuple[float, ...] = ()
    mirror_uv_px: tuple[tuple[float, float], ...] = ()
    mirror_electrons: tuple[float, ...] = ()
    mirror_glint: tuple[bool, ...] = ()
    stray_e_px_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN as None)."""

        def clean(v: Any) -> Any:
            if isinstance(v, float):
                return None if math.isnan(v) else v
            if isinstance(v, tuple | list):
                return [clean(x) for x in v]
            return v

        return {k: clean(v) for k, v in asdict(self).items()}


# ---------------------------------------------------------------------------------------
# Compiled kernels: outlines with exact chords, the ellipsoid's shading
# ---------------------------------------------------------------------------------------


@njit(inline="always", cache=True, error_model="numpy", boundscheck=False, nogil=True,
      fastmath={"contract", "arcp", "nsz"})
def _shade(u: float, v: float, o: np.ndarray, m: np.ndarray, sp: np.ndarray, c0: float,
           cx: float, cy: float, f: float, lambert: bool) -> tuple[float, bool]:
    """(law factor, lit) at image point (u, v): Lommel–Seeliger μ₀/(μ₀ + μ) or Lambert μ₀.

    ``o`` is the camera in the ellipsoid's normalised frame, ``m`` maps camera-frame
    vectors into it, ``sp`` = m · sun; for a ray d = ((u−cx)/f, (v−cy)/f, 1) the hit is
    y = o + t m d on the unit sphere, its normal ∝ mᵀ y, so n·sun ∝ y·sp and
    n·(−d) ∝ √disc.
    """
    xn = (u - cx) / f
    yn = (v - cy) / f
    d0 = m[0, 0] * xn + m[0, 1] * yn + m[0, 2]
    d1 = m[1, 0] * xn + m[1, 1] * yn + m[1, 2]
    d2 = m[2, 0] * xn + m[2, 1] * yn + m[2, 2]
    dd = d0 * d0 + d1 * d1 + d2 * d2
    od = o[0] * d0 + o[1] * d1 + o[2] * d2
    sq = math.sqrt(max(od * od - dd * c0, 0.0))
    t = (-od - sq) / dd
    y0 = o[0] + t * d0
    y1 = o[1] + t * d1
    y2 = o[2] + t * d2
    ys = y0 * sp[0] + y1 * sp[1] + y2 * sp[2]
    if ys <= 0.0:
        return 0.0, False
    if lambert:
        n0 = m[0, 0] * y0 + m[1, 0] * y1 + m[2, 0] * y2
        n1 = m[0, 1] * y0 + m[1, 1] * y1 + m[2, 1] * y2
        n2 = m[0, 2] * y0 + m[1, 2] * y1 + m[2, 2] * y2
        return ys / math.sqrt(n0 * n0 + n1 * n1 + n2 * n2), True
    dn = math.sqrt(1.0 + xn * xn + yn * yn)
    return ys / (ys + sq / dn), True


@_jit
def _chord(o: np.ndarray, m: np.ndarray, c0: float, v: float, cx: float, cy: float,
           f: float) -> tuple[float, float]:
    """Columns (u_lo, u_hi) where the image row v crosses the ellipsoid's outline (the rays
    that meet it); (1, 0) when it misses. The ray at column u meets it where
    (o·d′)² ≥ |d′|² c₀, d′ = m d(u, v): a quadratic in u."""
    yn = (v - cy) / f
    a0 = m[0, 0] / f
    a1 = m[1, 0] / f
    a2 = m[2, 0] / f
    b0 = m[0, 1] * yn + m[0, 2] - a0 * cx
    b1 = m[1, 1] * yn + m[1, 2] - a1 * cx
    b2 = m[2, 1] * yn + m[2, 2] - a2 * cx
    al = o[0] * a0 + o[1] * a1 + o[2] * a2
    be = o[0] * b0 + o[1] * b1 + o[2] * b2
    qa = al * al - c0 * (a0 * a0 + a1 * a1 + a2 * a2)
    qb = al * be - c0 * (a0 * b0 + a1 * b1 + a2 * b2)
    qc = be * be - c0 * (b0 * b0 + b1 * b1 + b2 * b2)
    disc = qb * qb - qa * qc
    if qa >= 0.0 or disc <= 0.0:
        return 1.0, 0.0
    r = math.sqrt(disc)
    return (-qb + r) / qa, (-qb - r) / qa


@_jit_fast
def _interior_row(out: np.ndarray, r: int, j0: int, j1: int, x0: int, vc: float,
                  o: np.ndarray, m: np.ndarray, sp: np.ndarray, c0: float, cx: float,
                  cy: float, f: float, lambert: bool) -> int:
    """Shade the fully covered pixels j0 … j1 − 1 of row r at their centres (branch-free,
    so that it vectorises); returns how many of them are lit."""
    yn = (vc - cy) / f
    inv_f = 1.0 / f
    # d′ = m · ((u − cx)/f, yn, 1) = a·u + b
    a0, a1, a2 = m[0, 0] * inv_f, m[1, 0] * inv_f, m[2, 0] * inv_f
    b0 = m[0, 1] * yn + m[0, 2] - a0 * cx
    b1 = m[1, 1] * yn + m[1, 2] - a1 * cx
    b2 = m[2, 1] * yn + m[2, 2] - a2 * cx
    lit = 0
    dst = out[r, j0:j1]  # indexed by a range counter: no wraparound checks
    for k in range(j1 - j0):
        u = float(x0 + j0 + k)
        d0 = a0 * u + b0
        d1 = a1 * u + b1
        d2 = a2 * u + b2
        dd = d0 * d0 + d1 * d1 + d2 * d2
        od = o[0] * d0 + o[1] * d1 + o[2] * d2
        sq = math.sqrt(max(od * od - dd * c0, 0.0))
        t = (-od - sq) / dd
        y0 = o[0] + t * d0
        y1 = o[1] + t * d1
        y2 = o[2] + t * d2
        ys = max(y0 * sp[0] + y1 * sp[1] + y2 * sp[2], 0.0)
        if lambert:
            n0 = m[0, 0] * y0 + m[1, 0] * y1 + m[2, 0] * y2
            n1 = m[0, 1] * y0 + m[1, 1] * y1 + m[2, 1] * y2
            n2 = m[0, 2] * y0 + m[1, 2] * y1 + m[2, 2] * y2
            dst[k] = ys / math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        else:
            xn = (u - cx) * inv_f
            dn = math.sqrt(1.0 + xn * xn + yn * yn)
            dst[k] = ys / (ys + sq / dn)
        lit += ys > 0.0
    return lit


@_jit_fast
def _raster_ellipsoid(out: np.ndarray, x0: int, y0: int, o: np.ndarray, m: np.ndarray,
                      sp: np.ndarray, cx: float, cy: float, f: float,
                      lambert: bool) -> tuple[float, float]:
    """The law factor × covered fraction of every pixel of ``out`` (whose pixel (0, 0) is
    detector column x0, row y0); returns (visible area, lit area) in pixels."""
    rows, cols = out.shape
    c0 = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - 1.0
    lo = np.empty(_SUBROWS)
    hi = np.empty(_SUBROWS)
    area = 0.0
    lit_area = 0.0
    for r in range(rows):
        vc = float(y0 + r)
        in_lo = -1e300
        in_hi = 1e300
        out_lo = 1e300
        out_hi = -1e300
        for s in range(_SUBROWS):
            a, b = _chord(o, m, c0, vc - 0.5 + (s + 0.5) / _SUBROWS, cx, cy, f)
            lo[s] = a
            hi[s] = b
            if b > a:
                out_lo = min(out_lo, a)
                out_hi = max(out_hi, b)
                in_lo = max(in_lo, a)
                in_hi = min(in_hi, b)
            else:
                in_lo = 1e300
        if out_hi <= out_lo:
            continue
        j_first = max(math.floor(out_lo + 0.5) - x0, 0)
        j_last = min(math.floor(out_hi + 0.5) - x0, cols - 1)
        # pixels wholly inside every sub-row's chord
        k_first = j_last + 1
        k_last = j_last
        if in_hi - in_lo > 1.0:
            k_first = max(math.ceil(in_lo + 0.5) - x0, j_first)
            k_last = min(math.floor(in_hi - 0.5) - x0, j_last)
            if k_last < k_first:
                k_first = j_last + 1
                k_last = j_last
        if k_last >= k_first:
            n_in = k_last - k_first + 1
            lit_area += _interior_row(out, r, k_first, k_last + 1, x0, vc, o, m, sp, c0, cx,
                                      cy, f, lambert)
            area += n_in
        for j in range(j_first, j_last + 1):
            if k_first <= j <= k_last:
                continue
            uc = float(x0 + j)
            acc = 0.0
            cover = 0.0
            lit_cover = 0.0
            for s in range(_SUBROWS):
                a = max(lo[s], uc - 0.5)
                b = min(hi[s], uc + 0.5)
                if b > a:
                    w = (b - a) / _SUBROWS
                    val, lit = _shade(0.5 * (a + b), vc - 0.5 + (s + 0.5) / _SUBROWS, o, m,
                                      sp, c0, cx, cy, f, lambert)
                    acc += w * val
                    cover += w
                    lit_cover += w * lit
            out[r, j] = acc
            area += cover
            lit_area += lit_cover
    return area, lit_area


@_jit
def _raster_disk(out: np.ndarray, x0: int, y0: int, uc: float, vc: float, radius: float,
                 value: float) -> None:
    """Add ``value`` × covered fraction of a disk (centre (uc, vc), radius px) to ``out``."""
    rows, cols = out.shape
    for r in range(rows):
        v = float(y0 + r)
        if abs(v - vc) > radius + 0.5:
            continue
        for j in range(cols):
            u = float(x0 + j)
            if abs(u - uc) > radius + 0.5:
                continue
            cover = 0.0
            for s in range(_SUBROWS):
                dv = v - 0.5 + (s + 0.5) / _SUBROWS - vc
                h2 = radius * radius - dv * dv
                if h2 <= 0.0:
                    continue
                h = math.sqrt(h2)
                a = max(uc - h, u - 0.5)
                b = min(uc + h, u + 0.5)
                if b > a:
                    cover += (b - a) / _SUBROWS
            out[r, j] += value * cover


@_jit_fast
def _raster_mirror(out: np.ndarray, x0: int, y0: int, cx: float, cy: float, f: float,
                   centre: np.ndarray, n: np.ndarray, e1: np.ndarray, e2: np.ndarray,
                   half: float, sun: np.ndarray, cos_rho: float, glint_value: float,
                   diffuse_value: float, samples: int) -> float:
    """Add a flat square mirror (camera frame) to ``out`` with ``samples``² rays per
    pixel: ``glint_value`` where the reflected ray points within ρ of the sun,
    ``diffuse_value`` elsewhere on its face; returns the glinting area (px)."""
    rows, cols = out.shape
    glint_px = 0.0
    w = 1.0 / (samples * samples)
    cn = centre[0] * n[0] + centre[1] * n[1] + centre[2] * n[2]
    for r in range(rows):
        for j in range(cols):
            acc = 0.0
            for si in range(samples):
                for sj in range(samples):
                    u = x0 + j - 0.5 + (sj + 0.5) / samples
                    v = y0 + r - 0.5 + (si + 0.5) / samples
                    d0 = (u - cx) / f
                    d1 = (v - cy) / f
                    dn = d0 * n[0] + d1 * n[1] + n[2]
                    if dn == 0.0:
                        continue
                    t = cn / dn
                    if t <= 0.0:
                        continue
                    p0 = t * d0 - centre[0]
                    p1 = t * d1 - centre[1]
                    p2 = t - centre[2]
                    if (abs(p0 * e1[0] + p1 * e1[1] + p2 * e1[2]) > half
                            or abs(p0 * e2[0] + p1 * e2[1] + p2 * e2[2]) > half):
                        continue
                    # reflect the ray: r = d − 2 (d·n) n, then compare with the sun
                    dl = math.sqrt(d0 * d0 + d1 * d1 + 1.0)
                    k = 2.0 * dn
                    r0 = (d0 - k * n[0]) / dl
                    r1 = (d1 - k * n[1]) / dl
                    r2 = (1.0 - k * n[2]) / dl
                    if r0 * sun[0] + r1 * sun[1] + r2 * sun[2] >= cos_rho:
                        acc += w * glint_value
                        glint_px += w
                    else:
                        acc += w * diffuse_value
            out[r, j] += acc
    return glint_px


# ---------------------------------------------------------------------------------------
# Python side: geometry helpers
# ---------------------------------------------------------------------------------------


def _outline(centre: np.ndarray, r_ca: np.ndarray, axes: np.ndarray, cam: CameraParams
             ) -> tuple[bool, np.ndarray, np.ndarray, float]:
    """The ellipsoid's outline ellipse in the image: (wholly in front of the camera,
    centre (u, v), semi-axes (major, minor) px, major axis angle rad)."""
    a_inv = r_ca @ np.diag(axes**2) @ r_ca.T  # A⁻¹, A the ellipsoid's matrix (camera frame)
    k = cam.intrinsics
    dual = k @ (a_inv - np.outer(centre, centre)) @ k.T
    # The outline is an ellipse (the ellipsoid wholly ahead of the camera's plane z = 0)
    # when the ellipsoid's extent along z stays positive: c_z² > (A⁻¹)_zz.
    if not centre[2] > 0.0 or not centre[2] ** 2 > a_inv[2, 2]:
        return False, np.full(2, math.nan), np.full(2, math.nan), math.nan
    d = dual / -dual[2, 2]
    p0 = -d[:2, 2]
    # E = the outline's shape matrix (semi-axes² its eigenvalues), closed form for 2 × 2
    exx = d[0, 0] + p0[0] * p0[0]
    eyy = d[1, 1] + p0[1] * p0[1]
    exy = d[0, 1] + p0[0] * p0[1]
    mean = 0.5 * (exx + eyy)
    half = math.hypot(0.5 * (exx - eyy), exy)
    semi = np.sqrt(np.maximum([mean + half, mean - half], 0.0))
    return True, p0, semi, 0.5 * math.atan2(2.0 * exy, exx - eyy)


def _project_point(p: np.ndarray, cam: CameraParams) -> tuple[float, float]:
    if p[2] <= 0.0:
        return math.nan, math.nan
    return (cam.cx_px + cam.focal_px * p[0] / p[2], cam.cy_px + cam.focal_px * p[1] / p[2])


def _hidden_by(ast: tuple[np.ndarray, np.ndarray] | None, p: np.ndarray) -> bool:
    """True if the segment from the camera to ``p`` (camera frame) meets the asteroid."""
    if ast is None:
        return False
    o, m = ast
    d = m @ p
    dd = float(d @ d)
    od = float(o @ d)
    c0 = float(o @ o) - 1.0
    disc = od * od - dd * c0
    if disc <= 0.0:
        return False
    t = (-od - math.sqrt(disc)) / dd
    return 0.0 < t < 1.0


def _window_box(window: tuple[int, int, int, int], margin: int) -> tuple[int, int, int, int]:
    x0, y0, w, h = window
    return x0 - margin, y0 - margin, x0 + w + margin, y0 + h + margin


def _clip_box(box: tuple[float, float, float, float], limit: tuple[int, int, int, int]
              ) -> tuple[int, int, int, int] | None:
    """Integer pixel box [x0, x1) × [y0, y1) covering ``box`` (u0, v0, u1, v1 in pixel
    coordinates), clipped to ``limit``; None if empty."""
    x0 = max(math.floor(box[0] + 0.5), limit[0])
    y0 = max(math.floor(box[1] + 0.5), limit[1])
    x1 = min(math.floor(box[2] + 0.5) + 1, limit[2])
    y1 = min(math.floor(box[3] + 0.5) + 1, limit[3])
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _blurred(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """The PSF over an extended-scene patch that has a margin of zeros (OpenCV Gaussian,
    4 σ kernel, zero beyond the patch: no light is reflected back in at its borders).
    In single precision (OpenCV's fast path; 1e-7 of a pixel's mean signal)."""
    size = 2 * max(1, math.ceil(4.0 * sigma_px)) + 1
    out = cv2.GaussianBlur(img.astype(np.float32), (size, size), sigmaX=sigma_px,
                           sigmaY=sigma_px, borderType=cv2.BORDER_CONSTANT)
    return np.asarray(out, dtype=np.float64)


# ---------------------------------------------------------------------------------------
# Rendering one camera
# ---------------------------------------------------------------------------------------


def render_stereo_camera(scene: StereoScene, camera: CameraParams, rng: np.random.Generator,
                         *, window: tuple[int, int, int, int] | None = None,
                         exposure_s: float | None = None
                         ) -> tuple[CameraFrame, StereoTruth]:
    """Render one exposure of one rig camera and its truth sidecar.

    Args:
        scene: the sun, asteroid, LEDs and sail films in the body frame.
        camera: the camera's true parameters and pose on the body (see
            :func:`rig_cameras`).
        rng: the only source of randomness (photon, dark and read noise).
        window: (column, row, width, height) of a readout window (ROI) on the detector, as
            a tracking camera reads; None reads the full frame.
        exposure_s: exposure (s); None uses ``camera.exposure_s`` (the device's
            auto-exposure passes its own).

    Returns:
        The frame (uint16 DN, its corner, exposure, saturated count) and the truth.
    """
    t = camera.exposure_s if exposure_s is None else float(exposure_s)
    if not (math.isfinite(t) and t > 0.0):
        raise StereoConfigError(f"exposure_s = {exposure_s!r}: expected > 0 s")
    if window is None:
        window = (0, 0, camera.width_px, camera.height_px)
    window = tuple(int(v) for v in window)  # type: ignore[assignment]
    sigma = camera.psf_sigma_px
    margin = math.ceil(4.0 * sigma) + 1
    limit = _window_box(window, margin)
    r_bc = camera.rotation
    t_b = np.asarray(camera.position_body_m)
    f, cx, cy = camera.focal_px, camera.cx_px, camera.cy_px
    sun = r_bc.T @ _unit(np.asarray(scene.sun_dir_body, dtype=np.float64))  # camera frame
    e_sun = scene.sun_irradiance_w_m2
    rho = scene.sun_angular_radius_rad
    l_sun = e_sun / (math.pi * math.sin(rho) ** 2)
    k_px = float(radiance_electrons_per_px(1.0, camera, t))  # e⁻ per px per W/m²/sr
    patches: list[ScenePatch] = []
    fields: dict[str, Any] = {}
    ast_frame: tuple[np.ndarray, np.ndarray] | None = None

    # -- the asteroid ------------------------------------------------------------------
    ast = scene.asteroid
    if ast is not None:
        c = r_bc.T @ (np.asarray(ast.centre_body_m) - t_b)
        r_ca = r_bc.T @ np.asarray(ast.rotation_body_from_asteroid).reshape(3, 3)
        axes = np.asarray(ast.semi_axes_m, dtype=np.float64)
        m = np.diag(1.0 / axes) @ r_ca.T  # camera frame → the ellipsoid's unit sphere
        o = -(m @ c)
        ast_frame = (o, m)
        rng_m = math.sqrt(float(c @ c))
        to_cam = -c / rng_m
        phase = math.degrees(math.acos(max(-1.0, min(1.0, float(to_cam @ sun)))))
        fields.update(range_m=rng_m, phase_angle_deg=phase, target_uv_px=_project_point(c, camera))
        ahead, p0, semi, ang = _outline(c, r_ca, axes, camera)
        if ahead and float(o @ o) > 1.0:
            fields.update(outline_centre_uv_px=(float(p0[0]), float(p0[1])),
                          outline_semi_axes_px=(float(semi[0]), float(semi[1])),
                          outline_angle_deg=math.degrees(ang))
            # sunward image direction and the terminator's crossing of the sun–view plane
            eps = 1e-3 * float(axes.min())
            s_uv = np.array(_project_point(c + eps * sun, camera)) - np.array(
                _project_point(c, camera))
            s_len = math.hypot(s_uv[0], s_uv[1])
            if s_len > 0:
                fields["sun_image_dir"] = (float(s_uv[0] / s_len), float(s_uv[1] / s_len))
            a_mat = m.T @ m
            line = _cross(a_mat @ sun, _cross(c, sun))
            if float(line @ line) > 0:
                tau = 1.0 / math.sqrt(float(line @ a_mat @ line))
                for p in (c + tau * line, c - tau * line):
                    if float((a_mat @ (p - c)) @ (-p)) > 0.0:
                        fields["terminator_uv_px"] = _project_point(p, camera)
            # the outline's bounding box: tangent columns and rows of the dual conic
            k = camera.intrinsics
            a_inv = r_ca @ np.diag(axes**2) @ r_ca.T
            dual = k @ (a_inv - np.outer(c, c)) @ k.T
            du = math.sqrt(max(dual[0, 2] ** 2 - dual[0, 0] * dual[2, 2], 0.0)) / abs(dual[2, 2])
            dv = math.sqrt(max(dual[1, 2] ** 2 - dual[1, 1] * dual[2, 2], 0.0)) / abs(dual[2, 2])
            box = _clip_box((p0[0] - du - margin, p0[1] - dv - margin, p0[0] + du + margin,
                             p0[1] + dv + margin), limit)
            if box is not None:
                x0, y0, x1, y1 = box
                img = np.zeros((y1 - y0, x1 - x0))
                area, lit_area = _raster_ellipsoid(
                    img, x0, y0, o, np.ascontiguousarray(m), np.ascontiguousarray(m @ sun),
                    cx, cy, f, ast.law == "lambert")
                scale = e_sun * ast.geometric_albedo * (
                    1.5 / math.pi if ast.law == "lambert" else 2.0 / math.pi) * k_px
                img *= scale
                col_sums = img.sum(axis=0)
                total = float(col_sums.sum())
                if total > 0.0:
                    row_sums = img.sum(axis=1)
                    fields["photocentre_uv_px"] = (
                        x0 + float(col_sums @ np.arange(img.shape[1])) / total,
                        y0 + float(row_sums @ np.arange(img.shape[0])) / total)
                fields.update(target_visible=area > 0.0, target_electrons=total,
                              lit_fraction=lit_area / area if area > 0 else math.nan)
                patches.append(ScenePatch(x0, y0, _blurred(img, sigma)))

    # -- the sun -----------------------------------------------------------------------
    stray = 0.0
    if e_sun > 0.0:
        sun_total = float(point_electrons(e_sun, camera, t))  # e⁻ collected, at the aperture
        off_axis = math.degrees(math.acos(max(-1.0, min(1.0, float(sun[2])))))
        uv = _project_point(sun, camera)
        r_px = f * math.tan(rho)
        on = sun[2] > 0.0 and (-r_px - 0.5 <= uv[0] <= camera.width_px - 0.5 + r_px) and (
            -r_px - 0.5 <= uv[1] <= camera.height_px - 0.5 + r_px)
        if on:
            fields.update(sun_uv_px=uv, sun_in_view=True)
            # the halo reaches out to where it falls below 0.05 e⁻ per pixel
            halo_e = _HALO_FRACTION * sun_total
            peak = halo_e / (2.0 * math.pi * _HALO_R0_PX**2)
            reach = _HALO_R0_PX * max((peak / 0.05) ** (1.0 / 3.0), 1.0) + r_px + margin
            box = _clip_box((uv[0] - reach, uv[1] - reach, uv[0] + reach, uv[1] + reach),
                            limit)
            if box is not None:
                x0, y0, x1, y1 = box
                img = np.zeros((y1 - y0, x1 - x0))
                _raster_disk(img, x0, y0, uv[0], uv[1], r_px, l_sun * k_px)
                img = _blurred(img, sigma)
                rows, cols = np.indices(img.shape)
                r2 = ((x0 + cols - uv[0]) ** 2 + (y0 + rows - uv[1]) ** 2) / _HALO_R0_PX**2
                img += peak * (1.0 + r2) ** -1.5
                patches.append(ScenePatch(x0, y0, img))
        elif off_axis < _BAFFLE_DEG:
            half_fov = 0.5 * math.radians(max(camera.fov_deg))
            scale = (half_fov / max(math.radians(off_axis), half_fov)) ** 2
            stray = _HALO_FRACTION * scale * sun_total / t / (camera.width_px * camera.height_px)

    # -- LEDs --------------------------------------------------------------------------
    led_uv: list[tuple[float, float]] = []
    led_e: list[float] = []
    point_uv: list[tuple[float, float]] = []
    point_e: list[float] = []
    for led in scene.leds:
        p = r_bc.T @ (np.asarray(led.position_body_m) - t_b)
        uv = _project_point(p, camera)
        d2 = float(p @ p)
        if (math.isnan(uv[0]) or _hidden_by(ast_frame, p) or d2 == 0.0
                or not (-0.5 <= uv[0] <= camera.width_px - 0.5
                        and -0.5 <= uv[1] <= camera.height_px - 0.5)):
            led_uv.append((math.nan, math.nan))
            led_e.append(0.0)
            continue
        n_e = float(point_electrons(led.intensity_w_sr / d2, camera, t))
        led_uv.append(uv)
        led_e.append(n_e)
        point_uv.append(uv)
        point_e.append(n_e)
    fields.update(led_uv_px=tuple(led_uv), led_electrons=tuple(led_e))

    # -- sail films --------------------------------------------------------------------
    m_uv: list[tuple[float, float]] = []
    m_e: list[float] = []
    m_glint: list[bool] = []
    cos_rho = math.cos(rho)
    for mir in scene.mirrors:
        nb, e1b, e2b = mir.axes()
        cc = r_bc.T @ (np.asarray(mir.centre_body_m) - t_b)
        n, e1, e2 = r_bc.T @ nb, r_bc.T @ e1b, r_bc.T @ e2b
        uv = _project_point(cc, camera)
        dist = math.sqrt(float(cc @ cc))
        view = -cc / dist  # from the mirror to the camera
        lit = float(n @ sun) > 0.0
        faces = float(n @ view) > 0.0
        if math.isnan(uv[0]) or not (lit and faces) or _hidden_by(ast_frame, cc):
            m_uv.append(uv)
            m_e.append(0.0)
            m_glint.append(False)
            continue
        diffuse = mir.diffuse_reflectance * e_sun * float(n @ sun) / math.pi  # W/m²/sr
        glint_l = mir.specular_reflectance * l_sun
        size_px = f * mir.side_m / dist
        half = 0.5 * mir.side_m
        if size_px >= _MIN_RESOLVED_PX:
            corners = [cc + sa * half * e1 + sb * half * e2 for sa in (-1, 1) for sb in (-1, 1)]
            cuv = np.array([_project_point(q, camera) for q in corners])
            if np.all(np.isfinite(cuv)):
                box = _clip_box((cuv[:, 0].min() - margin, cuv[:, 1].min() - margin,
                                 cuv[:, 0].max() + margin, cuv[:, 1].max() + margin), limit)
                if box is not None:
                    x0, y0, x1, y1 = box
                    img = np.zeros((y1 - y0, x1 - x0))
                    # ≥ 40 rays across the film's narrower projected side (4 … 16 a pixel)
                    narrow = min(math.dist(cuv[0], cuv[1]), math.dist(cuv[0], cuv[2]))
                    samples = int(min(16, max(_MIRROR_SAMPLES, math.ceil(40.0 / narrow))))
                    g_px = _raster_mirror(img, x0, y0, cx, cy, f, cc, n, e1, e2, half, sun,
                                          cos_rho, glint_l * k_px, diffuse * k_px, samples)
                    patches.append(ScenePatch(x0, y0, _blurred(img, sigma)))
                    m_uv.append(uv)
                    m_e.append(float(img.sum()))
                    m_glint.append(g_px > 0.0)
                    continue
        # unresolved: a point source of the film's intensity towards the camera
        cos_e = float(n @ view)
        area = mir.side_m**2
        reflected = view - 2.0 * float(view @ n) * n  # the sky direction the camera sees
        delta = math.acos(max(-1.0, min(1.0, float(-reflected @ sun))))
        span = mir.side_m / dist
        glint_share = min(max((rho - delta) / span + 0.5, 0.0), 1.0)
        intensity = area * cos_e * (diffuse + glint_share * glint_l)  # W/sr
        on = -0.5 <= uv[0] <= camera.width_px - 0.5 and -0.5 <= uv[1] <= camera.height_px - 0.5
        n_e = float(point_electrons(intensity / dist**2, camera, t)) if on else 0.0
        m_uv.append(uv if on else (math.nan, math.nan))
        m_e.append(n_e)
        m_glint.append(on and glint_share > 0.0)
        if on and n_e > 0.0:
            point_uv.append(uv)
            point_e.append(n_e)
    fields.update(mirror_uv_px=tuple(m_uv), mirror_electrons=tuple(m_e),
                  mirror_glint=tuple(m_glint), stray_e_px_s=stray)

    reach = math.ceil(5.5 * sigma) + 2
    for uv, n_e in zip(point_uv, point_e, strict=True):
        box = _clip_box((uv[0] - reach, uv[1] - reach, uv[0] + reach, uv[1] + reach), limit)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        img = np.zeros((y1 - y0, x1 - x0))
        add_point_sources(img, np.array([[uv[0] - x0, uv[1] - y0]]), np.array([n_e]), sigma)
        patches.append(ScenePatch(x0, y0, img))

    frame = expose_patches(_on_window(patches, window), camera, rng, window=window,
                           exposure_s=t, stray_e_px_s=stray)
    return frame, StereoTruth(**fields)


def _on_window(patches: list[ScenePatch], window: tuple[int, int, int, int]
               ) -> list[ScenePatch]:
    """The patches cropped to the readout window (rendered with a margin for the blur)."""
    wx0, wy0, w, h = window
    out = []
    for p in patches:
        rows, cols = p.mean_e.shape
        x0, y0 = max(p.x0_px, wx0), max(p.y0_px, wy0)
        x1, y1 = min(p.x0_px + cols, wx0 + w), min(p.y0_px + rows, wy0 + h)
        if x1 > x0 and y1 > y0:
            out.append(ScenePatch(x0, y0, p.mean_e[y0 - p.y0_px:y1 - p.y0_px,
                                                    x0 - p.x0_px:x1 - p.x0_px]))
    return out


def render_rig(scene: StereoScene, pose: RigPose, rng: np.random.Generator,
               base: CameraParams = STEREO_CAMERA, *,
               windows: tuple[tuple[int, int, int, int] | None,
                              tuple[int, int, int, int] | None] = (None, None),
               exposure_s: float | None = None
               ) -> tuple[tuple[CameraFrame, StereoTruth], tuple[CameraFrame, StereoTruth]]:
    """Both cameras of the rig at ``pose``: ((frame A, truth A), (frame B, truth B)),
    camera A drawn first from ``rng``."""
    cam_a, cam_b = rig_cameras(pose, base)
    a = render_stereo_camera(scene, cam_a, rng, window=windows[0], exposure_s=exposure_s)
    b = render_stereo_camera(scene, cam_b, rng, window=windows[1], exposure_s=exposure_s)
    return a, b


# ---------------------------------------------------------------------------------------
# Benchmark
# ---------------------------------------------------------------------------------------


def bench_scene(range_m: float = 1000.0, radius_m: float = 60.0) -> tuple[StereoScene, RigPose]:
    """The benchmark's scene: an asteroid of semi-axes (1, 0.8, 0.7) × ``radius_m`` on the
    board normal at ``range_m``, phase 40°, at 2.5 AU; one LED and one sail film beside
    it; the rig converged on it (B = 1 m)."""
    ph = math.radians(40.0)
    # The board normal at angle 0 is body +y and the asteroid sits on it; the sun 40° from
    # the line back to the rig, on the sail's sun side (+z).
    sun_body = (0.0, -math.cos(ph), math.sin(ph))
    ast = Asteroid((0.0, range_m, 0.0), (radius_m, 0.8 * radius_m, 0.7 * radius_m))
    scene = StereoScene.at_distance(
        sun_body, 2.5, asteroid=ast,
        leds=(Led((0.12 * range_m, range_m, 0.03 * range_m), 2.0),),
        mirrors=(SailMirror((-0.12 * range_m, range_m, -0.04 * range_m), (0.0, -1.0, 0.3)),))
    pose = RigPose(0.0, 1.0, converged_pan_deg(1.0, range_m), converged_pan_deg(1.0, range_m))
    return scene, pose


def bench_stereo(process: Callable[[CameraFrame], object] | None = None, n_frames: int = 40,
                 seed: int = 2024, repeats: int = 3, range_m: float = 1000.0,
                 radius_m: float = 60.0) -> dict[str, float | None]:
    """Milliseconds per camera frame of :func:`render_stereo_camera` at 640 × 480 and of
    on-board processing, best of ``repeats`` passes over ``n_frames`` frames.

    Both wall-clock (``*_ms``) and this thread's CPU time (``*_cpu_ms``, which a busy
    machine inflates less) are given. The scene is :func:`bench_scene`: at the default
    1 km an asteroid of 60 m (≈ 200 × 140 px), an LED and a sail film. envsim may not import
    ``devices`` (DESIGN.md), so the on-board processing is handed in as
    ``process(frame)`` (e.g. from :mod:`hil.stereo_check`); without it the process figures
    are None. ``render_roi_ms``/``process_roi_ms`` are for a 128 × 128 tracking window on
    the target (part of it: the asteroid is larger than the window).
    """
    scene, pose = bench_scene(range_m, radius_m)
    cam_a, _ = rig_cameras(pose)
    rng = np.random.default_rng(seed)
    frames = [render_stereo_camera(scene, cam_a, rng)[0] for _ in range(n_frames)]
    _, truth = render_stereo_camera(scene, cam_a, rng)
    u, v = truth.target_uv_px
    roi = (int(min(max(u - 64, 0), cam_a.width_px - 128)),
           int(min(max(v - 64, 0), cam_a.height_px - 128)), 128, 128)
    roi_frames = [render_stereo_camera(scene, cam_a, rng, window=roi)[0]
                  for _ in range(n_frames)]

    def best(run: Callable[[], None], count: int) -> tuple[float, float]:
        wall = cpu = math.inf
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            run()
            wall = min(wall, time.perf_counter() - t0)
            cpu = min(cpu, time.thread_time() - c0)
        return wall / count * 1e3, cpu / count * 1e3

    def render_all() -> None:
        for _ in range(n_frames):
            render_stereo_camera(scene, cam_a, rng)

    def render_roi() -> None:
        for _ in range(n_frames):
            render_stereo_camera(scene, cam_a, rng, window=roi)

    wall, cpu = best(render_all, n_frames)
    roi_wall, roi_cpu = best(render_roi, n_frames)
    result: dict[str, float | None] = {
        "render_ms": wall, "render_cpu_ms": cpu, "render_roi_ms": roi_wall,
        "render_roi_cpu_ms": roi_cpu, "process_ms": None, "process_cpu_ms": None,
        "process_roi_ms": None, "process_roi_cpu_ms": None,
        "target_px": float(math.pi * truth.outline_semi_axes_px[0]
                           * truth.outline_semi_axes_px[1]),
    }
    if process is not None:
        on_board = process
        on_board(frames[0])  # compile or load the cache untimed

        def process_all() -> None:
            for fr in frames:
                on_board(fr)

        def process_roi() -> None:
            for fr in roi_frames:
                on_board(fr)

        result["process_ms"], result["process_cpu_ms"] = best(process_all, n_frames)
        result["process_roi_ms"], result["process_roi_cpu_ms"] = best(process_roi, n_frames)
    return result
