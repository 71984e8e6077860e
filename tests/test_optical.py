"""The optical (firefly) channel, the flash-mode CCD and the on-board flash detection,
against independent truth: geometry by hand, the photon budget written out, noise tails
summed directly from the Poisson and Gaussian laws, and a link whose clocks drift."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from devices.flash_optics import (
    FlashDatasheet,
    FlashFrameResult,
    detect_flash_image,
    detect_flashes,
    flash_timing,
    range_from_irradiance_m,
    sim_ns_at_sail,
)
from devices.icd import dbc_path
from devices.led import LedDevice
from devices.node import NS, SailClockModel
from envsim import WireFormatError
from envsim.attitude import attitude_from_theta
from envsim.messages_optical import FlashImage, FlashSensorConfig, LedEmission
from envsim.optical import (
    Emitter,
    LedLayout,
    OpticalBody,
    SensorPose,
    flashes_seen,
    on_intervals,
    sun_direction_sensor,
)
from envsim.render.flashes import (
    FlashBackground,
    FlashModeParams,
    FlashTruth,
    flash_background,
    flash_image_message,
    render_flash_frame,
    render_flash_full_frame,
    render_seen_flashes,
    sun_mode_led_electrons,
    tail_probability,
)
from envsim.render.sunsensor import SunSensorParams
from flightsw.icd import Codec

SENSOR = SunSensorParams()
MODE = FlashModeParams()
SHEET = FlashDatasheet()
AU = 149597870700.0
RHO_1AU = 6.957e8 / AU
T_EXP = 0.065535  # 10 Hz: min(100 ms − 1 ms, 65.535 ms)
# The design written out (independent of the code): h/p, principal point, lens photometry.
H_OVER_P = 2.0e-3 / 5.5e-6
CX = CY = 647.5
E_PER_J_M2 = math.pi * 0.5e-3**2 * 0.8 * 0.5 / 3.6e-19  # electrons per (J/m²) on axis
READ, GAIN, BIAS = 10.0, 5.0, 64.0
DARK = 50.0 * T_EXP
SIGMA_PSF = 0.7


def _unit(v: Sequence[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return np.asarray(a / np.linalg.norm(a))


def _dir(alpha_deg: float, beta_deg: float) -> np.ndarray:
    return _unit([math.tan(math.radians(alpha_deg)), math.tan(math.radians(beta_deg)), 1.0])


def _local_axes(pos: np.ndarray) -> np.ndarray:
    """[ŝ t̂ ĥ] by hand: radial, ẑ × ŝ, and ŝ × t̂."""
    s = _unit(pos)
    t = _unit([-pos[1], pos[0], 0.0])
    return np.column_stack([s, t, np.cross(s, t)])


def _facing(pos: np.ndarray, towards: np.ndarray) -> tuple[float, ...]:
    """An attitude (body → local, row-major) whose e3 points along ``towards`` (inertial)."""
    n_local = _local_axes(pos).T @ _unit(towards)
    helper = np.array([0.0, 0.0, 1.0]) if abs(n_local[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(np.cross(helper, n_local))
    e2 = np.cross(n_local, e1)
    return tuple(np.column_stack([e1, e2, n_local]).reshape(9))


def _on(t_ns: int = 0, duration_ns: int = -1, mask: int = 0x0F, pct: float = 100.0,
        intensity: float = 1.0) -> LedEmission:
    return LedEmission(t_ns, duration_ns, mask, pct, (intensity,) * 8)


def _scene(distance_m: float, alpha_deg: float, beta_deg: float, theta_deg: float = 35.0,
           emissions: Sequence[LedEmission] | None = None, face_deg: float = 0.0
           ) -> tuple[OpticalBody, Emitter, np.ndarray]:
    """A receiver at 1 AU holding θ, and an emitter at ``distance_m`` where its sensor sees
    bearing (α, β); the emitter's front face turned ``face_deg`` away from the receiver."""
    rx_pos = np.array([AU * math.cos(0.3), AU * math.sin(0.3), 0.0])
    att = attitude_from_theta(math.radians(theta_deg))
    rx = OpticalBody.from_arrays(rx_pos, att)
    los = _local_axes(rx_pos) @ att @ _dir(alpha_deg, beta_deg)  # inertial
    tx_pos = rx_pos + distance_m * los
    back = -los
    if face_deg:
        side = _unit(np.cross(back, [0.0, 0.0, 1.0]))
        f = math.radians(face_deg)
        back = math.cos(f) * back + math.sin(f) * side
    em = Emitter(OpticalBody((float(tx_pos[0]), float(tx_pos[1]), float(tx_pos[2])),
                             _facing(tx_pos, back)),
                 list(emissions) if emissions is not None else [_on()],
                 LedLayout(positions_body_m=((0.0, 0.0, 0.0),) * 4 + ((0.0, 0.0, 0.0),) * 4))
    return rx, em, los


