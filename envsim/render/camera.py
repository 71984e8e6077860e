"""The camera model every imaging sensor shares: geometry, optics, exposure and noise.

Frames and pixels
-----------------
Camera frame (OpenCV's): z along the boresight, x to the right (columns grow), y down
(rows grow). A point (x, y, z) with z > 0 images at::

    u = cx + f · x / z        v = cy + f · y / z        (f = ``focal_px``)

``u`` is the column and ``v`` the row, both in pixels; pixel (row i, column j) covers
[j − ½, j + ½] × [i − ½, i + ½], so pixel centres are integers and the default principal
point ((W − 1)/2, (H − 1)/2) is the centre of the detector. The camera's pose on the sail
body is ``rotation_body_from_cam`` (its columns are the camera's x, y, z axes in body
components) and ``position_body_m``: p_body = R · p_cam + t.

Light to charge
---------------
- A point source of irradiance E (W/m², at the aperture) gives
  N = E · A · t · QE / E_ph electrons (A the aperture's area, t the exposure).
- An extended source of radiance L (W/m²/sr) gives each pixel it covers
  N = L · A · Ω_px · t · QE / E_ph, with Ω_px = 1/f² sr (f in pixels) the pixel's solid
  angle near the axis. The off-axis cos⁴ fall-off and vignetting are not modelled (as after
  a flat-field correction; ≤ 11 % at the corners of the default 640 × 480, f = 1663 px).
- The point-spread function is a Gaussian of σ = ``psf_sigma_px`` (diffraction, defocus,
  charge diffusion). Point sources are integrated exactly over each pixel (erf);
  extended scenes rendered at pixel centres are blurred with OpenCV's Gaussian filter.

Noise, in the order the charge meets it
---------------------------------------
Photon and dark charge Poisson, clipped at the full well; read noise N(0, σ_read); the ADC,
round(v / gain) + bias clipped to [0, 2^bits − 1], stored as uint16. A pixel is counted
saturated when its charge reached the full well or its code the ADC's top. How each pixel
is drawn (:func:`expose`, :func:`expose_patches`), all from the caller's
``numpy.random.Generator`` bit stream (its ``ctypes.next_uint64``: one seed, one stream,
reproducible frames; like numpy without its lock, one Generator must not be drawn from by
two threads at once):

- **Background** (dark current + uniform stray light, the same mean λ_b in every pixel,
  λ_b ≤ 30 e⁻): the exact distribution of the output code is computed once per frame,
  P(DN ≤ k) = Σ_n Pois(n; λ_b) Φ(((k + ½ − bias)·gain − min(n, full well)) / σ_read), and
  each pixel's code is drawn from it by inversion: 10 bits of a 64-bit word pick one of
  1024 equal slices of [0, 1); a slice that lies inside one code's interval gives that code
  (≈ 99 % of pixels), the others draw 53 more bits and search. That is exact inversion to
  double precision, six pixels per word.
- **Scene pixels** (mean λ = signal + λ_b) with read noise σ_read ≥ 3 e⁻ (the default 5):
  the count plus read noise, V, is one Cornish–Fisher-corrected normal,
  V = λ + s (z + γ(z² − 1)/6 + κ(z³ − 3z)/24 − γ²(2z³ − 5z)/36), s² = λ + σ_read², with the
  skewness γ = λ/s³ and excess kurtosis κ = λ/s⁴ of Poisson + Gaussian. Read noise that
  large smooths the Poisson lattice away (its characteristic function at 2π is
  exp(−2π²σ²) < 1e-77) and keeps γ ≤ 0.39/σ_read at every λ, so the law of the output
  code is met to a total-variation distance of at most 1e-4 (computed against the exact
  law for λ = 0.01 … 10⁴ e⁻, σ_read 3 and 5 e⁻, gains 1 and 5 e⁻/DN; about 1e-5 at the
  defaults), which 10⁷ draws of one mean could not tell apart; the tests check it by χ² on
  10⁶ draws at means from 0.3 to 15,000 e⁻. Each row of a scene patch is drawn in place
  from its first to its last lit pixel.
- With less read noise: below λ = 10 e⁻ the Poisson count by inversion, below 100 e⁻ by
  Hörmann's transformed rejection (PTRS, numpy's own algorithm), both exact, then the read
  noise; from 100 e⁻ the count by the Cornish–Fisher normal of Poisson alone, rounded to
  whole electrons (total-variation distance 2e-4 at 100 e⁻, 2e-5 at 1000), then the read
  noise. The same two-step draw serves wherever the full well may clip
  (λ + 10√λ ≥ full well), so that the clip comes before the read noise.
- Normal deviates come from a 256-layer ziggurat on 32-bit halves of the words (two
  deviates per word; x resolved to 2⁻²³ of its layer, 4e-7 σ).

Every function is pure: no I/O, no clock, no module state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numba import njit

from envsim import EnvsimError
from envsim.render.deviates import (
    POISSON_INVERSION_BELOW,
    ZIG_X,
    poisson_exact,
    uniform53,
    zig32,
)

__all__ = [
    "CameraConfigError",
    "CameraFrame",
    "CameraParams",
    "ScenePatch",
    "add_point_sources",
    "blur",
    "body_to_camera",
    "expose",
    "expose_patches",
    "point_electrons",
    "project",
    "radiance_electrons_per_px",
]

_jit = njit(cache=True, error_model="numpy", boundscheck=False, nogil=True)
# Pixel arithmetic may be contracted (fused multiply-add) and divisions turned into
# reciprocals: results still depend on nothing but the inputs, frame after frame.
_jit_fast = njit(cache=True, error_model="numpy", boundscheck=False, nogil=True,
                 fastmath={"contract", "arcp", "nsz"})
_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)

_LAMBDA_INVERSION = POISSON_INVERSION_BELOW  # below: Poisson by inversion (one uniform)
_LAMBDA_NORMAL = 100.0  # from here up: Cornish–Fisher normal; between: PTRS
_READ_SMOOTH_E = 3.0  # read noise from which the Cornish–Fisher normal serves every mean
_TABLE_MAX_LAMBDA = 30.0  # uniform backgrounds up to this mean are drawn from their exact law
_TABLE_MAX_CODES = 1 << 16
_GUIDE_BITS = 10
_GUIDE_SIZE = 1 << _GUIDE_BITS
_PER_WORD = 6  # 6 × 10 bits of each 64-bit word
_TAIL_SIGMAS = 13.0  # the code table spans the read noise this far (Φ(−13) = 6e-39)


class CameraConfigError(EnvsimError, ValueError):
    """A camera parameter is out of range; the message names it and what is expected."""


@dataclass(frozen=True, slots=True)
class CameraParams:
    """A camera's true parameters (what the hardware is).

    Lengths in metres, focal length and PSF in pixels, charges in electrons, times in
    seconds. ``cx_px``/``cy_px`` default (NaN) to the detector's centre.
    ``rotation_body_from_cam`` is a row-major 3 × 3 rotation.
    """

    width_px: int = 640
    height_px: int = 480
    focal_px: float = 1663.0
    cx_px: float = math.nan
    cy_px: float = math.nan
    pitch_m: float = 5.5e-6
    aperture_diameter_m: float = 0.025
    psf_sigma_px: float = 0.8
    exposure_s: float = 0.01
    qe: float = 0.6
    photon_energy_j: float = 3.6e-19
    full_well_e: float = 20000.0
    read_noise_e: float = 5.0
    dark_current_e_s: float = 20.0
    gain_e_per_dn: float = 5.0
    bias_dn: int = 64
    bit_depth: int = 12
    rotation_body_from_cam: tuple[float, ...] = field(default=_IDENTITY)
    position_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if math.isnan(self.cx_px):
            object.__setattr__(self, "cx_px", 0.5 * (self.width_px - 1))
        if math.isnan(self.cy_px):
            object.__setattr__(self, "cy_px", 0.5 * (self.height_px - 1))
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 1 <= value <= 16384):
                raise CameraConfigError(f"CameraParams.{name} = {value!r}: expected 1 … 16384")
        positive = ("focal_px", "pitch_m", "aperture_diameter_m", "exposure_s", "qe",
                    "photon_energy_j", "full_well_e", "gain_e_per_dn", "psf_sigma_px")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise CameraConfigError(f"CameraParams.{name} = {value!r}: expected > 0")
        for name in ("read_noise_e", "dark_current_e_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise CameraConfigError(f"CameraParams.{name} = {value!r}: expected ≥ 0")
        for name in ("cx_px", "cy_px"):
            if not math.isfinite(getattr(self, name)):
                raise CameraConfigError(f"CameraParams.{name}: expected a finite number")
        if self.qe > 1.0:
            raise CameraConfigError(f"CameraParams.qe = {self.qe!r}: expected ≤ 1")
        if not (isinstance(self.bit_depth, int | np.integer) and 1 <= self.bit_depth <= 16):
            raise CameraConfigError(
                f"CameraParams.bit_depth = {self.bit_depth!r}: expected 1 … 16 (uint16)")
        if not (isinstance(self.bias_dn, int | np.integer)
                and 0 <= self.bias_dn < 2**self.bit_depth):
            raise CameraConfigError(
                f"CameraParams.bias_dn = {self.bias_dn!r}: expected 0 … {2**self.bit_depth - 1}")
        r = np.asarray(self.rotation_body_from_cam, dtype=np.float64)
        if r.shape != (9,) or not np.allclose(r.reshape(3, 3) @ r.reshape(3, 3).T, np.eye(3),
                                              atol=1e-9) or np.linalg.det(r.reshape(3, 3)) < 0:
            raise CameraConfigError(
                "CameraParams.rotation_body_from_cam: expected 9 numbers, a row-major rotation")
        if len(self.position_body_m) != 3 or not all(map(math.isfinite, self.position_body_m)):
            raise CameraConfigError(
                f"CameraParams.position_body_m = {self.position_body_m!r}: expected 3 numbers")

    @property
    def rotation(self) -> np.ndarray:
        """R, 3 × 3: camera axes (columns) in body components."""
        return np.asarray(self.rotation_body_from_cam, dtype=np.float64).reshape(3, 3)

    @property
    def intrinsics(self) -> np.ndarray:
        """K, the 3 × 3 camera matrix (OpenCV's layout)."""
        return np.array([[self.focal_px, 0.0, self.cx_px],
                         [0.0, self.focal_px, self.cy_px],
                         [0.0, 0.0, 1.0]])

    @property
    def focal_length_m(self) -> float:
        """Focal length (m): ``focal_px`` × pitch."""
        return self.focal_px * self.pitch_m

    @property
    def aperture_area_m2(self) -> float:
        """Collecting area of the aperture (m²)."""
        return math.pi * (0.5 * self.aperture_diameter_m) ** 2

    @property
    def pixel_solid_angle_sr(self) -> float:
        """Solid angle of one pixel on the axis (sr): 1/f²."""
        return 1.0 / (self.focal_px * self.focal_px)

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Full field of view across columns and rows (degrees)."""
        return (math.degrees(2.0 * math.atan(0.5 * self.width_px / self.focal_px)),
                math.degrees(2.0 * math.atan(0.5 * self.height_px / self.focal_px)))

    @property
    def adc_max_dn(self) -> int:
        """Largest code the ADC emits (DN)."""
        return int(2**self.bit_depth - 1)


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One exposure as read out: uint16 DN, shape (rows, columns); ``saturated_px`` counts
    pixels that hit the full well or the ADC's top code. The image's pixel (0, 0) is detector
    pixel (row ``roi_y0``, column ``roi_x0``): (0, 0) for a full frame."""

    image: np.ndarray
    exposure_s: float
    saturated_px: int
    roi_x0: int = 0
    roi_y0: int = 0


@dataclass(frozen=True, slots=True)
class ScenePatch:
    """Mean signal (e⁻ per pixel, float64, rows × columns) over part of the detector; its
    pixel (0, 0) is detector pixel (row ``y0_px``, column ``x0_px``). Outside every patch
    the scene is dark."""

    x0_px: int
    y0_px: int
    mean_e: np.ndarray


def body_to_camera(points_body_m: np.ndarray, params: CameraParams) -> np.ndarray:
    """Points (N, 3) or (3,) from body to camera coordinates (m): R^T (p − t)."""
    p = np.asarray(points_body_m, dtype=np.float64)
    return (p - np.asarray(params.position_body_m)) @ params.rotation


def project(points_cam_m: np.ndarray, params: CameraParams) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) as (u column, v row) of camera-frame points (N, 3), and a
    mask of those in front of the camera and on the detector."""
    p = np.atleast_2d(np.asarray(points_cam_m, dtype=np.float64))
    z = p[:, 2]
    front = z > 0.0
    zs = np.where(front, z, 1.0)
    u = params.cx_px + params.focal_px * p[:, 0] / zs
    v = params.cy_px + params.focal_px * p[:, 1] / zs
    on = front & (u >= -0.5) & (u <= params.width_px - 0.5) & (v >= -0.5) & (
        v <= params.height_px - 0.5)
    return np.stack([u, v], axis=1), on


def point_electrons(irradiance_w_m2: float | np.ndarray, params: CameraParams,
                    exposure_s: float | None = None) -> Any:
    """Mean signal (e⁻) of a point source of irradiance E at the aperture: E·A·t·QE/E_ph."""
    t = params.exposure_s if exposure_s is None else exposure_s
    return np.asarray(irradiance_w_m2) * (params.aperture_area_m2 * t * params.qe
                                          / params.photon_energy_j)


def radiance_electrons_per_px(radiance_w_m2_sr: float | np.ndarray, params: CameraParams,
                              exposure_s: float | None = None) -> Any:
    """Mean signal (e⁻ per pixel) of an extended source of radiance L: L·A·Ω_px·t·QE/E_ph."""
    t = params.exposure_s if exposure_s is None else exposure_s
    return np.asarray(radiance_w_m2_sr) * (params.aperture_area_m2 * params.pixel_solid_angle_sr
                                           * t * params.qe / params.photon_energy_j)


@_jit
def _add_points(mean_e: np.ndarray, u: np.ndarray, v: np.ndarray, n_e: np.ndarray,
                sigma: float) -> None:
    rows, cols = mean_e.shape
    reach = 5.5 * sigma + 0.5  # what lies beyond is < 4e-8 of the source
    k = 1.0 / (math.sqrt(2.0) * sigma)
    for m in range(u.shape[0]):
        if not (n_e[m] > 0.0 and abs(u[m]) < 1e9 and abs(v[m]) < 1e9):
            continue
        uc, vc = u[m], v[m]
        j0 = max(0, math.floor(uc - reach))
        j1 = min(cols - 1, math.ceil(uc + reach))
        i0 = max(0, math.floor(vc - reach))
        i1 = min(rows - 1, math.ceil(vc + reach))
        if j0 > j1 or i0 > i1:
            continue
        wx = np.empty(j1 - j0 + 1)
        for j in range(j0, j1 + 1):
            wx[j - j0] = 0.5 * (math.erf((j + 0.5 - uc) * k) - math.erf((j - 0.5 - uc) * k))
        for i in range(i0, i1 + 1):
            wy = 0.5 * (math.erf((i + 0.5 - vc) * k) - math.erf((i - 0.5 - vc) * k))
            s = n_e[m] * wy
            for j in range(j0, j1 + 1):
                mean_e[i, j] += s * wx[j - j0]


def add_point_sources(mean_e: np.ndarray, uv_px: np.ndarray, electrons: np.ndarray,
                      sigma_px: float) -> None:
    """Add point sources to a mean-signal image (e⁻ per pixel, float64, in place).

    Each source at (u, v) spreads ``electrons`` over the pixels by a Gaussian PSF of σ
    ``sigma_px`` integrated exactly over every pixel; parts off the detector are lost.
    """
    uv = np.atleast_2d(np.asarray(uv_px, dtype=np.float64))
    n = np.atleast_1d(np.asarray(electrons, dtype=np.float64))
    if uv.shape[0] != n.shape[0]:
        raise CameraConfigError(f"{uv.shape[0]} positions but {n.shape[0]} electron counts")
    if mean_e.dtype != np.float64 or mean_e.ndim != 2:
        raise CameraConfigError("mean_e must be a 2-D float64 array")
    if not (math.isfinite(sigma_px) and sigma_px > 0.0):
        raise CameraConfigError(f"sigma_px = {sigma_px!r}: expected > 0")
    _add_points(mean_e, np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1]),
                n, float(sigma_px))


def blur(mean_e: np.ndarray, sigma_px: float) -> np.ndarray:
    """The PSF applied to an extended scene sampled at pixel centres (OpenCV Gaussian,
    reflected borders, 4 σ kernel); the total is kept away from the borders."""
    size = 2 * max(1, math.ceil(4.0 * sigma_px)) + 1
    return np.asarray(cv2.GaussianBlur(mean_e, (size, size), sigmaX=sigma_px, sigmaY=sigma_px,
                                       borderType=cv2.BORDER_REFLECT), dtype=np.float64)


# ---------------------------------------------------------------------------------------
# Random deviates from the Generator's bit stream
# ---------------------------------------------------------------------------------------


@_jit
def _normal(res: np.ndarray, next_u64: Any, state: int) -> float:
    """One standard normal deviate; ``res`` keeps the unused half of the last word
    (res[0] the bits, res[1] = 1 when they are there)."""
    if res[1]:
        res[1] = 0
        return zig32(res[0], next_u64, state)
    w = next_u64(state)
    res[0] = w >> np.uint64(32)
    res[1] = 1
    return zig32(w, next_u64, state)


@njit(inline="always", cache=True, error_model="numpy", boundscheck=False, nogil=True)
def _cornish_fisher(z: float, skew: float, kurt: float) -> float:
    """The standardised quantile of a law with this skewness and excess kurtosis at the
    normal quantile z (Cornish–Fisher, to the order of the kurtosis)."""
    z2 = z * z
    return (z + skew * (z2 - 1.0) / 6.0 + kurt * z * (z2 - 3.0) / 24.0
            - skew * skew * z * (2.0 * z2 - 5.0) / 36.0)


@_jit
def _pixel(lam: float, full_well: float, read_e: float, inv_gain: float, bias: float,
           adc_max: float, res: np.ndarray, next_u64: Any, state: int) -> tuple[float, bool]:
    """One pixel of mean charge ``lam`` e⁻ through the noise chain: (code, saturated).

    The scalar path, for the pixels the batches leave: exact Poisson counts (read noise
    below 3 e⁻ and λ < 100), or the Cornish–Fisher count where the full well may clip."""
    if lam <= 0.0:
        q = 0.0
        full = False
    elif lam < _LAMBDA_NORMAL:
        q = poisson_exact(lam, next_u64, state)
        full = q >= full_well
    else:
        sq = math.sqrt(lam)
        q = math.floor(lam + sq * _cornish_fisher(_normal(res, next_u64, state), 1.0 / sq,
                                                  1.0 / lam) + 0.5)
        q = max(q, 0.0)
        full = q >= full_well
    if full:
        q = full_well
    v = q + read_e * _normal(res, next_u64, state) if read_e > 0.0 else q
    dn = min(max(float(math.floor(v * inv_gain + bias + 0.5)), 0.0), adc_max)
    return dn, full or dn >= adc_max


# ---------------------------------------------------------------------------------------
# The exact law of a background pixel's code
# ---------------------------------------------------------------------------------------


@_jit
def _code_cdf(lam: float, full_well: float, read_e: float, inv_gain: float, bias: float,
              adc_max: float) -> tuple[int, np.ndarray]:
    """(k0, cdf): P(code ≤ k0 + i) for a pixel of mean charge ``lam`` (Poisson, clipped at
    the full well, plus N(0, read_e²), then the ADC). Codes below k0 and above the last have
    less than 1e-30 of probability; the last entry is 1. Empty when the law spans more
    than 65536 codes."""
    n_max = int(lam + 20.0 * math.sqrt(lam) + 40.0)  # Poisson terms beyond are < 1e-30
    pn = np.empty(n_max + 1)
    p = math.exp(-lam)
    for n in range(n_max + 1):
        pn[n] = p
        p *= lam / (n + 1)
    gain = 1.0 / inv_gain
    lo = math.floor((0.0 - _TAIL_SIGMAS * read_e) * inv_gain + bias) - 1
    hi = math.ceil((min(n_max, full_well) + _TAIL_SIGMAS * read_e) * inv_gain + bias) + 1
    k0 = int(max(0.0, lo))
    k1 = int(min(adc_max, hi))
    if k1 - k0 + 1 > _TABLE_MAX_CODES:
        return k0, np.empty(0)
    cdf = np.empty(k1 - k0 + 1)
    inv_s = 1.0 / (read_e * math.sqrt(2.0)) if read_e > 0.0 else 0.0
    for i in range(k1 - k0 + 1):
        k = k0 + i
        if k >= adc_max:
            cdf[i] = 1.0
            continue
        x = (k + 0.5 - bias) * gain  # code ≤ k  ⟺  charge + read noise < x
        acc = 0.0
        for n in range(n_max + 1):
            q = min(float(n), full_well)
            if read_e > 0.0:
                acc += pn[n] * 0.5 * math.erfc((q - x) * inv_s)
            elif q < x:
                acc += pn[n]
        cdf[i] = min(acc, 1.0)
    for i in range(1, cdf.size):  # guard monotonicity against rounding
        cdf[i] = max(cdf[i], cdf[i - 1])
    cdf[-1] = 1.0
    return k0, cdf


@_jit
def _guide(cdf: np.ndarray) -> np.ndarray:
    """For each of the 1024 slices [b/1024, (b+1)/1024) of a uniform deviate: the table
    index every u in it inverts to, or −(first candidate + 1) when the slice straddles a
    step of the CDF."""
    guide = np.empty(_GUIDE_SIZE, np.int64)
    k = 0
    for b in range(_GUIDE_SIZE):
        lo = b / _GUIDE_SIZE
        hi = (b + 1) / _GUIDE_SIZE
        while cdf[k] <= lo:
            k += 1
        k_hi = k
        while cdf[k_hi] < hi:
            k_hi += 1
        guide[b] = k if k == k_hi else -(k + 1)
    return guide


# ---------------------------------------------------------------------------------------
# Batches: words, background codes, normals, scene pixels
# ---------------------------------------------------------------------------------------

_CHUNK = 2048  # pixels per batch: the batch's buffers stay in the cache


@_jit
def _fill_words(buf: np.ndarray, n: int, next_u64: Any, state: int) -> None:
    """``n`` 64-bit words from the stream into ``buf``, in a loop that keeps nothing in
    float registers (every call through the bit generator's pointer spills them)."""
    for i in range(n):
        buf[i] = next_u64(state)


@_jit
def _fill_background(flat: np.ndarray, k0: int, cdf: np.ndarray, guide: np.ndarray,
                     next_u64: Any, state: int) -> None:
    """Every pixel of ``flat`` drawn from the background's code law."""
    n = flat.size
    n_words = (n + _PER_WORD - 1) // _PER_WORD
    words = np.empty(n_words, np.uint64)
    _fill_words(words, n_words, next_u64, state)
    mask = np.uint64(_GUIDE_SIZE - 1)
    # each slice's code (a placeholder where it straddles a step) and whether it does
    codes = np.empty(_GUIDE_SIZE, np.uint16)
    straddles = np.empty(_GUIDE_SIZE, np.uint8)
    for b in range(_GUIDE_SIZE):
        codes[b] = k0 + max(guide[b], 0)
        straddles[b] = guide[b] < 0
    pending = np.empty(n + 1, np.int64)  # pixels whose slice straddles a step of the CDF
    n_pending = 0
    whole = n // _PER_WORD
    for wi in range(whole):
        # a pass of pure table look-ups, then the word again only if a slice straddles
        w = words[wi]
        base = wi * _PER_WORD
        hit = np.uint8(0)
        for s in range(_PER_WORD):
            b = (w >> np.uint64(_GUIDE_BITS * s)) & mask  # unsigned: no wraparound checks
            flat[base + s] = codes[b]
            hit |= straddles[b]
        if hit:
            for s in range(_PER_WORD):
                b = (w >> np.uint64(_GUIDE_BITS * s)) & mask
                if straddles[b]:
                    pending[n_pending] = (base + s) * _GUIDE_SIZE + np.int64(b)
                    n_pending += 1
    if whole < n_words:  # the last, partial word
        w = words[whole]
        for m in range(whole * _PER_WORD, n):
            b = (w >> np.uint64(_GUIDE_BITS * (m - whole * _PER_WORD))) & mask
            flat[m] = codes[b]
            if straddles[b]:
                pending[n_pending] = m * _GUIDE_SIZE + np.int64(b)
                n_pending += 1
    for q in range(n_pending):
        m = pending[q] // _GUIDE_SIZE
        b = pending[q] % _GUIDE_SIZE
        k = -guide[b] - 1
        u = (b + uniform53(next_u64, state)) * (1.0 / _GUIDE_SIZE)
        while cdf[k] <= u:
            k += 1
        flat[m] = k0 + k


@_jit
def _fill_normals(z: np.ndarray, n: int, words: np.ndarray, slow: np.ndarray,
                  next_u64: Any, state: int) -> None:
    """``n`` standard normal deviates into ``z``: the ziggurat's fast path for a batch of
    32-bit halves, then the wedge and tail tests, with those same bits, for the 1.2 %
    that need them. ``words`` (≥ n/2) and ``slow`` (≥ n) are scratch."""
    n_words = (n + 1) // 2
    _fill_words(words, n_words, next_u64, state)
    n_slow = 0
    for k in range(n_words):
        for h in range(2):
            i = 2 * k + h
            if i >= n:
                break
            w = words[k] >> np.uint64(32 * h)
            layer = w & np.uint64(0xFF)  # unsigned: no wraparound checks on the tables
            x = float(np.int64((w >> np.uint64(9)) & np.uint64(0x7FFFFF))) * (
                1.0 / 8388608.0) * ZIG_X[layer]
            z[i] = -x if (w >> np.uint64(8)) & np.uint64(1) else x
            if x >= ZIG_X[layer + np.uint64(1)]:  # 1.2 % of them: a predictable branch
                slow[n_slow] = i
                n_slow += 1
    for k in range(n_slow):
        i = slow[k]
        z[i] = zig32(words[i >> 1] >> np.uint64(32 * (i & 1)), next_u64, state)


@_jit_fast
def _cf_codes(out: np.ndarray, lam: np.ndarray, sel: np.ndarray, n: int, z: np.ndarray,
              read_e: float, inv_gain: float, bias: float, adc_max: float,
              scratch: np.ndarray) -> None:
    """``out[sel[k]]``: the code of a pixel of mean charge ``lam[sel[k]]`` by the
    Cornish–Fisher normal, one deviate each from ``z``. Gathered into ``scratch`` first,
    so that the arithmetic runs over contiguous memory (vectorised)."""
    r2 = read_e * read_e
    for k in range(n):
        scratch[k] = lam[sel[k]]
    for k in range(n):
        lk = scratch[k]
        s2 = lk + r2
        s = math.sqrt(s2)
        skew = lk / (s2 * s)
        kurt = lk / (s2 * s2)
        w = _cornish_fisher(z[k], skew, kurt)
        scratch[k] = min(max(math.floor((lk + s * w) * inv_gain + bias + 0.5), 0.0), adc_max)
    for k in range(n):
        out[sel[k]] = scratch[k]


@_jit_fast
def _cf_span(flat: np.ndarray, start: int, mean: np.ndarray, m0: int, n: int,
             lam_b: float, z: np.ndarray, read_e: float, inv_gain: float, bias: float,
             adc_max: float) -> int:
    """``flat[start:start+n]``: codes of pixels of mean charge ``mean[m0:m0+n]`` + λ_b
    (negative means count as zero) by the Cornish–Fisher normal, one deviate each from
    ``z``; contiguous, so that it vectorises. Returns how many reached the ADC's top."""
    r2 = read_e * read_e
    top = 0
    src = mean[m0:m0 + n]  # slices indexed by range counters: no wraparound checks
    dst = flat[start:start + n]
    for k in range(n):
        lk = max(src[k], 0.0) + lam_b
        s2 = lk + r2
        s = math.sqrt(s2)
        skew = lk / (s2 * s)
        kurt = lk / (s2 * s2)
        w = _cornish_fisher(z[k], skew, kurt)
        dn = min(max(math.floor((lk + s * w) * inv_gain + bias + 0.5), 0.0), adc_max)
        top += dn >= adc_max
        dst[k] = np.uint16(dn)
    return top


@_jit
def _draw_batch(lam: np.ndarray, n: int, out: np.ndarray, full: np.ndarray,
                scratch: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                               np.ndarray, np.ndarray, np.ndarray],
                full_well: float, read_e: float, inv_gain: float, bias: float,
                adc_max: float, next_u64: Any, state: int) -> None:
    """Codes ``out[:n]`` (and full-well flags ``full[:n]``) of pixels of mean charge
    ``lam[:n]`` (n ≤ ``_CHUNK``). Deviates are drawn in batches; only the scalar class
    (exact Poisson by rejection, or near the full well) draws as it goes."""
    bright, faint, other, z, zf, words, slow, uw = scratch
    # λ + 10 √λ < full well  ⟺  λ < (√(25 + full well) − 5)²: the full well cannot clip
    cf_max = (math.sqrt(25.0 + full_well) - 5.0) ** 2 if read_e >= 1.0 else -1.0
    # With enough read noise the Cornish–Fisher normal holds for every mean (see above)
    cf_min = 0.0 if read_e >= _READ_SMOOTH_E else _LAMBDA_NORMAL
    nb = 0
    nf = 0
    no = 0
    for k in range(n):
        lk = lam[k]
        full[k] = False
        if cf_min <= lk < cf_max:
            bright[nb] = k
            nb += 1
        elif lk < _LAMBDA_INVERSION and lk < full_well:
            faint[nf] = k
            nf += 1
        else:
            other[no] = k
            no += 1
    if nb:
        _fill_normals(z, nb, words, slow, next_u64, state)
        _cf_codes(out, lam, bright, nb, z, read_e, inv_gain, bias, adc_max, zf)
    if nf:
        _fill_words(uw, nf, next_u64, state)
        if read_e > 0.0:
            _fill_normals(zf, nf, words, slow, next_u64, state)
    for q in range(nf):
        k = faint[q]
        lk = lam[k]
        u = float(np.int64(uw[q] >> np.uint64(11))) * (1.0 / 9007199254740992.0)
        p = math.exp(-lk)
        cdf = p
        c = 0.0
        while u > cdf and c < 1000.0:
            c += 1.0
            p *= lk / c
            cdf += p
        if c >= full_well:
            c = full_well
            full[k] = True
        v = c + read_e * zf[q] if read_e > 0.0 else c
        out[k] = min(max(math.floor(v * inv_gain + bias + 0.5), 0.0), adc_max)
    res = np.zeros(2, np.uint64)
    for q in range(no):
        k = other[q]
        out[k], full[k] = _pixel(lam[k], full_well, read_e, inv_gain, bias, adc_max, res,
                                 next_u64, state)


