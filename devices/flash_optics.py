"""The sun-sensor CCD's on-board flash detection (SUN_AND_FLASH mode) and its flash record.

In flash frames the sensor looks through its flash lens (1 mm, f = mask height, narrow-band
filter; envsim's ``envsim.render.flashes`` describes the optics) and its readout sends only
events: 7 × 7 cutouts of DN centred on every pixel that stands more than k σ above the mean
of the ring of pixels around it (k = 10^(FlashMinSnr_dB / 10)). The device knows only its
datasheet (the optics and electronics as calibrated) and what the readout sends.

Algorithm (:func:`detect_flashes`), per cutout:

1. Background: the mean m of the cutout's border ring (24 px), the readout's own level;
   the pixel noise from the datasheet's noise model at that level,
   σ = √(σ_read² + (m − bias) g) e⁻.
2. Centroid: a windowed centre of mass of the background-subtracted pixels within
   ``centroid_radius_px`` (2 px) of the estimate, three passes from the event pixel. With
   the spot's σ of 0.7 px the window holds 99.9 % of its light and adds the read noise of
   13 pixels only.
3. Signal: the sum S of the background-subtracted pixels inside the ring (5 × 5), divided
   by the share of the spot that sum holds for a Gaussian PSF of the datasheet's σ at the
   centroid (less the 25/24 of its share that the ring's mean took away): an aperture
   correction of 0.2 … 0.8 %. A spot with saturated pixels is fitted instead: the PSF's
   centre (searched over ± 0.6 px of the saturated plateau's centre, then ± 0.06 px),
   flux and background, by weighted least squares over the cutout's unsaturated pixels
   (ring included: a bright spot's wings reach it). That extends the calibrated irradiance
   some 100 × above saturation.
4. Bearing: tan α = (x − cx) p / h, tan β = (y − cy) p / h (ICD sensor frame), and the
   irradiance at the aperture, normal to the line of sight:
   E = N E_ph / (A T cos θ t QE), cos θ = 1/√(1 + tan²α + tan²β).
5. Events within ``merge_px`` of a brighter one are the same flash (a second local maximum
   in its spot) and are merged into it. The ``max_flashes`` (15, the ICD's FlashCount)
   brightest are reported.

Distance from calibrated intensity: an LED of known on-axis radiant intensity I (W/sr)
seen at irradiance E is at sqrt(I/E) (ICD) — if the sender faces the receiver; off its
axis by ψ it sends I cosⁿψ, and the range is overestimated by 1/√(cosⁿψ).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import can
import numpy as np
from numba import njit

from devices import DeviceError
from devices.node import NS, DeviceNode, SailClockModel

__all__ = [
    "FlashDatasheet",
    "FlashDatasheetError",
    "FlashDetection",
    "FlashFrameResult",
    "FlashImageLike",
    "FlashTiming",
    "detect_flash_image",
    "detect_flashes",
    "flash_record",
    "flash_timing",
    "range_from_irradiance_m",
    "sim_ns_at_sail",
    "threshold_sigma",
]

_jit = njit(cache=True, error_model="numpy", boundscheck=False, nogil=True)
FLASH_COUNT_MAX = 15  # SUN_FlashFrame.FlashCount is 4 bits; FlashIndex 0 … 14
_ANGLE_LIMIT_DEG = 60.0
_DB_RANGE = (-250.0, 50.0)


class FlashDatasheetError(DeviceError, ValueError):
    """A flash datasheet value or input is out of range; the message says what is expected."""


@dataclass(frozen=True, slots=True)
class FlashDatasheet:
    """What the device knows of its flash channel (calibrated) and how it processes it.

    Lengths in metres, charges in electrons, times in seconds. Defaults are the flight
    unit as built (envsim's ``SunSensorParams`` and ``FlashModeParams``); a calibration
    error is a datasheet that differs from the hardware.
    """

    pitch_m: float = 5.5e-6
    mask_height_m: float = 2.0e-3
    cx_px: float = 647.5
    cy_px: float = 647.5
    lens_diameter_m: float = 1.0e-3
    band_transmission: float = 0.8
    qe: float = 0.5
    photon_energy_j: float = 3.6e-19
    read_noise_e: float = 10.0
    gain_e_per_dn: float = 5.0
    bias_dn: int = 64
    full_well_e: float = 20000.0
    bit_depth: int = 12
    psf_sigma_px: float = 0.7
    dead_time_s: float = 1e-3
    max_exposure_s: float = 0.065535
    # processing
    centroid_radius_px: float = 2.0
    merge_px: float = 2.5
    max_flashes: int = FLASH_COUNT_MAX

    def __post_init__(self) -> None:
        positive = ("pitch_m", "mask_height_m", "lens_diameter_m", "band_transmission", "qe",
                    "photon_energy_j", "read_noise_e", "gain_e_per_dn", "full_well_e",
                    "psf_sigma_px", "max_exposure_s", "centroid_radius_px")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise FlashDatasheetError(f"FlashDatasheet.{name} = {value!r}: expected > 0")
        for name in ("merge_px", "dead_time_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise FlashDatasheetError(f"FlashDatasheet.{name} = {value!r}: expected ≥ 0")
        if not 1 <= self.max_flashes <= FLASH_COUNT_MAX:
            raise FlashDatasheetError(
                f"FlashDatasheet.max_flashes = {self.max_flashes!r}: expected 1 … 15 "
                "(SUN_FlashFrame.FlashCount)")
        if not 1 <= self.bit_depth <= 16:
            raise FlashDatasheetError(
                f"FlashDatasheet.bit_depth = {self.bit_depth!r}: expected 1 … 16")

    @property
    def lens_area_m2(self) -> float:
        """Collecting area of the flash lens (m²)."""
        return math.pi * (0.5 * self.lens_diameter_m) ** 2

    @property
    def saturation_dn(self) -> float:
        """Lowest code counted as saturated (DN): the full well or the ADC's top code, less
        four read-noise σ."""
        full = self.bias_dn + self.full_well_e / self.gain_e_per_dn
        return min(float(2**self.bit_depth - 1), full - 4.0 * self.read_noise_e
                   / self.gain_e_per_dn)


@dataclass(frozen=True, slots=True)
class FlashDetection:
    """One detected flash, ICD sensor frame (tan α = x/z, tan β = y/z).

    ``irradiance_w_m2`` is calibrated, at the aperture, normal to the line of sight;
    ``snr`` the event pixel's (charge above the ring's mean over the pixel noise);
    ``signal_e`` the spot's charge after the aperture correction; ``saturated`` when some
    of its pixels were (its flux then comes from the others).
    """

    alpha_rad: float
    beta_rad: float
    irradiance_w_m2: float
    snr: float
    signal_e: float
    centroid_x_px: float
    centroid_y_px: float
    saturated: bool

    @property
    def irradiance_dbw_m2(self) -> float:
        """10 · log10(E / 1 W/m²), the ICD's unit (−inf for no light)."""
        return 10.0 * math.log10(self.irradiance_w_m2) if self.irradiance_w_m2 > 0 else -math.inf

    def range_m(self, intensity_w_sr: float) -> float:
        """Distance (m) to an LED of on-axis radiant intensity ``intensity_w_sr`` that faces
        the receiver: sqrt(I / E)."""
        return range_from_irradiance_m(intensity_w_sr, self.irradiance_w_m2)