def _background(sun_dir: Sequence[float] | np.ndarray, k: float = 10.0,
                irradiance: float = 1361.0) -> FlashBackground:
    return flash_background(sun_dir, irradiance, RHO_1AU, SENSOR, MODE, T_EXP, k)


DARK_FIELD = (0.0, -math.sin(math.radians(75.0)), math.cos(math.radians(75.0)))  # sun out of view


# ---------------------------------------------------------------------------------------
# The channel: geometry, inverse square, timing
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(("alpha_deg", "beta_deg"), [(0.0, 0.0), (20.0, -12.0), (-40.0, 25.0)])
def test_bearing_and_inverse_square_at_the_aperture(alpha_deg: float, beta_deg: float) -> None:
    for d in (1000.0, 2000.0):
        rx, em, _ = _scene(d, alpha_deg, beta_deg)
        seen = flashes_seen([em], rx, 0, round(T_EXP * NS))
        assert len(seen) == 4  # the four front-face LEDs; the back face looks away
        f = seen[0]
        # positions of 1.5e11 m carry 3e-5 m of rounding: 3e-8 rad over 1 km
        assert f.tan_alpha == pytest.approx(math.tan(math.radians(alpha_deg)), abs=1e-7)
        assert f.tan_beta == pytest.approx(math.tan(math.radians(beta_deg)), abs=1e-7)
        assert f.distance_m == pytest.approx(d, rel=1e-7)
        assert f.beam_angle_rad == pytest.approx(0.0, abs=1e-6)
        assert f.irradiance_w_m2 == pytest.approx(1.0 / d**2, rel=1e-7)
        # lit from t = 0 at the emitter: its light arrives d/c into the exposure
        assert f.fluence_j_m2 == pytest.approx((T_EXP - d / 299_792_458.0) / d**2, rel=1e-6)


def test_lambertian_beam_and_percent() -> None:
    rx, em, _ = _scene(1500.0, 5.0, 5.0, emissions=[_on(pct=50.0)], face_deg=40.0)
    (f, *_) = flashes_seen([em], rx, 0, round(T_EXP * NS))
    assert math.degrees(f.beam_angle_rad) == pytest.approx(40.0, abs=1e-6)
    assert f.irradiance_w_m2 == pytest.approx(0.5 * math.cos(math.radians(40.0)) / 1500.0**2,
                                              rel=1e-7)
    rx, em, _ = _scene(1500.0, 5.0, 5.0, emissions=[_on(mask=0xFF)], face_deg=100.0)
    # the front face looks away: the back face's LEDs are seen
    assert [s.led for s in flashes_seen([em], rx, 0, round(T_EXP * NS))] == [4, 5, 6, 7]


def test_overlap_of_a_pulse_with_the_exposure_and_the_light_time() -> None:
    d = 3000.0
    delay = round(d / 299_792_458.0 * 1e9)  # 10 µs
    pulse = [_on(20_000_000, 30_000_000), _on(80_000_000)]  # 30 ms pulse, then on again
    rx, em, _ = _scene(d, 10.0, 0.0, emissions=pulse)
    (f, *_) = flashes_seen([em], rx, 35_000_000, 60_000_000)  # exposure [35, 95) ms
    on_ns = (50_000_000 + delay - 35_000_000) + (95_000_000 - 80_000_000 - delay)
    assert f.on_time_s == pytest.approx(on_ns * 1e-9, abs=1e-9)
    assert f.fluence_j_m2 == pytest.approx(on_ns * 1e-9 / d**2, rel=1e-6)
    # A new emission cuts the one before short; OFF (mask 0) has no interval.
    iv = on_intervals([_on(0, 50), _on(10, -1), _on(30, -1, mask=0)], 0, 100)
    assert [(i.start_ns, i.end_ns) for i in iv] == [(0, 10), (10, 30)]