@_jit
def _expose_kernel(image: np.ndarray, win_x0: int, win_y0: int, data: np.ndarray,
                   meta: np.ndarray, lam_b: float, full_well: float, read_e: float,
                   inv_gain: float, bias: float, adc_max: float, use_table: bool,
                   next_u64: Any, state: int) -> int:
    """The whole readout window into ``image`` (uint16); returns the saturated pixels.

    ``data`` holds the patches' mean signals back to back; ``meta`` row p is patch p's
    (column, row, width, height, offset into data), in detector pixels. Patches must not
    overlap.
    """
    rows, cols = image.shape
    flat = image.reshape(rows * cols)
    k0 = 0
    cdf = np.empty(0)
    if use_table:
        k0, cdf = _code_cdf(lam_b, full_well, read_e, inv_gain, bias, adc_max)
        use_table = cdf.size > 0
    scratch = (np.empty(_CHUNK, np.int64), np.empty(_CHUNK, np.int64),
               np.empty(_CHUNK, np.int64), np.empty(_CHUNK), np.empty(_CHUNK),
               np.empty(_CHUNK, np.uint64), np.empty(_CHUNK, np.int64),
               np.empty(_CHUNK, np.uint64))
    lam = np.empty(_CHUNK)
    where = np.empty(_CHUNK, np.int64)
    out = np.empty(_CHUNK)
    full = np.empty(_CHUNK, np.bool_)
    saturated = 0
    n = 0
    if use_table:
        _fill_background(flat, k0, cdf, _guide(cdf), next_u64, state)
        if k0 + cdf.size - 1 >= adc_max:  # only if the background can reach the top
            for m in range(rows * cols):
                saturated += flat[m] >= adc_max
        # Scene pixels: the background draw is replaced by one with the whole mean (signal
        # and dark charge are independent Poisson processes; their sum is one).
        # λ + 10 √λ < full well  ⟺  λ < (√(25 + full well) − 5)²: the full well cannot clip
        cf_max = (math.sqrt(25.0 + full_well) - 5.0) ** 2
        clip_at = cf_max - lam_b  # a mean from which the full well may clip
        smooth = read_e >= _READ_SMOOTH_E
        z, words, slow = scratch[3], scratch[5], scratch[6]
        top_bg = k0 + cdf.size - 1 >= adc_max
        for p in range(meta.shape[0]):
            px0, py0, pw, ph, off = meta[p, 0], meta[p, 1], meta[p, 2], meta[p, 3], meta[p, 4]
            j_lo = max(px0, win_x0)
            j_hi = min(px0 + pw, win_x0 + cols)
            for i in range(max(py0, win_y0), min(py0 + ph, win_y0 + rows)):
                base = off + (i - py0) * pw - px0
                row = (i - win_y0) * cols - win_x0
                # counts, not a max: integer sums vectorise, and NaN compares false
                lit = 0
                big = 0
                seg = data[base + j_lo:base + j_hi]  # range-indexed: no wraparound checks
                for k in range(seg.size):
                    lit += seg[k] > 0.0
                    big += seg[k] >= clip_at
                if lit == 0:  # most rows are dark
                    continue
                a = j_lo
                while a < j_hi and not data[base + a] > 0.0:
                    a += 1
                b = j_hi - 1
                while b >= a and not data[base + b] > 0.0:
                    b -= 1
                # the span from the first to the last lit pixel, drawn in place
                fast = smooth and big == 0
                if fast:
                    if top_bg:
                        for j in range(a, b + 1):
                            saturated -= flat[row + j] >= adc_max
                    for j0 in range(a, b + 1, _CHUNK):
                        count = min(_CHUNK, b + 1 - j0)
                        _fill_normals(z, count, words, slow, next_u64, state)
                        saturated += _cf_span(flat, row + j0, data, base + j0, count, lam_b, z,
                                              read_e, inv_gain, bias, adc_max)
                    continue
                for j in range(a, b + 1):
                    mean = data[base + j]
                    if mean > 0.0:
                        m = row + j
                        saturated -= flat[m] >= adc_max
                        where[n] = m
                        lam[n] = mean + lam_b
                        n += 1
                        if n == _CHUNK:
                            _draw_batch(lam, n, out, full, scratch, full_well, read_e,
                                        inv_gain, bias, adc_max, next_u64, state)
                            for q in range(n):
                                flat[where[q]] = np.uint16(out[q])
                                saturated += full[q] or out[q] >= adc_max
                            n = 0
    else:
        # Every pixel is drawn with its whole mean, row by row.
        row_mean = np.empty(cols)
        for r in range(rows):
            row_mean[:] = lam_b
            i = win_y0 + r
            for p in range(meta.shape[0]):
                px0, py0, pw, ph, off = meta[p, 0], meta[p, 1], meta[p, 2], meta[p, 3], meta[p, 4]
                if py0 <= i < py0 + ph:
                    base = off + (i - py0) * pw - px0
                    for j in range(max(px0, win_x0), min(px0 + pw, win_x0 + cols)):
                        row_mean[j - win_x0] += max(data[base + j], 0.0)
            for c in range(cols):
                where[n] = r * cols + c
                lam[n] = row_mean[c]
                n += 1
                if n == _CHUNK:
                    _draw_batch(lam, n, out, full, scratch, full_well, read_e, inv_gain,
                                bias, adc_max, next_u64, state)
                    for q in range(n):
                        flat[where[q]] = np.uint16(out[q])
                        saturated += full[q] or out[q] >= adc_max
                    n = 0
    if n:
        _draw_batch(lam, n, out, full, scratch, full_well, read_e, inv_gain, bias, adc_max,
                    next_u64, state)
        for q in range(n):
            flat[where[q]] = np.uint16(out[q])
            saturated += full[q] or out[q] >= adc_max
    return saturated


