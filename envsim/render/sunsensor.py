"""The sun-sensor CCD's optics: what a pinhole (mask) sun sensor's detector records.

Geometry
--------
A detector of square pixels (pitch p) lies under an opaque mask at height h; the mask has a
circular pinhole of diameter D whose foot on the detector is the principal point (cx, cy).
Sensor frame: z along the boresight (the sail normal, sun side), x and y across. For the
sun's unit vector d in that frame (d_z > 0), tan α = d_x/d_z, tan β = d_y/d_z, and the image
of the sun's centre falls at::

    column = cx + h tan α / p        row = cy + h tan β / p

Pixel (row i, column j) covers [j − ½, j + ½] × [i − ½, i + ½]: pixel centres are integers
and the default principal point (647.5, 647.5) is the centre of the detector. The pinhole
inverts the image like any camera, so the detector's column and row axes run along −x and
−y of the sensor frame (a 180° turn about the boresight) and no sign appears above.

Spot model
----------
The irradiance on the detector is E · T · cos θ · [P ⊛ S ⊛ G](q − c), θ the incidence angle:

- P, the pinhole's shadow: a uniform disk of diameter D. Mask and detector are parallel
  planes, so oblique light translates the shadow without stretching it; what oblique
  incidence changes is the flux through the aperture (its projected area, the cos θ) and
  the sun's blur below. The mask is thin: the wall vignetting of a thick mask is not
  modelled; light beyond ``fov_deg`` from the boresight is taken as blocked (baffle).
- S, the sun's disk (uniform radiance, no limb darkening, angular radius ρ) seen through
  the pinhole: the detector points whose ray comes from within ρ of d, i.e. the section of
  a cone by the detector plane, an ellipse stretched by sec²θ along the radial direction
  and by sec θ across it (semi-axes ≈ h ρ sec²θ and h ρ sec θ), weighted by cos³ of the
  local incidence (equal solid angles cover h² sec³ of detector). Its centroid therefore
  lies h sec²θ tan θ ρ²/4 outward of the image of the sun's centre (0.012 px at 59° and
  1 AU, 0.0005° of direction); the renderer reproduces that, while the truth sidecar
  reports the image of the sun's centre.
- G, a Gaussian PSF of σ = ``psf_sigma_px`` (pinhole diffraction, charge diffusion).

The signal is N = E · T · A · cos θ · t · QE / E_ph electrons (A the pinhole's area, T the
neutral-density filter's transmission, t the exposure, E_ph the mean photon energy).

Discretisation (what makes a 32 × 32 window cost tens of µs): a pixel's mean signal is
[P ⊛ G ⊛ S ⊛ box] at its centre. S is cut into 8 rows per pixel whose chords are solved
exactly, giving each pixel-sized cell its mass; P ⊛ G is sampled at pixel centres with
the blurred-rim profile Φ(t) − (σ/2a) φ(t), t = (a − r)/σ, whose curvature term makes its
integral the disk's area; the two are convolved on the pixel grid. Lumping each cell's
mass at its centre moves the centroid slightly and drops the pixel box's and the cells'
own spread, so the disk is shifted back and its blur widened by exactly what the lumping
lost: the rendered spot has the exact total, centroid (to 3e-4 px) and second moments.
Against an independent ray trace (``tests/test_sunsensor_optics.py``) the pixels agree to
about 1 % (L1) and the peak to 1 %, from 0.5 to 3.3 AU and 0° to 59.5°.

Noise, in the order the charge meets it: Poisson(signal + (dark + stray) · t) electrons
(per pixel by inversion below 10 e⁻ and Hörmann's PTRS above; a uniform charge below
0.5 e⁻ per pixel as its Poisson total dropped on uniformly chosen pixels, which is the
same distribution), clipped at the full well; read noise N(0, σ_read) (ziggurat); the ADC,
round(v / gain) + bias clipped to [0, 2^bits − 1], stored as uint16. Blooming (charge
spilling out of full pixels) and the angle dependence of the filter's transmission and of
the QE are not modelled. The kernels draw 64-bit words straight from the Generator's bit
generator (its ``ctypes.next_uint64``), so the Generator's state advances as it would
for numpy's own draws: one seed, one stream. Like numpy without its lock, one Generator
must not be drawn from by two threads at once.

Windowed readout
----------------
The full frame is too large to render for every sail at 1 Hz in real time, so, like many
APS sun sensors and star trackers, the sensor reads out a window (ROI) of ``roi_px`` ×
``roi_px`` pixels placed by its tracking loop. :func:`render_sun_sensor` renders that
window only; :func:`render_full_frame` renders the same physics over the whole detector
(acquisition, and users looking at images).

Design defaults, and why
------------------------
- pitch 5.5 µm, mask height 2.0 mm, pinhole 40 µm: the anchors' design (tan α = x/h).
  The pinhole (7.3 px) is larger than the sun's blur at 1 AU (3.4 px), so the spot has a
  flat top. Over the field the on-board centroid scatters by ≈ 0.006 px per axis at 1 AU,
  a direction error of 0.0007° (1σ), well inside the 0.01° asked for, so these stay.
- 1296 × 1296 px: the ±60° cone needs 2 h tan 60° / p = 1260 px for the sun's centre, and
  the spot reaches ≈ 12.5 px further at the edge of the field at 1 AU (pinhole radius +
  sun blur stretched by sec²60° = 4 + PSF tail); 1280 px would clip it for the last degree.
- ND filter T = 1e-3 and exposure 200 µs: without a filter a bright-but-unsaturated
  exposure would be 0.2 µs, shorter than an APS shutter can make. With it, a spot at normal
  incidence and 1 AU peaks at 11,400 e⁻ (57 % of the full well, so it stays unsaturated
  down to 0.76 AU) and holds 4.75e5 e⁻; at 3.3 AU it holds 4.4e4 e⁻ (2.2e4 at 59°),
  integrated SNR 110 … 175.
- full well 20,000 e⁻, 12 bits, gain 5 e⁻/DN, bias 64 DN: full well lands at 4064 DN, just
  below the ADC's 4095, so the pixel saturates before the converter does; the bias keeps
  the read noise of dark pixels above zero so that the background estimate is unbiased.
- read noise 10 e⁻, dark current 50 e⁻/s, QE 0.5, E_ph = 3.6e-19 J (≈ 550 nm), PSF σ 0.7 px.
- ROI 32 × 32 px: holds the whole spot anywhere in the field at 1 AU with a 3-pixel rim
  for the background estimate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from envsim import EnvsimError
from envsim.render.deviates import normal53, poisson_exact, uniform53

__all__ = [
    "SUN_RADIUS_M",
    "SunSensorConfigError",
    "SunSensorFrame",
    "SunSensorParams",
    "SunSensorTruth",
    "bench_sunsensor",
    "expected_spot_electrons",
    "render_full_frame",
    "render_sun_sensor",
    "roi_origin",
    "spot_electrons_total",
    "sun_angular_radius_rad",
]

SUN_RADIUS_M = 6.957e8  # IAU 2015 nominal solar radius
AU_M = 149597870700.0  # IAU 2012

_jit = njit(cache=True, error_model="numpy", boundscheck=False, nogil=True)
# Sums of many small products may be reassociated (vectorised): the results still depend
# on nothing but the inputs, so frames stay bit-for-bit reproducible.
_jit_fast = njit(
    cache=True, error_model="numpy", boundscheck=False, nogil=True, fastmath={"contract", "reassoc"}
)

_ROWS_PER_PX = 8  # chords per pixel row through the sun's image
_SQRT_HALF = math.sqrt(0.5)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_EDGE_SIGMAS = 4.0  # the blurred pinhole rim is rendered out to 4 σ (tail < 3e-5 of the top)


class SunSensorConfigError(EnvsimError, ValueError):
    """A sun-sensor parameter is out of range; the message names it and what is expected."""


@dataclass(frozen=True, slots=True)
class SunSensorParams:
    """The sun sensor's true optical and electrical parameters (what the hardware is).

    Lengths in metres, angles in degrees, charges in electrons, times in seconds.
    """

    pitch_m: float = 5.5e-6
    mask_height_m: float = 2.0e-3
    pinhole_diameter_m: float = 40e-6
    width_px: int = 1296
    height_px: int = 1296
    cx_px: float = 647.5
    cy_px: float = 647.5
    exposure_s: float = 200e-6
    filter_transmission: float = 1e-3
    qe: float = 0.5
    photon_energy_j: float = 3.6e-19
    full_well_e: float = 20000.0
    read_noise_e: float = 10.0
    dark_current_e_s: float = 50.0
    gain_e_per_dn: float = 5.0
    bias_dn: int = 64
    bit_depth: int = 12
    psf_sigma_px: float = 0.7  # the rim profile is accurate for a pinhole radius ≥ 2 σ
    roi_px: int = 32
    fov_deg: float = 60.0

    def __post_init__(self) -> None:
        positive = (
            "pitch_m", "mask_height_m", "pinhole_diameter_m", "exposure_s", "qe",
            "photon_energy_j", "full_well_e", "gain_e_per_dn", "filter_transmission",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise SunSensorConfigError(f"SunSensorParams.{name} = {value!r}: expected > 0")
        for name in ("read_noise_e", "dark_current_e_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise SunSensorConfigError(f"SunSensorParams.{name} = {value!r}: expected ≥ 0")
        if not 0.3 <= self.psf_sigma_px <= 10.0:
            raise SunSensorConfigError(
                f"SunSensorParams.psf_sigma_px = {self.psf_sigma_px!r}: expected 0.3 … 10 px "
                "(below 0.3 px the pixel-grid sampling of the PSF is no longer accurate)"
            )
        if self.qe > 1.0 or self.filter_transmission > 1.0:
            raise SunSensorConfigError("SunSensorParams.qe and .filter_transmission must be ≤ 1")
        if not 1 <= self.bit_depth <= 16:
            raise SunSensorConfigError(
                f"SunSensorParams.bit_depth = {self.bit_depth!r}: expected 1 … 16 (uint16)"
            )
        if not 0 <= self.bias_dn < 2**self.bit_depth:
            raise SunSensorConfigError(
                f"SunSensorParams.bias_dn = {self.bias_dn!r}: expected 0 … {2**self.bit_depth - 1}"
            )
        if not (8 <= self.roi_px <= min(self.width_px, self.height_px)):
            raise SunSensorConfigError(
                f"SunSensorParams.roi_px = {self.roi_px!r}: expected 8 … "
                f"{min(self.width_px, self.height_px)} (the detector's smaller side)"
            )
        if not (-0.5 <= self.cx_px <= self.width_px - 0.5) or not (
            -0.5 <= self.cy_px <= self.height_px - 0.5
        ):
            raise SunSensorConfigError(
                f"SunSensorParams principal point ({self.cx_px}, {self.cy_px}) px is off the "
                f"{self.width_px} × {self.height_px} detector"
            )
        if not 0.0 < self.fov_deg <= 80.0:
            raise SunSensorConfigError(
                f"SunSensorParams.fov_deg = {self.fov_deg!r}: expected 0 … 80 (half-angle; "
                "the sun's image through the pinhole is modelled for θ + ρ < 90°)"
            )

    @property
    def pinhole_area_m2(self) -> float:
        """Area of the pinhole (m²)."""
        return math.pi * (0.5 * self.pinhole_diameter_m) ** 2

    @property
    def adc_max_dn(self) -> int:
        """Largest code the ADC emits (DN)."""
        return int(2**self.bit_depth - 1)


@dataclass(frozen=True, slots=True)
class SunSensorFrame:
    """One exposure as the detector reads it out: what the device gets.

    ``image`` is the window, uint16 DN, shape (rows, columns); its pixel (0, 0) is detector
    pixel (row ``roi_y0``, column ``roi_x0``). ``saturated_px`` counts window pixels that hit
    the full well or the ADC's top code.
    """

    image: np.ndarray
    roi_x0: int
    roi_y0: int
    exposure_s: float
    saturated_px: int


@dataclass(frozen=True, slots=True)
class SunSensorTruth:
    """The truth sidecar of one frame (never shown to the device or the flight software).

    ``spot_x_px``/``spot_y_px``: detector column/row of the image of the sun's centre,
    cx + h tan α / p (NaN when not visible). ``alpha_rad``/``beta_rad``: atan(d_x/d_z) and
    atan(d_y/d_z) (NaN when d_z ≤ 0). ``electrons_total``: mean signal of the whole spot;
    ``electrons_in_roi``: the part that falls in the window (both before noise).
    """

    visible: bool
    spot_x_px: float
    spot_y_px: float
    alpha_rad: float
    beta_rad: float
    incidence_rad: float
    electrons_total: float
    electrons_in_roi: float
    irradiance_w_m2: float
    sun_angular_radius_rad: float


def sun_angular_radius_rad(distance_au: float) -> float:
    """Angular radius (rad) of the sun's disk seen from ``distance_au`` (0.2665° at 1 AU)."""
    return math.asin(SUN_RADIUS_M / (distance_au * AU_M))