def test_no_flash_outside_the_field_of_view() -> None:
    rx, em, _ = _scene(1000.0, 61.0, 0.0)
    assert flashes_seen([em], rx, 0, 1_000_000) == []
    out = flashes_seen([em], rx, 0, 1_000_000, include_outside_fov=True)
    assert out and not any(f.in_fov for f in out)
    assert math.degrees(out[0].incidence_rad) == pytest.approx(61.0, abs=1e-6)
    # a wider baffle sees it
    assert flashes_seen([em], rx, 0, 1_000_000, SensorPose(fov_deg=62.0))
    # and the renderer drops what is off the detector or the field
    bg = _background(DARK_FIELD)
    _, truth = render_flash_frame(_dir(61.0, 0.0)[None, :], [1e-3], bg, np.random.default_rng(0))
    assert not truth.visible[0]


def test_sun_direction_and_angle_to_the_sun() -> None:
    rx, em, _ = _scene(1000.0, 0.0, 0.0, theta_deg=35.0)
    sun = sun_direction_sensor(rx)
    # θ = 35°: the normal is 35° from the sun line, so the sun is 35° off the boresight
    assert math.degrees(math.acos(sun[2])) == pytest.approx(35.0, abs=1e-9)
    (f, *_) = flashes_seen([em], rx, 0, 1_000_000)
    assert math.degrees(f.sun_angle_rad) == pytest.approx(35.0, abs=1e-6)


# ---------------------------------------------------------------------------------------
# Photometry and geometry of the rendered frame, through on-board detection
# ---------------------------------------------------------------------------------------


def test_an_led_is_not_detectable_in_sun_mode() -> None:
    # 1 W/sr at 1 km through the ND 1e-3 pinhole of 40 µm for 200 µs
    by_hand = 1e-6 * 1e-3 * math.pi * 20e-6**2 * 200e-6 * 0.5 / 3.6e-19
    assert sun_mode_led_electrons(1.0, 1000.0) == pytest.approx(by_hand, rel=1e-12)
    assert by_hand < 1e-3  # a thousandth of an electron against 10 e⁻ of read noise


def _detect(dirs: Sequence[np.ndarray], fluence: Sequence[float], bg: FlashBackground,
            seed: int) -> tuple[FlashFrameResult, FlashTruth]:
    readout, truth = render_flash_frame(np.array(dirs), np.array(fluence), bg,
                                        np.random.default_rng(seed))
    return detect_flashes(readout.cutouts, readout.cutout_x0, readout.cutout_y0, SHEET,
                          exposure_s=readout.exposure_s), truth


def test_detected_flux_falls_as_inverse_square() -> None:
    bg = _background(DARK_FIELD)
    means = []
    for d in (1000.0, 2000.0, 4000.0):
        fluence = 1.0 / d**2 * T_EXP  # 1 W/sr on axis, lit the whole exposure
        sig = []
        for seed in range(40):
            result, _ = _detect([_dir(3.0, -2.0)], [fluence], bg, seed)
            assert len(result.flashes) == 1
            sig.append(result.flashes[0].signal_e)
            e = result.flashes[0].irradiance_w_m2
            assert range_from_irradiance_m(1.0, e) == pytest.approx(d, rel=0.06)
        means.append(float(np.mean(sig)))
        # the photon budget by hand: F · A · T · cos θ · QE / E_ph
        cos_i = float(_dir(3.0, -2.0)[2])
        assert means[-1] == pytest.approx(fluence * E_PER_J_M2 * cos_i, rel=0.015)
    assert means[0] / means[1] == pytest.approx(4.0, rel=0.02)
    assert means[1] / means[2] == pytest.approx(4.0, rel=0.03)


@pytest.mark.parametrize(("alpha_deg", "beta_deg"),
                         [(0.0, 0.0), (25.0, -10.0), (-45.0, 30.0), (55.0, 0.0)])
def test_bearing_where_the_projection_puts_it(alpha_deg: float, beta_deg: float) -> None:
    bg = _background(DARK_FIELD)
    col = CX + H_OVER_P * math.tan(math.radians(alpha_deg))
    row = CY + H_OVER_P * math.tan(math.radians(beta_deg))
    err = []
    for seed in range(10):
        result, truth = _detect([_dir(alpha_deg, beta_deg)], [T_EXP / 3000.0**2], bg, seed)
        assert truth.spot_x_px[0] == pytest.approx(col, abs=1e-9)
        assert truth.spot_y_px[0] == pytest.approx(row, abs=1e-9)
        (f,) = result.flashes
        err.append(math.hypot(f.centroid_x_px - col, f.centroid_y_px - row))
        assert math.degrees(f.alpha_rad) == pytest.approx(alpha_deg, abs=0.01)
        assert math.degrees(f.beta_rad) == pytest.approx(beta_deg, abs=0.01)
    assert float(np.sqrt(np.mean(np.square(err)))) < 0.05  # px, at a peak SNR > 100