# ---------------------------------------------------------------------------------------
# Python side
# ---------------------------------------------------------------------------------------


def _merged(patches: Sequence[ScenePatch]) -> list[tuple[int, int, np.ndarray]]:
    """Patches as (x0, y0, float64 array), overlapping ones summed into their union."""
    boxes: list[tuple[int, int, np.ndarray]] = []
    for p in patches:
        a = np.asarray(p.mean_e)
        if a.ndim != 2:
            raise CameraConfigError(
                f"ScenePatch.mean_e has shape {a.shape}: expected (rows, columns)")
        if a.size:
            boxes.append((int(p.x0_px), int(p.y0_px), np.ascontiguousarray(a, np.float64)))
    merged = True
    while merged and len(boxes) > 1:
        merged = False
        for i in range(len(boxes)):
            for k in range(i + 1, len(boxes)):
                xa, ya, a = boxes[i]
                xb, yb, b = boxes[k]
                if (xa < xb + b.shape[1] and xb < xa + a.shape[1] and ya < yb + b.shape[0]
                        and yb < ya + a.shape[0]):
                    x0, y0 = min(xa, xb), min(ya, yb)
                    x1 = max(xa + a.shape[1], xb + b.shape[1])
                    y1 = max(ya + a.shape[0], yb + b.shape[0])
                    u = np.zeros((y1 - y0, x1 - x0))
                    u[ya - y0:ya - y0 + a.shape[0], xa - x0:xa - x0 + a.shape[1]] += a
                    u[yb - y0:yb - y0 + b.shape[0], xb - x0:xb - x0 + b.shape[1]] += b
                    boxes[k] = (x0, y0, u)
                    del boxes[i]
                    merged = True
                    break
            if merged:
                break
    return boxes