def spot_electrons_total(
    irradiance_w_m2: float, cos_incidence: float, params: SunSensorParams, exposure_s: float
) -> float:
    """Mean signal (electrons) of the whole spot: E · T · A · cos θ · t · QE / E_ph."""
    return (
        irradiance_w_m2
        * params.filter_transmission
        * params.pinhole_area_m2
        * max(cos_incidence, 0.0)
        * exposure_s
        * params.qe
        / params.photon_energy_j
    )


def roi_origin(center_x_px: float, center_y_px: float, params: SunSensorParams) -> tuple[int, int]:
    """Detector pixel (column, row) of the window's corner for a window centred near a point.

    The window is ``roi_px`` square and kept wholly on the detector.
    """
    half = params.roi_px // 2
    x0 = round(center_x_px) - half if math.isfinite(center_x_px) else 0
    y0 = round(center_y_px) - half if math.isfinite(center_y_px) else 0
    x0 = min(max(x0, 0), params.width_px - params.roi_px)
    y0 = min(max(y0, 0), params.height_px - params.roi_px)
    return int(x0), int(y0)


# ---------------------------------------------------------------------------------------
# Compiled kernel: the spot's mean electrons over a window
# ---------------------------------------------------------------------------------------


@_jit
def _half_erfc(t: float, gauss: float) -> float:
    """Φ(t) = ½ erfc(−t/√2), given gauss = exp(−t²/2): Abramowitz & Stegun 7.1.26,
    absolute error < 1e-7, sharing the exponential the rim's curvature term needs."""
    x = abs(t) * _SQRT_HALF
    k = 1.0 / (1.0 + 0.3275911 * x)
    poly = -1.453152027 + k * 1.061405429
    poly = 0.254829592 + k * (-0.284496736 + k * (1.421413741 + k * poly))
    tail = 0.5 * gauss * k * poly
    return 1.0 - tail if t > 0.0 else tail


