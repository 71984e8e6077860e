"""The shutter bank seen by the messenger's receive camera: frames, truth and channel model.

The sending box
---------------
The mass-communication unit is a box with 8 × 8 shutters on its back (pitch ``pitch_m``,
square apertures ``aperture_m`` wide); sunlight enters its front and falls on a diffuse
white plate (a Lambertian diffuser of reflectance ρ) behind the shutters. Photometric model:

- open shutter: the plate's radiance L_open = ρ · E_sun · cos θ_sun / π (W m⁻² sr⁻¹), with
  E_sun the solar irradiance at the sail and θ_sun the sun's angle to the box's front
  normal;
- closed shutter and the face between apertures: L_closed = L_open / C, C the contrast ratio
  (light leaking past closed blades and scattered by the black face);
- the box is seen against dark sky (or the sail's unlit back); sunlight reflected by the
  sail film into the window, the box's depth vignetting oblique views, and the blades'
  finite switching time (they switch at the slot boundary) are not modelled.

A patch of area a seen at viewing angle φ (between the face normal and the line of sight)
from distance d gives irradiance E = L · a · cos φ / d² at the camera: the image is
foreshortened by cos φ across the tilt axis and the flux with it.

Geometry
--------
Camera frame as in :mod:`envsim.render.camera` (OpenCV: x right, y down, z forward). The
face's centre is at distance ``distance_m`` on the ray through pixel (cx + du, cy + dv).
Unturned, its columns run along +x, its rows along +y, and its normal faces the camera.
The face is rolled by ``roll_deg`` in its own plane, then tilted by ``view_angle_deg`` so
that it is foreshortened along image direction ``view_azimuth_deg`` (0 = along x: the +x
edge turns away from the camera, ``z = d + x sin φ``). Shutter ``i`` sits in row ``i // 8``,
column ``i % 8``, numbered from the −x, −y corner (what the sending device calls shutter i).

Rendering
---------
Each aperture (and the face) is cut into sub-patches no wider than the PSF's σ, each a
point source projected exactly (perspective and per-patch cos φ / d² included) and spread
by :func:`envsim.render.camera.add_point_sources` (Gaussian PSF integrated exactly over
each pixel). A patch spacing ≤ σ puts the ripple of the sampled box below 1e-8 of its
level. That gives, per full exposure, the footprint G_i (mean e⁻ per pixel of shutter i
open minus closed) and the background B (everything closed). A camera frame exposed over
[t, t + e] while shutter i is open for a fraction f_i of it has mean B + Σ f_i G_i: a
shutter that toggles mid-exposure gives the mix. The read-out is
:func:`envsim.render.camera.expose` (photon and dark Poisson, read noise, ADC), with the
receive camera's filter transmission applied to the scene.

Channel model
-------------
What the on-board receiver (``devices.shutter_link``) does with a frame is linear: least
squares over the footprints' support, y = A x with A = G_S⁺ (zero-forcing), then a
threshold at the midpoint of each shutter's two levels. With G known, y_i = (AG)_ii s_i +
Σ_j≠i (AG)_ij s_j + const + noise; (AG) is the identity while the footprints can be told
apart, and its leftover off-diagonal part (too few useful pixels, ill conditioning) counts
as Gaussian interference of variance ¼ Σ_j≠i (AG)_ij² (the other shutters open or closed
at random). Noise variance Σ_p A_ip² Var(x_p), where Var(x_p) is the pixel's mean charge
(shutter i in state s_i, the other shutters in use half open on average, background, dark,
stray) plus read noise² plus the ADC's gain²/12. In units of the step (AG)_ii, σ_i(s_i) is
the root of noise plus interference. Then, Q the Gaussian tail:

- NRZ slot decision: p = ½ [Q(½ / σ_i(0)) + Q(½ / σ_i(1))], averaged (24-point
  Gauss-Hermite) over the spread of the noise variance that the other shutters' random
  states cause;
- Manchester bit (difference of the two halves, margin 1): noise adds over the halves,
  crosstalk coherently, p = Q(1 / √(N_i(0) + N_i(1) + 4 X_i)) with N the noise and X the
  crosstalk variance of one slot: 3 dB better than NRZ on noise, no better on crosstalk.

The receiver's footprints come from its training: over N_T slots the error of each pixel of
Ĝ has variance 4 Var(x_p) / N_T, and inverting Ĝ leaves crosstalk of about n / N_T times
the noise variance (−1.8 dB at 64 shutters); the model adds it to X.

:func:`shutter_channel` evaluates this; :func:`channel_samples` draws per-shutter samples
per camera frame from it (the sample-level channel), :func:`channel_slot_bits` flips slot
states with its probabilities (the bit-level channel, for full-rate runs). The test
``tests/test_shutter.py`` checks the model against rendered-and-decoded frames. Not in the
model: second-order effects of the footprint estimate, the noise correlation between
neighbouring shutters (it makes errors come in pairs within a slot: the framing interleaves
against it), clipping at saturation (flagged in ``saturated``). Measured against
rendered-and-decoded frames (``python -m hil.shutter_check link``): within ±30 % from
1e-4 to 5e-2 line-bit error rate.

Receive camera, and why
-----------------------
A 10 cm shutter at 1 km is 0.17 px at f = 1663 px; 64 parallel channels need the shutters
resolved. Default: f = 0.2 m on 5.5 µm pixels (36 000 px), 50 mm aperture (f/4, diffraction
σ ≈ 0.17 px; PSF σ 0.5 px with aberrations and charge diffusion), so the 10 cm pitch is
3.6 px at 1 km. The camera reads a window around the face (:func:`window_px_for`: 56 px
square at 1 km, 144 px at 300 m, at most 256) at 25 000 frames/s (≥ 2 frames per slot at
10 kHz, and not exactly 2: see the receiver), 30 µs exposure (≤ slot − frame period, so one
frame lies wholly in each slot). A filter of transmission 0.4 keeps a resolved open shutter
(≈ 12 000 e⁻/px at 1 AU, sun normal to the box) inside the 20 000 e⁻ full well. Read noise
15 e⁻ (fast CMOS), dark current 20 e⁻/s, 12 bits, 5 e⁻/DN.

With these the link is limited by resolution, not photons: least squares separates the
shutters down to a pitch of about 0.85 px (4 km), and the noise it amplifies closes the
link between 4.1 and 4.4 km (``python -m hil.shutter_check link``). A longer focal length
moves that edge out in proportion.

Everything here is pure: no I/O, no clock, no module state; all draws from the caller's
``numpy.random.Generator``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from envsim import EnvsimError
from envsim.render.camera import (
    CameraParams,
    add_point_sources,
    expose,
    point_electrons,
    project,
)

__all__ = [
    "PatternSegment",
    "ReceiveCamera",
    "ShutterBankParams",
    "ShutterChannel",
    "ShutterConfigError",
    "ShutterFootprints",
    "ShutterImages",
    "ShutterTruth",
    "ShutterView",
    "bench_render",
    "channel_samples",
    "channel_slot_bits",
    "default_receive_camera",
    "frame_times_ns",
    "open_fractions",
    "q_function",
    "render_shutter_frames",
    "shutter_channel",
    "shutter_footprints",
    "window_px_for",
]

SOLAR_CONSTANT_W_M2 = 1361.0
SUPPORT_FRACTION = 0.02  # must equal devices.shutter_link.SUPPORT_FRACTION (the receiver's)


class ShutterConfigError(EnvsimError, ValueError):
    """A shutter-bank, view or camera parameter is out of range; the message names it."""


def _positive(obj: object, names: Sequence[str]) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ShutterConfigError(f"{type(obj).__name__}.{name} = {value!r}: expected > 0")


@dataclass(frozen=True, slots=True)
class ShutterBankParams:
    """The sending box: layout (m), diffuser reflectance, contrast ratio open : closed."""

    rows: int = 8
    cols: int = 8
    pitch_m: float = 0.10
    aperture_m: float = 0.08
    diffuser_reflectance: float = 0.9
    contrast_ratio: float = 200.0

    def __post_init__(self) -> None:
        if not (isinstance(self.rows, int) and isinstance(self.cols, int)
                and 1 <= self.rows * self.cols <= 64 and self.rows >= 1 and self.cols >= 1):
            raise ShutterConfigError(f"ShutterBankParams rows × cols = {self.rows} × "
                                     f"{self.cols}: expected 1 … 64 shutters")
        _positive(self, ("pitch_m", "aperture_m", "diffuser_reflectance", "contrast_ratio"))
        if self.aperture_m > self.pitch_m:
            raise ShutterConfigError(f"ShutterBankParams.aperture_m = {self.aperture_m!r}: "
                                     f"expected ≤ pitch_m = {self.pitch_m!r}")
        if self.diffuser_reflectance > 1.0 or self.contrast_ratio < 1.0:
            raise ShutterConfigError("ShutterBankParams: diffuser_reflectance must be ≤ 1 and "
                                     "contrast_ratio ≥ 1")

    @property
    def shutters(self) -> int:
        """Number of shutters on the face."""
        return self.rows * self.cols


@dataclass(frozen=True, slots=True)
class ShutterView:
    """Where the face is for the receive camera, and how the sun lights the box.

    ``distance_m`` camera to face centre; ``view_angle_deg`` between the face normal and the
    line of sight (0 … 85); ``view_azimuth_deg`` the image direction of foreshortening;
    ``roll_deg`` the face's turn in its own plane; ``offset_px`` the face centre's image
    offset from the principal point (columns, rows); ``sun_irradiance_w_m2`` at the sail
    (1361 at 1 AU); ``sun_incidence_deg`` the sun's angle to the box's front normal.
    """

    distance_m: float
    view_angle_deg: float = 0.0
    view_azimuth_deg: float = 0.0
    roll_deg: float = 0.0
    offset_px: tuple[float, float] = (0.0, 0.0)
    sun_irradiance_w_m2: float = SOLAR_CONSTANT_W_M2
    sun_incidence_deg: float = 0.0

    def __post_init__(self) -> None:
        _positive(self, ("distance_m",))
        if not 0.0 <= self.view_angle_deg <= 85.0:
            raise ShutterConfigError(f"ShutterView.view_angle_deg = {self.view_angle_deg!r}: "
                                     "expected 0 … 85")
        if not (math.isfinite(self.sun_irradiance_w_m2) and self.sun_irradiance_w_m2 >= 0):
            raise ShutterConfigError("ShutterView.sun_irradiance_w_m2: expected ≥ 0")
        if not 0.0 <= self.sun_incidence_deg <= 90.0:
            raise ShutterConfigError(f"ShutterView.sun_incidence_deg = "
                                     f"{self.sun_incidence_deg!r}: expected 0 … 90")
        if not all(map(math.isfinite, (*self.offset_px, self.view_azimuth_deg,
                                       self.roll_deg))):
            raise ShutterConfigError("ShutterView: angles and offset must be finite")


@dataclass(frozen=True, slots=True)
class ReceiveCamera:
    """The messenger's high-speed receive camera: the shared camera model (its window as
    the detector) plus frame rate (Hz), filter transmission and stray light (e⁻/px/s)."""

    params: CameraParams
    frame_rate_hz: float = 25_000.0
    filter_transmission: float = 0.4
    stray_e_px_s: float = 0.0

    def __post_init__(self) -> None:
        _positive(self, ("frame_rate_hz", "filter_transmission"))
        if self.filter_transmission > 1.0:
            raise ShutterConfigError("ReceiveCamera.filter_transmission: expected ≤ 1")
        if self.params.exposure_s * self.frame_rate_hz > 1.0 + 1e-9:
            raise ShutterConfigError(
                f"ReceiveCamera: exposure {self.params.exposure_s * 1e6:g} µs is longer than "
                f"the frame period {1e6 / self.frame_rate_hz:g} µs")
        if not (math.isfinite(self.stray_e_px_s) and self.stray_e_px_s >= 0):
            raise ShutterConfigError("ReceiveCamera.stray_e_px_s: expected ≥ 0")

    @property
    def frame_period_ps(self) -> int:
        """Frame period (integer picoseconds, the camera's own clock)."""
        return round(1e12 / self.frame_rate_hz)

    @property
    def exposure_ns(self) -> int:
        """Exposure (integer ns)."""
        return round(self.params.exposure_s * 1e9)


def default_receive_camera(window_px: int = 64, **overrides: Any) -> ReceiveCamera:
    """The default receive camera (module docstring) with a ``window_px`` square window;
    ``overrides`` replace :class:`CameraParams` fields."""
    params = CameraParams(width_px=window_px, height_px=window_px, focal_px=36_000.0,
                          pitch_m=5.5e-6, aperture_diameter_m=0.05, psf_sigma_px=0.5,
                          exposure_s=30e-6, qe=0.6, full_well_e=20_000.0, read_noise_e=15.0,
                          dark_current_e_s=20.0, gain_e_per_dn=5.0, bias_dn=64, bit_depth=12)
    return ReceiveCamera(replace(params, **overrides) if overrides else params)


def window_px_for(view: ShutterView, bank: ShutterBankParams, focal_px: float,
                  psf_sigma_px: float = 0.5, max_px: int = 256) -> int:
    """Smallest window side (a multiple of 8 px, ≥ 16) that holds the whole face and 4 σ
    of PSF around it, at most ``max_px``."""
    extent = max(bank.rows, bank.cols) * bank.pitch_m * focal_px / view.distance_m
    side = extent * math.sqrt(2.0) + 8 * psf_sigma_px + 2 * max(map(abs, view.offset_px)) + 4
    return int(min(max_px, max(16, 8 * math.ceil(side / 8))))


@dataclass(frozen=True)
class ShutterFootprints:
    """What each shutter puts on the detector over one full exposure (mean e⁻ per pixel,
    before noise): ``open_minus_closed`` (n, rows, cols) and ``background`` (rows, cols)
    for all shutters closed. ``centres_px`` (n, 2): image (column, row) of each aperture's
    centre; ``electrons_open`` (n,): total e⁻ of open minus closed; ``pitch_px``: the
    column and row pitch at the face centre."""

    open_minus_closed: NDArray[np.float64] = field(repr=False)
    background: NDArray[np.float64] = field(repr=False)
    centres_px: NDArray[np.float64]
    electrons_open: NDArray[np.float64]
    pitch_px: tuple[float, float]
    radiance_open_w_m2_sr: float


@dataclass(frozen=True)
class ShutterTruth:
    """The truth sidecar of a run of receive-camera frames (never shown to the device).

    ``centres_px`` (n, 2) image (column, row) of each shutter's centre; ``open_fraction``
    (K, n) the fraction of each frame's exposure each shutter was open (its state: 0 or 1,
    in between when it toggled mid-exposure); ``frame_start_ns`` (K,) sim time of each
    exposure's start; ``electrons_open`` (n,) e⁻ per fully open exposure; ``pitch_px``.
    """

    centres_px: NDArray[np.float64]
    open_fraction: NDArray[np.float64] = field(repr=False)
    frame_start_ns: NDArray[np.int64] = field(repr=False)
    electrons_open: NDArray[np.float64]
    pitch_px: tuple[float, float]
    saturated_px: NDArray[np.int64] = field(repr=False)


@dataclass(frozen=True)
class ShutterImages:
    """Rendered frames, uint16 DN (K, rows, cols), and their truth."""

    images: NDArray[np.uint16] = field(repr=False)
    truth: ShutterTruth


@dataclass(frozen=True, slots=True)
class PatternSegment:
    """A run of slots of the sender: slot m spans sim time [t0 + m T, t0 + (m + 1) T), T in
    integer picoseconds; ``slots`` (M, n) 0/1 states of shutters 0 … n − 1."""

    slot0_ns: int
    slot_period_ps: int
    slots: NDArray[np.uint8]


# ------------------------------------------------------------------------------------------
# Geometry and footprints
# ------------------------------------------------------------------------------------------

def _rot_z(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _face_frame(view: ShutterView, focal_px: float) -> tuple[NDArray[np.float64],
                                                               NDArray[np.float64]]:
    """Face centre (3,) and the face's axes as columns (col, row, outward normal), camera
    frame."""
    psi, phi = math.radians(view.view_azimuth_deg), math.radians(view.view_angle_deg)
    r = _rot_z(psi) @ _rot_y(-phi) @ _rot_z(-psi) @ _rot_z(math.radians(view.roll_deg))
    axes = r @ np.diag([1.0, 1.0, -1.0])
    d = view.distance_m
    du, dv = view.offset_px
    ray = np.array([du / focal_px, dv / focal_px, 1.0])
    centre = d * ray / np.linalg.norm(ray)
    return centre, axes


def _patch_grid(width_m: float, height_m: float, spacing_m: float
                ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    nx = max(1, math.ceil(width_m / spacing_m))
    ny = max(1, math.ceil(height_m / spacing_m))
    x = (np.arange(nx) + 0.5) / nx * width_m - 0.5 * width_m
    y = (np.arange(ny) + 0.5) / ny * height_m - 0.5 * height_m
    gx, gy = np.meshgrid(x, y)
    return gx.ravel(), gy.ravel(), (width_m / nx) * (height_m / ny)


def _patch_light(points_cam: NDArray[np.float64], normal: NDArray[np.float64],
                 patch_area_m2: float, radiance: float, cam: ReceiveCamera
                 ) -> NDArray[np.float64]:
    """Mean e⁻ over one exposure from each patch (radiance × area × cos / r²)."""
    dist = np.linalg.norm(points_cam, axis=1)
    cos_view = np.clip(-(points_cam @ normal) / dist, 0.0, 1.0)
    irradiance = radiance * patch_area_m2 * cos_view / dist**2
    return np.asarray(point_electrons(irradiance, cam.params), np.float64) * \
        cam.filter_transmission


def shutter_footprints(view: ShutterView, bank: ShutterBankParams, cam: ReceiveCamera
                       ) -> ShutterFootprints:
    """The footprints and background of every shutter on the receive camera's window."""
    p = cam.params
    centre, axes = _face_frame(view, p.focal_px)
    e_col, e_row, normal = axes[:, 0], axes[:, 1], axes[:, 2]
    l_open = (bank.diffuser_reflectance * view.sun_irradiance_w_m2
              * math.cos(math.radians(view.sun_incidence_deg)) / math.pi)
    l_closed = l_open / bank.contrast_ratio
    spacing = p.psf_sigma_px * view.distance_m / p.focal_px  # ≤ σ on the detector
    shape = (p.height_px, p.width_px)
    n = bank.shutters
    g = np.zeros((n, *shape))
    ax, ay, a_area = _patch_grid(bank.aperture_m, bank.aperture_m, spacing)
    centres = np.empty((n, 3))
    for i in range(n):
        r, c = divmod(i, bank.cols)
        offset = ((c - 0.5 * (bank.cols - 1)) * bank.pitch_m * e_col
                  + (r - 0.5 * (bank.rows - 1)) * bank.pitch_m * e_row)
        centres[i] = centre + offset
        pts = centres[i] + ax[:, None] * e_col + ay[:, None] * e_row
        uv, _ = project(pts, p)
        add_point_sources(g[i], uv, _patch_light(pts, normal, a_area, l_open - l_closed, cam),
                          p.psf_sigma_px)
    background = np.zeros(shape)
    fx, fy, f_area = _patch_grid(bank.cols * bank.pitch_m, bank.rows * bank.pitch_m, spacing)
    pts = centre + fx[:, None] * e_col + fy[:, None] * e_row
    uv, _ = project(pts, p)
    add_point_sources(background, uv, _patch_light(pts, normal, f_area, l_closed, cam),
                      p.psf_sigma_px)
    c_uv, _ = project(centres, p)
    # Pitch at the face centre: the image of one pitch step along each face axis.
    step = project(np.stack([centre, centre + bank.pitch_m * e_col,
                             centre + bank.pitch_m * e_row]), p)[0]
    pitch = (float(np.linalg.norm(step[1] - step[0])), float(np.linalg.norm(step[2] - step[0])))
    apertures = centres[:, None, :] + ax[None, :, None] * e_col + ay[None, :, None] * e_row
    e_open = _patch_light(apertures.reshape(-1, 3), normal, a_area, l_open - l_closed,
                          cam).reshape(n, -1).sum(axis=1)
    return ShutterFootprints(g, background, c_uv, e_open, pitch, l_open)


# ------------------------------------------------------------------------------------------
# Time: which shutter was open for how much of each exposure
# ------------------------------------------------------------------------------------------

def frame_times_ns(first_frame_ns: int, n_frames: int, frame_period_ps: int) -> NDArray[np.int64]:
    """Sim-time starts (ns, floored) of ``n_frames`` exposures every ``frame_period_ps``."""
    k = np.arange(n_frames, dtype=np.int64)
    return first_frame_ns + (k * frame_period_ps) // 1000


def open_fractions(segments: Sequence[PatternSegment], first_frame_ns: int, n_frames: int,
                   frame_period_ps: int, exposure_ns: int, shutters: int = 64
                   ) -> NDArray[np.float64]:
    """Fraction (K, shutters) of each exposure [t_k, t_k + e] that each shutter was open.

    Frame k starts at ``first_frame_ns + k · frame_period_ps``; outside the segments every
    shutter is closed. Exact for piecewise-constant states (instant switching).
    """
    if exposure_ns <= 0 or frame_period_ps <= 0 or n_frames < 0:
        raise ShutterConfigError("open_fractions: exposure, frame period and count must be > 0")
    out = np.zeros((n_frames, shutters))
    k = np.arange(n_frames, dtype=np.int64)
    for seg in segments:
        s = np.asarray(seg.slots, np.float64)
        m_slots, n = s.shape
        if n > shutters or seg.slot_period_ps <= 0:
            raise ShutterConfigError(f"pattern of {n} shutters (at most {shutters}) or slot "
                                     f"period {seg.slot_period_ps} ps")
        # Times in slot units from the segment's slot 0, exact integers until the division.
        start_ps = (first_frame_ns - seg.slot0_ns) * 1000 + k * frame_period_ps
        u0 = start_ps / seg.slot_period_ps
        u1 = (start_ps + exposure_ns * 1000) / seg.slot_period_ps
        hit = (u1 > 0) & (u0 < m_slots)
        if not np.any(hit):
            continue
        cum = np.vstack([np.zeros((1, n)), np.cumsum(s, axis=0)])

        def open_slots(u: NDArray[np.float64], s: NDArray[np.float64] = s,
                       cum: NDArray[np.float64] = cum, m_slots: int = m_slots
                       ) -> NDArray[np.float64]:
            uc = np.clip(u, 0.0, float(m_slots))
            m = np.minimum(np.floor(uc).astype(np.int64), m_slots - 1)
            return np.asarray(cum[m] + (uc - m)[:, None] * s[m])

        out[hit, :n] += (open_slots(u1[hit]) - open_slots(u0[hit])) / (u1 - u0)[hit, None]
    return out


# ------------------------------------------------------------------------------------------
# Frames
# ------------------------------------------------------------------------------------------

def render_shutter_frames(footprints: ShutterFootprints, fractions: NDArray[np.float64],
                          cam: ReceiveCamera, rng: np.random.Generator,
                          frame_start_ns: NDArray[np.int64] | None = None) -> ShutterImages:
    """Read out one camera frame per row of ``fractions`` (K, ≤ n open fractions).

    Mean image B + Σ f_i G_i, then :func:`envsim.render.camera.expose` with the camera's
    dark current and stray light.
    """
    f = np.atleast_2d(np.asarray(fractions, np.float64))
    g = footprints.open_minus_closed
    n = f.shape[1]
    if n > g.shape[0]:
        raise ShutterConfigError(f"{n} shutter states for {g.shape[0]} shutters")
    shape = footprints.background.shape
    flat = g[:n].reshape(n, -1)
    means = footprints.background.reshape(1, -1) + f @ flat
    images = np.empty((f.shape[0], *shape), np.uint16)
    saturated = np.empty(f.shape[0], np.int64)
    for k in range(f.shape[0]):
        frame = expose(means[k].reshape(shape), cam.params, rng, stray_e_px_s=cam.stray_e_px_s)
        images[k] = frame.image
        saturated[k] = frame.saturated_px
    starts = (np.zeros(f.shape[0], np.int64) if frame_start_ns is None
              else np.asarray(frame_start_ns, np.int64))
    truth = ShutterTruth(footprints.centres_px[:n], f, starts, footprints.electrons_open[:n],
                         footprints.pitch_px, saturated)
    return ShutterImages(images, truth)


# ------------------------------------------------------------------------------------------
# Channel model
# ------------------------------------------------------------------------------------------

def q_function(x: NDArray[np.float64] | float) -> NDArray[np.float64]:
    """Gaussian tail probability Q(x) = P(N(0, 1) > x)."""
    from math import erfc

    v = np.vectorize(lambda t: 0.5 * erfc(t / math.sqrt(2.0)), otypes=[np.float64])
    return np.asarray(v(np.asarray(x, np.float64)))


@dataclass(frozen=True)
class ShutterChannel:
    """The bit-level channel of each shutter in use (see module docstring).

    ``sigma_closed``/``sigma_open`` (n,): noise of the receiver's per-shutter estimate in
    units of the open-minus-closed step, shutter closed / open; ``p_slot`` (n,): NRZ slot
    decision error probability; ``p_manchester`` (n,): Manchester bit error probability;
    ``snr`` (n,): step / rms noise; ``electrons_open`` (n,) e⁻ per open exposure;
    ``pitch_px``; ``saturated``: the brightest pixel's mean reaches the full well (the
    linear model then does not hold).
    """

    sigma_closed: NDArray[np.float64]
    sigma_open: NDArray[np.float64]
    p_slot: NDArray[np.float64]
    p_manchester: NDArray[np.float64]
    snr: NDArray[np.float64]
    electrons_open: NDArray[np.float64]
    pitch_px: tuple[float, float]
    saturated: bool

    def ber(self, manchester: bool = False) -> float:
        """Mean line-bit error probability over the shutters in use."""
        return float(np.mean(self.p_manchester if manchester else self.p_slot))

    @property
    def snr_db(self) -> float:
        """Median SNR over the shutters in use (dB, 20 log10)."""
        return float(20.0 * np.log10(np.median(self.snr)))


def shutter_channel(view: ShutterView, bank: ShutterBankParams, cam: ReceiveCamera,
                    shutters: int = 64, footprints: ShutterFootprints | None = None,
                    support_fraction: float = SUPPORT_FRACTION,
                    training_slots: int | None = None) -> ShutterChannel:
    """The channel model for shutters ``0 … shutters − 1`` in use (the rest closed).

    ``training_slots``: the receiver's training length N_T (default the smallest power of
    two > ``shutters``, as ``devices.shutter_link`` frames it); 0 models a receiver that
    knows its footprints exactly.
    """
    if not 1 <= shutters <= bank.shutters:
        raise ShutterConfigError(f"shutters = {shutters!r}: expected 1 … {bank.shutters}")
    fp = footprints if footprints is not None else shutter_footprints(view, bank, cam)
    p = cam.params
    g = fp.open_minus_closed[:shutters].reshape(shutters, -1)
    b = fp.background.reshape(-1)
    total = g.sum(axis=0)
    support = np.flatnonzero(total >= support_fraction * total.max())
    a = np.linalg.pinv(g[:, support]).T  # (n, |S|): y = a · x, the least-squares states
    # Where the footprints cannot be separated (fewer useful pixels than shutters, or
    # ill-conditioned) a · G is not the identity: the leftover crosstalk from the other
    # shutters, each open or closed at random, counts as Gaussian interference.
    gs = g[:, support]
    ag = a @ gs.T
    gain = np.diag(ag).copy()
    interference = 0.25 * ((ag * ag).sum(axis=1) - gain**2)
    t = p.exposure_s
    floor_e2 = (p.dark_current_e_s + cam.stray_e_px_s) * t + p.read_noise_e**2 + \
        p.gain_e_per_dn**2 / 12.0
    a2 = a * a
    base = a2 @ (b[support] + 0.5 * total[support] + floor_e2)  # the others half open
    w = a2 @ gs.T  # (n, n): noise variance added by shutter j being open
    own = np.diag(w).copy()
    # The others' random states make the noise variance itself vary: σ² = mean ± √v z.
    spread = np.sqrt(0.25 * ((w * w).sum(axis=1) - own**2))
    # The receiver estimates G from its training (N_T slots, each code balanced), with
    # per-pixel error variance 4 Var(x_p) / N_T; its inverse then leaves crosstalk that,
    # summed over the n codes, has n / N_T times the noise variance.
    n_t = training_slots if training_slots is not None else 1 << shutters.bit_length()
    crosstalk = interference + (shutters / n_t * base if n_t > 0 else 0.0)
    z, h = np.polynomial.hermite_e.hermegauss(24)
    h = h / h.sum()
    scale2 = np.where(gain > 1e-9, gain, np.nan) ** 2

    def var(state: float, zk: float) -> NDArray[np.float64]:
        """NRZ: variance of one slot's estimate, in step units."""
        v = np.maximum(base + (state - 0.5) * own + spread * zk, 0.0) + crosstalk
        return np.asarray(np.nan_to_num(v / scale2, nan=np.inf))

    with np.errstate(divide="ignore", invalid="ignore"):  # σ = 0: Q(∞) = 0
        s0, s1 = np.sqrt(var(0.0, 0.0)), np.sqrt(var(1.0, 0.0))
        p_slot = np.zeros(shutters)
        for zk, hk in zip(z, h, strict=True):
            p_slot += hk * 0.5 * (q_function(0.5 / np.sqrt(var(0.0, zk)))
                                  + q_function(0.5 / np.sqrt(var(1.0, zk))))
        # Manchester: the difference of the two halves (margin 1). The noise adds over the
        # halves (its dependence on the others' states cancels: they are complementary);
        # crosstalk adds coherently (a neighbour flips between the halves): 4 × its NRZ
        # variance. So the line code gains 3 dB on noise and nothing on crosstalk.
        man = np.nan_to_num((2.0 * base + 4.0 * crosstalk) / scale2, nan=np.inf)
        p_man = q_function(1.0 / np.sqrt(man))
        snr = 1.0 / np.sqrt(0.5 * (s0**2 + s1**2))
    peak = float((b + total).max()) + p.dark_current_e_s * t
    saturated = peak >= min(p.full_well_e, (p.adc_max_dn - p.bias_dn) * p.gain_e_per_dn)
    return ShutterChannel(s0, s1, p_slot, p_man, snr, fp.electrons_open[:shutters],
                          fp.pitch_px, saturated)


def channel_samples(fractions: NDArray[np.float64], channel: ShutterChannel,
                    rng: np.random.Generator) -> NDArray[np.float64]:
    """Sample-level channel: what the receiver's photometry would give per camera frame,
    y = f + noise with variance σ₀² + f (σ₁² − σ₀²), shape (K, n), in open-minus-closed
    units (the receiver's constant offsets do not matter to it and are left out)."""
    f = np.asarray(fractions, np.float64)
    n = channel.sigma_open.size
    var = channel.sigma_closed**2 + f[:, :n] * (channel.sigma_open**2 - channel.sigma_closed**2)
    return f[:, :n] + np.sqrt(var) * rng.standard_normal(var.shape)


def channel_slot_bits(slots: NDArray[np.uint8], p_error: NDArray[np.float64],
                      rng: np.random.Generator) -> NDArray[np.uint8]:
    """Bit-level channel: the slot states (M, n) with each shutter's decisions flipped
    independently with its probability ``p_error`` (n,) — what an NRZ slicer delivers."""
    s = np.asarray(slots, np.uint8)
    flips = rng.random(s.shape) < np.asarray(p_error, np.float64)[None, : s.shape[1]]
    return (s ^ flips).astype(np.uint8)


def bench_render(view: ShutterView | None = None, n_frames: int = 2000, seed: int = 1
                 ) -> dict[str, float]:
    """Time the renderer: footprints once, then ms per camera frame (mean image + read-out)."""
    v = view if view is not None else ShutterView(distance_m=1000.0)
    bank = ShutterBankParams()
    cam = default_receive_camera(window_px_for(v, bank, 36_000.0))
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    fp = shutter_footprints(v, bank, cam)
    t1 = time.perf_counter()
    frac = rng.integers(0, 2, size=(n_frames, 64)).astype(np.float64)
    render_shutter_frames(fp, frac[:8], cam, rng)  # compile / warm
    t2 = time.perf_counter()
    render_shutter_frames(fp, frac, cam, rng)
    t3 = time.perf_counter()
    return {"footprints_ms": 1e3 * (t1 - t0), "render_ms_per_frame": 1e3 * (t3 - t2) / n_frames,
            "window_px": float(cam.params.width_px)}
