"""The stereo rig: its geometry, what its cameras see, the on-board processing, the device
on the bus and its messages, each against independent truth (geometry and photometry by
hand, frames decoded by the flight software's own ICD code)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from devices.icd import dbc_path
from devices.node import NS, AckResult, NodeState, SailClockModel
from devices.stereo import RigState, StereoDevice, StereoMode
from devices.stereo_optics import (
    StereoDatasheet,
    measure_target,
    next_exposure_s,
    track_step,
    triangulate,
)
from envsim import WireFormatError
from envsim.messages_stereo import StereoImage, StereoRigState
from envsim.render.camera import CameraParams, body_to_camera, project
from envsim.render.stereo import (
    STEREO_CAMERA,
    Asteroid,
    Led,
    RigPose,
    SailMirror,
    StereoConfigError,
    StereoScene,
    board_axes,
    converged_pan_deg,
    render_rig,
    render_stereo_camera,
    rig_cameras,
    rig_range_m,
)
from flightsw.icd import Codec
from hil.stereo_check import (
    _plot,
    ball_scene,
    converge,
    fit_disparity_sigma,
    range_error_table,
)

ROOT = Path(__file__).resolve().parent.parent
DS = StereoDatasheet()
F = STEREO_CAMERA.focal_px
CX, CY = STEREO_CAMERA.cx_px, STEREO_CAMERA.cy_px
# A camera at the body origin looking along body +z (identity pose)
PLAIN = replace(STEREO_CAMERA)
K_PX = (STEREO_CAMERA.aperture_area_m2 / F**2 * STEREO_CAMERA.qe
        / STEREO_CAMERA.photon_energy_j)  # e⁻ per (W/m²/sr · s) per pixel, by hand


def signal_e(image: np.ndarray, cam: CameraParams = STEREO_CAMERA) -> np.ndarray:
    """Background-subtracted signal in electrons (the dark charge is 20 e⁻/s)."""
    dark = cam.dark_current_e_s * cam.exposure_s
    return (image.astype(float) - cam.bias_dn) * cam.gain_e_per_dn - dark


# ---------------------------------------------------------------------------------------
# Rig geometry
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(("board_deg", "length_m", "h_m"), [(0.0, 1.0, 1000.0),
                                                           (30.0, 2.5, 300.0),
                                                           (-120.0, 10.0, 5000.0)])
def test_a_target_on_the_bisector_is_centred_in_both_cameras(board_deg: float,
                                                             length_m: float,
                                                             h_m: float) -> None:
    a = converged_pan_deg(length_m, h_m)
    assert math.tan(math.radians(a)) == pytest.approx(length_m / (2 * h_m))
    cam_a, cam_b = rig_cameras(RigPose(board_deg, length_m, a, a))
    phi = math.radians(board_deg)
    e_b = np.array([math.cos(phi), math.sin(phi), 0.0])
    normal = np.array([-math.sin(phi), math.cos(phi), 0.0])  # ẑ × ê_B, by hand
    assert np.allclose(cam_a.position_body_m, -0.5 * length_m * e_b)
    assert np.allclose(cam_b.position_body_m, 0.5 * length_m * e_b)
    target = h_m * normal
    for cam in (cam_a, cam_b):
        uv, on = project(body_to_camera(target[None], cam), cam)
        assert on[0] and uv[0] == pytest.approx([cam.cx_px, cam.cy_px], abs=1e-6)
    assert rig_range_m(length_m, a, a) == pytest.approx(h_m, rel=1e-12)


def test_image_axes_follow_the_dbc_conventions() -> None:
    cam_a, cam_b = rig_cameras(RigPose(0.0, 1.0, 0.0, 0.0))
    e_b, n = board_axes(0.0)
    assert np.allclose(e_b, [1, 0, 0]) and np.allclose(n, [0, 1, 0])
    # 1 km out on the normal, 10 m towards B and 5 m above the sail (+z)
    p = np.array([[10.0, 1000.0, 5.0]])
    (ua, va), _ = project(body_to_camera(p, cam_a), cam_a)[0][0], None
    (ub, vb), _ = project(body_to_camera(p, cam_b), cam_b)[0][0], None
    # A sees it towards B (+x); B, whose reported X is flipped, also towards B in columns
    assert ua - CX == pytest.approx(F * 10.5 / 1000.0, rel=1e-9)
    assert ub - CX == pytest.approx(F * 9.5 / 1000.0, rel=1e-9)
    # +y points away from the sail normal: a point above the sail is above the centre row
    assert va - CY == pytest.approx(-F * 5.0 / 1000.0, rel=1e-9)
    assert vb == pytest.approx(va)


def test_general_triangulation_by_hand() -> None:
    b_len, h, lateral, up = 2.0, 400.0, 30.0, -12.0
    a = math.degrees(math.atan((b_len / 2 + lateral) / h))
    b = math.degrees(math.atan((b_len / 2 - lateral) / h))
    assert rig_range_m(b_len, a, b) == pytest.approx(h, rel=1e-12)
    # camera A's image row for the elevation: tan ε = −Y / √(X² + f²)
    x_a = 0.0
    y_a = -F * up / math.hypot(h, b_len / 2 + lateral)
    hh, lat, el = triangulate(a, b, b_len, y_a, x_a, F)
    assert (hh, lat, el) == pytest.approx((h, lateral, up), rel=1e-9)


def test_rig_pose_rejects_bad_values() -> None:
    with pytest.raises(StereoConfigError, match="board_length_m"):
        RigPose(board_length_m=0.0)
    with pytest.raises(StereoConfigError, match="pan_b_deg"):
        RigPose(pan_b_deg=90.0)
    with pytest.raises(StereoConfigError, match="semi_axes_m"):
        Asteroid((0, 0, 10.0), (1.0, -1.0, 1.0))
    with pytest.raises(StereoConfigError, match="sun_dir_body"):
        StereoScene((0.0, 0.0, 0.0))
    with pytest.raises(StereoConfigError, match="intensity_w_sr"):
        Led((0, 0, 1.0), -1.0)


# ---------------------------------------------------------------------------------------
# What the cameras see
# ---------------------------------------------------------------------------------------


def sphere_at(z_m: float, r_m: float, phase_deg: float, law: str = "lommel-seeliger",
              au: float = 2.5) -> StereoScene:
    """A sphere on the plain camera's axis, the sun at ``phase_deg`` from the line back to
    the camera, turned towards +x."""
    ph = math.radians(phase_deg)
    sun = (math.sin(ph), 0.0, -math.cos(ph))
    return StereoScene.at_distance(sun, au, asteroid=Asteroid((0.0, 0.0, z_m), (r_m,) * 3,
                                                              law=law))  # type: ignore[arg-type]


def sphere_rays(z_m: float, r_m: float, sun: np.ndarray, samples: int = 4
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An independent numpy ray trace of a sphere on the plain camera's axis, ``samples``²
    rays per pixel: (hit, μ₀, μ, ray norms)."""
    r_px = F * r_m / math.sqrt(z_m**2 - r_m**2)
    n = int(r_px) + 3
    g = (np.arange(-n * samples, n * samples) + 0.5) / samples
    u, v = np.meshgrid(g, g)
    d = np.stack([u / F, v / F, np.ones_like(u)], axis=-1)
    c = np.array([0.0, 0.0, z_m])
    a = (d * d).sum(-1)
    b = -(d @ c)
    disc = b * b - a * (c @ c - r_m * r_m)
    hit = disc > 0
    t = (-b - np.sqrt(np.where(hit, disc, 0.0))) / a
    nrm = (d * t[..., None] - c) / r_m
    return hit, nrm @ sun, -(nrm * d).sum(-1) / np.sqrt(a), np.sqrt(a)