def test_no_detection_inside_the_suns_glare() -> None:
    sun = _dir(30.0, 0.0)
    bg = _background(sun)
    assert bg.guard_radius_px > 24.0
    near = _dir(30.0 + 2.0, 0.0)  # 2° from the sun: inside the guard
    far = _dir(-10.0, 15.0)  # 40° from it
    bright = T_EXP / 300.0**2  # 1 W/sr at 300 m: far above any threshold
    for seed in range(5):
        result, truth = _detect([near, far], [bright, bright], bg, seed)
        assert truth.in_guard.tolist() == [True, False]
        bearings = [(round(math.degrees(f.alpha_rad)), round(math.degrees(f.beta_rad)))
                    for f in result.flashes]
        assert bearings == [(-10, 15)]


def test_saturated_flash_is_measured_from_its_wings() -> None:
    bg = _background(DARK_FIELD)
    fluence = T_EXP / 250.0**2  # 1 W/sr at 250 m: the peak is 16 × the full well
    got = []
    for seed in range(10):
        result, truth = _detect([_dir(-5.0, 8.0)], [fluence], bg, seed)
        (f,) = result.flashes
        assert f.saturated and truth.peak_e[0] > 5 * 20000.0
        got.append(range_from_irradiance_m(1.0, f.irradiance_w_m2))
    assert float(np.mean(got)) == pytest.approx(250.0, rel=0.02)


# ---------------------------------------------------------------------------------------
# Noise: detection probability, false alarms, the statistics of the sparse readout
# ---------------------------------------------------------------------------------------


def _phi(z: np.ndarray) -> np.ndarray:
    return np.asarray(np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi))


def _q(z: float) -> float:
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def _pixel_tail(lam: float, x_e: float) -> float:
    """P(Poisson(lam) + N(0, READ²) ≥ x_e), summed term by term."""
    total, p = 0.0, math.exp(-lam)
    for q in range(int(lam + 12.0 * math.sqrt(lam) + x_e + 12.0 * READ) + 1):
        total += p * _q((x_e - q) / READ)
        p *= lam / (q + 1)
    return total


def _sigma_hw(m_dn: float) -> float:
    return math.sqrt((READ**2 + max(m_dn - BIAS, 0.0) * GAIN) / GAIN**2 + 1.0 / 12.0)


def _event_probability(lam_pixel: float, lam_ring: float, k: float) -> float:
    """P(DN > m + k σ(m)) for a pixel of mean lam_pixel e⁻ and a ring of 24 pixels of mean
    lam_ring, integrating over the ring mean (Gaussian) on a fine grid."""
    mu = BIAS + lam_ring / GAIN
    s_m = math.sqrt(((READ**2 + lam_ring) / GAIN**2 + 1.0 / 12.0) / 24.0)
    ms = mu + s_m * np.linspace(-8.0, 8.0, 1601)
    w = _phi((ms - mu) / s_m)
    w /= w.sum()
    cache: dict[int, float] = {}
    total = 0.0
    for m, wi in zip(ms, w, strict=True):
        d = math.floor(m + k * _sigma_hw(m)) + 1  # the least DN above the threshold
        if d not in cache:
            cache[d] = _pixel_tail(lam_pixel, (d - BIAS - 0.5) * GAIN)
        total += wi * cache[d]
    return total


def test_tail_probability_against_the_direct_sum() -> None:
    for lam in (0.5, 3.3, 40.0, 400.0):
        for z in (1.0, 3.0, 5.0, 7.0):
            x = lam + z * math.sqrt(lam + READ**2)
            exact = _pixel_tail(lam, x)
            assert tail_probability(lam, READ, x) == pytest.approx(exact, rel=0.02)


def _free_pixels() -> int:
    return (1296 - 2 * 3) ** 2  # events need a whole 7 × 7 ring on the detector