@_jit
def _sun_taps(
    ta0: float, tb0: float, q: float, dx: float, dy: float, dz: float, rho: float
) -> tuple[np.ndarray, int, np.ndarray, np.ndarray, float, float, float]:
    """The sun's image through a point pinhole, as masses on the pixel grid.

    Offsets are in pixels from the image of the sun's centre (slopes ta0, tb0; q = p/h is
    the slope per pixel); d is the sun's unit vector and rho its angular radius. A detector
    point belongs to the image when its ray comes from within rho of d, a cone whose
    section by the detector is an ellipse; the image is weighted by cos³ of the incidence
    (uniform radiance per solid angle spreads over h² sec³ of detector). The section is
    cut into ``_ROWS_PER_PX`` rows per pixel, each row's chord solved exactly (a quadratic
    in the slope), so cell masses are exact across each row and midpoint-rule accurate
    down it; the cos³ weight is taken at each cell's centre.

    Returns (the masses as a (2 kr + 1)² array summing to 1, centred on the image of the
    sun's centre; kr; each kernel row's first and last non-zero column; and the two
    corrections that lumping each cell's mass at its centre needs: the centroid shift
    (columns, rows) and the variance per axis, px², to add to the pinhole's blur).
    """
    theta = math.acos(min(dz, 1.0))
    h_px = 1.0 / q
    tan_t = math.sqrt(ta0 * ta0 + tb0 * tb0)
    t_far = math.tan(theta + rho)
    t_near = math.tan(theta - rho)
    semi_r = 0.5 * h_px * (t_far - t_near)
    off_r = h_px * (0.5 * (t_far + t_near) - tan_t)
    semi_t = h_px * math.sin(rho) / math.sqrt(max(math.cos(theta) ** 2 - math.sin(rho) ** 2, 1e-12))
    box_var = 1.0 / 12.0
    if semi_t < 1e-3:  # the sun is a point at this scale; a pixel's box is all the blur
        return np.ones((1, 1)), 0, np.zeros(1, np.int64), np.zeros(1, np.int64), 0.0, 0.0, box_var
    kr = math.ceil(max(semi_r + abs(off_r), 1.05 * semi_t) + 1.0)
    ks = 2 * kr + 1
    area = np.zeros((ks, ks))
    sum_x = np.zeros((ks, ks))
    sum_xx = np.zeros((ks, ks))
    sum_y = np.zeros((ks, ks))
    sum_yy = np.zeros((ks, ks))
    c2 = math.cos(rho) ** 2
    qa = dx * dx - c2  # < 0: the section is an ellipse (θ + ρ < 90°)
    nr = _ROWS_PER_PX
    dh = 1.0 / nr
    row_var = dh * dh / 12.0
    edge = kr + 0.5
    for r in range(ks * nr):
        y = -edge + (r + 0.5) * dh
        ty = tb0 + y * q
        c1 = ty * dy + dz
        cc = ty * ty + 1.0
        # (dx tx + c1)² ≥ c2 (tx² + cc): the chord of this row, between the two roots.
        disc = c2 * (dx * dx * cc + c1 * c1 - c2 * cc)
        if disc <= 0.0:
            continue
        root = math.sqrt(disc)
        t_lo = (-dx * c1 + root) / qa
        t_hi = (-dx * c1 - root) / qa
        x_lo = max((t_lo - ta0) * h_px, -edge)
        x_hi = min((t_hi - ta0) * h_px, edge)
        if x_hi <= x_lo:
            continue
        ki = min(math.floor(y + 0.5) + kr, ks - 1)
        j_first = math.floor(x_lo + 0.5)
        j_last = min(math.floor(x_hi + 0.5), kr)
        for kj in range(j_first, j_last + 1):
            a = max(x_lo, kj - 0.5)
            b = min(x_hi, kj + 0.5)
            if b <= a:
                continue
            ln = (b - a) * dh
            area[ki, kj + kr] += ln
            sum_x[ki, kj + kr] += 0.5 * (b * b - a * a) * dh
            sum_xx[ki, kj + kr] += (b * b * b - a * a * a) / 3.0 * dh
            sum_y[ki, kj + kr] += ln * y
            sum_yy[ki, kj + kr] += ln * (y * y + row_var)
    kern = np.zeros((ks, ks))
    run_lo = np.full(ks, ks, np.int64)
    run_hi = np.full(ks, -1, np.int64)
    m0 = 0.0
    mx = 0.0
    my = 0.0
    mxx = 0.0  # continuous second moments about the grid's origin
    myy = 0.0
    ex = 0.0  # the same, lumped at cell centres
    ey = 0.0
    exx = 0.0
    eyy = 0.0
    for ki in range(ks):
        i = ki - kr
        ty = tb0 + i * q
        for kj in range(ks):
            cover = area[ki, kj]
            if cover <= 0.0:
                continue
            j = kj - kr
            tx = ta0 + j * q
            n2 = 1.0 + tx * tx + ty * ty
            w = 1.0 / (n2 * math.sqrt(n2))
            kern[ki, kj] = w * cover
            run_lo[ki] = min(run_lo[ki], kj)
            run_hi[ki] = max(run_hi[ki], kj)
            m0 += w * cover
            mx += w * sum_x[ki, kj]
            my += w * sum_y[ki, kj]
            mxx += w * sum_xx[ki, kj]
            myy += w * sum_yy[ki, kj]
            ex += w * cover * j
            ey += w * cover * i
            exx += w * cover * j * j
            eyy += w * cover * i * i
    if m0 == 0.0:  # thinner than a row and between two: a point
        return np.ones((1, 1)), 0, np.zeros(1, np.int64), np.zeros(1, np.int64), 0.0, 0.0, box_var
    inv = 1.0 / m0
    kern *= inv
    mx *= inv
    my *= inv
    ex *= inv
    ey *= inv
    var_c = (mxx * inv - mx * mx) + (myy * inv - my * my)
    var_d = (exx * inv - ex * ex) + (eyy * inv - ey * ey)
    # What the pixel's box and the lumping have left out, as an isotropic blur.
    extra = box_var + 0.5 * (var_c - var_d)
    return kern, kr, run_lo, run_hi, mx - ex, my - ey, extra


