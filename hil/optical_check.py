"""Checks of the optical (firefly) channel for users: ``python -m hil.optical_check``.

``range [--json] [--frames N] [--seed S] [--intensity W_SR] [--db DB]``
    For an LED of ``--intensity`` W/sr (default 1) facing the receiver from distances of
    100 m to 20 km, at bearings drawn uniformly over the sun sensor's field (the receiver
    holds θ = 35°, so the sun is 35° off its boresight, at 1 AU), the whole chain —
    optical channel, flash-mode rendering, on-board detection — is run ``--frames`` times
    per distance. Printed per distance: the detection probability (measured, and the
    analytic one averaged over the same bearings), the bearing error (rms, degrees), the
    range error sqrt(I/E) − d (rms and mean, percent), and the share of detections that
    were saturated.

``bench [--json]``
    :func:`bench_flashes`: render and on-board detection time per flash-mode frame.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from devices.flash_optics import FlashDatasheet, detect_flashes, threshold_sigma
from envsim.attitude import attitude_from_theta
from envsim.messages_optical import LedEmission
from envsim.optical import (
    Emitter,
    LedLayout,
    OpticalBody,
    flashes_seen,
    inertial_from_body,
    sun_direction_sensor,
)
from envsim.render.flashes import (
    FlashModeParams,
    detection_probability,
    flash_background,
    flash_exposure_s,
    render_flash_frame,
    render_seen_flashes,
)
from envsim.render.sunsensor import SunSensorParams, sun_angular_radius_rad

AU_M = 149597870700.0
DISTANCES_M = (100.0, 300.0, 1000.0, 2000.0, 5000.0, 8000.0, 10000.0, 12000.0, 15000.0,
               20000.0)
ONE_LED = LedLayout(positions_body_m=((0.0, 0.0, 0.0),), normals_body=((0.0, 0.0, 1.0),))


@dataclass(frozen=True)
class RangeRow:
    """One distance of the range check."""

    distance_m: float
    frames: int
    p_detect: float
    p_detect_predicted: float
    bearing_rms_deg: float
    range_rms_pct: float
    range_bias_pct: float
    saturated_share: float


def _facing(pos: np.ndarray, towards: np.ndarray) -> tuple[float, ...]:
    """Attitude (body → local) whose e3 points along ``towards`` (inertial)."""
    local = inertial_from_body(OpticalBody((float(pos[0]), float(pos[1]), float(pos[2])))).T
    n = local @ (towards / np.linalg.norm(towards))
    helper = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(helper, n)
    e1 /= np.linalg.norm(e1)
    return tuple(np.column_stack([e1, np.cross(n, e1), n]).reshape(9))


def _bearings(rng: np.random.Generator, n: int, sun: np.ndarray, guard_deg: float,
              fov_deg: float = 55.0) -> np.ndarray:
    """n directions uniform in solid angle within ``fov_deg`` of the boresight, none within
    ``guard_deg`` of the sun."""
    out: list[np.ndarray] = []
    while len(out) < n:
        cos_t = 1.0 - rng.random() * (1.0 - math.cos(math.radians(fov_deg)))
        phi = rng.random() * 2.0 * math.pi
        s = math.sqrt(1.0 - cos_t * cos_t)
        d = np.array([s * math.cos(phi), s * math.sin(phi), cos_t])
        if math.degrees(math.acos(min(1.0, float(d @ sun)))) > guard_deg:
            out.append(d)
    return np.array(out)


def range_check(frames: int = 200, seed: int = 1, intensity_w_sr: float = 1.0,
                flash_min_snr_db: float = 10.0,
                distances_m: Sequence[float] = DISTANCES_M) -> list[RangeRow]:
    """Detection probability, bearing and range error against distance (see the module)."""
    sensor, mode, sheet = SunSensorParams(), FlashModeParams(), FlashDatasheet()
    t_exp = flash_exposure_s(10.0, mode)
    exposure_ns = round(t_exp * 1e9)
    rx_pos = np.array([AU_M, 0.0, 0.0]) @ np.array([[math.cos(0.4), math.sin(0.4), 0.0],
                                                     [-math.sin(0.4), math.cos(0.4), 0.0],
                                                     [0.0, 0.0, 1.0]])
    rx = OpticalBody.from_arrays(rx_pos, attitude_from_theta(math.radians(35.0)))
    to_inertial = inertial_from_body(rx)
    sun = sun_direction_sensor(rx)
    bg = flash_background(sun, 1361.0, sun_angular_radius_rad(1.0), sensor, mode, t_exp,
                          threshold_sigma(flash_min_snr_db))
    guard_deg = math.degrees(bg.guard_radius_px * sensor.pitch_m / sensor.mask_height_m)
    rng = np.random.default_rng(seed)
    h_px = sensor.mask_height_m / sensor.pitch_m
    rows = []
    for d in distances_m:
        dirs = _bearings(rng, frames, sun, guard_deg + 1.0)
        hits, sat, predicted = 0, 0, 0.0
        bearing_err: list[float] = []
        range_err: list[float] = []
        for u in dirs:
            los = to_inertial @ u
            tx_pos = rx_pos + d * los
            em = Emitter(OpticalBody((float(tx_pos[0]), float(tx_pos[1]), float(tx_pos[2])),
                                     _facing(tx_pos, -los)),
                         [LedEmission(-10**9, -1, 1, 100.0, (intensity_w_sr,) * 8)], ONE_LED)
            seen = flashes_seen([em], rx, 0, exposure_ns)
            readout, truth = render_seen_flashes(seen, bg, rng)
            if truth.visible[0]:
                predicted += detection_probability(float(truth.electrons[0]),
                                                   float(truth.spot_x_px[0]),
                                                   float(truth.spot_y_px[0]), bg)
            res = detect_flashes(readout.cutouts, readout.cutout_x0, readout.cutout_y0, sheet,
                                 exposure_s=readout.exposure_s)
            x = sensor.cx_px + h_px * u[0] / u[2]
            y = sensor.cy_px + h_px * u[1] / u[2]
            near = [f for f in res.flashes
                    if math.hypot(f.centroid_x_px - x, f.centroid_y_px - y) < 3.0]
            if not near:
                continue
            f = near[0]
            hits += 1
            sat += f.saturated
            ta, tb = math.tan(f.alpha_rad), math.tan(f.beta_rad)
            est = np.array([ta, tb, 1.0]) / math.sqrt(1.0 + ta * ta + tb * tb)
            bearing_err.append(math.degrees(math.acos(min(1.0, float(est @ u)))))
            range_err.append(100.0 * (f.range_m(intensity_w_sr) / d - 1.0))
        rows.append(RangeRow(
            distance_m=d, frames=frames, p_detect=hits / frames,
            p_detect_predicted=predicted / frames,
            bearing_rms_deg=float(np.sqrt(np.mean(np.square(bearing_err)))) if hits else math.nan,
            range_rms_pct=float(np.sqrt(np.mean(np.square(range_err)))) if hits else math.nan,
            range_bias_pct=float(np.mean(range_err)) if hits else math.nan,
            saturated_share=sat / hits if hits else math.nan))
    return rows


def bench_flashes(n_frames: int = 500, n_leds: int = 3, seed: int = 7,
                  repeats: int = 3) -> dict[str, float]:
    """Milliseconds per flash-mode frame: render (windows, noise events, readout) and
    on-board detection, best of ``repeats`` passes over ``n_frames`` frames; ``n_leds``
    LEDs of 1 W/sr at 3 km in view, the sun 30° off the boresight at 1 AU, 10 dB. Also the
    background (``flash_background``, once per sun direction) in ms."""
    sensor, mode, sheet = SunSensorParams(), FlashModeParams(), FlashDatasheet()
    t_exp = flash_exposure_s(10.0, mode)
    sun = (math.sin(math.radians(30.0)), 0.0, math.cos(math.radians(30.0)))

    def background() -> Any:
        return flash_background(sun, 1361.0, sun_angular_radius_rad(1.0), sensor, mode, t_exp,
                                10.0)

    bg = background()
    rng = np.random.default_rng(seed)
    alphas = np.linspace(-40.0, 20.0, n_leds)
    dirs = np.array([[math.tan(math.radians(a)), math.tan(math.radians(-a / 2)), 1.0]
                     for a in alphas])
    fluence = np.full(n_leds, t_exp / 3000.0**2)
    frames = [render_flash_frame(dirs, fluence, bg, rng)[0] for _ in range(n_frames)]

    def best(run: Any) -> float:
        fastest = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            run()
            fastest = min(fastest, time.perf_counter() - t0)
        return fastest / n_frames * 1e3

    def render_all() -> None:
        for _ in range(n_frames):
            render_flash_frame(dirs, fluence, bg, rng)

    def detect_all() -> None:
        for r in frames:
            detect_flashes(r.cutouts, r.cutout_x0, r.cutout_y0, sheet, exposure_s=r.exposure_s)

    fastest_bg = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        background()
        fastest_bg = min(fastest_bg, time.perf_counter() - t0)
    return {"render_ms": best(render_all), "detect_ms": best(detect_all),
            "background_ms": fastest_bg * 1e3, "leds": float(n_leds)}


def _print_rows(rows: list[RangeRow], intensity: float, db: float) -> None:
    print(f"LED {intensity:g} W/sr facing the receiver; threshold {db:g} dB; sun 35° off the "
          "boresight at 1 AU; bearings uniform over the field outside the sun's guard")
    print(f"{'distance':>10} {'P_detect':>9} {'predicted':>9} {'bearing':>10} "
          f"{'range rms':>10} {'range bias':>10} {'saturated':>9}")
    print(f"{'m':>10} {'':>9} {'':>9} {'rms deg':>10} {'%':>10} {'%':>10} {'share':>9}")
    for r in rows:
        print(f"{r.distance_m:10.0f} {r.p_detect:9.3f} {r.p_detect_predicted:9.3f} "
              f"{r.bearing_rms_deg:10.4f} {r.range_rms_pct:10.2f} {r.range_bias_pct:10.2f} "
              f"{r.saturated_share:9.2f}")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.optical_check {range,bench} [--json]``."""
    p = argparse.ArgumentParser(prog="python -m hil.optical_check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    r = sub.add_parser("range", help="detection probability, bearing and range error vs d")
    r.add_argument("--json", action="store_true")
    r.add_argument("--frames", type=int, default=200)
    r.add_argument("--seed", type=int, default=1)
    r.add_argument("--intensity", type=float, default=1.0, help="W/sr on axis")
    r.add_argument("--db", type=float, default=10.0, help="FlashMinSnr_dB")
    b = sub.add_parser("bench", help="render and detection ms per flash frame")
    b.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.what == "range":
        if args.frames < 1 or args.intensity <= 0.0:
            p.error("--frames must be ≥ 1 and --intensity > 0")
        rows = range_check(args.frames, args.seed, args.intensity, args.db)
        if args.json:
            print(json.dumps([r.__dict__ for r in rows], indent=1))
        else:
            _print_rows(rows, args.intensity, args.db)
        return 0
    result = bench_flashes()
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"flash frame ({result['leds']:.0f} LEDs, sun in view, 10 dB): render "
              f"{result['render_ms']:.3f} ms, on-board detection {result['detect_ms']:.3f} ms; "
              f"background {result['background_ms']:.2f} ms once per sun direction")
    return 0


if __name__ == "__main__":
    sys.exit(main())
