"""The stereo rig's self-tests: ranging a ball, range error against distance, benchmark.

``python -m hil.stereo_check range-error [--json] [--png FILE] [--pairs N]`` prints, per
distance Z, the rig converged on a ball (a = b = atan(B/2Z)) and ``--pairs`` exposure pairs
rendered with fresh noise and measured on board: the scatter of the disparity
d = X_A + X_B (px, the reported 1/64-px values), the scatter of the range computed from the
reported angles (h = B / (tan a + tan b)), the stereo law's prediction Z²/(f·B)·δd from that
same δd, their ratio, and the range's bias. It also fits one δd to all distances (least
squares of δZ against Z²/(f·B)) and draws measured δZ and both curves against Z into a PNG
(matplotlib).

``python -m hil.stereo_check converge [--json]`` runs the STEREO device logic in the loop
(TRACK mode, slewing at its rates) on a ball off the board normal until the rig reports
Converged, then ranges it with the isosceles triangle, h = B / (2 tan a), from the record's
own angles and the measured board length.

``python -m hil.stereo_check bench [--json]`` times the renderer and the on-board processing
per camera frame at 640 × 480 (:func:`envsim.render.stereo.bench_stereo`).

This module is the bench's: it may import both the world's renderer and the device's
processing, which may not import each other.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, cast

import can
import numpy as np

from devices.icd import encode_with_crc, load_database
from devices.node import NS, SailClockModel
from devices.stereo import StereoDevice, StereoMode
from devices.stereo_optics import (
    StereoDatasheet,
    line_angle_deg,
    next_exposure_s,
    process_camera_frame,
    quantise,
)
from envsim.messages_stereo import StereoRigState
from envsim.render.stereo import (
    STEREO_CAMERA,
    Asteroid,
    RigPose,
    StereoScene,
    bench_stereo,
    converged_pan_deg,
    render_rig,
)

__all__ = [
    "RangeErrorRow",
    "ball_scene",
    "bench",
    "converge",
    "fit_disparity_sigma",
    "main",
    "range_error_table",
]

ANGLE_STEP_DEG = 1e-4  # STR_Angles resolution
DISTANCES_M = (50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0, 5000.0)


def ball_scene(range_m: float, radius_m: float = 5.0, lateral_m: float = 0.0,
               phase_deg: float = 30.0, distance_au: float = 2.5) -> StereoScene:
    """A Lommel–Seeliger ball (p = 0.15) at ``range_m`` along the board normal of a rig at
    board angle 0 (body +y), ``lateral_m`` along its baseline (body +x), lit from the sail's
    sun side at ``phase_deg``: the photocentre's phase shift is across the baseline (image
    rows), so it does not bias the disparity."""
    ph = math.radians(phase_deg)
    ball = Asteroid((lateral_m, range_m, 0.0), (radius_m, radius_m, radius_m))
    return StereoScene.at_distance((0.0, -math.cos(ph), math.sin(ph)), distance_au,
                                   asteroid=ball)


@dataclass(frozen=True, slots=True)
class RangeErrorRow:
    """One distance of the range-error table (lengths in metres, angles in degrees)."""

    range_m: float
    pan_deg: float
    image_diameter_px: float
    exposure_us: float
    pairs: int
    disparity_sd_px: float
    range_sd_m: float
    predicted_sd_m: float
    ratio: float
    range_bias_m: float


def _auto_exposure(scene: StereoScene, pose: RigPose, rng: np.random.Generator,
                   ds: StereoDatasheet, exposure_s: float, rounds: int = 4) -> float:
    for _ in range(rounds):
        (fa, _), (fb, _) = render_rig(scene, pose, rng, exposure_s=exposure_s)
        ma, mb = process_camera_frame(fa, ds), process_camera_frame(fb, ds)
        exposure_s = min(next_exposure_s(ma, exposure_s, ds),
                         next_exposure_s(mb, exposure_s, ds))
    return exposure_s


def range_error_table(distances_m: Sequence[float] = DISTANCES_M, pairs: int = 40,
                      radius_m: float = 5.0, board_length_m: float = 1.0, seed: int = 1,
                      phase_deg: float = 90.0, datasheet: StereoDatasheet | None = None
                      ) -> list[RangeErrorRow]:
    """Range error against distance for a ball on the board normal, the rig converged.

    Every pair is rendered (envsim) and measured (the device's processing). As on board,
    a and b come from the unquantised centroids and are quantised to STR_Angles' 0.0001°;
    h = B / (tan a + tan b) from them, as the flight software computes it. δd is the
    scatter of the on-board disparity X_A + X_B before the DBC's 1/64 px. At
    ``phase_deg`` = 90° the sun is along the sail normal, so each camera's photocentre
    shifts along its image rows only; at other phases the two cameras' photocentres shift
    across (their views of the sun differ by the convergence angle): a range bias.
    """
    ds = datasheet if datasheet is not None else StereoDatasheet()
    rng = np.random.default_rng(seed)
    f = ds.focal_px
    rows = []
    for z in distances_m:
        pan = converged_pan_deg(board_length_m, z)
        pose = RigPose(0.0, board_length_m, pan, pan)
        scene = ball_scene(z, radius_m, phase_deg=phase_deg)
        exposure = _auto_exposure(scene, pose, rng, ds, STEREO_CAMERA.exposure_s)
        d, h = [], []
        for _ in range(pairs):
            (fa, _), (fb, _) = render_rig(scene, pose, rng, exposure_s=exposure)
            ma, mb = process_camera_frame(fa, ds), process_camera_frame(fb, ds)
            if not (ma.valid and mb.valid):
                continue
            xa, xb = ma.x_px, -mb.x_px  # B's X counts towards camera A
            a = quantise(line_angle_deg(pan, xa, f), ANGLE_STEP_DEG)
            b = quantise(line_angle_deg(pan, xb, f), ANGLE_STEP_DEG)
            d.append(xa + xb)
            h.append(board_length_m / (math.tan(math.radians(a)) + math.tan(math.radians(b))))
        n = len(d)
        sd_d = float(np.std(d, ddof=1)) if n > 1 else math.nan
        sd_h = float(np.std(h, ddof=1)) if n > 1 else math.nan
        pred = z * z / (f * board_length_m) * sd_d
        rows.append(RangeErrorRow(
            range_m=z, pan_deg=pan, image_diameter_px=2.0 * f * radius_m / math.sqrt(
                z * z - radius_m * radius_m), exposure_us=exposure * 1e6, pairs=n,
            disparity_sd_px=sd_d, range_sd_m=sd_h, predicted_sd_m=pred,
            ratio=sd_h / pred if pred > 0 else math.nan,
            range_bias_m=float(np.mean(h)) - z if n else math.nan))
    return rows


def fit_disparity_sigma(rows: Sequence[RangeErrorRow], focal_px: float = 1663.0,
                        board_length_m: float = 1.0) -> float:
    """The one δd (px) that best fits every row's range scatter to Z²/(f·B)·δd (least
    squares, each row weighted by its relative error, so near and far count alike)."""
    g = np.array([r.range_m**2 / (focal_px * board_length_m) for r in rows])
    s = np.array([r.range_sd_m for r in rows])
    ok = np.isfinite(s) & (s > 0)
    w = 1.0 / s[ok] ** 2
    return float(np.sum(w * g[ok] * s[ok]) / np.sum(w * g[ok] ** 2))


def _plot(rows: Sequence[RangeErrorRow], fitted_px: float, path: str, focal_px: float,
          board_length_m: float) -> str:
    """Measured δZ, Z²/(f·B)·δd per distance and with the fitted δd, log–log, to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    z = np.array([r.range_m for r in rows])
    zz = np.geomspace(z.min(), z.max(), 100)
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    ax.loglog(z, [r.range_sd_m for r in rows], "o", label="measured δZ (rendered, on board)")
    ax.loglog(z, [r.predicted_sd_m for r in rows], "x", ms=8,
              label="Z²/(f·B)·δd, δd measured at each Z")
    ax.loglog(zz, zz**2 / (focal_px * board_length_m) * fitted_px, "-",
              label=f"Z²/(f·B)·δd, δd fitted = {fitted_px:.4f} px")
    ax.set_xlabel("range Z (m)")
    ax.set_ylabel("range error δZ, 1σ (m)")
    ax.set_title(f"Stereo range error, B = {board_length_m:g} m, f = {focal_px:g} px")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return "matplotlib"


