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
  angle near the axis.
- The point-spread function is a Gaussian of σ = ``psf_sigma_px`` (diffraction, defocus,
  charge diffusion). Point sources are integrated exactly over each pixel (erf);
  extended scenes rendered at pixel centres are blurred with OpenCV's Gaussian filter.

Noise, in the order the charge meets it (shared with the sun sensor's kernel): photon and
dark charge Poisson, clipped at the full well; read noise N(0, σ_read); the ADC,
round(v / gain) + bias clipped to [0, 2^bits − 1], stored as uint16. All draws come from
the caller's ``numpy.random.Generator``: one seed, one stream, reproducible frames.

Every function is pure: no I/O, no clock, no module state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numba import njit

from envsim import EnvsimError
from envsim.render.sunsensor import _digitise

__all__ = [
    "CameraConfigError",
    "CameraFrame",
    "CameraParams",
    "add_point_sources",
    "blur",
    "body_to_camera",
    "expose",
    "point_electrons",
    "project",
    "radiance_electrons_per_px",
]

_jit = njit(cache=True, error_model="numpy", boundscheck=False, nogil=True)
_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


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
        if self.qe > 1.0:
            raise CameraConfigError(f"CameraParams.qe = {self.qe!r}: expected ≤ 1")
        if not 1 <= self.bit_depth <= 16:
            raise CameraConfigError(
                f"CameraParams.bit_depth = {self.bit_depth!r}: expected 1 … 16 (uint16)")
        if not 0 <= self.bias_dn < 2**self.bit_depth:
            raise CameraConfigError(
                f"CameraParams.bias_dn = {self.bias_dn!r}: expected 0 … {2**self.bit_depth - 1}")
        r = np.asarray(self.rotation_body_from_cam, dtype=np.float64)
        if r.shape != (9,) or not np.allclose(r.reshape(3, 3) @ r.reshape(3, 3).T, np.eye(3),
                                              atol=1e-9):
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
    pixels that hit the full well or the ADC's top code."""

    image: np.ndarray
    exposure_s: float
    saturated_px: int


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
    reach = max(2, math.ceil(4.0 * sigma))
    k = 1.0 / (math.sqrt(2.0) * sigma)
    for m in range(u.shape[0]):
        if not (n_e[m] > 0.0):
            continue
        uc, vc = u[m], v[m]
        j0 = max(0, math.floor(uc) - reach)
        j1 = min(cols - 1, math.floor(uc) + reach + 1)
        i0 = max(0, math.floor(vc) - reach)
        i1 = min(rows - 1, math.floor(vc) + reach + 1)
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
    _add_points(mean_e, np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1]),
                n, float(sigma_px))


def blur(mean_e: np.ndarray, sigma_px: float) -> np.ndarray:
    """The PSF applied to an extended scene sampled at pixel centres (OpenCV Gaussian,
    reflected borders, 4 σ kernel); the total is kept away from the borders."""
    size = 2 * max(1, math.ceil(4.0 * sigma_px)) + 1
    return np.asarray(cv2.GaussianBlur(mean_e, (size, size), sigmaX=sigma_px, sigmaY=sigma_px,
                                       borderType=cv2.BORDER_REFLECT), dtype=np.float64)


def expose(mean_e: np.ndarray, params: CameraParams, rng: np.random.Generator,
           exposure_s: float | None = None, stray_e_px_s: float = 0.0) -> CameraFrame:
    """Read out a scene: ``mean_e`` (rows × columns, mean signal e⁻ per pixel) plus dark
    current and uniform stray light over the exposure, through the noise chain and ADC."""
    t = params.exposure_s if exposure_s is None else float(exposure_s)
    if not (math.isfinite(t) and t > 0.0):
        raise CameraConfigError(f"exposure_s = {t!r}: expected > 0")
    if not (math.isfinite(stray_e_px_s) and stray_e_px_s >= 0.0):
        raise CameraConfigError(f"stray_e_px_s = {stray_e_px_s!r}: expected ≥ 0")
    m = np.ascontiguousarray(mean_e, dtype=np.float64)
    if m.ndim != 2:
        raise CameraConfigError(f"mean_e has shape {m.shape}: expected (rows, columns)")
    image = np.empty(m.shape, np.uint16)
    bits = rng.bit_generator.ctypes
    saturated = _digitise(
        m, (params.dark_current_e_s + stray_e_px_s) * t, float(params.full_well_e),
        float(params.read_noise_e), 1.0 / params.gain_e_per_dn, float(params.bias_dn),
        float(params.adc_max_dn), bits.next_uint64, bits.state_address, image,
    )  # fmt: skip
    return CameraFrame(image=image, exposure_s=t, saturated_px=int(saturated))