@pytest.mark.parametrize("db", [6.0, 6.5])
def test_noise_events_of_the_sparse_readout_follow_the_tail(db: float) -> None:
    k = 10.0 ** (db / 10.0)
    bg = _background(DARK_FIELD, k)
    expected = _free_pixels() * _event_probability(DARK, DARK, k)
    assert bg.expected_noise_events == pytest.approx(expected, rel=0.03)
    rng = np.random.default_rng(11)
    frames = 50 if expected > 50 else 200
    counts = [render_flash_frame(np.zeros((0, 3)), np.zeros(0), bg, rng)[1].noise_events
              for _ in range(frames)]
    mean = float(np.mean(counts))
    assert mean == pytest.approx(expected,
                                 abs=4.0 * math.sqrt(expected / frames) + 0.03 * expected)
    # binomial ≈ Poisson: variance = mean, within the sample variance's own scatter
    assert float(np.var(counts)) == pytest.approx(expected, rel=4.0 * math.sqrt(2 / frames))


def test_full_frame_rendering_gives_the_same_noise_events() -> None:
    k = 10.0 ** (6.0 / 10.0)
    bg = _background(DARK_FIELD, k)
    expected = _free_pixels() * _event_probability(DARK, DARK, k)  # ≈ 99 per frame
    rng = np.random.default_rng(5)
    counts = [render_flash_full_frame(np.zeros((0, 3)), np.zeros(0), bg, rng)[2].window_events
              for _ in range(3)]
    assert float(np.mean(counts)) == pytest.approx(expected, abs=4.0 * math.sqrt(expected / 3))


def test_false_alarms_reported_by_the_device_against_the_threshold() -> None:
    rng = np.random.default_rng(2)
    for db, frames in ((7.0, 300), (10.0, 100)):
        k = 10.0 ** (db / 10.0)
        bg = _background(DARK_FIELD, k)
        expected = _free_pixels() * _event_probability(DARK, DARK, k)
        n = 0
        for _ in range(frames):
            readout, _ = render_flash_frame(np.zeros((0, 3)), np.zeros(0), bg, rng)
            n += len(detect_flashes(readout.cutouts, readout.cutout_x0, readout.cutout_y0,
                                    SHEET, exposure_s=T_EXP).flashes)
        per_frame = n / frames
        assert per_frame == pytest.approx(expected,
                                          abs=4.0 * math.sqrt(expected / frames) + 0.05 * expected)
    assert expected < 1e-12  # at the power-on 10 dB a false alarm never happens


def _spot_fractions(x: float, y: float) -> dict[tuple[int, int], float]:
    k = 1.0 / (math.sqrt(2.0) * SIGMA_PSF)

    def share(c: float, lo: float) -> float:
        return 0.5 * (math.erf((lo + 1.0 - c) * k) - math.erf((lo - c) * k))

    return {(i, j): share(x, j - 0.5) * share(y, i - 0.5)
            for i in range(round(y) - 2, round(y) + 3) for j in range(round(x) - 2, round(x) + 3)}


def _gaussian_detection_probability(n_e: float, x: float, y: float, k: float,
                                    background_e: float = DARK) -> float:
    """The Gaussian tail: each spot pixel's DN − ring mean is Gaussian; an event when it
    passes k σ (the integer DN smooths the threshold by a uniform step, variance 1/12)."""
    miss = 1.0
    b = background_e
    for f in _spot_fractions(x, y).values():
        lam = b + n_e * f
        mean = (lam - b) / GAIN
        var = (lam + READ**2) / GAIN**2 + ((READ**2 + b) / GAIN**2 + 1 / 12) / 24 + 1 / 12
        miss *= 1.0 - _q((k * _sigma_hw(BIAS + b / GAIN) - mean) / math.sqrt(var))
    return 1.0 - miss


def _halo_by_hand(sun_sensor: np.ndarray, x: float, y: float) -> float:
    """The sun's scattered light in pixel (x, y): N_sun · 1e-6 / φ² · Ω_px, with N_sun its
    in-band charge through the lens (55 W/m² at 1 AU) and Ω_px = (p/h)² cos³θ."""
    n_sun = 55.0 * T_EXP * E_PER_J_M2 * float(sun_sensor[2])
    los = _unit([(x - CX) / H_OVER_P, (y - CY) / H_OVER_P, 1.0])
    phi = math.acos(float(np.dot(los, sun_sensor)))
    return n_sun * 1e-6 / phi**2 * float(los[2]) ** 3 / H_OVER_P**2


