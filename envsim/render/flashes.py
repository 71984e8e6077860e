"""What the sun-sensor CCD records of other sails' LED flashes: its flash mode.

Is an LED visible in sun mode?
------------------------------
No. The sun mode (:mod:`envsim.render.sunsensor`) looks through a 40 µm pinhole behind an
ND filter of 1e-3 for 200 µs: an LED of 1 W/sr at 1 km (E = 1e-6 W/m²) gives
E·T·A·t·QE/E_ph = 3.5e-4 electrons, spread over the pinhole's 42-pixel shadow with 10 e⁻
of read noise in each pixel (:func:`sun_mode_led_snr`: SNR 5e-6). Even with the filter
out and a 65 ms exposure the pinhole collects 114 e⁻ (SNR 1.7). The pinhole is what makes
the sun's image exact; it is also 1.3e-9 m², far too small a bucket for a faint flash.

The flash mode (``SUN_AND_FLASH``)
----------------------------------
The sensor's mask is a two-position slide (a MEMS actuator, < 1 ms): the SUN position is
the ND-filtered pinhole, the FLASH position a lens of ``lens_diameter_m`` = 1 mm whose
focal length is the mask height (2 mm, f/2) and whose foot is the same principal point,
behind an interference filter matched to the LEDs' line (``band_transmission`` 0.8 for the
LED's light; the sun's ``sun_in_band_w_m2`` = 55 W/m² of its 1361 passes the 30 nm band).
So the flash image has the sun image's geometry (column = cx + h tan α / p) and the lens
gathers 625 × the pinhole's light with no ND loss, focused into a spot of σ = 0.7 px
(slightly defocused so that the centroid has 3 × 3 pixels to work on).

- Frames run at the commanded FrameRate_Hz, exposures of min(1/f − 1 ms, 65.535 ms) (the
  ICD's 16-bit Exposure_us): 65.5 ms at the power-on 10 Hz. The 1 Hz sun frame is taken
  through the pinhole in a flash frame's dead time.
- An LED of 1 W/sr at d gives 5.7e10/d² electrons on axis (5.7e4 at 1 km, the brightest
  pixel 18 % to 28 % of it); with 10 e⁻ read noise and 3.3 e⁻ of dark charge a pixel's
  noise is 10.2 e⁻, so at the power-on threshold of 10 dB (10 σ) an LED of 1 W/sr on a dark
  part of the field is seen half the time out to 11.6 km, 90 % of the time to 10.7 km
  (:func:`detection_range_m`; ``python -m hil.optical_check range`` measures it through
  the whole chain). 8 dB reaches 14.9 km for 1e-3 false alarms per frame, 7 dB 16.9 km
  for one per frame. An LED saturates inside 0.7 … 0.9 km; the device then measures it
  from its unsaturated wings.
- The sun through the lens saturates a few pixels by 10⁸ and its scattered light (a Harvey
  halo: a fraction ``halo_coeff``/φ² of its flux per steradian at φ from it; 1e-6 for a
  clean, superpolished lens in its baffle, a total integrated scatter of 4e-5) lights the
  field around it: with the sun 35° off the boresight at 1 AU, 476 e⁻ per pixel at 10°
  from it, 70 e⁻ at 30°, 13 e⁻ at 60°. The readout blanks a guard disk of the saturated
  radius (11 px) plus ``guard_px`` (24 px): 35 px, 5.6° around the sun; no flash is
  detected there (the sun's glare). Beyond it the halo's shot noise raises the threshold:
  the 50 % range of 1 W/sr is 7.2 km at 10° from the sun, 9.2 km at 20°, 10.2 km at 30°.

The readout (what the device gets)
----------------------------------
A full 1296 × 1296 frame at 10 Hz would be 34 MB/s per sail; the readout electronics, like
a star tracker's event readout, send only events. A pixel is an event when

- it stands more than k σ above its local background m, the mean of the 24 pixels of the
  ring at the border of the ``cutout_px`` (7) square centred on it; k =
  ``threshold_sigma`` = 10^(FlashMinSnr_dB / 10) (the ICD's dB are 10·log10 of the charge
  SNR, as for the sun's SpotSnr_dB), σ = √((σ_read² + (m − bias) g)/g² + 1/12) DN the
  noise the electronics know for that level (read noise, shot noise, ADC step);
- it is the largest of its 3 × 3 neighbourhood (ties go to the first in raster order);
- it lies outside the guard disk and at least half a cutout from the detector's edge.

Each event comes as its cutout (uint16 DN, centred on it); at most ``max_cutouts`` (64),
the highest in SNR first. A local background follows the halo's gradient, which a coarse
background map could not.

How a frame is rendered (and why it is exact where it matters)
--------------------------------------------------------------
Only windows around the LED spots are rendered pixel by pixel (mean electrons of dark,
halo and PSF-integrated spots, then the sun sensor's noise chain: Poisson, read noise,
ADC) and searched for events by the readout's own rule. Everywhere else every pixel is
independent noise of known distribution, so the number of its pixels that pass is drawn
from the binomial tail: Binomial(n, p) per ``tile_px`` square tile of free pixels, with

    p = Σ_D P(m gives the integer threshold D) · P(Poisson(λ) + N(0, σ_read²) ≥ (D − bias − ½) g)

(m is the ring mean, Gaussian by the central limit; the pixel's tail is a saddle-point,
Lugannani–Rice, approximation accurate to ≈ 1 %; p is averaged over 4 × 4 points of the
tile, with the ring's own mean there near the sun). The events are placed
uniformly at random among the tile's free pixels; each one's ring is drawn from the
unconditional distribution and kept with the chance its mean gives the event, and the
event pixel from the tail beyond the threshold that ring sets.
:func:`render_flash_full_frame` renders every pixel instead (≈ 70 ms) and applies the same
rule: the tests check that both give the same events.

Not modelled: LEDs' spectra beyond the band transmission, lens distortion and vignetting
beyond cos θ (the lens is a calibrated rectilinear f-tan θ lens), blooming (APS: none),
the shape of the sun's saturated core in the sparse path (it lies inside the guard),
events whose local-maximum test would need pixels outside their window (one in a few
thousand), bright extended sources (other sails' sunlit films, the asteroid).

Every function is pure: no I/O, no clock, no module state; all draws from the caller's
``numpy.random.Generator``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from envsim import EnvsimError
from envsim.messages_optical import FlashImage
from envsim.optical import SeenFlash
from envsim.render.deviates import normal53, uniform53
from envsim.render.sunsensor import SunSensorParams, _digitise

__all__ = [
    "FlashBackground",
    "FlashConfigError",
    "FlashModeParams",
    "FlashReadout",
    "FlashTruth",
    "detection_probability",
    "detection_range_m",
    "flash_background",
    "flash_electrons",
    "flash_exposure_s",
    "flash_image_message",
    "render_flash_frame",
    "render_flash_full_frame",
    "render_seen_flashes",
    "sun_mode_led_electrons",
    "sun_mode_led_snr",
    "tail_probability",
]

_jit = njit(cache=True, error_model="numpy", boundscheck=False, nogil=True)
_SQRT_HALF = math.sqrt(0.5)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_IRRADIANCE_1AU_W_M2 = 1361.0


class FlashConfigError(EnvsimError, ValueError):
    """A flash-mode parameter or input is out of range; the message says what is expected."""


@dataclass(frozen=True, slots=True)
class FlashModeParams:
    """The flash aperture and the flash-mode readout (lengths m, times s, charges e⁻).

    The detector itself (pitch, mask height = the lens's focal length, noise, ADC) is the
    sun sensor's :class:`~envsim.render.sunsensor.SunSensorParams`. ``tile_px`` is the grid
    of the noise-event statistics, not a readout feature.
    """

    lens_diameter_m: float = 1.0e-3
    band_transmission: float = 0.8
    sun_in_band_w_m2: float = 55.0
    halo_coeff: float = 1e-6
    psf_sigma_px: float = 0.7
    tile_px: int = 36
    cutout_px: int = 7
    max_cutouts: int = 64
    guard_px: float = 24.0
    dead_time_s: float = 1e-3
    max_exposure_s: float = 0.065535

    def __post_init__(self) -> None:
        for name in ("lens_diameter_m", "band_transmission", "psf_sigma_px", "max_exposure_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise FlashConfigError(f"FlashModeParams.{name} = {value!r}: expected > 0")
        for name in ("sun_in_band_w_m2", "halo_coeff", "guard_px", "dead_time_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise FlashConfigError(f"FlashModeParams.{name} = {value!r}: expected ≥ 0")
        if self.band_transmission > 1.0:
            raise FlashConfigError(
                f"FlashModeParams.band_transmission = {self.band_transmission!r}: expected ≤ 1")
        if not (isinstance(self.cutout_px, int) and self.cutout_px >= 3 and self.cutout_px % 2):
            raise FlashConfigError(
                f"FlashModeParams.cutout_px = {self.cutout_px!r}: expected an odd number ≥ 3")
        if not (isinstance(self.tile_px, int) and self.tile_px >= 8):
            raise FlashConfigError(f"FlashModeParams.tile_px = {self.tile_px!r}: expected ≥ 8")
        if not (isinstance(self.max_cutouts, int) and 1 <= self.max_cutouts <= 4096):
            raise FlashConfigError(
                f"FlashModeParams.max_cutouts = {self.max_cutouts!r}: expected 1 … 4096")

    @property
    def lens_area_m2(self) -> float:
        """Collecting area of the flash lens (m²)."""
        return math.pi * (0.5 * self.lens_diameter_m) ** 2


def flash_exposure_s(frame_rate_hz: float, mode: FlashModeParams | None = None) -> float:
    """Exposure of a flash frame at ``frame_rate_hz`` (s): min(1/f − dead time, 65.535 ms)."""
    mode = mode if mode is not None else FlashModeParams()
    if not (math.isfinite(frame_rate_hz) and 0.0 < frame_rate_hz <= 1000.0):
        raise FlashConfigError(f"frame_rate_hz = {frame_rate_hz!r}: expected 1 … 1000 Hz")
    t = min(1.0 / frame_rate_hz - mode.dead_time_s, mode.max_exposure_s)
    if t <= 0.0:
        raise FlashConfigError(
            f"frame_rate_hz = {frame_rate_hz!r}: the frame is shorter than the dead time "
            f"({mode.dead_time_s} s)")
    return t


def flash_electrons(fluence_j_m2: float | np.ndarray, cos_incidence: float | np.ndarray,
                    sensor: SunSensorParams, mode: FlashModeParams) -> Any:
    """Mean signal (e⁻) of a flash through the lens: F · A · T · cos θ · QE / E_ph, with F
    the fluence at the aperture over the exposure (J/m², normal to the line of sight)."""
    return (np.asarray(fluence_j_m2) * mode.lens_area_m2 * mode.band_transmission
            * np.maximum(np.asarray(cos_incidence), 0.0) * sensor.qe / sensor.photon_energy_j)


def sun_mode_led_electrons(intensity_w_sr: float, distance_m: float,
                           sensor: SunSensorParams | None = None,
                           exposure_s: float | None = None,
                           filter_transmission: float | None = None) -> float:
    """Electrons an on-axis LED gives the sun mode's pinhole: (I/d²)·T·A·t·QE/E_ph."""
    sensor = sensor if sensor is not None else SunSensorParams()
    t = sensor.exposure_s if exposure_s is None else exposure_s
    tr = sensor.filter_transmission if filter_transmission is None else filter_transmission
    e = intensity_w_sr / distance_m**2
    return e * tr * sensor.pinhole_area_m2 * t * sensor.qe / sensor.photon_energy_j


def sun_mode_led_snr(intensity_w_sr: float, distance_m: float,
                     sensor: SunSensorParams | None = None, exposure_s: float | None = None,
                     filter_transmission: float | None = None) -> float:
    """Best-case SNR of an on-axis LED in the sun mode: all its charge S summed over the
    pinhole's shadow of n pixels, S/√(S + n(σ_read² + dark·t))."""
    sensor = sensor if sensor is not None else SunSensorParams()
    t = sensor.exposure_s if exposure_s is None else exposure_s
    s = sun_mode_led_electrons(intensity_w_sr, distance_m, sensor, t, filter_transmission)
    n = math.pi * (0.5 * sensor.pinhole_diameter_m / sensor.pitch_m) ** 2
    return s / math.sqrt(s + n * (sensor.read_noise_e**2 + sensor.dark_current_e_s * t))


# ---------------------------------------------------------------------------------------
# Compiled kernels
# ---------------------------------------------------------------------------------------


@_jit
def _q(z: float) -> float:
    return 0.5 * math.erfc(z * _SQRT_HALF)


@_jit
def _tail(lam: float, s: float, x: float) -> float:
    """P(Poisson(lam) + N(0, s²) ≥ x): Lugannani–Rice saddle-point approximation.

    Cumulant generating function K(t) = lam (eᵗ − 1) + s² t²/2; the saddle point solves
    K'(t) = x by Newton's method (K' is convex, so the iterates close in from one side).
    """
    s2 = s * s
    var = lam + s2
    sd = math.sqrt(var)
    z = (x - lam) / sd
    if lam <= 0.0:
        return _q(x / s)
    t = (x - lam) / var
    for _ in range(60):
        et = lam * math.exp(t)
        step = (et + s2 * t - x) / (et + s2)
        t -= step
        if abs(step) < 1e-13 * (1.0 + abs(t)):
            break
    et = lam * math.exp(t)
    k = lam * (math.exp(t) - 1.0) + 0.5 * s2 * t * t
    w2 = 2.0 * (t * x - k)
    w = math.sqrt(max(w2, 0.0))
    if t < 0.0:
        w = -w
    u = t * math.sqrt(et + s2)
    if abs(w) < 1e-5 or abs(u) < 1e-9:
        # At the mean the formula is 0/0; the Edgeworth term is exact to O(1/var) there.
        gamma = lam / (var * sd)
        p = _q(z) + _INV_SQRT_2PI * math.exp(-0.5 * z * z) * gamma / 6.0 * (z * z - 1.0)
    else:
        p = _q(w) + _INV_SQRT_2PI * math.exp(-0.5 * w * w) * (1.0 / u - 1.0 / w)
    return min(max(p, 0.0), 1.0)


@_jit
def _halo(j: float, i: float, cx: float, cy: float, h_px: float, sx: float, sy: float,
          sz: float, halo_k: float, phi_min: float) -> float:
    """Halo electrons in pixel (row i, column j): halo_k cos³θ / φ², φ its angle to the sun."""
    if halo_k <= 0.0:
        return 0.0
    ta = (j - cx) / h_px
    tb = (i - cy) / h_px
    inv = 1.0 / math.sqrt(1.0 + ta * ta + tb * tb)
    ux = ta * inv
    uy = tb * inv
    uz = inv
    cxp = uy * sz - uz * sy
    cyp = uz * sx - ux * sz
    czp = ux * sy - uy * sx
    phi = math.atan2(math.sqrt(cxp * cxp + cyp * cyp + czp * czp), ux * sx + uy * sy + uz * sz)
    phi = max(phi, phi_min)
    return halo_k * inv * inv * inv / (phi * phi)


@_jit
def _sigma_dn(m: float, read_e: float, gain: float, bias: float) -> float:
    """The readout's pixel noise (DN) at a local background of m DN."""
    return math.sqrt((read_e * read_e + max(m - bias, 0.0) * gain) / (gain * gain) + 1.0 / 12.0)


@_jit
def _threshold_dn(m: float, k: float, read_e: float, gain: float, bias: float) -> float:
    """f(m) = m + k σ(m): a pixel of DN v is an event when v > f(m) (f increases with m)."""
    return m + k * _sigma_dn(m, read_e, gain, bias)


@_jit
def _m_at(y: float, k: float, read_e: float, gain: float, bias: float) -> float:
    """The ring mean m with f(m) = y (Newton's method; f is smooth and increasing)."""
    m = y - k * _sigma_dn(y, read_e, gain, bias)
    for _ in range(30):
        sd = _sigma_dn(m, read_e, gain, bias)
        slope = 1.0 + (k / (2.0 * gain * sd) if m > bias else 0.0)
        step = (m + k * sd - y) / slope
        m -= step
        if abs(step) < 1e-10:
            break
    return m


@_jit
def _event_prob(lam_c: float, lam_r: float, n_ring: int, k: float, read_e: float, gain: float,
                bias: float) -> float:
    """Chance that a noise pixel of mean lam_c e⁻ passes the readout's threshold, its ring
    of n_ring pixels having mean lam_r e⁻: Σ over the integer thresholds D the ring mean
    can set (m Gaussian by the central limit) of P(D) · P(pixel ≥ D)."""
    mu = bias + lam_r / gain
    s_m = math.sqrt(((read_e * read_e + lam_r) / (gain * gain) + 1.0 / 12.0) / n_ring)
    d_lo = math.floor(_threshold_dn(mu - 7.0 * s_m, k, read_e, gain, bias)) + 1
    d_hi = math.floor(_threshold_dn(mu + 7.0 * s_m, k, read_e, gain, bias)) + 1
    total = 0.0
    below = 0.0
    for d in range(d_lo, d_hi + 1):
        # floor(f(m)) + 1 = D for D − 1 ≤ f(m) < D
        upper = 1.0 if d == d_hi else 1.0 - _q((_m_at(float(d), k, read_e, gain, bias) - mu)
                                                 / s_m)
        w = upper - below
        below = upper
        if w > 0.0:
            total += w * _tail(lam_c, read_e, (d - bias - 0.5) * gain)
    return total


@_jit
def _ring_halo(j: float, i: float, half: int, cx: float, cy: float, h_px: float, sx: float,
               sy: float, sz: float, halo_k: float, phi_min: float) -> float:
    """Mean halo over the ring (the border of the (2 half + 1)² square) around (i, j)."""
    acc = 0.0
    n = 0
    for a in range(-half, half + 1):
        for b in range(-half, half + 1):
            if abs(a) == half or abs(b) == half:
                acc += _halo(j + b, i + a, cx, cy, h_px, sx, sy, sz, halo_k, phi_min)
                n += 1
    return acc / n


@_jit
def _tiles(width: int, height: int, tile: int, half: int, cx: float, cy: float, h_px: float,
           sx: float, sy: float, sz: float, halo_k: float, phi_min: float, dark_e: float,
           read_e: float, gain: float, bias: float, k_sigma: float, gx: float, gy: float,
           gr: float, near_px: float, lam_e: np.ndarray, p_tail: np.ndarray,
           free: np.ndarray) -> None:
    """Each tile's mean background, its free pixels (outside the guard and the detector's
    margin) and the mean chance that one of them is a noise event.

    The chance is averaged over 4 × 4 points of the tile (it grows steeply with the halo).
    Far from the sun the ring's mean is the pixel's own level and the chance a function of
    that level alone, interpolated from a table; within ``near_px`` of the sun the halo's
    curvature lifts the ring above the pixel, and the chance is evaluated at each point.
    """
    ty_n, tx_n = lam_e.shape
    gr2 = gr * gr
    n_ring = 4 * 2 * half
    ns = 4
    # ln p against u = ln(1 + λ), λ from the dark level to the brightest halo outside the guard
    lam_hi = dark_e + (halo_k * h_px * h_px / max(gr, 1.0) ** 2 if halo_k > 0.0 else 0.0)
    u_lo = math.log1p(dark_e)
    u_hi = max(math.log1p(lam_hi) * 1.05, u_lo + 1e-3)
    n_tab = 256
    du = (u_hi - u_lo) / (n_tab - 1)
    table = np.empty(n_tab)
    for q in range(n_tab):
        lam_q = math.expm1(u_lo + q * du)
        table[q] = math.log(max(_event_prob(lam_q, lam_q, n_ring, k_sigma, read_e, gain, bias),
                                1e-300))
    near2 = near_px * near_px
    for ty in range(ty_n):
        y0 = ty * tile
        y1 = min(y0 + tile, height)
        for tx in range(tx_n):
            x0 = tx * tile
            x1 = min(x0 + tile, width)
            # free pixels: inside the margin where a whole ring exists, outside the guard
            i_a = max(y0, half)
            i_b = min(y1, height - half)
            j_a = max(x0, half)
            j_b = min(x1, width - half)
            n_px = max(i_b - i_a, 0) * max(j_b - j_a, 0)
            n_guard = 0
            if gr > 0.0 and n_px:
                for i in range(max(i_a, math.floor(gy - gr)), min(i_b, math.ceil(gy + gr) + 1)):
                    for j in range(max(j_a, math.floor(gx - gr)),
                                   min(j_b, math.ceil(gx + gr) + 1)):
                        if (j - gx) ** 2 + (i - gy) ** 2 <= gr2:
                            n_guard += 1
            free[ty, tx] = n_px - n_guard
            near = halo_k > 0.0 and ((x0 + x1) * 0.5 - gx) ** 2 + ((y0 + y1) * 0.5 - gy) ** 2 \
                <= near2
            n_s = 0
            total = 0.0
            acc = 0.0
            for a in range(ns):
                yi = y0 + (a + 0.5) * (y1 - y0) / ns - 0.5
                for b in range(ns):
                    xj = x0 + (b + 0.5) * (x1 - x0) / ns - 0.5
                    if gr > 0.0 and (xj - gx) ** 2 + (yi - gy) ** 2 <= gr2:
                        continue
                    lam = dark_e + _halo(xj, yi, cx, cy, h_px, sx, sy, sz, halo_k, phi_min)
                    n_s += 1
                    total += lam
                    if near:
                        lam_r = dark_e + _ring_halo(xj, yi, half, cx, cy, h_px, sx, sy, sz,
                                                    halo_k, phi_min)
                        acc += _event_prob(lam, lam_r, n_ring, k_sigma, read_e, gain, bias)
                    else:
                        f = (math.log1p(lam) - u_lo) / du
                        q = min(max(int(f), 0), n_tab - 2)
                        w = min(max(f - q, 0.0), 1.0)
                        acc += math.exp(table[q] + w * (table[q + 1] - table[q]))
            lam_e[ty, tx] = total / n_s if n_s else dark_e
            p_tail[ty, tx] = acc / n_s if n_s and free[ty, tx] > 0 else 0.0


@_jit
def _pixel_fraction(c: float, k: float, lo: float) -> float:
    # ∫ over [lo, lo + 1] of a unit Gaussian centred on c; k = 1 / (√2 σ)
    return 0.5 * (math.erf((lo + 1.0 - c) * k) - math.erf((lo - c) * k))


@_jit
def _window_mean(x0: int, y0: int, mean_e: np.ndarray, su: np.ndarray, sv: np.ndarray,
                 se: np.ndarray, sigma: float, cx: float, cy: float, h_px: float, sx: float,
                 sy: float, sz: float, halo_k: float, phi_min: float, dark_e: float) -> None:
    """Mean electrons of a window (corner column x0, row y0): dark, halo and the spots."""
    rows, cols = mean_e.shape
    for a in range(rows):
        for b in range(cols):
            mean_e[a, b] = dark_e + _halo(x0 + b, y0 + a, cx, cy, h_px, sx, sy, sz, halo_k,
                                          phi_min)
    k = 1.0 / (math.sqrt(2.0) * sigma)
    reach = max(3, math.ceil(5.0 * sigma))
    for m in range(su.shape[0]):
        if not (se[m] > 0.0):
            continue
        j0 = max(x0, math.floor(su[m]) - reach)
        j1 = min(x0 + cols - 1, math.floor(su[m]) + reach + 1)
        i0 = max(y0, math.floor(sv[m]) - reach)
        i1 = min(y0 + rows - 1, math.floor(sv[m]) + reach + 1)
        if j0 > j1 or i0 > i1:
            continue
        wx = np.empty(j1 - j0 + 1)
        for j in range(j0, j1 + 1):
            wx[j - j0] = _pixel_fraction(su[m], k, j - 0.5)
        for i in range(i0, i1 + 1):
            s = se[m] * _pixel_fraction(sv[m], k, i - 0.5)
            for j in range(j0, j1 + 1):
                mean_e[i - y0, j - x0] += s * wx[j - j0]


@_jit
def _is_event(img: np.ndarray, a: int, b: int) -> bool:
    """Largest of its 3 × 3 neighbourhood; ties go to the first in raster order."""
    rows, cols = img.shape
    v = img[a, b]
    for da in range(-1, 2):
        for db in range(-1, 2):
            if da == 0 and db == 0:
                continue
            aa = a + da
            bb = b + db
            if 0 <= aa < rows and 0 <= bb < cols:
                w = img[aa, bb]
                earlier = da < 0 or (da == 0 and db < 0)
                if w > v or (earlier and w == v):
                    return False
    return True


@_jit
def _ring_mean(img: np.ndarray, a: int, b: int, half: int) -> float:
    s = 0.0
    n = 0
    for da in range(-half, half + 1):
        for db in range(-half, half + 1):
            if abs(da) == half or abs(db) == half:
                s += img[a + da, b + db]
                n += 1
    return s / n


@_jit
def _find_events(img: np.ndarray, x0: int, y0: int, ia0: int, ia1: int, jb0: int, jb1: int,
                 width: int, height: int, half: int, k: float, read_e: float, gain: float,
                 bias: float, gx: float, gy: float, gr: float, ev_i: np.ndarray,
                 ev_j: np.ndarray, ev_snr: np.ndarray) -> int:
    """Events (the readout's rule) among rows ia0 … ia1 and columns jb0 … jb1 of an image
    whose pixel (0, 0) is detector (row y0, column x0); the image must hold every searched
    pixel's ring. Returns the count; beyond the arrays' length events are only counted."""
    rows, cols = img.shape
    # ring sums from a summed-area table: the (2h+1)² box less the (2h−1)² box
    sat = np.zeros((rows + 1, cols + 1), np.int64)
    for a in range(rows):
        run = 0
        for b in range(cols):
            run += img[a, b]
            sat[a + 1, b + 1] = sat[a, b + 1] + run
    n_ring = 8 * half
    # No threshold is lower: a ring's mean never falls 3 read-noise σ below the bias (its
    # own spread is σ/√24), and the noise is at least the read noise's.
    floor_dn = bias - 3.0 * read_e / gain + k * math.sqrt(read_e * read_e / (gain * gain)
                                                          + 1.0 / 12.0)
    n = 0
    gr2 = gr * gr
    cap = ev_i.shape[0]
    for a in range(max(ia0, half - y0), min(ia1, height - half - 1 - y0) + 1):
        i = y0 + a
        for b in range(max(jb0, half - x0), min(jb1, width - half - 1 - x0) + 1):
            j = x0 + b
            v = float(img[a, b])
            if v <= floor_dn:
                continue
            if not _is_event(img, a, b):
                continue
            outer = (sat[a + half + 1, b + half + 1] - sat[a - half, b + half + 1]
                     - sat[a + half + 1, b - half] + sat[a - half, b - half])
            inner = (sat[a + half, b + half] - sat[a - half + 1, b + half]
                     - sat[a + half, b - half + 1] + sat[a - half + 1, b - half + 1])
            m = (outer - inner) / n_ring
            if v <= _threshold_dn(m, k, read_e, gain, bias):
                continue
            if gr > 0.0 and (j - gx) ** 2 + (i - gy) ** 2 <= gr2:
                continue
            if n < cap:
                ev_i[n] = i
                ev_j[n] = j
                ev_snr[n] = (v - m) / _sigma_dn(m, read_e, gain, bias)
            n += 1
    return n


@_jit
def _tail_draw(lam: float, s: float, x: float, next_u64: Any, state: int) -> float:
    """A value of Poisson(lam) + N(0, s²) conditional on being ≥ x (electrons)."""
    # The charge k, weighted by its chance to push the pixel past x: Pois(k) Q((x − k)/s).
    # The weight peaks where ln(k/lam) = (x − k)/s² (the Poisson and Gaussian tails trade
    # off); 9 of its widths either side hold all of it.
    if lam > 0.0:
        kc = max(lam, 1.0)
        for _ in range(50):
            g = math.log(kc / lam) - (x - kc) / (s * s)
            kc = max(kc - g / (1.0 / kc + 1.0 / (s * s)), 1e-3)
            if abs(g) < 1e-9:
                break
        width = math.sqrt(1.0 / (1.0 / kc + 1.0 / (s * s)))
        k_lo = max(0, math.floor(min(kc, lam) - 9.0 * width - 3.0))
        k_hi = math.ceil(kc + 9.0 * width + 3.0)
    else:
        k_lo = 0
        k_hi = 0
    w = np.zeros(k_hi - k_lo + 1)
    total = 0.0
    lp = k_lo * math.log(lam) - lam - math.lgamma(k_lo + 1.0) if lam > 0.0 else 0.0
    for k in range(k_lo, k_hi + 1):
        if lp > -745.0:
            v = math.exp(lp) * _q((x - k) / s)
            w[k - k_lo] = v
            total += v
        if lam > 0.0:
            lp += math.log(lam / (k + 1.0))
    kk = max(0, math.floor(lam))  # beyond any representable weight: the Poisson mode
    if total > 0.0:
        u = uniform53(next_u64, state) * total
        acc = 0.0
        for m in range(w.shape[0]):
            acc += w[m]
            if u <= acc:
                kk = k_lo + m
                break
    # read noise z ≥ a, by rejection (a ≤ 0.5) or Robert's exponential proposal
    a = (x - kk) / s
    if a <= 0.5:
        while True:
            z = normal53(next_u64, state)
            if z >= a:
                break
    else:
        alpha = 0.5 * (a + math.sqrt(a * a + 4.0))
        while True:
            z = a - math.log(1.0 - uniform53(next_u64, state)) / alpha
            if uniform53(next_u64, state) <= math.exp(-0.5 * (z - alpha) ** 2):
                break
    return kk + s * z


@_jit
def _binomial_at_least_one(n: int, p: float, h: float, next_u64: Any, state: int) -> int:
    """Binomial(n, p) conditional on ≥ 1, by inversion; h = −n ln(1 − p)."""
    mean = n * p
    if mean > 50.0:  # the normal limit, where ≥ 1 is all but certain
        k = math.floor(mean + math.sqrt(mean * (1.0 - p)) * normal53(next_u64, state) + 0.5)
        return min(max(k, 1), n)
    p0 = math.exp(-h)
    u = p0 + uniform53(next_u64, state) * (1.0 - p0)
    pk = p0
    cdf = p0
    k = 0
    ratio = p / (1.0 - p)
    while (u > cdf or k == 0) and k < n:
        pk *= (n - k) / (k + 1.0) * ratio
        k += 1
        cdf += pk
    return max(k, 1)


@_jit
def _stat_events(free: np.ndarray, p_tail: np.ndarray, h_tail: np.ndarray, tile: int,
                 width: int, height: int, half: int, boxes: np.ndarray, gx: float, gy: float,
                 gr: float, next_u64: Any, state: int, ev_i: np.ndarray,
                 ev_j: np.ndarray) -> int:
    """Noise events outside the windows: per tile Binomial(free pixels, p), placed
    uniformly at random among the tile's free pixels. Returns the count (beyond the
    arrays' length the excess is counted, not placed).

    Tiles without events are skipped by an exponential clock: a tile has none with chance
    e^(−h), h = −n ln(1 − p), so with E ~ Exp(1) the first tile whose running sum of h
    passes E is the next one with an event (memoryless: E − h is again Exp(1)); there its
    count is drawn given ≥ 1 and a new clock starts. One addition per empty tile.
    """
    ty_n, tx_n = free.shape
    gr2 = gr * gr
    cap = ev_i.shape[0]
    n = 0
    clock = -math.log(1.0 - uniform53(next_u64, state))
    for ty in range(ty_n):
        for tx in range(tx_n):
            h = h_tail[ty, tx]
            if h <= 0.0:
                continue
            y0 = max(ty * tile, half)
            y1 = min(ty * tile + tile, height - half)
            x0 = max(tx * tile, half)
            x1 = min(tx * tile + tile, width - half)
            n_free = free[ty, tx]
            cut = 0
            for w in range(boxes.shape[0]):  # window pixels are rendered, not drawn
                ov_x = min(x1, boxes[w, 2] + 1) - max(x0, boxes[w, 0])
                ov_y = min(y1, boxes[w, 3] + 1) - max(y0, boxes[w, 1])
                if ov_x > 0 and ov_y > 0:
                    cut += ov_x * ov_y
            p = p_tail[ty, tx]
            if cut:
                n_free = max(n_free - cut, 0)
                h = -n_free * math.log1p(-p) if n_free else 0.0
            if clock > h:
                clock -= h
                continue
            clock = -math.log(1.0 - uniform53(next_u64, state))
            c = _binomial_at_least_one(n_free, p, h, next_u64, state)
            for _ in range(c):
                if n >= cap:
                    n += 1
                    continue
                i = y0
                j = x0
                for _try in range(100000):
                    j = x0 + min(int(uniform53(next_u64, state) * (x1 - x0)), x1 - x0 - 1)
                    i = y0 + min(int(uniform53(next_u64, state) * (y1 - y0)), y1 - y0 - 1)
                    if gr > 0.0 and (j - gx) ** 2 + (i - gy) ** 2 <= gr2:
                        continue
                    inside = False
                    for w in range(boxes.shape[0]):
                        if boxes[w, 0] <= j <= boxes[w, 2] and boxes[w, 1] <= i <= boxes[w, 3]:
                            inside = True
                            break
                    if not inside:
                        break
                ev_i[n] = i
                ev_j[n] = j
                n += 1
    return n


@_jit
def _stat_cutouts(ev_i: np.ndarray, ev_j: np.ndarray, c: int, k_sigma: float, cx: float,
                  cy: float, h_px: float, sx: float, sy: float, sz: float, halo_k: float,
                  phi_min: float, dark_e: float, full_well: float, read_e: float, gain: float,
                  bias: float, adc_max: float, next_u64: Any, state: int, out: np.ndarray,
                  snr: np.ndarray) -> None:
    """Cutouts of noise events: the ring (and the rest) drawn from the unconditional
    distribution and kept with the chance its mean lets the event through, then the event
    pixel drawn from the tail beyond the threshold that ring sets."""
    half = c // 2
    n_ring = 4 * 2 * half
    mean = np.empty((c, c))
    for m in range(ev_i.shape[0]):
        i = ev_i[m]
        j = ev_j[m]
        for a in range(c):
            for b in range(c):
                mean[a, b] = dark_e + _halo(j - half + b, i - half + a, cx, cy, h_px, sx, sy,
                                            sz, halo_k, phi_min)
        lam = mean[half, half]
        lam_r = 0.0
        for a in range(c):
            for b in range(c):
                if a == 0 or b == 0 or a == c - 1 or b == c - 1:
                    lam_r += mean[a, b]
        lam_r /= n_ring
        mu = bias + lam_r / gain
        s_m = math.sqrt(((read_e * read_e + lam_r) / (gain * gain) + 1.0 / 12.0) / n_ring)
        # rings below 3.5 of their σ are kept for sure (a bias of their 2e-4 share)
        d_min = math.floor(_threshold_dn(mu - 3.5 * s_m, k_sigma, read_e, gain, bias)) + 1
        p_max = _tail(lam, read_e, (d_min - bias - 0.5) * gain)
        d = d_min
        for _try in range(10000):
            _digitise(mean, 0.0, full_well, read_e, 1.0 / gain, bias, adc_max, next_u64, state,
                      out[m])
            ring = _ring_mean(out[m], half, half, half)
            d = math.floor(_threshold_dn(ring, k_sigma, read_e, gain, bias)) + 1
            if p_max <= 0.0 or uniform53(next_u64, state) * p_max <= _tail(
                    lam, read_e, (max(d, d_min) - bias - 0.5) * gain):
                break
        v = _tail_draw(lam, read_e, (d - bias - 0.5) * gain, next_u64, state)
        code = min(float(max(math.floor(min(v, full_well + 8.0 * read_e) / gain + bias + 0.5),
                             d)), adc_max)
        out[m, half, half] = np.uint16(code)
        ring = _ring_mean(out[m], half, half, half)
        snr[m] = (code - ring) / _sigma_dn(ring, read_e, gain, bias)


@_jit
def _sparse_frame(boxes: np.ndarray, su: np.ndarray, sv: np.ndarray, se: np.ndarray,
                  sigma_psf: float, width: int, height: int, half: int, k: float, tile: int,
                  free: np.ndarray, p_tail: np.ndarray, h_tail: np.ndarray, cx: float,
                  cy: float, h_px: float, sx: float, sy: float, sz: float, halo_k: float,
                  phi_min: float, dark_e: float, full_well: float, read_e: float,
                  gain: float, bias: float, adc_max: float, gx: float, gy: float, gr: float,
                  next_u64: Any, state: int,
                  out_cut: np.ndarray, out_x0: np.ndarray, out_y0: np.ndarray,
                  out_snr: np.ndarray, counts: np.ndarray) -> None:
    """One flash frame's events: the windows rendered and searched, then the noise events
    of the rest. Writes up to len(out_cut) cutouts; counts = (window events, noise events,
    cutouts written)."""
    cap = out_cut.shape[0]
    c = 2 * half + 1
    n_out = 0
    n_win = 0
    for w in range(boxes.shape[0]):
        bx0, by0, bx1, by1 = boxes[w, 0], boxes[w, 1], boxes[w, 2], boxes[w, 3]
        # the window: the inner box and a ring's width around it, on the detector
        wx0 = max(bx0 - half, 0)
        wy0 = max(by0 - half, 0)
        wx1 = min(bx1 + half, width - 1)
        wy1 = min(by1 + half, height - 1)
        mean = np.empty((wy1 - wy0 + 1, wx1 - wx0 + 1))
        _window_mean(wx0, wy0, mean, su, sv, se, sigma_psf, cx, cy, h_px, sx, sy, sz, halo_k,
                     phi_min, dark_e)
        img = np.empty(mean.shape, np.uint16)
        _digitise(mean, 0.0, full_well, read_e, 1.0 / gain, bias, adc_max, next_u64, state,
                  img)
        n_in = (by1 - by0 + 1) * (bx1 - bx0 + 1)
        ev_i = np.empty(n_in, np.int64)
        ev_j = np.empty(n_in, np.int64)
        ev_s = np.empty(n_in)
        n = _find_events(img, wx0, wy0, by0 - wy0, by1 - wy0, bx0 - wx0, bx1 - wx0, width,
                         height, half, k, read_e, gain, bias, gx, gy, gr, ev_i, ev_j, ev_s)
        n_win += n
        for m in range(min(n, n_in)):
            if n_out >= cap:
                break
            ox = ev_j[m] - half
            oy = ev_i[m] - half
            for a in range(c):
                for b in range(c):
                    out_cut[n_out, a, b] = img[oy - wy0 + a, ox - wx0 + b]
            out_x0[n_out] = ox
            out_y0[n_out] = oy
            out_snr[n_out] = ev_s[m]
            n_out += 1
    room = cap - n_out
    ev_i = np.empty(max(room, 1), np.int64)
    ev_j = np.empty(max(room, 1), np.int64)
    n_noise = _stat_events(free, p_tail, h_tail, tile, width, height, half, boxes, gx, gy, gr,
                           next_u64, state, ev_i[:room], ev_j[:room])
    placed = min(n_noise, room)
    if placed > 0:
        _stat_cutouts(ev_i[:placed], ev_j[:placed], c, k, cx, cy, h_px, sx, sy, sz, halo_k,
                      phi_min, dark_e, full_well, read_e, gain, bias, adc_max, next_u64, state,
                      out_cut[n_out:n_out + placed], out_snr[n_out:n_out + placed])
        for m in range(placed):
            out_x0[n_out + m] = ev_j[m] - half
            out_y0[n_out + m] = ev_i[m] - half
    counts[0] = n_win
    counts[1] = n_noise
    counts[2] = n_out + placed


@_jit
def _truth_arrays(x: np.ndarray, y: np.ndarray, vis: np.ndarray, n_e: np.ndarray,
                  sigma_psf: float, cx: float, cy: float, h_px: float, sx: float, sy: float,
                  sz: float, halo_k: float, phi_min: float, dark_e: float, read_e: float,
                  gain: float, bias: float, k: float, gx: float, gy: float, gr: float,
                  peak: np.ndarray, noise: np.ndarray, excess: np.ndarray,
                  in_guard: np.ndarray) -> None:
    kk = 1.0 / (math.sqrt(2.0) * sigma_psf)
    for m in range(x.shape[0]):
        if not vis[m]:
            continue
        c = round(x[m])
        r = round(y[m])
        best = 0.0
        for i in range(r - 1, r + 2):
            for j in range(c - 1, c + 2):
                best = max(best, _pixel_fraction(x[m], kk, j - 0.5)
                           * _pixel_fraction(y[m], kk, i - 0.5))
        peak[m] = n_e[m] * best
        lam = dark_e + _halo(x[m], y[m], cx, cy, h_px, sx, sy, sz, halo_k, phi_min)
        noise[m] = math.sqrt(read_e * read_e + lam)
        d = math.floor(_threshold_dn(bias + lam / gain, k, read_e, gain, bias)) + 1
        excess[m] = (d - bias - 0.5) * gain - lam
        in_guard[m] = gr > 0.0 and (x[m] - gx) ** 2 + (y[m] - gy) ** 2 <= gr * gr


@_jit
def _project(d: np.ndarray, f: np.ndarray, cx: float, cy: float, h_px: float, width: int,
             height: int, cos_fov: float, scale: float, vis: np.ndarray, x: np.ndarray,
             y: np.ndarray, n_e: np.ndarray) -> int:
    """Where each source images (cx + h tan α, cy + h tan β) and its electrons
    (fluence · scale · cos θ) when in the field and on the detector; returns the number of
    malformed inputs (non-finite, zero-length direction, negative fluence)."""
    bad = 0
    for m in range(d.shape[0]):
        dx, dy, dz = d[m, 0], d[m, 1], d[m, 2]
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        vis[m] = False
        x[m] = math.nan
        y[m] = math.nan
        n_e[m] = 0.0
        if not (norm > 0.0 and math.isfinite(norm) and f[m] >= 0.0 and math.isfinite(f[m])):
            bad += 1
            continue
        z = dz / norm
        if z <= 0.0 or z < cos_fov:
            continue
        u = cx + h_px * dx / dz
        v = cy + h_px * dy / dz
        if -0.5 <= u <= width - 0.5 and -0.5 <= v <= height - 0.5:
            vis[m] = True
            x[m] = u
            y[m] = v
            n_e[m] = f[m] * scale * z
    return bad


@_jit
def _full_mean(mean_e: np.ndarray, cx: float, cy: float, h_px: float, sx: float, sy: float,
               sz: float, halo_k: float, phi_min: float, dark_e: float, sun_u: float,
               sun_v: float, sun_a: float, sun_e: float) -> None:
    """Mean electrons of the whole detector: dark, halo and the sun's core (a disk of
    radius sun_a px sampled 4 × 4 per pixel; it is saturated and inside the guard)."""
    rows, cols = mean_e.shape
    for i in range(rows):
        for j in range(cols):
            mean_e[i, j] = dark_e + _halo(j, i, cx, cy, h_px, sx, sy, sz, halo_k, phi_min)
    if sun_e > 0.0:
        r = max(sun_a, 0.5)
        dens = sun_e / (math.pi * r * r) / 16.0
        for i in range(max(0, math.floor(sun_v - r) - 1), min(rows, math.ceil(sun_v + r) + 2)):
            for j in range(max(0, math.floor(sun_u - r) - 1),
                           min(cols, math.ceil(sun_u + r) + 2)):
                for a in range(4):
                    for b in range(4):
                        dy = i - 0.375 + 0.25 * a - sun_v
                        dx = j - 0.375 + 0.25 * b - sun_u
                        if dx * dx + dy * dy <= r * r:
                            mean_e[i, j] += dens


# ---------------------------------------------------------------------------------------
# Python side
# ---------------------------------------------------------------------------------------


def tail_probability(mean_e: float, read_noise_e: float, threshold_e: float) -> float:
    """P(Poisson(mean_e) + N(0, read_noise_e²) ≥ threshold_e), saddle-point (≈ 1 %)."""
    if not (read_noise_e > 0.0 and mean_e >= 0.0):
        raise FlashConfigError("tail_probability: expected read noise > 0 and a mean ≥ 0")
    return float(_tail(float(mean_e), float(read_noise_e), float(threshold_e)))


@dataclass(frozen=True, slots=True)
class FlashBackground:
    """The flash frame's background for one sun geometry and exposure (e⁻, DN, px).

    Computed by :func:`flash_background` once per sun direction (the sail turns at most
    once a second) and reused for every flash frame until it changes. Per ``tile_px``
    tile: ``tile_bg_e`` its mean background (dark and halo), ``tile_free_px`` its pixels
    that can be events (outside the guard and the detector's margin), ``tile_p`` the chance
    that one of them is a noise event, ``tile_h`` = −n ln(1 − p) (a tile is free of noise
    events with chance e^(−h)).
    """

    sensor: SunSensorParams
    mode: FlashModeParams
    exposure_s: float
    threshold_sigma: float
    sun_visible: bool
    sun_x_px: float
    sun_y_px: float
    sun_dir_sensor: tuple[float, float, float]
    sun_electrons: float
    sun_radius_px: float
    halo_k_e: float
    phi_min_rad: float
    dark_e: float
    guard_radius_px: float
    tile_bg_e: np.ndarray
    tile_p: np.ndarray
    tile_free_px: np.ndarray
    tile_h: np.ndarray

    @property
    def expected_noise_events(self) -> float:
        """Mean number of noise events per frame with no windows (Σ free px × p)."""
        return float(np.sum(self.tile_free_px * self.tile_p))

    def halo_e(self, x_px: float, y_px: float) -> float:
        """Mean halo electrons in pixel (column x, row y)."""
        s = self.sensor
        sx, sy, sz = self.sun_dir_sensor
        return float(_halo(float(x_px), float(y_px), s.cx_px, s.cy_px,
                           s.mask_height_m / s.pitch_m, sx, sy, sz, self.halo_k_e,
                           self.phi_min_rad))

    def threshold_dn(self, background_e: float) -> int:
        """D: the least DN that is an event over a ring whose mean is exactly
        ``background_e`` electrons (the ring's own noise aside)."""
        s = self.sensor
        m = s.bias_dn + background_e / s.gain_e_per_dn
        f = float(_threshold_dn(m, self.threshold_sigma, s.read_noise_e, s.gain_e_per_dn,
                                s.bias_dn))
        return math.floor(f) + 1


def _check_detector(sensor: SunSensorParams) -> None:
    if sensor.read_noise_e < 1.0:
        raise FlashConfigError(
            f"SunSensorParams.read_noise_e = {sensor.read_noise_e!r}: the flash-mode noise "
            "statistics need read noise ≥ 1 e⁻")


def _saturation_radius_px(sun_e: float, a_px: float, sigma: float, halo_at_1px: float,
                          full_well: float) -> float:
    """Radius (px) out to which the sun's core and halo fill pixels past the full well."""
    area = math.pi * max(a_px, 0.5) ** 2

    def mean(r: float) -> float:
        core = sun_e / area * 0.5 * math.erfc((r - a_px) / (sigma * math.sqrt(2.0)))
        return core + halo_at_1px / max(r, 0.5) ** 2

    if mean(0.0) < full_well:
        return 0.0
    lo, hi = 0.0, 4096.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if mean(mid) >= full_well:
            lo = mid
        else:
            hi = mid
    return lo


def flash_background(
    sun_dir_sensor: np.ndarray | Sequence[float],
    sun_irradiance_w_m2: float,
    sun_angular_radius_rad: float,
    sensor: SunSensorParams,
    mode: FlashModeParams,
    exposure_s: float,
    threshold_sigma: float,
) -> FlashBackground:
    """The sun's glare, the guard and the noise-event statistics of flash frames.

    Args:
        sun_dir_sensor: direction to the sun in the sensor frame (any length).
        sun_irradiance_w_m2: the sun's irradiance at the sail (W/m², 1361 at 1 AU).
        sun_angular_radius_rad: the sun's angular radius (rad).
        sensor: the detector (the sun sensor's parameters).
        mode: the flash aperture and readout.
        exposure_s: the flash exposure (s); see :func:`flash_exposure_s`.
        threshold_sigma: k, events stand > k σ above their background (10^(dB/10)).
    """
    _check_detector(sensor)
    if not (math.isfinite(exposure_s) and 0.0 < exposure_s <= 10.0):
        raise FlashConfigError(f"exposure_s = {exposure_s!r}: expected 0 … 10 s")
    if not (math.isfinite(threshold_sigma) and threshold_sigma > 0.0):
        raise FlashConfigError(f"threshold_sigma = {threshold_sigma!r}: expected > 0")
    if not (math.isfinite(sun_irradiance_w_m2) and sun_irradiance_w_m2 >= 0.0):
        raise FlashConfigError(f"sun_irradiance_w_m2 = {sun_irradiance_w_m2!r}: expected ≥ 0")
    if not 0.0 <= sun_angular_radius_rad < 0.1:
        raise FlashConfigError(
            f"sun_angular_radius_rad = {sun_angular_radius_rad!r}: expected 0 … 0.1 rad")
    d = np.asarray(sun_dir_sensor, dtype=np.float64)
    norm = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
    if not (math.isfinite(norm) and norm > 0.0):
        raise FlashConfigError(f"sun_dir_sensor = {sun_dir_sensor!r}: expected a non-zero "
                               "3-vector")
    sx, sy, sz = (float(v) for v in d / norm)
    h_px = sensor.mask_height_m / sensor.pitch_m
    cos_fov = math.cos(math.radians(sensor.fov_deg))
    sun_u = sensor.cx_px + h_px * sx / sz if sz > 0.0 else math.nan
    sun_v = sensor.cy_px + h_px * sy / sz if sz > 0.0 else math.nan
    visible = bool(sz >= cos_fov and -0.5 <= sun_u <= sensor.width_px - 0.5
                   and -0.5 <= sun_v <= sensor.height_px - 0.5)
    t = float(exposure_s)
    sun_e = halo_k = a_px = guard = 0.0
    if visible and sun_irradiance_w_m2 > 0.0:
        in_band = mode.sun_in_band_w_m2 * sun_irradiance_w_m2 / _IRRADIANCE_1AU_W_M2
        sun_e = float(flash_electrons(in_band * t, sz, sensor, mode))
        halo_k = sun_e * mode.halo_coeff / (h_px * h_px)
        a_px = h_px * sun_angular_radius_rad / (sz * sz)  # radial semi-axis: the larger
        r_sat = _saturation_radius_px(sun_e, a_px, mode.psf_sigma_px, halo_k * h_px * h_px,
                                      sensor.full_well_e)
        guard = r_sat + mode.guard_px
    else:
        sun_u = sun_v = math.nan
    tile = mode.tile_px
    shape = (-(-sensor.height_px // tile), -(-sensor.width_px // tile))
    lam_e = np.empty(shape)
    p = np.empty(shape)
    free = np.empty(shape, np.int64)
    phi_min = max(sun_angular_radius_rad, 1.0 / h_px)
    dark_e = sensor.dark_current_e_s * t
    # The halo's curvature lifts a ring above its centre by ≈ 13 λ/r² (r px from the sun):
    # beyond 3 guard radii that is below 2 % of the noise, and the table serves.
    _tiles(int(sensor.width_px), int(sensor.height_px), int(tile), mode.cutout_px // 2,
           float(sensor.cx_px), float(sensor.cy_px), h_px, sx, sy, sz, halo_k, phi_min, dark_e,
           float(sensor.read_noise_e), float(sensor.gain_e_per_dn), float(sensor.bias_dn),
           float(threshold_sigma), 0.0 if math.isnan(sun_u) else sun_u,
           0.0 if math.isnan(sun_v) else sun_v, guard, 3.0 * guard + mode.tile_px, lam_e, p,
           free)
    return FlashBackground(
        sensor=sensor, mode=mode, exposure_s=t, threshold_sigma=float(threshold_sigma),
        sun_visible=visible, sun_x_px=sun_u, sun_y_px=sun_v, sun_dir_sensor=(sx, sy, sz),
        sun_electrons=sun_e, sun_radius_px=a_px, halo_k_e=halo_k, phi_min_rad=phi_min,
        dark_e=dark_e, guard_radius_px=guard, tile_bg_e=lam_e, tile_p=p, tile_free_px=free,
        tile_h=-free * np.log1p(-np.minimum(p, 1.0 - 1e-16)))


@dataclass(frozen=True, slots=True)
class FlashReadout:
    """One flash-mode exposure as the readout delivers it (what the device gets).

    ``cutouts`` (n, c, c) uint16 DN, each centred on an event, with corners
    (``cutout_x0`` column, ``cutout_y0`` row), highest SNR first; ``dropped`` events beyond
    ``max_cutouts``; the guard disk (``guard_x_px``, ``guard_y_px``, radius ``guard_r_px``,
    0 = none); the exposure and the threshold k it was read out with.
    """

    exposure_s: float
    threshold_sigma: float
    cutouts: np.ndarray
    cutout_x0: np.ndarray
    cutout_y0: np.ndarray
    dropped: int
    guard_x_px: float
    guard_y_px: float
    guard_r_px: float


@dataclass(frozen=True, slots=True)
class FlashTruth:
    """The truth sidecar of a flash frame (never shown to the device).

    Per input source (arrays of length N): ``visible`` (in the field and on the detector),
    ``spot_x_px``/``spot_y_px`` (column/row where cx + h tan α / p puts it; NaN when not
    visible), ``electrons`` (mean signal), ``peak_e`` (mean signal of its brightest pixel),
    ``noise_e`` (pixel noise σ of the background there), ``excess_e`` (charge above the
    background its brightest pixel needs to be an event, the ring's noise aside),
    ``in_guard``. Frame: ``window_events`` and ``noise_events`` (before the readout's cap),
    the sun's image and the guard radius.
    """

    visible: np.ndarray
    spot_x_px: np.ndarray
    spot_y_px: np.ndarray
    electrons: np.ndarray
    peak_e: np.ndarray
    noise_e: np.ndarray
    excess_e: np.ndarray
    in_guard: np.ndarray
    window_events: int
    noise_events: int
    sun_x_px: float
    sun_y_px: float
    guard_radius_px: float


def _spots(dirs_sensor: np.ndarray, fluence_j_m2: np.ndarray, bg: FlashBackground
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    s, mode = bg.sensor, bg.mode
    d = np.ascontiguousarray(dirs_sensor, dtype=np.float64).reshape(-1, 3)
    f = np.ascontiguousarray(fluence_j_m2, dtype=np.float64).reshape(-1)
    if d.shape[0] != f.shape[0]:
        raise FlashConfigError(
            f"{d.shape[0]} directions for {f.shape[0]} fluences: expected (N, 3) and (N,)")
    n = d.shape[0]
    vis = np.empty(n, np.bool_)
    x, y, n_e = np.empty(n), np.empty(n), np.empty(n)
    bad = _project(d, f, float(s.cx_px), float(s.cy_px), s.mask_height_m / s.pitch_m,
                   int(s.width_px), int(s.height_px), math.cos(math.radians(s.fov_deg)),
                   mode.lens_area_m2 * mode.band_transmission * s.qe / s.photon_energy_j,
                   vis, x, y, n_e)
    if bad:
        raise FlashConfigError(f"{bad} of {n} sources have a non-finite or zero-length "
                               "direction or a fluence that is not finite and ≥ 0 J/m²")
    return vis, x, y, n_e


def _windows(x: np.ndarray, y: np.ndarray, n_e: np.ndarray, bg: FlashBackground
             ) -> list[tuple[int, int, int, int]]:
    """Inner boxes (x0, y0, x1, y1), inclusive, of the spots; close ones merged."""
    s, mode = bg.sensor, bg.mode
    reach = max(3, math.ceil(4.0 * mode.psf_sigma_px) + 1)
    margin = mode.cutout_px // 2
    boxes = []
    for xi, yi, ni in zip(x, y, n_e, strict=True):
        if ni > 0.0:
            c, r = round(float(xi)), round(float(yi))
            boxes.append([max(c - reach, 0), max(r - reach, 0),
                          min(c + reach, s.width_px - 1), min(r + reach, s.height_px - 1)])
    merged = True
    while merged and len(boxes) > 1:
        merged = False
        for a in range(len(boxes)):
            for b in range(a + 1, len(boxes)):
                p, q = boxes[a], boxes[b]
                # closer than a ring: one window, so that no ring straddles two
                if (p[0] <= q[2] + 2 * margin and q[0] <= p[2] + 2 * margin
                        and p[1] <= q[3] + 2 * margin and q[1] <= p[3] + 2 * margin):
                    boxes[a] = [min(p[0], q[0]), min(p[1], q[1]), max(p[2], q[2]),
                                max(p[3], q[3])]
                    del boxes[b]
                    merged = True
                    break
            if merged:
                break
    return [(b[0], b[1], b[2], b[3]) for b in boxes]


def _args(bg: FlashBackground) -> tuple[float, float, float, float, float, float, float, float]:
    s = bg.sensor
    sx, sy, sz = bg.sun_dir_sensor
    return (float(s.cx_px), float(s.cy_px), s.mask_height_m / s.pitch_m, sx, sy, sz,
            bg.halo_k_e, bg.phi_min_rad)


def _guard(bg: FlashBackground) -> tuple[float, float, float]:
    if bg.guard_radius_px <= 0.0:
        return 0.0, 0.0, 0.0
    return bg.sun_x_px, bg.sun_y_px, bg.guard_radius_px


def _truth(bg: FlashBackground, vis: np.ndarray, x: np.ndarray, y: np.ndarray,
           n_e: np.ndarray, window_events: int, noise_events: int) -> FlashTruth:
    s = bg.sensor
    n = len(n_e)
    peak, noise, excess = np.zeros(n), np.full(n, np.nan), np.full(n, np.nan)
    in_guard = np.zeros(n, np.bool_)
    cx, cy, h_px, sx, sy, sz, halo_k, phi_min = _args(bg)
    read_e, gain, bias, _ = _detector_args(s)
    gx, gy, gr = _guard(bg)
    _truth_arrays(x, y, vis, n_e, float(bg.mode.psf_sigma_px), cx, cy, h_px, sx, sy, sz,
                  halo_k, phi_min, bg.dark_e, read_e, gain, bias, bg.threshold_sigma, gx, gy,
                  gr, peak, noise, excess, in_guard)
    return FlashTruth(visible=vis, spot_x_px=x, spot_y_px=y, electrons=n_e, peak_e=peak,
                      noise_e=noise, excess_e=excess, in_guard=in_guard,
                      window_events=window_events, noise_events=noise_events,
                      sun_x_px=bg.sun_x_px, sun_y_px=bg.sun_y_px,
                      guard_radius_px=bg.guard_radius_px)


def _readout(bg: FlashBackground, cut: np.ndarray, x0: np.ndarray, y0: np.ndarray,
             snr: np.ndarray, n_total: int) -> FlashReadout:
    order = np.argsort(-snr, kind="stable")[: bg.mode.max_cutouts]
    gx, gy, gr = _guard(bg)
    return FlashReadout(
        exposure_s=bg.exposure_s, threshold_sigma=bg.threshold_sigma,
        cutouts=np.ascontiguousarray(cut[order]), cutout_x0=x0[order].astype(np.int32),
        cutout_y0=y0[order].astype(np.int32), dropped=max(0, n_total - len(order)),
        guard_x_px=gx, guard_y_px=gy, guard_r_px=gr)


def _detector_args(s: SunSensorParams) -> tuple[float, float, float, float]:
    return float(s.read_noise_e), float(s.gain_e_per_dn), float(s.bias_dn), float(s.adc_max_dn)


def render_flash_frame(
    dirs_sensor: np.ndarray | Sequence[Sequence[float]],
    fluence_j_m2: np.ndarray | Sequence[float],
    background: FlashBackground,
    rng: np.random.Generator,
) -> tuple[FlashReadout, FlashTruth]:
    """Render one flash-mode exposure: the readout the device gets and its truth.

    Args:
        dirs_sensor: (N, 3) directions of the point sources (LEDs) in the sensor frame.
        fluence_j_m2: (N,) each source's fluence at the aperture over the exposure (J/m²,
            ∫ irradiance dt normal to the line of sight; see :class:`SeenFlash`).
        background: the frame's background (:func:`flash_background`): sun, halo,
            exposure, threshold.
        rng: the only source of randomness.

    Returns:
        The readout (event cutouts) and the truth sidecar.
    """
    bg = background
    s, mode = bg.sensor, bg.mode
    vis, x, y, n_e = _spots(np.asarray(dirs_sensor, dtype=np.float64),
                            np.asarray(fluence_j_m2, dtype=np.float64), bg)
    boxes = np.array(_windows(x, y, n_e, bg), dtype=np.int64).reshape(-1, 4)
    cx, cy, h_px, sx, sy, sz, halo_k, phi_min = _args(bg)
    gx, gy, gr = _guard(bg)
    read_e, gain, bias, adc_max = _detector_args(s)
    c = mode.cutout_px
    cap = 4 * mode.max_cutouts
    cut = np.empty((cap, c, c), np.uint16)
    x0 = np.empty(cap, np.int64)
    y0 = np.empty(cap, np.int64)
    snr = np.empty(cap)
    counts = np.zeros(3, np.int64)
    lit = n_e > 0.0
    bits = rng.bit_generator.ctypes
    _sparse_frame(boxes, np.ascontiguousarray(x[lit]), np.ascontiguousarray(y[lit]),
                  np.ascontiguousarray(n_e[lit]), float(mode.psf_sigma_px), int(s.width_px),
                  int(s.height_px), c // 2, bg.threshold_sigma, mode.tile_px, bg.tile_free_px,
                  bg.tile_p, bg.tile_h, cx, cy, h_px, sx, sy, sz, halo_k, phi_min, bg.dark_e,
                  float(s.full_well_e), read_e, gain, bias, adc_max, gx, gy, gr,
                  bits.next_uint64, bits.state_address, cut, x0, y0, snr, counts)
    n_win, n_noise, n_out = (int(v) for v in counts)
    readout = _readout(bg, cut[:n_out], x0[:n_out], y0[:n_out], snr[:n_out], n_win + n_noise)
    return readout, _truth(bg, vis, x, y, n_e, n_win, n_noise)


def render_flash_full_frame(
    dirs_sensor: np.ndarray | Sequence[Sequence[float]],
    fluence_j_m2: np.ndarray | Sequence[float],
    background: FlashBackground,
    rng: np.random.Generator,
) -> tuple[np.ndarray, FlashReadout, FlashTruth]:
    """The same exposure with every pixel rendered (≈ 70 ms): (image, readout, truth).

    The reference for :func:`render_flash_frame`'s statistics, and the image for users
    (uint16 DN, height × width). Arguments as :func:`render_flash_frame`; every event is
    a window event here.
    """
    bg = background
    s, mode = bg.sensor, bg.mode
    vis, x, y, n_e = _spots(np.asarray(dirs_sensor, dtype=np.float64),
                            np.asarray(fluence_j_m2, dtype=np.float64), bg)
    cx, cy, h_px, sx, sy, sz, halo_k, phi_min = _args(bg)
    gx, gy, gr = _guard(bg)
    read_e, gain, bias, adc_max = _detector_args(s)
    mean = np.empty((s.height_px, s.width_px))
    _full_mean(mean, cx, cy, h_px, sx, sy, sz, halo_k, phi_min, bg.dark_e,
               bg.sun_x_px if bg.sun_visible else 0.0, bg.sun_y_px if bg.sun_visible else 0.0,
               bg.sun_radius_px, bg.sun_electrons if bg.sun_visible else 0.0)
    lit = n_e > 0.0
    spots = np.zeros_like(mean)
    _window_mean(0, 0, spots, np.ascontiguousarray(x[lit]), np.ascontiguousarray(y[lit]),
                 np.ascontiguousarray(n_e[lit]), float(mode.psf_sigma_px), cx, cy, h_px, sx,
                 sy, sz, 0.0, phi_min, 0.0)
    mean += spots
    img = np.empty(mean.shape, np.uint16)
    bits = rng.bit_generator.ctypes
    _digitise(mean, 0.0, float(s.full_well_e), read_e, 1.0 / gain, bias, adc_max,
              bits.next_uint64, bits.state_address, img)
    cap = 1 << 16
    ev_i = np.empty(cap, np.int64)
    ev_j = np.empty(cap, np.int64)
    ev_s = np.empty(cap)
    half, c = mode.cutout_px // 2, mode.cutout_px
    n = _find_events(img, 0, 0, 0, s.height_px - 1, 0, s.width_px - 1, int(s.width_px),
                     int(s.height_px), half, bg.threshold_sigma, read_e, gain, bias, gx, gy,
                     gr, ev_i, ev_j, ev_s)
    m = min(n, cap)
    ox = ev_j[:m] - half
    oy = ev_i[:m] - half
    cut = np.empty((m, c, c), np.uint16)
    for q in range(m):
        cut[q] = img[oy[q]:oy[q] + c, ox[q]:ox[q] + c]
    readout = _readout(bg, cut, ox, oy, ev_s[:m], n)
    return img, readout, _truth(bg, vis, x, y, n_e, n, 0)


def render_seen_flashes(
    flashes: Sequence[SeenFlash], background: FlashBackground, rng: np.random.Generator
) -> tuple[FlashReadout, FlashTruth]:
    """:func:`render_flash_frame` for the optical channel's output (one exposure)."""
    dirs = np.array([f.direction_sensor for f in flashes], dtype=np.float64).reshape(-1, 3)
    fluence = np.array([f.fluence_j_m2 for f in flashes], dtype=np.float64)
    return render_flash_frame(dirs, fluence, background, rng)


def flash_image_message(readout: FlashReadout, sim_time_ns: int,
                        cls: type[FlashImage] = FlashImage) -> FlashImage:
    """The readout as the zenoh message to the sun-sensor device (exposure start
    ``sim_time_ns``); ``cls`` :class:`~envsim.messages_optical.BackFlashImage` for the
    sensor's back head."""
    return cls.from_arrays(
        sim_time_ns, round(readout.exposure_s * 1e9), readout.threshold_sigma,
        readout.cutouts, readout.cutout_x0, readout.cutout_y0, readout.dropped,
        (readout.guard_x_px, readout.guard_y_px, readout.guard_r_px),
        cutout_px=readout.cutouts.shape[1] if readout.cutouts.ndim == 3 else 7)


def detection_probability(electrons: float, x_px: float, y_px: float,
                          background: FlashBackground) -> float:
    """Chance that a spot of ``electrons`` at (column x, row y) makes an event:
    1 − Π (1 − P(pixel ≥ its threshold)) over its pixels, each pixel's threshold set by
    its ring (ring noise included; the ring's share of the spot's wings neglected)."""
    bg = background
    s, mode = bg.sensor, bg.mode
    read_e, gain, bias, _ = _detector_args(s)
    k = 1.0 / (math.sqrt(2.0) * mode.psf_sigma_px)
    n_ring = 8 * (mode.cutout_px // 2)
    miss = 1.0
    c, r = round(x_px), round(y_px)
    for i in range(r - 2, r + 3):
        fy = float(_pixel_fraction(y_px, k, i - 0.5))
        for j in range(c - 2, c + 3):
            lam_b = bg.dark_e + bg.halo_e(j, i)
            lam = lam_b + electrons * fy * float(_pixel_fraction(x_px, k, j - 0.5))
            miss *= 1.0 - float(_event_prob(lam, lam_b, n_ring, bg.threshold_sigma, read_e,
                                            gain, bias))
    return 1.0 - miss


def detection_range_m(intensity_w_sr: float, background: FlashBackground,
                      probability: float = 0.5, incidence_deg: float = 0.0,
                      azimuth_deg: float = 0.0) -> float:
    """Distance (m) at which an LED of ``intensity_w_sr`` towards the receiver, lit through
    the whole exposure, is detected with ``probability``, averaged over where its spot
    falls within a pixel, at ``incidence_deg`` off the boresight towards ``azimuth_deg``
    (0 = +x)."""
    bg = background
    s = bg.sensor
    cos_i = math.cos(math.radians(incidence_deg))
    h_px = s.mask_height_m / s.pitch_m
    tan_i = math.tan(math.radians(incidence_deg))
    x0 = s.cx_px + h_px * tan_i * math.cos(math.radians(azimuth_deg))
    y0 = s.cy_px + h_px * tan_i * math.sin(math.radians(azimuth_deg))
    phases = [(a / 4.0 - 0.375, b / 4.0 - 0.375) for a in range(4) for b in range(4)]

    def p_mean(d: float) -> float:
        n_e = float(flash_electrons(intensity_w_sr / d**2 * bg.exposure_s, cos_i, s, bg.mode))
        return sum(detection_probability(n_e, round(x0) + px, round(y0) + py, bg)
                   for px, py in phases) / len(phases)

    lo, hi = 1.0, 1e7
    for _ in range(50):
        mid = math.sqrt(lo * hi)
        if p_mean(mid) >= probability:
            lo = mid
        else:
            hi = mid
    return lo