def ls_sphere_flux(z_m: float, r_m: float, sun: np.ndarray, albedo: float, e_sun: float,
                   samples: int = 4) -> float:
    """Σ over the image of L·Ω (W/m² at the aperture, Ω = 1/f² per pixel, as the camera
    model) for a Lommel–Seeliger sphere on the plain camera's axis."""
    hit, mu0, mu, _ = sphere_rays(z_m, r_m, sun, samples)
    lit = hit & (mu0 > 0)
    radiance = np.where(lit, e_sun * 2 * albedo / math.pi * mu0 / (mu0 + mu), 0.0)
    return float(radiance.sum() / samples**2 / F**2)


@pytest.mark.parametrize(("z_m", "r_m"), [(1000.0, 50.0), (300.0, 40.0), (5000.0, 90.0)])
def test_sphere_at_full_phase_has_the_size_its_distance_gives(z_m: float, r_m: float) -> None:
    sun = np.array([0.0, 0.0, -1.0])  # behind the camera
    scene = StereoScene.at_distance(tuple(sun), 2.5, asteroid=Asteroid((0, 0, z_m), (r_m,) * 3))
    cam = replace(PLAIN, exposure_s=1e-4)
    frame, truth = render_stereo_camera(scene, cam, np.random.default_rng(1))
    # Perspective outline of a sphere: radius f R / √(Z² − R²) (≈ 2 f R / Z across)
    r_px = F * r_m / math.sqrt(z_m**2 - r_m**2)
    assert truth.outline_semi_axes_px == pytest.approx((r_px, r_px), rel=1e-9)
    assert truth.outline_centre_uv_px == pytest.approx((CX, CY), abs=1e-9)
    assert truth.phase_angle_deg == pytest.approx(0.0, abs=1e-6)
    sig = signal_e(frame.image, cam)
    # The size from the image alone: pixels above half the level just inside the edge (a
    # blurred edge crosses half its level where the edge is; the level is taken near the
    # limb because the disk brightens slightly towards it)
    rows, cols = np.indices(sig.shape)
    rho = np.hypot(cols - CX, rows - CY)
    edge_level = np.median(sig[(rho > r_px - 4) & (rho < r_px - 2)])
    area = float((sig > 0.5 * edge_level).sum())
    assert math.sqrt(area / math.pi) == pytest.approx(r_px, abs=0.2)
    # The flux against an independent ray trace (the disk brightens a little towards its
    # limb: each point's own phase grows to R/Z there)
    e_sun = 1361.0 / 2.5**2
    expected = ls_sphere_flux(z_m, r_m, sun, 0.15, e_sun) * (
        cam.aperture_area_m2 * cam.exposure_s * cam.qe / cam.photon_energy_j)
    assert sig.sum() == pytest.approx(expected, rel=0.002)
    assert truth.target_electrons == pytest.approx(expected, rel=0.002)
    assert truth.lit_fraction == pytest.approx(1.0, abs=1e-9)