@dataclass(frozen=True, slots=True)
class FlashFrameResult:
    """What one flash frame held: the flashes (brightest first, at most ``max_flashes``),
    the events the readout sent, those merged into a brighter one, and those not reported
    (dropped by the readout, or beyond ``max_flashes``)."""

    exposure_s: float
    flashes: tuple[FlashDetection, ...]
    events: int
    merged: int
    dropped: int


class FlashImageLike(Protocol):
    """What :func:`detect_flash_image` needs (``envsim.wire.FlashImage`` has it)."""

    @property
    def sim_time_ns(self) -> int: ...
    @property
    def exposure_ns(self) -> int: ...
    @property
    def dropped(self) -> int: ...
    def cutouts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def range_from_irradiance_m(intensity_w_sr: float, irradiance_w_m2: float) -> float:
    """Distance (m) from an LED of known intensity I (W/sr) seen at E (W/m²): sqrt(I/E)."""
    if not (intensity_w_sr > 0.0 and irradiance_w_m2 > 0.0):
        raise FlashDatasheetError(
            f"range needs I > 0 and E > 0, got I = {intensity_w_sr!r} W/sr, "
            f"E = {irradiance_w_m2!r} W/m²")
    return math.sqrt(intensity_w_sr / irradiance_w_m2)


