"""``hil render``: a sensor image of a scenario, checked against independent geometry."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from hil.cli import main

ROOT = Path(__file__).resolve().parent.parent
DEMO = str(ROOT / "scenarios" / "demo.toml")


def test_sun_sensor_image_puts_the_spot_where_tan_alpha_says(tmp_path: Path) -> None:
    theta = -35.3
    status = main(["render", DEMO, "--sail", "0", "--device", "sunsensor", "--at", "30",
                   "--set", f"sail.0.theta_deg={theta}", "--out", str(tmp_path)])
    assert status == 0
    meta = json.loads((tmp_path / "slow-sunsensor-30s.json").read_text())
    img = cv2.imread(str(tmp_path / meta["image"]), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.shape == (1296, 1296)  # 12-bit sensor: 16-bit PNG
    assert meta["bit_depth"] == 12 and meta["sim_time_ns"] == 30_000_000_000
    # Independent truth: the mask at h = 2 mm over 5.5 µm pixels, tan α = x / h, α = −θ.
    x_expected = 647.5 + 2.0e-3 * math.tan(math.radians(-theta)) / 5.5e-6
    assert meta["truth"]["sun"]["spot_x_px"] == pytest.approx(x_expected, abs=1e-3)
    # The image itself: background-subtracted centroid of the bright spot.
    bias = float(np.median(img))
    sig = np.clip(img.astype(np.float64) - bias, 0.0, None)
    sig[sig < 50.0] = 0.0
    ys, xs = np.indices(sig.shape)
    assert (sig * xs).sum() / sig.sum() == pytest.approx(x_expected, abs=0.05)
    assert (sig * ys).sum() / sig.sum() == pytest.approx(647.5, abs=0.05)
    assert (tmp_path / meta["preview"]).exists()


@pytest.mark.parametrize(("args", "words"), [
    (["--sail", "7", "--device", "sunsensor"], "0 … 1"),
    (["--sail", "nobody", "--device", "sunsensor"], "no such sail"),
    (["--sail", "0", "--device", "radar"], "no renderer"),
    # a pose where there is none to set is not ignored
    (["--sail", "0", "--device", "sunsensor", "--pose", "board_deg=90"],
     "--pose: --device sunsensor has no pose to set; only stereo-a and stereo-b"),
])
def test_bad_requests_exit_2_with_a_message(args: list[str], words: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["render", DEMO, *args, "--at", "1", "--out", str(tmp_path)]) == 2
    assert words in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written
    # an --out it had to make is not left behind, empty, by a refused request
    assert main(["render", DEMO, *args, "--at", "1", "--out", str(tmp_path / "new")]) == 2
    assert not (tmp_path / "new").exists()


OPTICAL = str(ROOT / "scenarios" / "optical-link.toml")


@pytest.mark.parametrize("distance_km", [2.0, 4.0])  # nearer, the spot saturates
def test_flash_frame_shows_the_leds_with_the_photon_budget_by_hand(distance_km: float,
                                                                   tmp_path: Path) -> None:
    phase = 3.83e-7 * distance_km  # the leader ahead along the orbit, on the boresight
    assert main(["render", OPTICAL, "--sail", "follower", "--device", "flash", "--at", "1",
                 "--set", f"sail.1.phase_deg={phase}", "--out", str(tmp_path)]) == 0
    meta = json.loads((tmp_path / "follower-flash-1s.json").read_text())
    img = cv2.imread(str(tmp_path / meta["image"]), cv2.IMREAD_UNCHANGED).astype(np.float64)
    # By hand: four 1 W/sr LEDs face the receiver; E = I/d²; a 1 mm lens, 0.8 band filter,
    # QE 0.5, 3.6e-19 J photons, the exposure the sidecar states; 5 e⁻ per DN.
    d_m = distance_km * 1000.0 * 0.999994  # the orbit's chord, not its arc: 6 ppm shorter
    t = meta["truth"]["exposure_s"]
    lens_m2 = math.pi * 0.5e-3**2
    e_per_led = 1.0 / d_m**2 * t * lens_m2 * 0.8 * 0.5 / 3.6e-19
    box = img[637:659, 637:659]
    bias = float(img[100:300, 100:300].mean())  # dark level (a median of integers is biased)
    assert (box - bias).sum() * 5.0 == pytest.approx(4 * e_per_led, rel=0.03)
    _, xs = np.indices(box.shape)
    w = np.clip(box - bias, 0.0, None)
    w[w < 20.0] = 0.0
    assert 637 + (w * xs).sum() / w.sum() == pytest.approx(647.5, abs=0.05)  # on the boresight


def test_stereo_camera_sees_the_ball_at_the_size_its_distance_gives(tmp_path: Path) -> None:
    scenario = str(ROOT / "scenarios" / "stereo-ranging.toml")
    pan = math.degrees(math.atan(0.5 / 1000.0))  # camera A, 0.5 m off the centre line
    assert main(["render", scenario, "--sail", "0", "--device", "stereo-a", "--at", "0",
                 "--pose", "board_deg=90", "--pose", f"pan_a_deg={pan}",
                 "--out", str(tmp_path)]) == 0
    meta = json.loads((tmp_path / "sail0-stereo-a-0s.json").read_text())
    img = cv2.imread(str(tmp_path / meta["image"]), cv2.IMREAD_UNCHANGED).astype(np.float64)
    assert img.shape == (480, 640)
    # Independent truth: a 20 m sphere at 1 km (less the 0.5 m baseline offset) subtends
    # a disk of radius f R / sqrt(Z² − R²) px, fully lit (the sun is behind the camera).
    z_m, r_m, f_px = math.hypot(1000.0, 0.5), 20.0, 1663.0
    radius_px = f_px * r_m / math.sqrt(z_m**2 - r_m**2)
    dark = float(img[:100, :100].mean())
    lit = img > dark + 0.5 * (float(np.percentile(img, 99.9)) - dark)
    assert math.sqrt(lit.sum() / math.pi) == pytest.approx(radius_px, rel=0.03)
    ys, xs = np.nonzero(lit)
    assert xs.mean() == pytest.approx(319.5, abs=0.5) and ys.mean() == pytest.approx(239.5,
                                                                                    abs=0.5)


def test_a_long_advance_shows_progress_and_lands_where_one_step_call_does(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import hil.render as render_mod
    from hil.scenario import load

    whole, common = render_mod.render(load(DEMO, []), "0", "sunsensor", 5000.0)  # one call
    monkeypatch.setattr(render_mod, "PROGRESS_CHUNK_STEPS", 700)  # 5000 steps: 8 chunks
    assert main(["render", DEMO, "--sail", "0", "--device", "sunsensor", "--at", "5000",
                 "--out", str(tmp_path)]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "advancing" in ln]
    assert len(lines) == 8 and lines[-1].endswith("5000 of 5000 sim s (100 %)")
    # the share done, not rounded down to a tenth: 700 of 5000 steps is 14 %
    assert lines[0].endswith("700 of 5000 sim s (14 %)"), lines[0]
    meta = json.loads((tmp_path / "slow-sunsensor-5000s.json").read_text())
    # Chunked stepping is the same arithmetic: the same state and image, to the bit.
    assert meta["pos_m"] == [float(v) for v in common["pos_m"]]
    img = cv2.imread(str(tmp_path / meta["image"]), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(img, whole.image)


BULK = str(ROOT / "scenarios" / "bulk-link.toml")


def test_shutter_frame_shows_the_checkerboard_foreshortened_as_the_view_angle_says(
        tmp_path: Path) -> None:
    assert main(["render", BULK, "--sail", "messenger", "--device", "shutter", "--at", "10",
                 "--out", str(tmp_path)]) == 0
    meta = json.loads((tmp_path / "messenger-shutter-10s.json").read_text())
    t = meta["truth"]
    # Independent geometry: both sails hold θ = −35.3°, the messenger 1 km ahead along the
    # orbit, so it looks at the worker's box 90° − 35.3° off its face, the sun 35.3° off it.
    assert t["sender"] == "worker"
    assert t["view"]["distance_m"] == pytest.approx(1000.0, abs=1.0)
    assert t["view"]["view_angle_deg"] == pytest.approx(54.7, abs=0.01)
    assert t["view"]["sun_incidence_deg"] == pytest.approx(35.3, abs=0.01)
    # Pitch on the detector: 0.10 m × 36 000 px / 1 km, foreshortened by cos 54.7° across.
    along = 0.10 * 36_000.0 / 1000.0
    grid = np.array([s["centre_px"] for s in t["shutters"]]).reshape(8, 8, 2)  # row, col
    across = np.linalg.norm(np.diff(grid, axis=1), axis=2).mean()
    down = np.linalg.norm(np.diff(grid, axis=0), axis=2).mean()
    assert across == pytest.approx(along * math.cos(math.radians(54.7)), rel=1e-3)
    assert down == pytest.approx(along, rel=1e-3)
    # The image: every open shutter's pixel brighter than every closed one's.
    img = cv2.imread(str(tmp_path / meta["image"]), cv2.IMREAD_UNCHANGED).astype(np.float64)
    assert meta["bit_depth"] == 12 and img.max() < 4096

    dn = [float(img[round(s["centre_px"][1]), round(s["centre_px"][0])]) for s in t["shutters"]]
    lit = [v for v, s in zip(dn, t["shutters"], strict=True) if s["open"]]
    dark = [v for v, s in zip(dn, t["shutters"], strict=True) if not s["open"]]
    assert len(lit) == len(dark) == 32 and min(lit) > max(dark)


def test_shutter_with_no_box_in_sight_and_imageless_devices_say_where_to_look(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # From the worker, the messenger's box faces away (both faces look back along -y).
    assert main(["render", BULK, "--sail", "worker", "--device", "shutter", "--at", "10",
                 "--out", str(tmp_path)]) == 2
    assert "messenger's box faces away" in capsys.readouterr().err
    assert main(["render", BULK, "--sail", "worker", "--device", "led", "--at", "1",
                 "--out", str(tmp_path)]) == 2
    assert "--device flash" in capsys.readouterr().err