@_jit_fast
def _add_spot(
    out: np.ndarray,
    x0: int,
    y0: int,
    dx: float,
    dy: float,
    dz: float,
    cx: float,
    cy: float,
    h_px: float,
    rho: float,
    radius_px: float,
    sigma_px: float,
    n_e: float,
) -> None:
    """Add the spot's mean electrons to ``out`` (window with corner at column x0, row y0).

    d is the sun's unit vector (d_z > 0), (cx, cy) the principal point, h_px the mask
    height in pixels, rho the sun's angular radius, radius_px the pinhole's radius, n_e
    the spot's total electrons.
    """
    rows, cols = out.shape
    ta0 = dx / dz
    tb0 = dy / dz
    kern, kr, run_lo, run_hi, shift_x, shift_y, extra = _sun_taps(
        ta0, tb0, 1.0 / h_px, dx, dy, dz, rho
    )
    ks = 2 * kr + 1
    sx = cx + h_px * ta0 + shift_x
    sy = cy + h_px * tb0 + shift_y
    # P ⊛ G ⊛ (what the lumped sun still lacks of the box), at pixel centres: the blurred
    # rim ½ erfc(−t/√2) less its curvature term (σ/2a) φ(t), t = (a − r)/σ, which makes
    # the profile's integral the disk's area to O(σ²/a²) instead of π (a² + σ²).
    sigma = math.sqrt(max(sigma_px * sigma_px + extra, 0.5 * sigma_px * sigma_px))
    ext = radius_px + _EDGE_SIGMAS * sigma
    i_lo = math.floor(sy - ext)
    i_hi = math.ceil(sy + ext)
    j_lo = math.floor(sx - ext)
    j_hi = math.ceil(sx + ext)
    di = i_hi - i_lo + 1
    dj = j_hi - j_lo + 1
    disk = np.zeros((di, dj))
    inv_s = 1.0 / sigma
    curv = 0.5 * sigma / radius_px
    dsum = 0.0
    for a in range(di):
        y = i_lo + a - sy
        if abs(y) > ext:
            continue
        half = math.sqrt(ext * ext - y * y)  # the disk's chord on this row
        for b in range(max(math.ceil(sx - half) - j_lo, 0), min(int(sx + half) - j_lo, dj - 1) + 1):
            x = j_lo + b - sx
            t = (radius_px - math.sqrt(x * x + y * y)) * inv_s
            g = math.exp(-0.5 * t * t)
            v = _half_erfc(t, g) - curv * _INV_SQRT_2PI * g
            if v > 0.0:
                v = min(v, 1.0)
                disk[a, b] = v
                dsum += v
    disk *= n_e / dsum
    # (P ⊛ G) ⊛ sun: every disk pixel scatters the sun's taps into the window.
    n_taps = 0
    tap_i = np.empty(ks * ks, np.int64)
    tap_j = np.empty(ks * ks, np.int64)
    tap_w = np.empty(ks * ks)
    for ki in range(ks):
        for kj in range(run_lo[ki], run_hi[ki] + 1):
            if kern[ki, kj] > 0.0:
                tap_i[n_taps] = ki - kr
                tap_j[n_taps] = kj - kr
                tap_w[n_taps] = kern[ki, kj]
                n_taps += 1
    for a in range(di):
        i0 = i_lo + a - y0
        if i0 + kr < 0 or i0 - kr >= rows:
            continue
        for b in range(dj):
            v = disk[a, b]
            if v == 0.0:
                continue
            j0 = j_lo + b - x0
            if j0 + kr < 0 or j0 - kr >= cols:
                continue
            if kr <= i0 < rows - kr and kr <= j0 < cols - kr:  # whole footprint inside
                for k in range(n_taps):
                    out[i0 + tap_i[k], j0 + tap_j[k]] += v * tap_w[k]
            else:
                for k in range(n_taps):
                    i = i0 + tap_i[k]
                    j = j0 + tap_j[k]
                    if 0 <= i < rows and 0 <= j < cols:
                        out[i, j] += v * tap_w[k]