def threshold_sigma(flash_min_snr_db: float) -> float:
    """The readout's threshold k from SUN_ConfigCmd.FlashMinSnr_dB: 10^(dB/10)."""
    if not (math.isfinite(flash_min_snr_db) and 0.0 <= flash_min_snr_db <= 63.75):
        raise FlashDatasheetError(
            f"FlashMinSnr_dB = {flash_min_snr_db!r}: expected 0 … 63.75 dB")
    return float(10.0 ** (flash_min_snr_db / 10.0))


# ---------------------------------------------------------------------------------------
# Compiled kernel
# ---------------------------------------------------------------------------------------


@_jit
def _share(c: float, k: float, lo: float, hi: float) -> float:
    # ∫ over [lo, hi] of a unit Gaussian centred on c; k = 1 / (√2 σ)
    return 0.5 * (math.erf((hi - c) * k) - math.erf((lo - c) * k))


@_jit
def _chi2(e: np.ndarray, ok: np.ndarray, wt: np.ndarray, x: float, y: float, kk: float
          ) -> tuple[float, float, float]:
    """Weighted least squares of e = b + N w(x, y) over the pixels marked ok: (χ², N, b)."""
    c = e.shape[0]
    wx = np.empty(c)
    wy = np.empty(c)
    for q in range(c):
        wx[q] = _share(x, kk, q - 0.5, q + 0.5)
        wy[q] = _share(y, kk, q - 0.5, q + 0.5)
    s1 = sw = sww = se = swe = 0.0
    for a in range(c):
        for b in range(c):
            if ok[a, b]:
                w = wy[a] * wx[b]
                g = wt[a, b]
                s1 += g
                sw += g * w
                sww += g * w * w
                se += g * e[a, b]
                swe += g * w * e[a, b]
    det = s1 * sww - sw * sw
    if det <= 0.0:
        return math.inf, 0.0, 0.0
    n = (s1 * swe - sw * se) / det
    b0 = (se - n * sw) / s1
    chi = 0.0
    for a in range(c):
        for b in range(c):
            if ok[a, b]:
                r = e[a, b] - b0 - n * wy[a] * wx[b]
                chi += wt[a, b] * r * r
    return chi, n, b0


@_jit
def _fit_saturated(cut: np.ndarray, read_e: float, gain: float, bias: float, sat_dn: float,
                   kk: float) -> tuple[float, float, float]:
    """(x, y, N) of a saturated spot: a grid search of the PSF's centre around the
    plateau's centre, coarse then fine, with flux and background solved at each point."""
    c = cut.shape[0]
    e = np.empty((c, c))
    ok = np.zeros((c, c), np.bool_)
    wt = np.empty((c, c))
    xs = ys = 0.0
    n_sat = 0
    for a in range(c):
        for b in range(c):
            e[a, b] = (cut[a, b] - bias) * gain
            if cut[a, b] >= sat_dn:
                xs += b
                ys += a
                n_sat += 1
            else:
                ok[a, b] = True
            wt[a, b] = 1.0 / (read_e * read_e + max(e[a, b], 0.0))
    x0 = xs / n_sat
    y0 = ys / n_sat
    best = (math.inf, x0, y0, 0.0)
    for step in (0.06, 0.006):
        cx, cy = best[1], best[2]
        for i in range(-10, 11):
            for j in range(-10, 11):
                x = cx + j * step
                y = cy + i * step
                chi, n, _ = _chi2(e, ok, wt, x, y, kk)
                if chi < best[0]:
                    best = (chi, x, y, n)
    return best[1], best[2], best[3]