def expose_patches(patches: Sequence[ScenePatch], params: CameraParams,
                   rng: np.random.Generator, *,
                   window: tuple[int, int, int, int] | None = None,
                   exposure_s: float | None = None,
                   stray_e_px_s: float = 0.0) -> CameraFrame:
    """Read out a window of the detector whose scene is dark except for ``patches``.

    Args:
        patches: mean signal (e⁻ per pixel) over parts of the detector; overlapping
            patches add; parts outside the window are not read. Negative or NaN means
            count as zero.
        params: the camera's true parameters.
        rng: the only source of randomness (photon, dark and read noise).
        window: (column, row, width, height) of the readout window in detector pixels,
            wholly on the detector; None reads the full frame.
        exposure_s: exposure (s) for dark current and stray light; None uses
            ``params.exposure_s``. (The patches' signal is already for the exposure.)
        stray_e_px_s: uniform stray light (glare) over the detector (e⁻ per pixel per s).

    Returns:
        The frame: uint16 DN of shape (height, width), its corner, the saturated count.
    """
    t = params.exposure_s if exposure_s is None else float(exposure_s)
    if not (math.isfinite(t) and t > 0.0):
        raise CameraConfigError(f"exposure_s = {t!r}: expected > 0")
    if not (math.isfinite(stray_e_px_s) and stray_e_px_s >= 0.0):
        raise CameraConfigError(f"stray_e_px_s = {stray_e_px_s!r}: expected ≥ 0")
    if window is None:
        window = (0, 0, params.width_px, params.height_px)
    x0, y0, w, h = (int(v) for v in window)
    if not (w >= 1 and h >= 1 and x0 >= 0 and y0 >= 0 and x0 + w <= params.width_px
            and y0 + h <= params.height_px):
        raise CameraConfigError(
            f"window = {window!r}: expected (column, row, width, height) on the "
            f"{params.width_px} × {params.height_px} detector")
    boxes = _merged(patches)
    if len(boxes) == 1:
        data = boxes[0][2].reshape(-1)
    else:
        data = np.concatenate([b.reshape(-1) for _, _, b in boxes]) if boxes else np.zeros(0)
    meta = np.zeros((len(boxes), 5), np.int64)
    offset = 0
    for k, (bx, by, b) in enumerate(boxes):
        meta[k] = (bx, by, b.shape[1], b.shape[0], offset)
        offset += b.size
    lam_b = (params.dark_current_e_s + stray_e_px_s) * t
    use_table = lam_b <= _TABLE_MAX_LAMBDA and lam_b + _TAIL_SIGMAS * (
        math.sqrt(lam_b) + 1.0) < params.full_well_e
    image = np.empty((h, w), np.uint16)
    bits = rng.bit_generator.ctypes
    saturated = _expose_kernel(
        image, x0, y0, data, meta, lam_b, float(params.full_well_e),
        float(params.read_noise_e), 1.0 / params.gain_e_per_dn, float(params.bias_dn),
        float(params.adc_max_dn), use_table, bits.next_uint64, bits.state_address,
    )  # fmt: skip
    return CameraFrame(image=image, exposure_s=t, saturated_px=int(saturated), roi_x0=x0,
                       roi_y0=y0)