def test_lambert_sphere_centre_radiance_by_hand() -> None:
    cam = replace(PLAIN, exposure_s=1e-4)
    frame, _ = render_stereo_camera(sphere_at(500.0, 60.0, 0.0, "lambert"), cam,
                                    np.random.default_rng(2))
    # Lambert albedo 3p/2: the centre of the disk (μ₀ = 1) has L = (3p/2) E / π
    e_sun = 1361.0 / 2.5**2
    expected = 1.5 * 0.15 * e_sun / math.pi * K_PX * cam.exposure_s
    centre = signal_e(frame.image, cam)[238:242, 317:322].mean()
    assert centre == pytest.approx(expected, rel=0.01)


def test_ellipsoid_outline_follows_its_orientation() -> None:
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    rot = (c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)  # 30° about the line of sight
    ast = Asteroid((0.0, 0.0, 2000.0), (80.0, 40.0, 40.0), rot)
    scene = StereoScene.at_distance((0.0, 0.0, -1.0), 2.5, asteroid=ast)
    _, truth = render_stereo_camera(scene, PLAIN, np.random.default_rng(3))
    major, minor = truth.outline_semi_axes_px
    # viewed along its 40 m axis from 2 km: semi-axes f·80/√(Z² − 40²), f·40/√(…)
    assert major == pytest.approx(F * 80 / math.sqrt(2000**2 - 40**2), rel=2e-4)
    assert minor == pytest.approx(F * 40 / math.sqrt(2000**2 - 40**2), rel=1e-6)
    assert truth.outline_angle_deg % 180.0 == pytest.approx(30.0, abs=1e-6)


@pytest.mark.parametrize("phase_deg", [45.0, 90.0, 135.0])
def test_terminator_and_lit_share_follow_the_phase(phase_deg: float) -> None:
    z, r = 1000.0, 60.0
    ph = math.radians(phase_deg)
    sun = np.array([math.sin(ph), 0.0, -math.cos(ph)])  # α from the line back to the camera
    cam = replace(PLAIN, exposure_s=3e-4)
    scene = StereoScene.at_distance(tuple(sun), 2.5, asteroid=Asteroid((0, 0, z), (r,) * 3))
    frame, truth = render_stereo_camera(scene, cam, np.random.default_rng(4))
    assert truth.phase_angle_deg == pytest.approx(phase_deg, abs=1e-6)
    # the lit part of the disk: (1 + cos α)/2 seen from afar; from 1 km the camera sees
    # the sphere from a cone, so count the independent ray trace's lit rays instead
    hit, mu0, _, _ = sphere_rays(z, r, sun, samples=6)
    assert truth.lit_fraction == pytest.approx((hit & (mu0 > 0)).sum() / hit.sum(), abs=2e-3)
    far = StereoScene.at_distance(tuple(sun), 2.5, asteroid=Asteroid((0, 0, 1e4), (100.0,) * 3))
    _, t_far = render_stereo_camera(far, cam, np.random.default_rng(4))  # R/Z = 1 %
    assert t_far.lit_fraction == pytest.approx((1 + math.cos(ph)) / 2, abs=0.015)
    # The terminator where it crosses the plane of sun, centre and camera: the point of
    # the great circle ⟂ sun in that plane that faces the camera, projected by hand
    c = np.array([0.0, 0.0, z])
    tangent = c / z - (c / z @ sun) * sun
    tangent /= np.linalg.norm(tangent)
    p = c - r * tangent  # (the other one faces away)
    u_term = CX + F * p[0] / p[2]
    assert truth.sun_image_dir == pytest.approx((1.0, 0.0), abs=1e-9)
    assert truth.terminator_uv_px[0] == pytest.approx(u_term, abs=1e-6)
    r_px = F * r / math.sqrt(z * z - r * r)
    # from afar, the orthographic rule: the terminator at r cos α behind the centre
    r_far = F * 100.0 / math.sqrt(1e8 - 1e4)
    assert t_far.terminator_uv_px[0] == pytest.approx(CX - r_far * math.cos(ph), abs=0.3)
    # and in the image: dark beyond it, lit inside it, along the centre row
    row = signal_e(frame.image, cam)[238:242].mean(axis=0)
    noise = 5.0 * cam.read_noise_e / 2.0  # 5 σ of a 4-row mean
    dark_side = np.arange(math.floor(CX - r_px) + 3, math.floor(u_term) - 2)
    lit_side = np.arange(math.ceil(u_term) + 3, math.ceil(CX + r_px) - 3)
    assert np.all(np.abs(row[dark_side]) < noise)
    assert np.all(row[lit_side] > noise)
    assert truth.photocentre_uv_px[0] > CX + 1.0  # the centroid moves towards the sun


