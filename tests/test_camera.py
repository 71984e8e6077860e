"""The shared camera model against independent truth: geometry by hand, photometry by hand,
and every pixel's noise against the exact law of its output code, computed here from first
principles (Poisson counts, Gaussian read noise, the ADC's rounding)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from envsim.render.camera import (
    CameraConfigError,
    CameraParams,
    ScenePatch,
    add_point_sources,
    blur,
    body_to_camera,
    expose,
    expose_patches,
    point_electrons,
    project,
    radiance_electrons_per_px,
)

# ---------------------------------------------------------------------------------------
# The exact law of one pixel's code, written out independently of the module
# ---------------------------------------------------------------------------------------


def code_pmf(mean_e: float, p: CameraParams) -> np.ndarray:
    """P(code = k), k = 0 … 2^bits − 1, for a pixel of mean charge ``mean_e`` (signal plus
    dark): n ~ Poisson, clipped at the full well, plus N(0, σ_read²), code =
    clip(floor(v / gain + bias + ½), 0, top)."""
    top = p.adc_max_dn
    spread = 14.0 * math.sqrt(mean_e) + 40.0  # Poisson terms beyond are below 1e-40
    n = np.arange(max(0, int(mean_e - spread)), int(mean_e + spread))
    if mean_e > 0:
        log_p = -mean_e + n * math.log(mean_e) - np.array([math.lgamma(k + 1.0) for k in n])
        pn = np.exp(log_p)
    else:
        pn = (n == 0).astype(float)
    q = np.minimum(n, p.full_well_e)
    edges = (np.arange(top) + 0.5 - p.bias_dn) * p.gain_e_per_dn  # code ≤ k ⟺ v < edge k
    cdf = np.zeros(top)
    lo, hi = q.min() - 15.0 * p.read_noise_e - 1.0, q.max() + 15.0 * p.read_noise_e + 1.0
    cdf[edges >= hi] = 1.0
    inside = (edges > lo) & (edges < hi)
    if p.read_noise_e > 0:
        erfc = np.frompyfunc(math.erfc, 1, 1)
        for k in np.nonzero(inside)[0]:
            arg = (q - edges[k]) / (p.read_noise_e * math.sqrt(2.0))
            cdf[k] = float(np.sum(pn * 0.5 * erfc(arg).astype(float)))
    else:
        for k in np.nonzero(inside)[0]:
            cdf[k] = float(np.sum(pn[q < edges[k]]))
    cdf = np.concatenate([cdf, [1.0]])
    return np.diff(np.concatenate([[0.0], cdf]))


def chi2_against(image: np.ndarray, pmf: np.ndarray) -> tuple[float, int]:
    """Pearson's χ² of the codes in ``image`` against ``pmf`` (bins with ≥ 10 expected,
    the rest pooled), and its degrees of freedom."""
    n = image.size
    hist = np.bincount(image.ravel(), minlength=pmf.size).astype(float)
    expected = n * pmf
    big = expected >= 10
    obs = np.concatenate([hist[big], [hist[~big].sum()]])
    exp = np.concatenate([expected[big], [expected[~big].sum()]])
    keep = exp > 0
    return float(((obs[keep] - exp[keep]) ** 2 / exp[keep]).sum()), int(keep.sum() - 1)


def assert_chi2_ok(image: np.ndarray, pmf: np.ndarray) -> None:
    chi2, dof = chi2_against(image, pmf)
    # mean dof, sd √(2 dof): 5 sd is a false alarm once in 10⁶ runs
    assert chi2 < dof + 5.0 * math.sqrt(2.0 * dof), f"χ² = {chi2:.1f} for {dof} dof"


# ---------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------


def test_projection_of_known_points_by_hand() -> None:
    p = CameraParams(width_px=640, height_px=480, focal_px=1000.0)
    assert (p.cx_px, p.cy_px) == (319.5, 239.5)
    pts = np.array([[0.0, 0.0, 10.0], [1.0, -0.5, 10.0], [-2.0, 1.0, 5.0], [0.0, 0.0, -1.0]])
    uv, on = project(pts, p)
    assert uv[0] == pytest.approx([319.5, 239.5])
    assert uv[1] == pytest.approx([319.5 + 100.0, 239.5 - 50.0])
    assert uv[2] == pytest.approx([319.5 - 400.0, 239.5 + 200.0])
    assert list(on) == [True, True, False, False]  # off the detector; behind the camera


def test_body_to_camera_with_a_pose() -> None:
    # Camera looking along body +x, its x axis along body −y, its y along body −z
    # (columns of R are the camera axes in body components), mounted at (1, 2, 3) m.
    r = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    p = CameraParams(focal_px=500.0, rotation_body_from_cam=tuple(r.ravel()),
                     position_body_m=(1.0, 2.0, 3.0))
    body = np.array([[11.0, 1.0, 2.5]])  # 10 m ahead, 1 m to body −y, 0.5 m to body −z
    cam = body_to_camera(body, p)
    assert cam[0] == pytest.approx([1.0, 0.5, 10.0])
    uv, on = project(cam, p)
    assert uv[0] == pytest.approx([p.cx_px + 50.0, p.cy_px + 25.0]) and on[0]


# ---------------------------------------------------------------------------------------
# Photometry
# ---------------------------------------------------------------------------------------


def test_radiance_and_point_source_electrons_by_hand() -> None:
    p = CameraParams(aperture_diameter_m=0.02, focal_px=2000.0, qe=0.5,
                     photon_energy_j=4.0e-19, exposure_s=0.001)
    area = math.pi * 0.01**2
    # A point source of 1e-9 W/m²: E · A · t · QE / E_ph
    assert point_electrons(1e-9, p) == pytest.approx(1e-9 * area * 1e-3 * 0.5 / 4e-19)
    # An extended source of 2 W/m²/sr, each pixel 1/f² sr
    assert radiance_electrons_per_px(2.0, p) == pytest.approx(
        2.0 * area * (1.0 / 2000.0**2) * 1e-3 * 0.5 / 4e-19)
    assert radiance_electrons_per_px(2.0, p, exposure_s=0.002) == pytest.approx(
        2.0 * radiance_electrons_per_px(2.0, p))


@pytest.mark.parametrize(("u", "v", "sigma"), [(100.0, 80.0, 0.8), (57.3, 41.81, 0.5),
                                                (60.5, 30.25, 1.7), (70.25, 20.4, 0.3)])
def test_point_source_conserves_flux_centroid_and_width(u: float, v: float,
                                                        sigma: float) -> None:
    img = np.zeros((160, 200))
    add_point_sources(img, np.array([[u, v]]), np.array([12345.0]), sigma)
    assert img.sum() == pytest.approx(12345.0, rel=1e-7)  # the PSF is cut beyond 5.5 σ
    rows, cols = np.indices(img.shape)
    cu = (img * cols).sum() / img.sum()
    cv = (img * rows).sum() / img.sum()
    # Pixel-centred moments of a pixel-integrated Gaussian: the centroid is off by the
    # sawtooth round(x) − x smoothed by the PSF, whose first harmonic survives as
    # exp(−2π²σ²)/π (0.0023 px at σ = 0.5 px, 3e-6 at 0.8 px).
    bias = math.exp(-2.0 * math.pi**2 * sigma**2) / math.pi
    assert (cu, cv) == pytest.approx((u, v), abs=1.1 * bias + 1e-7)
    # Gaussian ⊛ the pixel's box: variance σ² + 1/12 per axis, to the same harmonic
    var_u = (img * (cols - cu) ** 2).sum() / img.sum()
    assert var_u == pytest.approx(sigma**2 + 1.0 / 12.0, abs=1e-5 + 2.0 * bias)


def test_point_source_off_the_edge_loses_what_falls_off() -> None:
    img = np.zeros((50, 50))
    add_point_sources(img, np.array([[-0.5, 25.0]]), np.array([1000.0]), 1.0)
    assert img.sum() == pytest.approx(500.0, rel=1e-7)  # exactly half is on the detector


def test_blur_keeps_the_total_and_spreads_by_sigma() -> None:
    img = np.zeros((41, 41))
    img[20, 20] = 1000.0
    out = blur(img, 1.2)
    assert out.sum() == pytest.approx(1000.0, rel=1e-6)
    _, cols = np.indices(out.shape)
    var = (out * (cols - 20.0) ** 2).sum() / out.sum()
    assert var == pytest.approx(1.2**2, rel=0.02)  # sampled Gaussian, truncated at 4 σ


# ---------------------------------------------------------------------------------------
# Noise: every code against its exact law
# ---------------------------------------------------------------------------------------


def test_dark_frame_mean_and_variance() -> None:
    p = CameraParams(exposure_s=0.05, dark_current_e_s=20.0)  # 1 e⁻ of dark charge
    frame = expose(np.zeros((480, 640)), p, np.random.default_rng(1))
    assert frame.image.dtype == np.uint16 and frame.image.shape == (480, 640)
    img = frame.image.astype(float)
    pmf = code_pmf(1.0, p)
    k = np.arange(pmf.size)
    mean = float((k * pmf).sum())
    var = float(((k - mean) ** 2 * pmf).sum())
    # By hand: bias + λ/g = 64.2 DN; variance (λ + σ²)/g² + 1/12 (rounding) ≈ 1.12 DN²
    assert mean == pytest.approx(64.0 + 1.0 / 5.0, abs=1e-3)
    assert var == pytest.approx((1.0 + 25.0) / 25.0 + 1.0 / 12.0, rel=0.01)
    n = img.size
    assert img.mean() == pytest.approx(mean, abs=5.0 * math.sqrt(var / n))
    assert img.var() == pytest.approx(var, rel=0.02)
    assert_chi2_ok(frame.image, pmf)
    assert frame.saturated_px == 0


@pytest.mark.parametrize("mean_e", [0.3, 4.0, 40.0, 400.0, 4000.0, 15000.0])
def test_scene_pixels_follow_the_exact_law_of_their_code(mean_e: float) -> None:
    p = CameraParams()
    dark = p.dark_current_e_s * p.exposure_s
    frame = expose(np.full((1000, 1000), mean_e), p, np.random.default_rng(int(mean_e * 7)))
    assert_chi2_ok(frame.image, code_pmf(mean_e + dark, p))


@pytest.mark.parametrize("mean_e", [3.0, 50.0, 300.0])
def test_without_read_noise_the_codes_are_poisson_counts(mean_e: float) -> None:
    # gain 1, bias 0, no read noise: the code is the photon count itself
    p = CameraParams(read_noise_e=0.0, gain_e_per_dn=1.0, bias_dn=0, dark_current_e_s=0.0,
                     bit_depth=16, full_well_e=60000.0)
    frame = expose(np.full((700, 700), mean_e), p, np.random.default_rng(11))
    n = np.arange(65536)
    log_p = -mean_e + n * math.log(mean_e) - np.array([math.lgamma(k + 1.0) for k in n])
    assert_chi2_ok(frame.image, np.exp(log_p))


@pytest.mark.parametrize("read_e", [0.5, 2.0])
def test_small_read_noise_uses_exact_counts(read_e: float) -> None:
    p = CameraParams(read_noise_e=read_e, gain_e_per_dn=1.0, bias_dn=10)
    for mean_e in (2.0, 30.0):
        frame = expose(np.full((600, 600), mean_e), p, np.random.default_rng(3))
        assert_chi2_ok(frame.image, code_pmf(mean_e + p.dark_current_e_s * p.exposure_s, p))


def test_read_noise_alone_is_gaussian_to_a_fiftieth_of_a_sigma() -> None:
    # 50 e⁻ of read noise read out at 1 e⁻/DN: every code is a 1/50 σ bin of the normal
    p = CameraParams(read_noise_e=50.0, gain_e_per_dn=1.0, bias_dn=1000, dark_current_e_s=0.0,
                     bit_depth=14)
    frame = expose(np.zeros((1000, 2000)), p, np.random.default_rng(21))
    k = np.arange(2**14)
    edges = (k + 0.5 - 1000) / 50.0
    cdf = np.array([0.5 * math.erfc(-x / math.sqrt(2.0)) for x in edges])
    cdf[-1] = 1.0
    assert_chi2_ok(frame.image, np.diff(np.concatenate([[0.0], cdf])))
    z = (frame.image.astype(float) - 1000) / 50.0
    assert float(np.mean(z**4)) == pytest.approx(3.0 + 1.0 / (50.0**2 * 2), abs=0.02)


def test_bright_background_without_the_table_follows_its_law() -> None:
    # Stray light of 4000 e⁻/px/s over 10 ms: 40 e⁻ of background, beyond the table
    p = CameraParams()
    frame = expose_patches([], p, np.random.default_rng(8), stray_e_px_s=4000.0)
    assert_chi2_ok(frame.image, code_pmf(40.0 + 0.2, p))


def test_saturation_full_well_and_bit_depth() -> None:
    p = CameraParams()  # full well 20000 e⁻ = 4064 DN, below the 12-bit top (4095)
    scene = np.zeros((100, 100))
    scene[:50] = 1e6  # far beyond the full well
    scene[50:60] = 19990.0  # at the well: about half the pixels clip
    frame = expose(scene, p, np.random.default_rng(2))
    top = frame.image[:50].astype(float)
    # Full pixels read the full well plus read noise: 64 + 20000/5 = 4064 DN, σ 1 DN
    assert top.mean() == pytest.approx(4064.0, abs=0.05)
    assert frame.image.max() <= p.adc_max_dn
    clipped = frame.saturated_px - 50 * 100
    assert 0.3 * 1000 < clipped < 0.7 * 1000
    # An 8-bit ADC with the same gain tops out at 255 DN: those pixels count as saturated
    p8 = replace(p, bit_depth=8, bias_dn=10)
    scene8 = np.zeros((100, 100))
    scene8[:, :30] = 1500.0  # 10 + 300 DN, beyond 255
    f8 = expose(scene8, p8, np.random.default_rng(2))
    assert f8.image.max() == 255 and (f8.image[:, :30] == 255).all()
    assert f8.saturated_px == 100 * 30


def test_seeded_frames_are_reproducible_and_the_stream_advances() -> None:
    p = CameraParams()
    scene = np.zeros((480, 640))
    add_point_sources(scene, np.array([[300.2, 200.7]]), np.array([5e4]), p.psf_sigma_px)
    scene[100:200, 100:300] = 700.0
    a = expose(scene, p, np.random.default_rng(42))
    b = expose(scene, p, np.random.default_rng(42))
    assert np.array_equal(a.image, b.image) and a.saturated_px == b.saturated_px
    rng = np.random.default_rng(42)
    first = expose(scene, p, rng)
    second = expose(scene, p, rng)
    assert np.array_equal(first.image, a.image)
    assert not np.array_equal(first.image, second.image)
    assert not np.array_equal(a.image, expose(scene, p, np.random.default_rng(43)).image)


def test_patches_add_where_they_overlap_and_windows_read_part() -> None:
    p = CameraParams(read_noise_e=0.0, gain_e_per_dn=1.0, bias_dn=0, dark_current_e_s=0.0)
    a = ScenePatch(100, 100, np.full((50, 50), 1000.0))
    b = ScenePatch(120, 130, np.full((50, 50), 1000.0))
    frame = expose_patches([a, b], p, np.random.default_rng(4))
    img = frame.image.astype(float)
    # Poisson(λ) has mean λ and variance λ
    assert img[130:150, 120:150].mean() == pytest.approx(2000.0, abs=3.0)
    assert img[100:130, 100:120].mean() == pytest.approx(1000.0, abs=3.0)
    assert img[100:130, 100:120].var() == pytest.approx(1000.0, rel=0.1)
    assert img[:90].max() == 0.0
    window = (110, 120, 64, 48)
    w = expose_patches([a, b], p, np.random.default_rng(4), window=window)
    assert w.image.shape == (48, 64) and (w.roi_x0, w.roi_y0) == (110, 120)
    # detector pixel (row 125, column 115) lies in patch a only; (row 140, col 130) in both
    assert w.image[125 - 120, 115 - 110] == pytest.approx(1000.0, abs=5 * math.sqrt(1000))
    assert w.image[140 - 120, 130 - 110] == pytest.approx(2000.0, abs=5 * math.sqrt(2000))


def test_a_point_source_in_a_window_lands_where_projection_puts_it() -> None:
    p = CameraParams(focal_px=1663.0)
    target_cam = np.array([[3.0, -1.5, 2000.0]])
    (uv,), _ = project(target_cam, p)
    x0, y0 = int(uv[0]) - 16, int(uv[1]) - 16
    patch = np.zeros((32, 32))
    # 5e4 e⁻ in all: the peak pixel holds 12,000 e⁻, below the full well
    add_point_sources(patch, np.array([[uv[0] - x0, uv[1] - y0]]), np.array([5e4]),
                      p.psf_sigma_px)
    frame = expose_patches([ScenePatch(x0, y0, patch)], p, np.random.default_rng(9),
                           window=(x0 - 8, y0 - 8, 48, 48))
    signal = frame.image.astype(float) - (p.bias_dn + 0.2 / p.gain_e_per_dn)
    total = signal.sum()
    rows, cols = np.indices(signal.shape)
    pi, pj = np.unravel_index(np.argmax(signal), signal.shape)
    near = (rows - pi) ** 2 + (cols - pj) ** 2 <= 25  # the spot, not the window's noise
    s = signal * near
    cu = frame.roi_x0 + (s * cols).sum() / s.sum()
    cv = frame.roi_y0 + (s * rows).sum() / s.sum()
    # by hand: cx + f x/z, cy + f y/z
    assert cu == pytest.approx(p.cx_px + 1663.0 * 3.0 / 2000.0, abs=0.02)
    assert cv == pytest.approx(p.cy_px - 1663.0 * 1.5 / 2000.0, abs=0.02)
    assert total * p.gain_e_per_dn == pytest.approx(5e4, rel=0.02)  # 3 σ of shot + read noise
    assert frame.saturated_px == 0


# ---------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(("field", "value"), [
    ("width_px", 0), ("height_px", 20000), ("focal_px", -1.0), ("pitch_m", 0.0),
    ("aperture_diameter_m", math.nan), ("psf_sigma_px", 0.0), ("exposure_s", -1e-3),
    ("qe", 1.5), ("qe", 0.0), ("full_well_e", 0.0), ("read_noise_e", -1.0),
    ("dark_current_e_s", math.inf), ("gain_e_per_dn", 0.0), ("bit_depth", 17),
    ("bias_dn", 4096), ("rotation_body_from_cam", (1.0, 0.0, 0.0)),
    ("rotation_body_from_cam", (1.0, 0, 0, 0, 1.0, 0, 0, 0, -1.0)),
    ("position_body_m", (0.0, math.nan, 0.0)), ("cx_px", math.inf),
])
def test_bad_parameters_raise_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(CameraConfigError, match=field):
        CameraParams(**{field: value})  # type: ignore[arg-type]


def test_bad_exposure_inputs_raise() -> None:
    p = CameraParams()
    rng = np.random.default_rng(0)
    with pytest.raises(CameraConfigError, match="exposure_s"):
        expose(np.zeros((4, 4)), p, rng, exposure_s=0.0)
    with pytest.raises(CameraConfigError, match="stray_e_px_s"):
        expose(np.zeros((4, 4)), p, rng, stray_e_px_s=-1.0)
    with pytest.raises(CameraConfigError, match="mean_e"):
        expose(np.zeros(4), p, rng)
    with pytest.raises(CameraConfigError, match="window"):
        expose_patches([], p, rng, window=(600, 0, 64, 64))