def converge(range_m: float = 1000.0, lateral_deg: float = 2.0, board_length_m: float = 1.0,
             max_frames: int = 60, seed: int = 3, phase_deg: float = 90.0
             ) -> dict[str, float | int | bool]:
    """The device's own servo (TRACK) on a ball ``lateral_deg`` off the board normal.

    Steps the STEREO logic one 1-s frame at a time: its tick publishes the pose and a
    capture request, the pair is rendered at that pose, the device measures it, servoes
    and sends the record; the records are decoded with the ICD (cantools). Stops when a
    record says Converged; ranges it with h = B / (2 tan a).
    """
    db = load_database()
    dev = StereoDevice(SailClockModel(), board_length_m=board_length_m)
    lateral = range_m * math.tan(math.radians(lateral_deg))
    scene = ball_scene(range_m, lateral_m=lateral, phase_deg=phase_deg)
    truth_h = math.hypot(range_m, lateral)  # on the bisector the height is the distance
    rng = np.random.default_rng(seed)
    cmd = db.get_message_by_name("STR_CameraCmd")
    data = encode_with_crc(db, "STR_CameraCmd", {"Mode": int(StereoMode.TRACK),
                                                 "PanA_deg": 0.0, "PanB_deg": 0.0}, 1)
    dev.on_tick(0, NS)
    dev.take_effects()
    dev.on_frame(can.Message(arbitration_id=cmd.frame_id, data=data, is_extended_id=False),
                 1000)
    result: dict[str, float | int | bool] = {"converged": False, "frames": 0}
    hb = db.get_message_by_name("FSW_Heartbeat")
    for k in range(1, max_frames + 1):
        t = k * NS
        # the flight computer is alive: its heartbeat, as on the bus, before each frame
        beat = hb.encode({"NodeId": 1, "Counter": k % 16, "State": 1, "Uptime_s": k,
                          "CanTec": 0, "E2eErrorCount": 0})
        dev.on_frame(can.Message(arbitration_id=hb.frame_id, data=beat, is_extended_id=False),
                     t - NS // 2)
        dev.on_tick(t, NS)
        (state,) = [StereoRigState.unpack(p) for p in dev.take_effects()]
        if not state.capture:
            continue
        pose = RigPose(state.board_angle_deg, state.board_length_m, state.pan_a_deg,
                       state.pan_b_deg)
        (fa, _), (fb, _) = render_rig(scene, pose, rng, exposure_s=state.exposure_ns / NS)
        dev.on_stereo_image(t, 0, fa.image, fa.roi_x0, fa.roi_y0, state.exposure_ns, k)
        outs = dev.on_stereo_image(t, 1, fb.image, fb.roi_x0, fb.roi_y0, state.exposure_ns,
                                   k)
        if not outs:
            continue
        angles = cast(dict[str, Any], db.decode_message("STR_Angles", bytes(outs[2].msg.data)))
        if angles["Converged"]:
            a, b = float(angles["AngleA_deg"]), float(angles["AngleB_deg"])
            length = state.board_length_m
            h = length / (2.0 * math.tan(math.radians(0.5 * (a + b))))
            result = {"converged": True, "frames": k, "a_deg": a, "b_deg": b,
                      "board_angle_deg": state.board_angle_deg, "range_m": h,
                      "truth_range_m": truth_h, "error_m": h - truth_h}
            break
        result["frames"] = k
    return result


def bench(n_frames: int = 40) -> dict[str, float | None]:
    """Render and on-board processing per 640 × 480 camera frame (ms)."""
    ds = StereoDatasheet()
    return bench_stereo(functools.partial(process_camera_frame, datasheet=ds),
                        n_frames=n_frames)


def _table_text(rows: Sequence[RangeErrorRow], fitted: float, png: str | None,
                how: str | None, phase_deg: float = 90.0) -> str:
    head = (f"{'Z m':>7} {'pan °':>8} {'⌀ px':>6} {'exp µs':>7} {'n':>3} {'δd px':>8} "
            f"{'δZ m':>9} {'Z²δd/fB m':>10} {'ratio':>6} {'bias m':>8}")
    lines = [f"Stereo range error, ball R = 5 m at phase {phase_deg:g}°, B = 1 m, f = 1663 px "
             "(rendered, measured on board, ranged from STR_Angles)", head]
    for r in rows:
        lines.append(f"{r.range_m:7.0f} {r.pan_deg:8.4f} {r.image_diameter_px:6.1f} "
                     f"{r.exposure_us:7.0f} {r.pairs:3d} {r.disparity_sd_px:8.4f} "
                     f"{r.range_sd_m:9.4f} {r.predicted_sd_m:10.4f} {r.ratio:6.2f} "
                     f"{r.range_bias_m:8.3f}")
    lines.append(f"one δd for all distances (least squares): {fitted:.4f} px")
    if png:
        lines.append(f"plot: {png} ({how})")
    return "\n".join(lines)


def _int_at_least(lo: int, why: str = ""):  # type: ignore[no-untyped-def]
    """An argparse ``type``: an integer ≥ ``lo``, else a usage error (status 2)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"expected an integer ≥ {lo}{why}, got {text}")
        return value

    return parse


def _png_path(p: argparse.ArgumentParser, png: str) -> None:
    """Make ``png``'s folder (as ``hil render --out`` does), or refuse the path up front
    (status 2) rather than after the minutes of rendering."""
    from pathlib import Path

    from matplotlib.backend_bases import FigureCanvasBase

    path = Path(png)
    suffix = path.suffix.lower().lstrip(".")
    kinds = FigureCanvasBase.get_supported_filetypes()
    if suffix and suffix not in kinds:
        p.error(f"--png {png}: matplotlib cannot write .{suffix} files; give a .png path")
    if path.is_dir():
        p.error(f"--png {png}: a folder; give the path of the image file to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        why = ("a file is in the way" if isinstance(exc, FileExistsError | NotADirectoryError)
               else exc.strerror or str(exc))
        p.error(f"--png {png}: cannot create its folder {path.parent} ({why})")
    if not os.access(path.parent, os.W_OK):
        p.error(f"--png {png}: its folder {path.parent} is not writable")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m hil.stereo_check``."""
    from envsim.cli import within

    p = argparse.ArgumentParser(prog="python -m hil.stereo_check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["range-error", "converge", "bench"])
    p.add_argument("--json", action="store_true")
    p.add_argument("--png", default=None,
                   help="range-error: write the plot here (its folder is made if need be)")
    p.add_argument("--pairs", type=_int_at_least(2, " (a scatter needs two pairs)"),
                   default=40, help="range-error: pairs per distance (≥ 2; 40)")
    p.add_argument("--seed", type=_int_at_least(0), default=1,
                   help="random seed of the noise (≥ 0; 1)")
    p.add_argument("--phase", type=within(0.0, 180.0, "°"), default=90.0,
                   help="range-error: phase angle of the ball (0 … 180 degrees; 90 = sun "
                        "on the sail normal)")
    args = p.parse_args(argv)
    if args.what == "range-error":
        if args.png:
            _png_path(p, args.png)
        rows = range_error_table(pairs=args.pairs, seed=args.seed, phase_deg=args.phase)
        fitted = fit_disparity_sigma(rows)
        how = _plot(rows, fitted, args.png, 1663.0, 1.0) if args.png else None
        if args.json:
            print(json.dumps({"rows": [asdict(r) for r in rows], "fitted_disparity_sd_px":
                              fitted, "png": args.png, "plotted_with": how}, indent=1))
        else:
            print(_table_text(rows, fitted, args.png, how, args.phase))
    elif args.what == "converge":
        res = converge(seed=args.seed)
        print(json.dumps(res, indent=1) if args.json else "\n".join(
            f"{k}: {v}" for k, v in res.items()))
    else:
        res_b = bench()
        print(json.dumps(res_b, indent=1) if args.json else "\n".join(
            f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}" for k, v in res_b.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