@_jit
def _measure(cut: np.ndarray, read_e: float, gain: float, bias: float, sat_dn: float,
             sigma_psf: float, r_c: float, out: np.ndarray) -> None:
    """Per cutout: (x, y in cutout px, N e⁻, peak SNR, saturated) into out[m, 0:5]."""
    n, c, _ = cut.shape
    h = c // 2
    kk = 1.0 / (math.sqrt(2.0) * sigma_psf)
    n_ring = 8 * h
    v = np.empty((c, c))
    for m in range(n):
        ring = 0.0
        sat = False
        for a in range(c):
            for b in range(c):
                if cut[m, a, b] >= sat_dn:
                    sat = True
                if a == 0 or b == 0 or a == c - 1 or b == c - 1:
                    ring += cut[m, a, b]
        ring /= n_ring
        sd_e = math.sqrt(read_e * read_e + max(ring - bias, 0.0) * gain)
        for a in range(c):
            for b in range(c):
                v[a, b] = (cut[m, a, b] - ring) * gain
        # windowed centre of mass, three passes from the event pixel
        xc = float(h)
        yc = float(h)
        for _ in range(3):
            s0 = 0.0
            sx = 0.0
            sy = 0.0
            for a in range(1, c - 1):
                for b in range(1, c - 1):
                    if (b - xc) ** 2 + (a - yc) ** 2 <= r_c * r_c:
                        s0 += v[a, b]
                        sx += v[a, b] * b
                        sy += v[a, b] * a
            if s0 <= 0.0:
                break
            xc = min(max(sx / s0, 1.0), c - 2.0)
            yc = min(max(sy / s0, 1.0), c - 2.0)
        if sat:
            xs, ys, n_fit = _fit_saturated(cut[m], read_e, gain, bias, sat_dn, kk)
            out[m, 0] = xs
            out[m, 1] = ys
            out[m, 2] = n_fit
            out[m, 3] = v[h, h] / sd_e
            out[m, 4] = 1.0
            continue
        # the PSF's shares: inside the ring (c − 2)², in the ring, and per inner pixel
        f_in = _share(xc, kk, 0.5, c - 1.5) * _share(yc, kk, 0.5, c - 1.5)
        f_all = _share(xc, kk, -0.5, c - 0.5) * _share(yc, kk, -0.5, c - 0.5)
        w_ring = (f_all - f_in) / n_ring
        num = 0.0
        for a in range(1, c - 1):
            for b in range(1, c - 1):
                num += v[a, b]
        den = f_in - (c - 2) ** 2 * w_ring
        signal = num / den if den > 1e-6 else num
        out[m, 0] = xc
        out[m, 1] = yc
        out[m, 2] = signal
        out[m, 3] = v[h, h] / sd_e
        out[m, 4] = 0.0


# ---------------------------------------------------------------------------------------
# Python side
# ---------------------------------------------------------------------------------------