@_jit
def _geometry(
    dx: float,
    dy: float,
    dz: float,
    h_px: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    fov_rad: float,
) -> tuple[bool, float, float, float, float, float, float, float, float]:
    """(visible, α, β, θ, sun-centre column, row (NaN unless visible), unit d)."""
    nan = math.nan
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz = dx / norm, dy / norm, dz / norm
    incidence = math.acos(max(-1.0, min(1.0, dz)))
    if dz <= 0.0:
        return False, nan, nan, incidence, nan, nan, dx, dy, dz
    ta = dx / dz
    tb = dy / dz
    sx = cx + h_px * ta
    sy = cy + h_px * tb
    on_detector = -0.5 <= sx <= width - 0.5 and -0.5 <= sy <= height - 0.5
    if not (incidence <= fov_rad and on_detector):
        return False, math.atan(ta), math.atan(tb), incidence, nan, nan, dx, dy, dz
    return True, math.atan(ta), math.atan(tb), incidence, sx, sy, dx, dy, dz


@_jit
def _digitise(
    mean_e: np.ndarray,
    offset_e: float,
    full_well_e: float,
    read_noise_e: float,
    inv_gain: float,
    bias_dn: float,
    adc_max_dn: float,
    next_u64: Any,
    state: int,
    image: np.ndarray,
) -> int:
    """Noise chain of the window into ``image`` (uint16); returns the saturated pixels.

    ``mean_e`` is the spot's mean signal (e⁻ per pixel), ``offset_e`` the mean dark and
    stray charge per pixel, uniform over the window.
    """
    rows, cols = mean_e.shape
    n_px = rows * cols
    charge = np.zeros((rows, cols))
    # Signal and dark charge are independent Poisson processes, so they may be drawn apart.
    # The spot's signal pixel by pixel, where it is non-zero:
    for i in range(rows):
        for j in range(cols):
            if mean_e[i, j] > 0.0:
                charge[i, j] = poisson_exact(mean_e[i, j], next_u64, state)
    if offset_e < 0.5:
        # A faint uniform charge (50 e⁻/s × 200 µs = 0.01 e⁻ per pixel) as its window
        # total, Poisson(n λ), dropped on uniformly chosen pixels: the same distribution
        # as one draw per pixel, for a handful of draws instead of a thousand.
        for _ in range(int(poisson_exact(offset_e * n_px, next_u64, state))):
            idx = min(int(uniform53(next_u64, state) * n_px), n_px - 1)
            charge[idx // cols, idx % cols] += 1.0
    elif offset_e > 0.0:
        for i in range(rows):
            for j in range(cols):
                charge[i, j] += poisson_exact(offset_e, next_u64, state)
    # Read noise: one normal deviate per pixel by the ziggurat, one 64-bit word each.
    z = np.empty(n_px)
    for m in range(n_px):
        z[m] = normal53(next_u64, state)
    saturated = 0
    m = 0
    for i in range(rows):
        for j in range(cols):
            q = charge[i, j]
            full = q >= full_well_e
            if full:
                q = full_well_e
            dn = math.floor((q + read_noise_e * z[m]) * inv_gain + bias_dn + 0.5)
            m += 1
            if dn < 0.0:
                dn = 0.0
            if dn >= adc_max_dn:
                dn = adc_max_dn
                full = True
            saturated += full
            image[i, j] = np.uint16(dn)
    return saturated


@_jit
def _render_window(
    image: np.ndarray,
    x0: int,
    y0: int,
    visible: bool,
    dx: float,
    dy: float,
    dz: float,
    cx: float,
    cy: float,
    h_px: float,
    rho: float,
    radius_px: float,
    sigma_px: float,
    n_e: float,
    offset_e: float,
    full_well_e: float,
    read_noise_e: float,
    inv_gain: float,
    bias_dn: float,
    adc_max_dn: float,
    next_u64: Any,
    state: int,
) -> tuple[int, float]:
    """One frame of the window into ``image``: (saturated pixels, mean spot e⁻ in it)."""
    mean_e = np.zeros(image.shape)
    if visible and n_e > 0.0:
        _add_spot(mean_e, x0, y0, dx, dy, dz, cx, cy, h_px, rho, radius_px, sigma_px, n_e)
    saturated = _digitise(
        mean_e, offset_e, full_well_e, read_noise_e, inv_gain, bias_dn, adc_max_dn,
        next_u64, state, image,
    )  # fmt: skip
    return saturated, mean_e.sum()


# ---------------------------------------------------------------------------------------
# Python side
# ---------------------------------------------------------------------------------------

_Geo = tuple[bool, float, float, float, float, float, float, float, float]


def _geo(
    sun_dir_sensor: np.ndarray | tuple[float, float, float] | list[float],
    params: SunSensorParams,
) -> _Geo:
    dx, dy, dz = sun_dir_sensor
    dx, dy, dz = float(dx), float(dy), float(dz)
    if not (math.isfinite(dx + dy + dz) and (dx != 0.0 or dy != 0.0 or dz != 0.0)):
        raise SunSensorConfigError(
            f"sun_dir_sensor = {sun_dir_sensor!r}: expected a finite, non-zero 3-vector"
        )
    geo: _Geo = _geometry(
        dx, dy, dz, params.mask_height_m / params.pitch_m, float(params.cx_px),
        float(params.cy_px), int(params.width_px), int(params.height_px),
        math.radians(params.fov_deg),
    )  # fmt: skip
    return geo


def _check_inputs(
    irradiance_w_m2: float,
    sun_angular_radius_rad: float,
    exposure_s: float,
    stray_light_e_px_s: float,
) -> None:
    if not (math.isfinite(irradiance_w_m2) and irradiance_w_m2 >= 0.0):
        raise SunSensorConfigError(
            f"irradiance_w_m2 = {irradiance_w_m2!r}: expected ≥ 0 (1361 W/m² at 1 AU)"
        )
    if not 0.0 <= sun_angular_radius_rad < 0.1:
        raise SunSensorConfigError(
            f"sun_angular_radius_rad = {sun_angular_radius_rad!r}: expected 0 … 0.1 rad "
            "(0.00465 rad at 1 AU; see sun_angular_radius_rad())"
        )
    if not (math.isfinite(exposure_s) and exposure_s > 0.0):
        raise SunSensorConfigError(f"exposure_s = {exposure_s!r}: expected > 0 s")
    if not (math.isfinite(stray_light_e_px_s) and stray_light_e_px_s >= 0.0):
        raise SunSensorConfigError(
            f"stray_light_e_px_s = {stray_light_e_px_s!r}: expected ≥ 0 e⁻/px/s"
        )


def expected_spot_electrons(
    sun_dir_sensor: np.ndarray | tuple[float, float, float] | list[float],
    irradiance_w_m2: float,
    sun_angular_radius_rad: float,
    params: SunSensorParams,
    roi_x0: int = 0,
    roi_y0: int = 0,
    cols: int | None = None,
    rows: int | None = None,
    exposure_s: float | None = None,
) -> np.ndarray:
    """Noise-free mean signal (electrons per pixel, float64) of the spot over a window.

    The window's corner is detector pixel (column ``roi_x0``, row ``roi_y0``); its size
    defaults to the whole detector. Dark current, stray light and noise are not included.
    ``irradiance_w_m2`` is the sun's irradiance at normal incidence (W/m²).
    """
    t = params.exposure_s if exposure_s is None else float(exposure_s)
    _check_inputs(irradiance_w_m2, sun_angular_radius_rad, t, 0.0)
    geo = _geo(sun_dir_sensor, params)
    out = np.zeros(
        (params.height_px if rows is None else rows, params.width_px if cols is None else cols)
    )
    if geo[0] and irradiance_w_m2 > 0.0:
        _add_spot(
            out, int(roi_x0), int(roi_y0), geo[6], geo[7], geo[8], float(params.cx_px),
            float(params.cy_px), params.mask_height_m / params.pitch_m,
            float(sun_angular_radius_rad), 0.5 * params.pinhole_diameter_m / params.pitch_m,
            float(params.psf_sigma_px),
            spot_electrons_total(irradiance_w_m2, geo[8], params, t),
        )  # fmt: skip
    return out


def _render(
    sun_dir_sensor: np.ndarray | tuple[float, float, float] | list[float],
    irradiance_w_m2: float,
    sun_angular_radius_rad: float,
    params: SunSensorParams,
    rng: np.random.Generator,
    window: tuple[int, int, int, int] | None,
    roi_center_px: tuple[float, float] | None,
    exposure_s: float | None,
    stray_light_e_px_s: float,
) -> tuple[SunSensorFrame, SunSensorTruth]:
    t = params.exposure_s if exposure_s is None else float(exposure_s)
    _check_inputs(irradiance_w_m2, sun_angular_radius_rad, t, stray_light_e_px_s)
    geo = _geo(sun_dir_sensor, params)
    visible = geo[0]
    if window is None:
        if roi_center_px is not None:
            cx, cy = roi_center_px
        elif visible:
            cx, cy = geo[4], geo[5]
        else:  # nothing to track: the window rests on the principal point
            cx, cy = params.cx_px, params.cy_px
        x0, y0 = roi_origin(float(cx), float(cy), params)
        window = (x0, y0, params.roi_px, params.roi_px)
    x0, y0, cols, rows = window
    n_e = spot_electrons_total(irradiance_w_m2, geo[8], params, t) if visible else 0.0
    image = np.empty((rows, cols), np.uint16)
    # The kernel draws straight from the Generator's bit stream, so the Generator's state
    # advances exactly as if numpy had drawn (the stream stays the caller's).
    bits = rng.bit_generator.ctypes
    saturated, n_roi = _render_window(
        image, x0, y0, visible, geo[6], geo[7], geo[8], float(params.cx_px),
        float(params.cy_px), params.mask_height_m / params.pitch_m,
        float(sun_angular_radius_rad), 0.5 * params.pinhole_diameter_m / params.pitch_m,
        float(params.psf_sigma_px), n_e,
        (params.dark_current_e_s + stray_light_e_px_s) * t, float(params.full_well_e),
        float(params.read_noise_e), 1.0 / params.gain_e_per_dn, float(params.bias_dn),
        float(2**params.bit_depth - 1), bits.next_uint64, bits.state_address,
    )  # fmt: skip
    frame = SunSensorFrame(image=image, roi_x0=x0, roi_y0=y0, exposure_s=t, saturated_px=saturated)
    truth = SunSensorTruth(
        visible=visible,
        spot_x_px=geo[4],
        spot_y_px=geo[5],
        alpha_rad=geo[1],
        beta_rad=geo[2],
        incidence_rad=geo[3],
        electrons_total=n_e,
        electrons_in_roi=float(n_roi),
        irradiance_w_m2=float(irradiance_w_m2),
        sun_angular_radius_rad=float(sun_angular_radius_rad),
    )
    return frame, truth


def render_sun_sensor(
    sun_dir_sensor: np.ndarray | tuple[float, float, float] | list[float],
    irradiance_w_m2: float,
    sun_angular_radius_rad: float,
    params: SunSensorParams,
    rng: np.random.Generator,
    roi_center_px: tuple[float, float] | None = None,
    *,
    exposure_s: float | None = None,
    stray_light_e_px_s: float = 0.0,
) -> tuple[SunSensorFrame, SunSensorTruth]:
    """Render one windowed exposure of the sun sensor and its truth sidecar.

    Args:
        sun_dir_sensor: direction to the sun in the sensor frame (any length; normalised).
        irradiance_w_m2: the sun's irradiance at the sail, normal incidence (W/m²;
            1361 at 1 AU).
        sun_angular_radius_rad: the sun's angular radius (rad); see
            :func:`sun_angular_radius_rad`.
        params: the sensor's true parameters.
        rng: the only source of randomness (photon, dark and read noise).
        roi_center_px: detector (column, row) the window is centred on, as the sensor's
            tracking loop commands it. None centres it on the spot the physics predicts:
            this stands for a tracking loop that has locked on (its acquisition is
            modelled by :func:`render_full_frame`); with the sun out of the field, None
            rests the window on the principal point. The window is kept on the detector.
        exposure_s: exposure (s); None uses ``params.exposure_s`` (auto-exposure loops
            pass theirs here).
        stray_light_e_px_s: uniform stray light (glare) reaching the detector
            (electrons per pixel per second).

    Returns:
        The frame (uint16 DN window, its corner, exposure, saturated pixel count) and the
        truth. Out of the field of view the window holds dark noise only and
        ``truth.visible`` is False.
    """
    return _render(
        sun_dir_sensor,
        irradiance_w_m2,
        sun_angular_radius_rad,
        params,
        rng,
        None,
        roi_center_px,
        exposure_s,
        stray_light_e_px_s,
    )


def render_full_frame(
    sun_dir_sensor: np.ndarray | tuple[float, float, float] | list[float],
    irradiance_w_m2: float,
    sun_angular_radius_rad: float,
    params: SunSensorParams,
    rng: np.random.Generator,
    *,
    exposure_s: float | None = None,
    stray_light_e_px_s: float = 0.0,
) -> tuple[SunSensorFrame, SunSensorTruth]:
    """Render the whole detector (``height_px`` × ``width_px``, uint16 DN): same physics.

    For acquisition (finding the sun before the window can track it) and for users who
    want to look at an image; tens of milliseconds per frame, mostly the noise. Arguments
    and units as :func:`render_sun_sensor`; the frame's corner is (0, 0).
    """
    return _render(
        sun_dir_sensor,
        irradiance_w_m2,
        sun_angular_radius_rad,
        params,
        rng,
        (0, 0, params.width_px, params.height_px),
        None,
        exposure_s,
        stray_light_e_px_s,
    )


def bench_sunsensor(
    process: Callable[[SunSensorFrame], object] | None = None,
    n_frames: int = 2000,
    seed: int = 2024,
    repeats: int = 3,
) -> dict[str, float | None]:
    """Wall-clock microseconds per frame of :func:`render_sun_sensor` and of on-board
    processing, best of ``repeats`` passes over ``n_frames`` frames.

    Frames are rendered at 1 AU with the default parameters, the sun at directions drawn
    uniformly over the field of view, plus a separate figure at the field's edge (59°),
    where the sun's blur is largest. envsim may not import ``devices`` (DESIGN.md), so the
    on-board processing is handed in as ``process(frame)``, for example
    ``functools.partial(devices.sunsensor_optics.process_sensor_frame,
    datasheet=SunSensorDatasheet())``; without it ``process_us`` is None.

    Returns:
        ``render_us`` (mean over the field), ``render_edge_us`` (at 59°) and
        ``process_us`` (mean over the rendered frames, or None).
    """
    params = SunSensorParams()
    rng = np.random.default_rng(seed)
    rho = sun_angular_radius_rad(1.0)
    cos_t = 1.0 - rng.random(n_frames) * (1.0 - math.cos(math.radians(params.fov_deg)))
    sin_t = np.sqrt(1.0 - cos_t**2)
    phi = rng.random(n_frames) * 2.0 * math.pi
    dirs = [
        (float(s * math.cos(p)), float(s * math.sin(p)), float(c))
        for s, p, c in zip(sin_t, phi, cos_t, strict=True)
    ]
    edge = (math.sin(math.radians(59.0)), 0.0, math.cos(math.radians(59.0)))
    frames = [render_sun_sensor(d, 1361.0, rho, params, rng)[0] for d in dirs]  # warm

    def best(run: Callable[[], None], count: int) -> float:
        fastest = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            run()
            fastest = min(fastest, time.perf_counter() - t0)
        return fastest / count * 1e6

    def render_field() -> None:
        for d in dirs:
            render_sun_sensor(d, 1361.0, rho, params, rng)

    n_edge = max(1, n_frames // 4)

    def render_edge() -> None:
        for _ in range(n_edge):
            render_sun_sensor(edge, 1361.0, rho, params, rng)

    result: dict[str, float | None] = {
        "render_us": best(render_field, n_frames),
        "render_edge_us": best(render_edge, n_edge),
        "process_us": None,
    }
    if process is not None:
        on_board = process
        on_board(frames[0])  # compile or load the cache untimed

        def process_all() -> None:
            for f in frames:
                on_board(f)

        result["process_us"] = best(process_all, n_frames)
    return result