def test_led_flux_falls_as_the_inverse_square_and_lands_where_projected() -> None:
    cam = replace(PLAIN, exposure_s=1e-3)  # the peak pixel holds 11,000 e⁻ at 400 m
    sums = []
    for d in (400.0, 800.0):
        led = Led((0.05 * d, -0.02 * d, d), 0.5)  # same direction, twice as far
        scene = StereoScene.at_distance((1.0, 0.0, 0.0), 2.5, leds=(led,))
        frame, truth = render_stereo_camera(scene, cam, np.random.default_rng(5))
        (u, v), = truth.led_uv_px
        assert (u, v) == pytest.approx((CX + F * 0.05, CY - F * 0.02), abs=1e-9)
        sig = signal_e(frame.image, cam)
        rows, cols = np.indices(sig.shape)
        near = (cols - u) ** 2 + (rows - v) ** 2 <= 36
        total = sig[near].sum()
        # I/d² at the aperture, times A t QE / E_ph: by hand
        expected = 0.5 / d**2 * cam.aperture_area_m2 * cam.exposure_s * cam.qe / 3.6e-19
        assert total == pytest.approx(expected, rel=0.03)
        cu = (sig * near * cols).sum() / total
        assert cu == pytest.approx(u, abs=0.05)
        sums.append(total)
    assert sums[0] / sums[1] == pytest.approx(4.0, rel=0.04)


def test_an_led_behind_the_asteroid_is_hidden() -> None:
    ast = Asteroid((0.0, 0.0, 1000.0), (50.0, 50.0, 50.0))
    scene = StereoScene.at_distance((0.0, 0.0, -1.0), 2.5, asteroid=ast,
                                    leds=(Led((0.0, 0.0, 2000.0), 5.0),
                                          Led((200.0, 0.0, 2000.0), 5.0)))
    _, truth = render_stereo_camera(scene, PLAIN, np.random.default_rng(6))
    assert truth.led_electrons[0] == 0.0 and math.isnan(truth.led_uv_px[0][0])
    assert truth.led_electrons[1] > 0.0


def test_sail_film_glints_only_where_the_sun_reflects_into_the_camera() -> None:
    d = 3000.0
    sun = np.array([0.8, 0.0, 0.6])  # 53° off the boresight: beyond the stray-light baffle
    view = np.array([0.0, 0.0, -1.0])  # from the film to the camera
    n_glint = (sun + view) / np.linalg.norm(sun + view)  # the mirror's normal for a glint
    tilt = math.radians(3.0)
    rot = np.array([[math.cos(tilt), 0, math.sin(tilt)], [0, 1, 0],
                    [-math.sin(tilt), 0, math.cos(tilt)]])
    cam = replace(PLAIN, exposure_s=1e-4)
    out = {}
    for name, n in (("glint", n_glint), ("dim", rot @ n_glint)):
        film = SailMirror((0.0, 0.0, d), tuple(n))
        scene = StereoScene.at_distance(tuple(sun), 1.0, mirrors=(film,))
        frame, truth = render_stereo_camera(scene, cam, np.random.default_rng(7))
        out[name] = (frame, truth, n)
    g_frame, g_truth, _ = out["glint"]
    assert g_truth.mirror_glint == (True,) and g_frame.saturated_px > 10
    d_frame, d_truth, n = out["dim"]
    assert d_truth.mirror_glint == (False,) and d_frame.saturated_px == 0
    # dim: Lambertian 2 %: L = 0.02 E cos i / π over the film's solid angle A cos e / d²
    cos_i, cos_e = float(n @ sun), float(n @ view)
    radiance = 0.02 * 1361.0 * cos_i / math.pi
    expected = radiance * 100.0 * cos_e / d**2 * cam.aperture_area_m2 * cam.exposure_s * (
        cam.qe / 3.6e-19)
    assert d_truth.mirror_electrons[0] == pytest.approx(expected, rel=0.01)
    assert signal_e(d_frame.image, cam)[200:280, 280:360].sum() == pytest.approx(
        expected, rel=0.03)


def test_the_sun_in_view_saturates_where_it_projects() -> None:
    sun = np.array([0.02, -0.01, 1.0])
    scene = StereoScene.at_distance(tuple(sun / np.linalg.norm(sun)), 1.0)
    frame, truth = render_stereo_camera(scene, PLAIN, np.random.default_rng(8))
    assert truth.sun_in_view
    u, v = truth.sun_uv_px
    assert (u, v) == pytest.approx((CX + F * 0.02, CY - F * 0.01), abs=1e-9)
    # the full well (20,000 e⁻ = 64 + 4000 DN), plus a DN or two of read noise
    assert abs(int(frame.image[round(v), round(u)]) - 4064) <= 5
    r_px = F * math.tan(4.6524e-3)  # the sun's disk at 1 AU: 7.7 px
    assert frame.saturated_px > math.pi * r_px**2
    # glare: the halo lifts pixels 40 px away well above the dark level
    assert signal_e(frame.image)[round(v), round(u) + 40] > 50.0
    # out of the field but within the baffle's 45°: uniform stray light; beyond: none
    level = []
    for off_deg in (20.0, 50.0):
        o = math.radians(off_deg)
        s = StereoScene.at_distance((math.sin(o), 0.0, math.cos(o)), 1.0)
        f, t = render_stereo_camera(s, PLAIN, np.random.default_rng(9))
        assert not t.sun_in_view
        level.append(signal_e(f.image).mean())
        assert level[-1] == pytest.approx(t.stray_e_px_s * PLAIN.exposure_s, abs=0.05)
    assert level[0] > 1.0 and level[1] == pytest.approx(0.0, abs=0.05)