def test_detection_probability_against_the_gaussian_tail() -> None:
    bg = _background(DARK_FIELD)
    d = _dir(0.0, 0.0)
    x = y = CX  # the spot on a pixel corner (the principal point is between pixels)
    rng = np.random.default_rng(9)
    for peak_snr in (8.5, 10.0, 11.5):
        # the spot's electrons that put its brightest pixel at peak_snr σ
        f_peak = max(_spot_fractions(x, y).values())
        n_e = peak_snr * math.sqrt(READ**2 + DARK) / f_peak
        fluence = n_e / E_PER_J_M2
        predicted = _gaussian_detection_probability(n_e, x, y, 10.0)
        frames = 300
        hits = 0
        for _ in range(frames):
            readout, _ = render_flash_frame(d[None, :], [fluence], bg, rng)
            res = detect_flashes(readout.cutouts, readout.cutout_x0, readout.cutout_y0, SHEET,
                                 exposure_s=T_EXP)
            hits += any(math.hypot(f.centroid_x_px - x, f.centroid_y_px - y) < 2.0
                        for f in res.flashes)
        sd = math.sqrt(predicted * (1.0 - predicted) / frames)
        assert hits / frames == pytest.approx(predicted, abs=4.0 * sd + 0.02), peak_snr


# ---------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------


def test_messages_round_trip_and_refuse_malformed_payloads() -> None:
    e = LedEmission(123, 4_000, 0x0F, 50.0, (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0))
    assert LedEmission.unpack(e.pack()) == e
    assert e.intensity_w_sr(1) == 1.0 and e.intensity_w_sr(7) == 0.0
    c = FlashSensorConfig(5, 2, 7, 100_000_000, 65_535_000, 10.0)
    assert FlashSensorConfig.unpack(c.pack()) == c
    bg = _background(_dir(30.0, 0.0))
    readout, _ = render_flash_frame(np.array([_dir(0.0, 0.0)]), [T_EXP / 1e6], bg,
                                    np.random.default_rng(1))
    msg = flash_image_message(readout, 42)
    back = FlashImage.unpack(msg.pack())
    assert back == msg and back.n_cutouts == 1 and back.guard_r_px > 0
    a = detect_flash_image(back, SHEET)
    b = detect_flashes(readout.cutouts, readout.cutout_x0, readout.cutout_y0, SHEET,
                       exposure_s=readout.exposure_s)
    assert [(f.centroid_x_px, f.centroid_y_px, f.signal_e) for f in a.flashes] == [
        (f.centroid_x_px, f.centroid_y_px, f.signal_e) for f in b.flashes]
    assert a.flashes[0].irradiance_w_m2 == pytest.approx(b.flashes[0].irradiance_w_m2, rel=1e-12)
    good = (e.pack(), c.pack(), msg.pack())
    for cls, payload in zip((LedEmission, FlashSensorConfig, FlashImage), good, strict=True):
        with pytest.raises(WireFormatError):
            cls.unpack(payload[:-1])  # type: ignore[attr-defined]
        with pytest.raises(WireFormatError):
            cls.unpack(bytes([0x20]) + payload[1:])  # type: ignore[attr-defined]
    with pytest.raises(WireFormatError):
        LedEmission(0, -2, 1, 50.0, (1.0,) * 8)
    with pytest.raises(WireFormatError):
        LedEmission(0, -1, 1, 150.0, (1.0,) * 8)


# ---------------------------------------------------------------------------------------
# Symbol timing: an on/off link between two drifting clocks
# ---------------------------------------------------------------------------------------


