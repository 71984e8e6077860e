"""The stereo rig's on-board image processing: target centroids, angles, range, servo.

Each camera's electronics get the window the detector read out (uint16 DN and where it
sits) and know only their datasheet (the camera as calibrated on the ground); never the
world's truth, nor envsim's render kernels.

Target measurement (:func:`measure_target`)
-------------------------------------------
1. Background: a histogram of every 4th pixel of every 4th row; its mode, the spread of
   the codes below the mode (robust σ = 1.4826 × their median distance from the mode,
   uncontaminated by anything bright), then the mean and standard deviation of the sampled
   codes within 5 σ of the mode. The mean, not the mode: the codes are integers about one
   DN wide in noise, and a mode would quantise the level.
2. Detection: pixels more than ``threshold_sigma`` σ above the background, joined into
   blobs (8-connected) by runs of each row and a union–find over touching runs.
3. The target is the blob nearest the tracking hint (the last centroid in this camera),
   else the largest; a blob with at least ``sun_min_px`` saturated pixels inside a halo
   at least as large again is the sun and its glare, and is passed over while any other
   blob is there (an over-exposed body is saturated over most of its blob instead).
4. Centroid: the centre of mass of every background-subtracted pixel (negative ones too)
   in the target's bounding box grown by ``margin_px`` (the PSF's wings below the
   threshold), leaving out the pixels of other blobs. For an extended, partly lit body it
   is the photocentre, which sits towards the sun from the body's centre; both cameras
   see the same offset, so it is common to both lines of sight and ranging measures the
   distance to the lit surface it marks.
5. Reported: X_px, Y_px = centroid − principal point (detector column, row), to the DBC's
   1/64 px; valid when found, not touching the window's edge, with SNR ≥ ``min_snr``
   and at most ``max_saturated_fraction`` of it saturated.

Rig geometry (as the ICD): a and b are each camera line's angle to the target relative to
the board normal, positive towards the board's centre line: a = pan_A + atan(X_A/f) and
b = pan_B + atan(X_B/f), with camera B's X_px counted positive towards camera A (its
column offset negated). In the sail plane, h = B / (tan a + tan b); with a = b,
h = B / (2 tan a). A disparity error δd (px) gives δh = h² / (f B) · δd.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numba import njit

from devices import DeviceError

__all__ = [
    "FrameLike",
    "StereoDatasheet",
    "StereoDatasheetError",
    "TargetMeasurement",
    "TrackStep",
    "line_angle_deg",
    "measure_target",
    "next_exposure_s",
    "process_camera_frame",
    "quantise",
    "track_step",
    "triangulate",
]

_jit = njit(cache=True, error_model="numpy", boundscheck=False, nogil=True)
_NAN = math.nan
_MAX_RUNS = 1 << 14  # more runs than this in one window is glare or noise, not a target
_SAMPLE_STEP = 4


class StereoDatasheetError(DeviceError, ValueError):
    """A datasheet value or an input is out of range; the message names it."""


@dataclass(frozen=True, slots=True)
class StereoDatasheet:
    """What each rig camera knows about itself (calibration) and how it processes frames.

    Optics and electronics default to the camera as built (envsim's ``STEREO_CAMERA``):
    focal length and principal point in pixels, charges in electrons. Processing settings
    follow; exposures in seconds.
    """

    width_px: int = 640
    height_px: int = 480
    focal_px: float = 1663.0
    cx_px: float = 319.5
    cy_px: float = 239.5
    gain_e_per_dn: float = 5.0
    read_noise_e: float = 5.0
    full_well_e: float = 20000.0
    bias_dn: int = 64
    bit_depth: int = 12
    # processing
    threshold_sigma: float = 5.0
    min_blob_px: int = 3
    margin_px: int = 3
    min_snr: float = 10.0
    max_saturated_fraction: float = 0.5
    sun_min_px: int = 20
    # auto-exposure: the target's peak is aimed at this share of the full well
    exposure_target_fraction: float = 0.5
    min_exposure_s: float = 1e-5
    max_exposure_s: float = 0.05

    def __post_init__(self) -> None:
        positive = ("focal_px", "gain_e_per_dn", "full_well_e", "threshold_sigma",
                    "exposure_target_fraction", "min_exposure_s", "max_exposure_s")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise StereoDatasheetError(f"StereoDatasheet.{name} = {value!r}: expected > 0")
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 4 <= value <= 16384):
                raise StereoDatasheetError(
                    f"StereoDatasheet.{name} = {value!r}: expected 4 … 16384")
        if not (isinstance(self.bit_depth, int) and 1 <= self.bit_depth <= 16):
            raise StereoDatasheetError(
                f"StereoDatasheet.bit_depth = {self.bit_depth!r}: expected 1 … 16")
        for name in ("min_blob_px", "margin_px", "sun_min_px"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0):
                raise StereoDatasheetError(f"StereoDatasheet.{name} = {value!r}: expected ≥ 0")
        if not 0.0 < self.max_saturated_fraction <= 1.0:
            raise StereoDatasheetError(
                "StereoDatasheet.max_saturated_fraction = "
                f"{self.max_saturated_fraction!r}: expected in (0, 1]")
        if self.min_exposure_s > self.max_exposure_s:
            raise StereoDatasheetError(
                "StereoDatasheet.min_exposure_s must not exceed max_exposure_s")

    @property
    def saturation_dn(self) -> float:
        """Lowest code counted as saturated (DN): the full well or the ADC's top code,
        less four read-noise σ (a full pixel still carries read noise)."""
        adc_max = float(2**self.bit_depth - 1)
        full = self.bias_dn + self.full_well_e / self.gain_e_per_dn
        return min(adc_max, full - 4.0 * self.read_noise_e / self.gain_e_per_dn)


@dataclass(frozen=True, slots=True)
class TargetMeasurement:
    """One camera frame's target: detector column/row of its centroid (``u_px``,
    ``v_px``) and relative to the principal point (``x_px``, ``y_px``); NaN when not
    found. ``signal_e`` is its background-subtracted signal, ``snr`` the integrated SNR,
    ``peak_e`` its brightest pixel above the background."""

    found: bool
    valid: bool
    u_px: float
    v_px: float
    x_px: float
    y_px: float
    signal_e: float
    snr: float
    peak_e: float
    area_px: int
    saturated_px: int
    at_edge: bool
    blobs: int
    sun_in_view: bool
    background_dn: float
    noise_dn: float


class FrameLike(Protocol):
    """Anything carrying a window and its placement (e.g. envsim's ``CameraFrame``)."""

    @property
    def image(self) -> np.ndarray: ...
    @property
    def roi_x0(self) -> int: ...
    @property
    def roi_y0(self) -> int: ...


# ---------------------------------------------------------------------------------------
# Compiled kernel
# ---------------------------------------------------------------------------------------


@_jit
def _find(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@_jit
def _background(img: np.ndarray, top: int, min_sigma: float) -> tuple[float, float]:
    """(level, σ) in DN from a sparse grid of the window's pixels; ``min_sigma`` is the
    read noise in DN, below which the codes' spread cannot be (it keeps the averaging
    window symmetric when the codes are a few DN wide)."""
    rows, cols = img.shape
    hist = np.zeros(top + 2, np.int64)
    n = 0
    for i in range(_SAMPLE_STEP // 2, rows, _SAMPLE_STEP):
        for j in range(_SAMPLE_STEP // 2, cols, _SAMPLE_STEP):
            hist[min(int(img[i, j]), top + 1)] += 1
            n += 1
    if n == 0:  # a window smaller than the grid: every pixel
        for i in range(rows):
            for j in range(cols):
                hist[min(int(img[i, j]), top + 1)] += 1
                n += 1
    mode = 0
    for k in range(hist.size):
        if hist[k] > hist[mode]:
            mode = k
    # below the mode: the background's own lower half (bright things lie above)
    below = 0
    for k in range(mode + 1):
        below += hist[k]
    half = (below + 1) // 2
    seen = 0
    med_dev = 0.0
    for dk in range(mode + 1):
        seen += hist[mode - dk]
        if seen >= half:
            med_dev = float(dk)
            break
    robust = max(1.4826 * med_dev, min_sigma, 0.5)
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    lo = max(0, math.floor(mode - 5.0 * robust))
    hi = min(hist.size - 1, math.ceil(mode + 5.0 * robust))
    for k in range(lo, hi + 1):
        s0 += hist[k]
        s1 += hist[k] * k
        s2 += hist[k] * k * k
    bg = s1 / s0
    sd = max(math.sqrt(max(s2 / s0 - bg * bg, 0.0)), 0.2887)  # at least the ADC's 1/√12
    return bg, sd


@_jit
def _measure(img: np.ndarray, top: int, k_sigma: float, sat_dn: float, margin: int,
             min_blob: int, sun_min: int, max_sat_frac: float, hint_u: float,
             hint_v: float, min_sigma: float
             ) -> tuple[int, float, float, float, float, int, int, bool, int, bool, float,
                        float, float]:
    """(found, u, v, signal DN, peak DN, area, saturated px, at edge, blobs, sun in view,
    background DN, σ DN, pixels summed); u, v in window pixel coordinates."""
    rows, cols = img.shape
    bg, sd = _background(img, top, min_sigma)
    thr = bg + k_sigma * sd
    # runs of pixels above the threshold, row by row, joined to touching runs above
    run_row = np.empty(_MAX_RUNS, np.int64)
    run_j0 = np.empty(_MAX_RUNS, np.int64)
    run_j1 = np.empty(_MAX_RUNS, np.int64)
    parent = np.empty(_MAX_RUNS, np.int64)
    # (np.empty: every entry is written when its run is found; no 4 MB memset a frame)
    s_v = np.empty(_MAX_RUNS)
    s_vj = np.empty(_MAX_RUNS)
    n_sat = np.empty(_MAX_RUNS, np.int64)
    peak = np.empty(_MAX_RUNS)
    n_runs = 0
    prev_lo = 0
    prev_hi = 0
    overflow = False
    # codes are integers: code > thr ⟺ code > ⌊thr⌋, an integer compare
    thr_code = math.floor(thr)
    for i in range(rows):
        cur_lo = n_runs
        line = img[i]
        # most rows hold nothing: one branch-free pass (vectorised, in the codes' own
        # type) says so
        row_max = line[0]
        for j in range(cols):
            row_max = max(row_max, line[j])
        j = 0 if row_max > thr_code else cols
        while j < cols:
            if line[j] <= thr_code:
                j += 1
                continue
            j0 = j
            sv = 0.0
            svj = 0.0
            ns = 0
            pk = 0.0
            while j < cols and line[j] > thr_code:
                v = line[j] - bg
                sv += v
                svj += v * j
                ns += line[j] >= sat_dn
                pk = max(pk, v)
                j += 1
            if n_runs == _MAX_RUNS:
                overflow = True
                break
            r = n_runs
            run_row[r] = i
            run_j0[r] = j0
            run_j1[r] = j
            parent[r] = r
            s_v[r] = sv
            s_vj[r] = svj
            n_sat[r] = ns
            peak[r] = pk
            n_runs += 1
            for q in range(prev_lo, prev_hi):  # 8-connected: touching or diagonal
                if run_j0[q] <= j and j0 <= run_j1[q]:
                    a = _find(parent, q)
                    b = _find(parent, r)
                    if a != b:
                        parent[max(a, b)] = min(a, b)
        if overflow:
            break
        prev_lo = cur_lo
        prev_hi = n_runs
    if n_runs == 0 or overflow:
        return 0, _NAN, _NAN, 0.0, 0.0, 0, 0, False, 0, overflow, bg, sd, 0.0
    # blobs: sums per root
    area = np.zeros(n_runs, np.int64)
    sv_b = np.zeros(n_runs)
    svj_b = np.zeros(n_runs)
    svi_b = np.zeros(n_runs)
    sat_b = np.zeros(n_runs, np.int64)
    pk_b = np.zeros(n_runs)
    i0_b = np.full(n_runs, rows, np.int64)
    i1_b = np.full(n_runs, -1, np.int64)
    j0_b = np.full(n_runs, cols, np.int64)
    j1_b = np.full(n_runs, -1, np.int64)
    for r in range(n_runs):
        root = _find(parent, r)
        parent[r] = root
        area[root] += run_j1[r] - run_j0[r]
        sv_b[root] += s_v[r]
        svj_b[root] += s_vj[r]
        svi_b[root] += s_v[r] * run_row[r]
        sat_b[root] += n_sat[r]
        pk_b[root] = max(pk_b[root], peak[r])
        i0_b[root] = min(i0_b[root], run_row[r])
        i1_b[root] = max(i1_b[root], run_row[r])
        j0_b[root] = min(j0_b[root], run_j0[r])
        j1_b[root] = max(j1_b[root], run_j1[r] - 1)
    blobs = 0
    sun = False
    best = -1
    best_key = -1e300
    use_hint = hint_u == hint_u and hint_v == hint_v
    for r in range(n_runs):
        if parent[r] != r or area[r] < min_blob:
            continue
        blobs += 1
        # the sun: a saturated core inside a glare halo at least as large again (an
        # over-exposed body is saturated over most of its blob instead)
        is_sun = sat_b[r] >= sun_min and area[r] >= 2 * sat_b[r]
        sun = sun or is_sun
        if use_hint:
            du = max(j0_b[r] - hint_u, 0.0, hint_u - j1_b[r])
            dv = max(i0_b[r] - hint_v, 0.0, hint_v - i1_b[r])
            key = -(du * du + dv * dv) + 1e-9 * area[r]
        else:
            key = float(area[r])
        if is_sun:
            key -= 1e200  # the sun only when nothing else is there
        if key > best_key:
            best_key = key
            best = r
    if best < 0:
        return 0, _NAN, _NAN, 0.0, 0.0, 0, 0, False, 0, sun, bg, sd, 0.0
    at_edge = i0_b[best] == 0 or j0_b[best] == 0 or i1_b[best] == rows - 1 or (
        j1_b[best] == cols - 1)
    # the windowed centre of mass, other blobs' pixels left out
    wi0 = max(i0_b[best] - margin, 0)
    wi1 = min(i1_b[best] + margin, rows - 1)
    wj0 = max(j0_b[best] - margin, 0)
    wj1 = min(j1_b[best] + margin, cols - 1)
    other = np.zeros((wi1 - wi0 + 1, wj1 - wj0 + 1), np.uint8)
    for r in range(n_runs):
        if parent[r] != best and wi0 <= run_row[r] <= wi1:
            for jj in range(max(run_j0[r], wj0), min(run_j1[r], wj1 + 1)):
                other[run_row[r] - wi0, jj - wj0] = 1
    s0 = 0.0
    sx = 0.0
    sy = 0.0
    n_sum = 0.0
    for i in range(wi0, wi1 + 1):
        line = img[i]
        mask = other[i - wi0]
        for j in range(wj0, wj1 + 1):
            if mask[j - wj0]:
                continue
            v = line[j] - bg
            s0 += v
            sx += v * j
            sy += v * i
            n_sum += 1.0
    if s0 <= 0.0:  # noise won over the sum: the thresholded blob's own centroid
        s0 = sv_b[best]
        sx = svj_b[best]
        sy = svi_b[best]
    return (1, sx / s0, sy / s0, s0, pk_b[best], int(area[best]), int(sat_b[best]), at_edge,
            blobs, sun, bg, sd, n_sum)


# ---------------------------------------------------------------------------------------
# Python side
# ---------------------------------------------------------------------------------------


def measure_target(image: np.ndarray, roi_x0: int, roi_y0: int, datasheet: StereoDatasheet,
                   hint_uv_px: tuple[float, float] | None = None) -> TargetMeasurement:
    """Find and centroid the target in one camera's window.

    Args:
        image: the window, DN (uint16), shape (rows, columns).
        roi_x0, roi_y0: detector column and row of the window's pixel (0, 0).
        datasheet: the camera's calibration and processing settings.
        hint_uv_px: detector (column, row) where the target was last seen, to keep
            tracking the same object when several are in view; None picks the largest.

    Returns:
        The measurement; ``valid`` says whether its centroid may be used.
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.shape[0] < 4 or img.shape[1] < 4:
        raise StereoDatasheetError(
            f"image of shape {img.shape}: expected a 2-D window of at least 4 × 4 pixels")
    if img.dtype != np.uint16:
        img = img.astype(np.uint16)
    ds = datasheet
    gain = ds.gain_e_per_dn
    hu, hv = (math.nan, math.nan) if hint_uv_px is None else (
        float(hint_uv_px[0]) - roi_x0, float(hint_uv_px[1]) - roi_y0)
    (found, u, v, signal_dn, peak_dn, area, n_sat, at_edge, blobs, sun, bg, sd,
     n_sum) = _measure(img, int(2**ds.bit_depth - 1), float(ds.threshold_sigma),
                       float(ds.saturation_dn), int(ds.margin_px), int(ds.min_blob_px),
                       int(ds.sun_min_px), float(ds.max_saturated_fraction), hu, hv,
                       ds.read_noise_e / gain)
    if not found:
        return TargetMeasurement(False, False, _NAN, _NAN, _NAN, _NAN, 0.0, 0.0, 0.0, 0, 0,
                                 False, int(blobs), bool(sun), float(bg), float(sd))
    signal_e = signal_dn * gain
    noise_e = sd * gain
    snr = signal_e / math.sqrt(max(signal_e, 0.0) + n_sum * noise_e * noise_e)
    col, row = roi_x0 + u, roi_y0 + v
    valid = (not at_edge and snr >= ds.min_snr
             and n_sat <= ds.max_saturated_fraction * area)
    return TargetMeasurement(True, bool(valid), col, row, col - ds.cx_px, row - ds.cy_px,
                             signal_e, snr, peak_dn * gain, int(area), int(n_sat),
                             bool(at_edge), int(blobs), bool(sun), float(bg), float(sd))


def process_camera_frame(frame: FrameLike, datasheet: StereoDatasheet,
                         hint_uv_px: tuple[float, float] | None = None) -> TargetMeasurement:
    """:func:`measure_target` on a frame object (``image``, ``roi_x0``, ``roi_y0``)."""
    return measure_target(frame.image, frame.roi_x0, frame.roi_y0, datasheet, hint_uv_px)


def quantise(value: float, step: float) -> float:
    """``value`` to the nearest multiple of ``step`` (the DBC's resolution)."""
    return round(value / step) * step


def line_angle_deg(pan_deg: float, x_px: float, focal_px: float) -> float:
    """The angle (degrees) of the line to a target at image offset ``x_px`` (positive
    towards the board's centre line) from a camera panned by ``pan_deg``."""
    return pan_deg + math.degrees(math.atan(x_px / focal_px))


def triangulate(a_deg: float, b_deg: float, board_length_m: float, y_a_px: float = 0.0,
                x_a_px: float = 0.0, focal_px: float = 1663.0
                ) -> tuple[float, float, float]:
    """The target in the board's frame from the line angles a and b (degrees):
    (h, lateral, elevation) in metres — h along the board normal, lateral along the
    baseline from the board's centre towards camera B, elevation along the sail normal.

    h = B / (tan a + tan b) (the isosceles h = B / (2 tan a) when a = b); the elevation
    comes from camera A's image row: tan ε = −Y / √(X² + f²) (image +y is −ẑ).
    """
    ta, tb = math.tan(math.radians(a_deg)), math.tan(math.radians(b_deg))
    if not ta + tb > 0.0:
        return math.inf, math.nan, math.nan
    h = board_length_m / (ta + tb)
    lateral = -0.5 * board_length_m + h * ta
    in_plane = h / math.cos(math.radians(a_deg))  # camera A to the target's foot
    elevation = -y_a_px / math.hypot(x_a_px, focal_px) * in_plane
    return h, lateral, elevation


@dataclass(frozen=True, slots=True)
class TrackStep:
    """One servo step of the rig (TRACK mode, paper §6.2): the pans and board angle to go
    to (degrees), the measured line angles a and b, and whether a = b within tolerance
    with the target centred in both cameras."""

    pan_a_deg: float
    pan_b_deg: float
    board_angle_deg: float
    a_deg: float
    b_deg: float
    converged: bool


def track_step(pan_a_deg: float, pan_b_deg: float, board_angle_deg: float, x_a_px: float,
               x_b_px: float, focal_px: float, tolerance_deg: float = 0.002) -> TrackStep:
    """Where the rig should go next to centre the target in both cameras with a = b.

    ``x_a_px`` is camera A's offset (+ towards B), ``x_b_px`` camera B's (+ towards A).
    Each camera turns onto its line (pan ← a, b); the board turns by
    −atan((tan a − tan b)/2), which puts the target on its perpendicular bisector
    (tan a − tan b = 2 × lateral / h; turning the board by +φ about the sail normal adds
    h·φ to the lateral offset); the pans then become the mean line for the new board.
    """
    a = line_angle_deg(pan_a_deg, x_a_px, focal_px)
    b = line_angle_deg(pan_b_deg, x_b_px, focal_px)
    ta, tb = math.tan(math.radians(a)), math.tan(math.radians(b))
    turn = -math.degrees(math.atan(0.5 * (ta - tb)))
    # after the turn both lines meet the target at the isosceles angle
    mean = math.degrees(math.atan(0.5 * (ta + tb)))
    converged = abs(a - b) <= tolerance_deg and max(abs(a - pan_a_deg),
                                                    abs(b - pan_b_deg)) <= tolerance_deg
    return TrackStep(mean, mean, board_angle_deg + turn, a, b, converged)


def next_exposure_s(measurement: TargetMeasurement, exposure_s: float,
                    datasheet: StereoDatasheet) -> float:
    """Auto-exposure: the exposure that puts the target's brightest pixel at
    ``exposure_target_fraction`` of the full well (from its peak this frame), within the
    datasheet's limits; doubles when nothing was found, thirds when it is saturated."""
    ds = datasheet
    goal = ds.exposure_target_fraction * ds.full_well_e
    if not measurement.found:
        new = 2.0 * exposure_s
    elif measurement.saturated_px > 0:
        new = exposure_s / 3.0
    else:
        new = exposure_s * goal / max(measurement.peak_e, 1.0)
        new = min(new, 4.0 * exposure_s)  # one step at a time: the peak may be noise
    return min(max(new, ds.min_exposure_s), ds.max_exposure_s)