def detect_flashes(
    cutouts: np.ndarray,
    cutout_x0: np.ndarray,
    cutout_y0: np.ndarray,
    datasheet: FlashDatasheet,
    *,
    exposure_s: float,
    dropped: int = 0,
) -> FlashFrameResult:
    """Detected flashes of one flash frame, from its readout's event cutouts.

    Args:
        cutouts: (n, c, c) DN, each centred on an event (c odd, ≥ 5).
        cutout_x0, cutout_y0: (n,) detector column and row of each cutout's corner.
        datasheet: the device's calibration and processing settings.
        exposure_s: the frame's exposure (s).
        dropped: events the readout could not send (counted as not reported).
    """
    cut = np.asarray(cutouts)
    n = cut.shape[0] if cut.ndim == 3 else 0
    if cut.ndim != 3 or (n and (cut.shape[1] != cut.shape[2] or cut.shape[1] < 5
                                or cut.shape[1] % 2 == 0)):
        raise FlashDatasheetError(
            f"cutouts of shape {cut.shape}: expected (n, c, c) with c odd and ≥ 5")
    if not (math.isfinite(exposure_s) and exposure_s > 0.0):
        raise FlashDatasheetError(f"exposure_s = {exposure_s!r}: expected > 0 s")
    x0 = np.asarray(cutout_x0, dtype=np.float64).reshape(-1)
    y0 = np.asarray(cutout_y0, dtype=np.float64).reshape(-1)
    if len(x0) != n or len(y0) != n:
        raise FlashDatasheetError(f"{n} cutouts but {len(x0)} and {len(y0)} corners")
    ds = datasheet
    out = np.zeros((n, 5))
    if n:
        _measure(np.ascontiguousarray(cut, dtype=np.uint16), float(ds.read_noise_e),
                 float(ds.gain_e_per_dn), float(ds.bias_dn), float(ds.saturation_dn),
                 float(ds.psf_sigma_px), float(ds.centroid_radius_px), out)
    col = x0 + out[:, 0]
    row = y0 + out[:, 1]
    order = np.argsort(-out[:, 2], kind="stable")
    kept: list[int] = []
    merged = 0
    for m in order:
        if any((col[m] - col[q]) ** 2 + (row[m] - row[q]) ** 2 <= ds.merge_px**2 for q in kept):
            merged += 1
        else:
            kept.append(int(m))
    scale = ds.pitch_m / ds.mask_height_m
    per_e = ds.photon_energy_j / (ds.lens_area_m2 * ds.band_transmission * exposure_s * ds.qe)
    flashes = []
    for m in kept[: ds.max_flashes]:
        ta = (col[m] - ds.cx_px) * scale
        tb = (row[m] - ds.cy_px) * scale
        cos_inc = 1.0 / math.sqrt(1.0 + ta * ta + tb * tb)
        signal = float(out[m, 2])
        flashes.append(FlashDetection(
            alpha_rad=math.atan(ta), beta_rad=math.atan(tb),
            irradiance_w_m2=max(signal, 0.0) * per_e / cos_inc, snr=float(out[m, 3]),
            signal_e=signal, centroid_x_px=float(col[m]), centroid_y_px=float(row[m]),
            saturated=bool(out[m, 4])))
    return FlashFrameResult(exposure_s=float(exposure_s), flashes=tuple(flashes), events=n,
                            merged=merged,
                            dropped=int(dropped) + max(0, len(kept) - ds.max_flashes))


def detect_flash_image(image: FlashImageLike, datasheet: FlashDatasheet) -> FlashFrameResult:
    """:func:`detect_flashes` on a readout message (``envsim.wire.FlashImage``)."""
    cut, x0, y0 = image.cutouts()
    return detect_flashes(cut, x0, y0, datasheet, exposure_s=image.exposure_ns * 1e-9,
                          dropped=image.dropped)


def _clamp(x: float, lo: float, hi: float) -> float:
    return max(lo, min(hi, x)) if math.isfinite(x) else (lo if x < 0 else hi)