def test_frames_are_reproducible_and_windows_see_the_same_target() -> None:
    scene = ball_scene(800.0, radius_m=8.0)
    pose = RigPose(0.0, 1.0, converged_pan_deg(1.0, 800.0), converged_pan_deg(1.0, 800.0))
    (fa, ta), (fb, _) = render_rig(scene, pose, np.random.default_rng(9))
    (fa2, _), (fb2, _) = render_rig(scene, pose, np.random.default_rng(9))
    assert np.array_equal(fa.image, fa2.image) and np.array_equal(fb.image, fb2.image)
    cam_a, _ = rig_cameras(pose)
    w, tw = render_stereo_camera(scene, cam_a, np.random.default_rng(10),
                                 window=(260, 180, 120, 120))
    assert w.image.shape == (120, 120) and (w.roi_x0, w.roi_y0) == (260, 180)
    full = measure_target(fa.image, 0, 0, DS)
    win = measure_target(w.image, w.roi_x0, w.roi_y0, DS)
    assert (win.u_px, win.v_px) == pytest.approx((full.u_px, full.v_px), abs=0.02)
    assert tw.photocentre_uv_px == pytest.approx(ta.photocentre_uv_px, abs=1e-9)


# ---------------------------------------------------------------------------------------
# On-board processing
# ---------------------------------------------------------------------------------------


def test_on_board_centroid_and_background_against_truth() -> None:
    ast = Asteroid((0.0, 1200.0, 0.0), (30.0, 24.0, 20.0))
    scene = StereoScene.at_distance((0.0, -0.6, 0.8), 2.5, asteroid=ast)
    pose = RigPose(0.0, 1.0, 0.02, 0.03)
    (fa, ta), (fb, tb) = render_rig(scene, pose, np.random.default_rng(11))
    for frame, truth in ((fa, ta), (fb, tb)):
        m = measure_target(frame.image, 0, 0, DS)
        assert m.valid and m.blobs == 1 and not m.sun_in_view
        assert (m.u_px, m.v_px) == pytest.approx(truth.photocentre_uv_px, abs=0.01)
        assert m.signal_e == pytest.approx(truth.target_electrons, rel=0.005)
        dark = STEREO_CAMERA.dark_current_e_s * STEREO_CAMERA.exposure_s
        assert m.background_dn == pytest.approx(64 + dark / 5.0, abs=0.03)


def test_the_tracking_hint_keeps_the_same_target_and_the_sun_is_passed_over() -> None:
    cam = replace(PLAIN, exposure_s=2e-4)
    small = Asteroid((-60.0, 0.0, 2000.0), (10.0, 10.0, 10.0))
    big = Asteroid((80.0, 30.0, 1500.0), (25.0, 25.0, 25.0))
    rng = np.random.default_rng(12)
    f1, t_small = render_stereo_camera(StereoScene.at_distance((0, 0, -1.0), 2.5,
                                                               asteroid=small), cam, rng)
    f2, t_big = render_stereo_camera(StereoScene.at_distance((0, 0, -1.0), 2.5,
                                                             asteroid=big), cam, rng)
    both = np.maximum(f1.image, f2.image)  # two bodies in one view
    m = measure_target(both, 0, 0, DS)
    assert m.blobs == 2
    assert (m.u_px, m.v_px) == pytest.approx(t_big.photocentre_uv_px, abs=0.05)
    hinted = measure_target(both, 0, 0, DS, hint_uv_px=t_small.target_uv_px)
    assert (hinted.u_px, hinted.v_px) == pytest.approx(t_small.photocentre_uv_px, abs=0.05)
    # the sun in the corner of the view: bigger than the target, but saturated
    sun = np.array([-0.12, -0.09, 1.0])
    f3, _ = render_stereo_camera(StereoScene.at_distance(tuple(sun / np.linalg.norm(sun)),
                                                         1.0), cam, rng)
    glare = np.maximum(f3.image, f1.image)
    g = measure_target(glare, 0, 0, DS)
    assert g.sun_in_view
    assert (g.u_px, g.v_px) == pytest.approx(t_small.photocentre_uv_px, abs=0.2)


def test_nothing_in_view_is_not_found() -> None:
    frame, _ = render_stereo_camera(StereoScene((1.0, 0.0, 0.0)), PLAIN,
                                    np.random.default_rng(13))
    m = measure_target(frame.image, 0, 0, DS)
    assert not m.found and not m.valid and m.blobs == 0


def test_track_step_puts_the_target_on_the_bisector() -> None:
    b_len, h, lateral = 1.0, 800.0, 25.0
    a_t = math.degrees(math.atan((b_len / 2 + lateral) / h))
    b_t = math.degrees(math.atan((b_len / 2 - lateral) / h))
    pan_a, pan_b = 0.5, -0.3
    xa = F * math.tan(math.radians(a_t - pan_a))
    xb = F * math.tan(math.radians(b_t - pan_b))
    step = track_step(pan_a, pan_b, 10.0, xa, xb, F)
    assert (step.a_deg, step.b_deg) == pytest.approx((a_t, b_t), abs=1e-9)
    # turning the board by −atan(lateral / h) puts the target on its normal
    assert step.board_angle_deg == pytest.approx(10.0 - math.degrees(math.atan(lateral / h)),
                                                 abs=1e-9)
    assert step.pan_a_deg == step.pan_b_deg and not step.converged
    done = track_step(0.1, 0.1, 0.0, 0.0, 0.0, F)
    assert done.converged and done.board_angle_deg == 0.0