def _link(distance_m: float, bits: Sequence[int], seed: int, data_pct: float = 100.0
          ) -> tuple[list[int], float]:
    """Send ``bits`` NRZ at FrameRate/4 from a sail whose clock runs +100 ppm to one whose
    clock runs −100 ppm, frames not aligned with the bits: a start bit at full intensity,
    the data at ``data_pct``. The receiver takes the start from the first frame that saw
    it and samples the frame nearest each bit's centre by its own clock. Returns (decoded,
    the largest peak SNR seen)."""
    codec = Codec(dbc_path())
    tx_clock = SailClockModel(offset_ns=7_123_456_789, drift_ppm=100.0)
    rx_clock = SailClockModel(offset_ns=123_456_789, drift_ppm=-100.0)
    led = LedDevice(tx_clock)
    led.on_tick(0, NS)
    bit_sail_ns = 400_000_000  # 2.5 bit/s in the sender's time
    start_sail = tx_clock.sail_ns(300_000_000)
    emissions = []
    for n, b in enumerate([1, *bits, 0]):  # a start bit, the data, a stop
        t = sim_ns_at_sail(tx_clock, start_sail + n * bit_sail_ns)
        led.on_frame(codec.encode("FSW_Heartbeat", NodeId=1, State=1), t)
        _, e = led.on_frame(codec.encode("LED_Cmd", Mode=1 if b else 0, Pattern=0x0F,
                                         Intensity_pct=100.0 if n == 0 else data_pct,
                                         Duration_us=0), t)
        if e is not None:
            emissions.append(LedEmission(*e))
    rx, em, _ = _scene(distance_m, -20.0, 10.0, emissions=emissions)
    em = Emitter(em.body, emissions, em.layout)
    timing = flash_timing(rx_clock, 10, 0)
    bg = flash_background(sun_direction_sensor(rx), 1361.0, RHO_1AU, SENSOR, MODE,
                          timing.exposure_ns * 1e-9, 10.0)
    rng = np.random.default_rng(seed)
    frames = []  # (receiver sail time at mid-exposure, saw a flash)
    n_frames = (len(bits) + 3) * 4 + 4
    snr = 0.0
    for j in range(n_frames):
        t0 = timing.first_exposure_ns + j * timing.period_ns
        seen = flashes_seen([em], rx, t0, timing.exposure_ns)
        readout, truth = render_seen_flashes(seen, bg, rng)
        if len(seen):
            snr = max(snr, float(truth.peak_e.max() / truth.noise_e[0]))
        res = detect_flashes(readout.cutouts, readout.cutout_x0, readout.cutout_y0, SHEET,
                             exposure_s=readout.exposure_s)
        frames.append((rx_clock.sail_ns(t0 + timing.exposure_ns // 2), bool(res.flashes)))
    first = next(t for t, hit in frames if hit)
    start = first - timing.exposure_ns // 2  # the start bit began within a frame before
    decoded = []
    for n in range(1, len(bits) + 1):
        centre = start + round((n + 0.5) * bit_sail_ns)
        decoded.append(int(min(frames, key=lambda f: abs(f[0] - centre))[1]))
    return decoded, snr


def test_link_between_drifting_clocks_is_error_free_at_high_snr() -> None:
    bits = [int(b) for b in np.random.default_rng(4).integers(0, 2, 80)]
    decoded, snr = _link(2000.0, bits, seed=1)
    assert snr > 30.0
    assert decoded == bits


def test_link_bit_errors_come_where_the_snr_says() -> None:
    bits = [1, 0] * 40
    distance = 10_000.0  # the start bit: 40 σ, never missed
    x = CX + H_OVER_P * math.tan(math.radians(-20.0))
    y = CY + H_OVER_P * math.tan(math.radians(10.0))
    cos_i = float(_dir(-20.0, 10.0)[2])

    rx, _, _ = _scene(distance, -20.0, 10.0)
    background = DARK + _halo_by_hand(sun_direction_sensor(rx), x, y)  # 18° from the sun
    assert background > 100.0

    def p_detect_at(pct: float) -> float:
        n_e = T_EXP / distance**2 * 4 * pct / 100 * E_PER_J_M2 * cos_i  # 4 LEDs, one spot
        return _gaussian_detection_probability(n_e, x, y, 10.0, background)

    lo, hi = 1.0, 100.0  # the intensity at which a frame sees a data bit 60 % of the time
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if p_detect_at(mid) > 0.6 else (mid, hi)
    pct = round(hi * 2.0) / 2.0  # LED_Cmd's 0.5 % steps
    p_detect = p_detect_at(pct)
    assert 0.3 < p_detect < 0.85
    decoded, _ = _link(distance, bits, seed=3, data_pct=pct)
    ones = [d for b, d in zip(bits, decoded, strict=True) if b == 1]
    zeros = [d for b, d in zip(bits, decoded, strict=True) if b == 0]
    assert sum(zeros) == 0  # no false alarm at 10 dB
    miss = 1.0 - sum(ones) / len(ones)
    sd = math.sqrt(p_detect * (1.0 - p_detect) / len(ones))
    assert miss == pytest.approx(1.0 - p_detect, abs=4.0 * sd + 0.03)