def flash_record(node: DeviceNode, result: FlashFrameResult,
                 frame_time_sail_ns: int, face: int = 0) -> list[can.Message]:
    """The ICD's flash record of one CCD frame: SUN_FlashFrame, then FlashCount × SUN_Flash
    (FlashIndex 0 … FlashCount − 1), all with the header's Counter; ``face`` 1: the back
    head's, SUN_BackFlashFrame and SUN_BackFlash (bearings in that head's frame).

    ``frame_time_sail_ns`` is the sail time at mid-exposure (FrameTime_us is its µs modulo
    2^32). Angles are clamped to ±60°, irradiance to −250 … 50 dBW/m².
    """
    flashes = result.flashes[:FLASH_COUNT_MAX]
    head_name, flash_name = (("SUN_FlashFrame", "SUN_Flash") if face == 0
                             else ("SUN_BackFlashFrame", "SUN_BackFlash"))
    head = node.encode(head_name, FlashCount=len(flashes),
                       FrameTime_us=(int(frame_time_sail_ns) // 1000) % 2**32,
                       Exposure_us=min(65535, round(result.exposure_s * 1e6)))
    counter = node.last_counter(head_name)
    msgs = [head]
    for index, f in enumerate(flashes):
        msgs.append(node.encode(
            flash_name, counter=counter, FlashIndex=index,
            Alpha_deg=_clamp(math.degrees(f.alpha_rad), -_ANGLE_LIMIT_DEG, _ANGLE_LIMIT_DEG),
            Beta_deg=_clamp(math.degrees(f.beta_rad), -_ANGLE_LIMIT_DEG, _ANGLE_LIMIT_DEG),
            Irradiance_dBWm2=_clamp(f.irradiance_dbw_m2, *_DB_RANGE)))
    return msgs


@dataclass(frozen=True, slots=True)
class FlashTiming:
    """The CCD's flash frames in sim time: exposures start at ``first_exposure_ns`` +
    k · ``period_ns`` and last ``exposure_ns`` (the sail clock's frame period and exposure,
    turned into sim ns)."""

    first_exposure_ns: int
    period_ns: int
    exposure_ns: int


def sim_ns_at_sail(clock: SailClockModel, sail_ns: int) -> int:
    """The first sim time at which the sail clock reads at least ``sail_ns``."""
    rate = 1.0 + clock.drift_ppm * 1e-6
    t = math.floor((sail_ns - clock.offset_ns) / rate)
    while clock.sail_ns(t) < sail_ns:
        t += 1
    while clock.sail_ns(t - 1) >= sail_ns:
        t -= 1
    return t


def flash_timing(clock: SailClockModel, frame_rate_hz: int, from_sim_ns: int,
                 datasheet: FlashDatasheet | None = None) -> FlashTiming:
    """Flash frames at ``frame_rate_hz`` of the sail clock from ``from_sim_ns`` on.

    The CCD's frame clock runs on the sail clock: frames start on whole multiples of the
    period in sail time (the first one at or after ``from_sim_ns``), each exposing for
    min(period − dead time, 65.535 ms). A drifting clock makes both a little longer or
    shorter in sim time.
    """
    ds = datasheet if datasheet is not None else FlashDatasheet()
    if not (isinstance(frame_rate_hz, int) and 1 <= frame_rate_hz <= 1000):
        raise FlashDatasheetError(f"FrameRate_Hz = {frame_rate_hz!r}: expected 1 … 1000")
    period_sail = round(NS / frame_rate_hz)
    exposure_sail = min(period_sail - round(ds.dead_time_s * NS), round(ds.max_exposure_s * NS))
    if exposure_sail <= 0:
        raise FlashDatasheetError(
            f"FrameRate_Hz = {frame_rate_hz}: no time to expose after the {ds.dead_time_s} s "
            "dead time")
    now = clock.sail_ns(from_sim_ns)
    start_sail = -(-now // period_sail) * period_sail
    rate = 1.0 + clock.drift_ppm * 1e-6
    return FlashTiming(first_exposure_ns=sim_ns_at_sail(clock, start_sail),
                       period_ns=round(period_sail / rate),
                       exposure_ns=round(exposure_sail / rate))