def test_auto_exposure_aims_the_peak_at_half_the_well() -> None:
    ast = Asteroid((0.0, 0.0, 900.0), (40.0, 40.0, 40.0))
    scene = StereoScene.at_distance((0.0, 0.0, -1.0), 1.0, asteroid=ast)
    rng = np.random.default_rng(14)
    t = 2e-5
    for _ in range(4):
        frame, _ = render_stereo_camera(scene, PLAIN, rng, exposure_s=t)
        m = measure_target(frame.image, 0, 0, DS)
        t = next_exposure_s(m, t, DS)
    frame, _ = render_stereo_camera(scene, PLAIN, rng, exposure_s=t)
    m = measure_target(frame.image, 0, 0, DS)
    assert m.saturated_px == 0
    assert m.peak_e == pytest.approx(0.5 * DS.full_well_e, rel=0.1)


# ---------------------------------------------------------------------------------------
# The device on the bus
# ---------------------------------------------------------------------------------------


def fsw() -> Codec:
    return Codec(dbc_path())


def alive(dev: StereoDevice, codec: Codec, t_ns: int) -> None:
    """The flight computer's heartbeat reaches the rig at ``t_ns``."""
    dev.on_frame(codec.encode("FSW_Heartbeat", NodeId=1, State=1, Uptime_s=t_ns // NS), t_ns)


def status_of(dev: StereoDevice, codec: Codec, t_ns: int) -> dict[str, float]:
    alive(dev, codec, t_ns - NS // 2)
    outs = dev.on_tick(t_ns, NS)
    (st,) = [codec.decode(o.msg) for o in outs if o.msg.arbitration_id == 0x460]
    assert st.ok
    return st.signals


def rig_state(dev: StereoDevice) -> StereoRigState:
    (state,) = [StereoRigState.unpack(p) for p in dev.take_effects()]
    return state


def test_commands_slew_at_finite_rates_and_are_acknowledged() -> None:
    dev, codec = StereoDevice(SailClockModel()), fsw()
    dev.on_tick(0, NS)
    dev.take_effects()
    dev.on_frame(codec.encode("STR_CameraCmd", Mode=0, PanA_deg=25.0, PanB_deg=-5.0), 1)
    dev.on_frame(codec.encode("STR_BoardCmd", BoardAngle_deg=-20.0, BoardLength_m=1.5), 2)
    st = status_of(dev, codec, NS)
    s1 = rig_state(dev)
    assert st["CamAckResult"] == AckResult.ACCEPTED and st["BoardAckResult"] == 1
    assert st["RigState"] == RigState.SLEWING
    # 1 s at 10°/s, 5°/s and 5 cm/s
    assert (s1.pan_a_deg, s1.pan_b_deg) == pytest.approx((10.0, -5.0), abs=1e-6)
    assert s1.board_angle_deg == pytest.approx(-5.0, abs=1e-6)
    assert s1.board_length_m == pytest.approx(1.05, abs=1e-9)
    assert st["BoardAngle_deg"] == pytest.approx(-5.0) and st["BoardLength_m"] == 1.05
    assert not s1.capture  # IDLE asks for no images
    st = status_of(dev, codec, 11 * NS)
    s2 = rig_state(dev)
    assert (s2.pan_a_deg, s2.board_angle_deg, s2.board_length_m) == pytest.approx(
        (25.0, -20.0, 1.5))
    assert st["RigState"] == RigState.IDLE


def test_malformed_and_out_of_range_commands_are_rejected_and_counted() -> None:
    dev, codec = StereoDevice(SailClockModel()), fsw()
    dev.on_tick(0, NS)
    dev.on_frame(codec.encode("STR_CameraCmd", Mode=1, PanA_deg=85.0, PanB_deg=0.0), 1)
    assert dev.cam_ack[1] is AckResult.REJECTED_RANGE
    dev.on_frame(codec.encode("STR_BoardCmd", BoardAngle_deg=0.0, BoardLength_m=25.0), 2)
    assert dev.board_ack[1] is AckResult.REJECTED_RANGE
    bad = codec.encode("STR_CameraCmd", Mode=1, PanA_deg=1.0, PanB_deg=1.0)
    bad.data = bytearray([bad.data[0] ^ 0x5A, *bad.data[1:]])
    dev.on_frame(bad, 3)
    assert dev.cam_ack[1] is AckResult.REJECTED_CRC
    good = codec.encode("STR_CameraCmd", Mode=1, PanA_deg=1.0, PanB_deg=1.0)
    dev.on_frame(good, 4)
    assert dev.cam_ack[1] is AckResult.ACCEPTED
    dev.on_frame(good, 5)  # the same Counter again: stale
    assert dev.cam_ack[1] is AckResult.REJECTED_COUNTER
    short = can.Message(arbitration_id=0x0E1, data=b"\x00\x01\x02", is_extended_id=False)
    dev.on_frame(short, 6)
    assert dev.board_ack[1] is AckResult.REJECTED_RANGE  # wrong length
    assert dev.e2e_errors == 3 and dev.rejected == 5
    hb = codec.decode(dev.on_tick(NS, NS)[0].msg)
    assert hb.ok and hb.signals["E2eErrorCount"] == 3 and hb.signals["NodeId"] == 6
    # SAFE: commands are refused, the rig holds still, reports go on
    dev.on_frame(codec.encode("NMT_NodeCmd", TargetNodeId=6, Command=3, Magic=0xA55A), 7)
    assert dev.state is NodeState.SAFE
    dev.on_frame(codec.encode("STR_BoardCmd", BoardAngle_deg=5.0, BoardLength_m=1.0), 8)
    assert dev.board_ack[1] is AckResult.REJECTED_STATE


def test_without_the_flight_computer_the_rig_goes_safe_and_holds_still() -> None:
    dev, codec = StereoDevice(SailClockModel()), fsw()
    dev.on_tick(0, NS)
    dev.on_frame(codec.encode("STR_CameraCmd", Mode=0, PanA_deg=60.0, PanB_deg=0.0), 1)
    for k in range(1, 5):  # no FSW_Heartbeat: more than 3 s at the 4 s tick
        dev.on_tick(k * NS, NS)
    assert dev.state is NodeState.SAFE
    held = [StereoRigState.unpack(p) for p in dev.take_effects()][-1].pan_a_deg
    assert held == pytest.approx(40.0)  # 4 s at 10°/s, then no further
    dev.on_frame(codec.encode("STR_BoardCmd", BoardAngle_deg=5.0, BoardLength_m=1.0),
                 4 * NS + 1)
    assert dev.board_ack[1] is AckResult.REJECTED_STATE
    dev.on_tick(5 * NS, NS)
    assert rig_state(dev).pan_a_deg == held
    alive(dev, codec, 5 * NS + 10)  # the heartbeat is back: operational, moving again
    assert dev.state is NodeState.OPERATIONAL
    st = status_of(dev, codec, 6 * NS)
    assert rig_state(dev).pan_a_deg == pytest.approx(50.0) and st["RigState"] == 1


def test_nmt_reset_restarts_counters_and_stops_the_rig() -> None:
    dev, codec = StereoDevice(SailClockModel()), fsw()
    dev.on_tick(0, NS)
    dev.on_frame(codec.encode("STR_CameraCmd", Mode=2, PanA_deg=30.0, PanB_deg=30.0), 1)
    first = [o.msg for o in dev.on_tick(NS, NS)]
    dev.take_effects()
    assert [m.data[1] & 0xF for m in first] == [1, 1]
    dev.on_frame(codec.encode("NMT_NodeCmd", TargetNodeId=0, Command=1, Magic=0xA55A),
                 NS + 1)
    assert dev.resets == 1 and dev.mode is StereoMode.IDLE
    after = [o.msg for o in dev.on_tick(2 * NS, NS)]
    assert [m.data[1] & 0xF for m in after] == [0, 0]
    state = rig_state(dev)
    assert not state.capture
    pan = state.pan_a_deg
    dev.on_tick(3 * NS, NS)
    assert rig_state(dev).pan_a_deg == pan  # it stopped where it stood


def test_capture_sends_one_record_the_flight_software_decodes() -> None:
    h = 900.0
    scene = ball_scene(h, radius_m=6.0)
    pan = converged_pan_deg(1.0, h)
    dev, codec = StereoDevice(SailClockModel()), fsw()
    dev.on_tick(0, NS)
    dev.take_effects()
    dev.on_frame(codec.encode("STR_CameraCmd", Mode=1, PanA_deg=pan, PanB_deg=pan), 10)
    rng = np.random.default_rng(15)
    records = []
    for k in range(1, 4):
        t = k * NS
        alive(dev, codec, t - NS // 2)
        dev.on_tick(t, NS)
        state = rig_state(dev)
        if not state.capture:
            continue
        pose = RigPose(state.board_angle_deg, state.board_length_m, state.pan_a_deg,
                       state.pan_b_deg)
        (fa, ta), (fb, tb) = render_rig(scene, pose, rng, exposure_s=state.exposure_ns / NS)
        assert dev.on_stereo_image(t, 0, fa.image, 0, 0, state.exposure_ns, k) == []
        outs = dev.on_stereo_image(t, 1, fb.image, 0, 0, state.exposure_ns, k)
        records.append((outs, ta, tb, t))
    assert len(records) == 1  # CAPTURE: one record
    outs, ta, tb, t = records[0]
    rx = [codec.decode(o.msg) for o in outs]
    assert [r.name for r in rx] == ["STR_ImageA", "STR_ImageB", "STR_Angles"]
    assert all(r.ok for r in rx) and all(o.at_ns == t + dev.latency_ns for o in outs)
    assert len({o.msg.data[1] & 0xF for o in outs}) == 1  # one Counter for the record
    img_a, img_b, ang = (r.signals for r in rx)
    pan = round(pan, 2)  # STR_CameraCmd carries pans to 0.01°: the rig went there
    assert img_a["Valid"] == img_b["Valid"] == ang["Valid"] == 1
    assert img_a["X_px"] == pytest.approx(ta.photocentre_uv_px[0] - CX, abs=0.03)
    assert img_a["Y_px"] == pytest.approx(ta.photocentre_uv_px[1] - CY, abs=0.03)
    assert img_b["X_px"] == pytest.approx(-(tb.photocentre_uv_px[0] - CX), abs=0.03)
    assert img_a["FrameCounter"] == img_b["FrameCounter"] == 1
    a = pan + math.degrees(math.atan(img_a["X_px"] / F))
    assert ang["AngleA_deg"] == pytest.approx(a, abs=2e-4)
    assert ang["Converged"] == 1
    length = status_of(dev, codec, 5 * NS)["BoardLength_m"]
    h_est = length / (2 * math.tan(math.radians(0.5 * (ang["AngleA_deg"] + ang["AngleB_deg"]))))
    sigma = h * h / (F * length) * 0.02  # 0.02 px of disparity: 10 σ of the on-board scatter
    assert h_est == pytest.approx(h, abs=sigma)


def test_track_mode_servoes_the_board_onto_an_off_axis_ball() -> None:
    res = converge(range_m=1000.0, lateral_deg=3.0, seed=16)
    assert res["converged"] and res["frames"] <= 6
    assert res["board_angle_deg"] == pytest.approx(-3.0, abs=0.003)
    assert res["a_deg"] == pytest.approx(res["b_deg"], abs=0.002)
    assert res["range_m"] == pytest.approx(res["truth_range_m"], abs=15.0)  # ≈ 3 σ at 1 km


# ---------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------


def test_stereo_image_round_trip_and_malformed_payloads() -> None:
    pix = np.arange(12, dtype="<u2").reshape(3, 4)
    msg = StereoImage(123_456_789, 1, 250_000, 77, 10, 20, 4, 3, 2, pix.tobytes())
    back = StereoImage.unpack(msg.pack())
    assert back == msg and np.array_equal(back.image(), pix)
    raw = msg.pack()
    for bad in (raw[:10], bytes([0x21]) + raw[1:], raw[:1] + b"\x07" + raw[2:], raw[:-2],
                raw[:10] + b"\x02" + raw[11:]):
        with pytest.raises(WireFormatError):
            StereoImage.unpack(bad)


def test_rig_state_round_trip_and_malformed_payloads() -> None:
    s = StereoRigState(5 * NS, 0.0286, -0.0286, -3.5, 1.25, True, 180_000,
                       (0, 0, 0, 0), (100, 50, 128, 128))
    assert StereoRigState.unpack(s.pack()) == s
    raw = bytearray(s.pack())
    raw[10:18] = np.float64(np.nan).tobytes()  # pan A
    with pytest.raises(WireFormatError, match="pan_a_deg"):
        StereoRigState.unpack(bytes(raw))
    with pytest.raises(WireFormatError):
        StereoRigState.unpack(s.pack()[:-1])
    with pytest.raises(WireFormatError):
        StereoRigState.unpack(b"\x31")


# ---------------------------------------------------------------------------------------
# The range-error law
# ---------------------------------------------------------------------------------------


def test_range_error_follows_the_stereo_law(tmp_path: Path) -> None:
    rows = range_error_table(distances_m=(200.0, 800.0, 2500.0), pairs=14, seed=17)
    for r in rows:
        assert r.pairs == 14
        # δZ measured from the reported angles against Z²/(f·B)·δd from the same pairs
        assert r.ratio == pytest.approx(1.0, abs=0.25)
        assert abs(r.range_bias_m) < 4.0 * r.range_sd_m / math.sqrt(r.pairs) + 0.05
    fitted = fit_disparity_sigma(rows)
    assert 0.001 < fitted < 0.05
    png = tmp_path / "range.png"
    assert _plot(rows, fitted, str(png), F, 1.0) == "matplotlib"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _stereo_check(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil.stereo_check", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=300, check=False)


@pytest.mark.parametrize(("args", "message"), [
    (["--pairs", "0"], "argument --pairs: expected an integer ≥ 2 (a scatter needs two "
                       "pairs), got 0"),
    (["--pairs", "1"], "argument --pairs: expected an integer ≥ 2"),
    (["--pairs", "many"], "argument --pairs: expected an integer, got 'many'"),
    (["--seed", "-1"], "argument --seed: expected an integer ≥ 0, got -1"),
    (["--phase", "200"], "argument --phase: expected 0 … 180°, got 200"),
    (["--phase", "nan"], "argument --phase: expected 0 … 180°, got nan"),
    (["--png", "{tmp}/plot.xyz"], "--png {tmp}/plot.xyz: matplotlib cannot write .xyz files"),
    (["--png", "{tmp}"], "--png {tmp}: a folder; give the path of the image file"),
    (["--png", "{tmp}/a-file/x.png"], "--png {tmp}/a-file/x.png: cannot create its folder "
                                      "{tmp}/a-file (a file is in the way)"),
], ids=["pairs 0", "pairs 1", "pairs word", "seed", "phase 200", "phase nan", "png suffix",
        "png folder", "png under a file"])
def test_range_error_refuses_a_bad_option_before_it_renders(
        tmp_path: Path, args: list[str], message: str) -> None:
    (tmp_path / "a-file").write_text("")
    done = _stereo_check("range-error", *(a.format(tmp=tmp_path) for a in args))
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and done.stdout == ""
    assert done.stderr.splitlines()[-1].startswith(
        f"python -m hil.stereo_check: error: {message.format(tmp=tmp_path)}")


def test_range_error_makes_the_folder_of_its_png(tmp_path: Path) -> None:
    png = tmp_path / "not" / "yet" / "range.png"
    done = _stereo_check("range-error", "--pairs", "2", "--png", str(png), "--json")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["png"] == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