def expose(mean_e: np.ndarray, params: CameraParams, rng: np.random.Generator,
           exposure_s: float | None = None, stray_e_px_s: float = 0.0) -> CameraFrame:
    """Read out a scene: ``mean_e`` (rows × columns, mean signal e⁻ per pixel) plus dark
    current and uniform stray light over the exposure, through the noise chain and ADC.

    The image has ``mean_e``'s shape (it need not be the detector's); see the module's
    docstring for how each pixel is drawn.
    """
    m = np.asarray(mean_e)
    if m.ndim != 2:
        raise CameraConfigError(f"mean_e has shape {m.shape}: expected (rows, columns)")
    rows, cols = m.shape
    # The readout is the array's own extent, whatever the detector's size.
    shaped = params if (rows, cols) == (params.height_px, params.width_px) else _resized(
        params, cols, rows)
    return expose_patches([ScenePatch(0, 0, m)], shaped, rng, exposure_s=exposure_s,
                          stray_e_px_s=stray_e_px_s)


def _resized(params: CameraParams, width: int, height: int) -> CameraParams:
    if not (1 <= width <= 16384 and 1 <= height <= 16384):
        raise CameraConfigError(f"mean_e of {height} × {width}: expected 1 … 16384 a side")
    from dataclasses import replace

    return replace(params, width_px=width, height_px=height, cx_px=params.cx_px,
                   cy_px=params.cy_px)
