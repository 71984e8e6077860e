"""``hil render``: one sensor image of a scenario's world, with its truth sidecar.

The scenario's world is built as ``hil run`` builds it and advanced, physics only, to the
requested time; no flight software runs, so each sail keeps the attitude the scenario
gives it. The sensor's frame is rendered whole (not the tracking window a run reads out)
and written as a PNG — 16-bit, raw digital numbers, where the sensor is deeper than
8 bits — beside a JSON sidecar with what each pixel-level object should be (the truth),
the sensor's parameters and the geometry. An 8-bit ``*-preview.png`` stretched from the
dark level to the brightest pixel is written for eyes.

Renderers are found by device name in :data:`RENDERERS`; ``flash`` is the sun sensor's
flash mode (every LED of every other sail lit, since no flight software runs);
``stereo-a`` and ``stereo-b`` are the rig's cameras at its power-on pose (board at 0°,
pans 0, 1 m: both look along body +y, in the sail's plane), or the pose ``--pose`` gives;
``shutter`` is the sail's receive camera on the nearest other sail's shutter box in sight,
one frame of a checkerboard pattern. Devices with no image of their own are named in
:data:`NO_IMAGE` with where to look instead.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from envsim.render.sunsensor import SunSensorParams, render_full_frame, sun_angular_radius_rad
from envsim.sim import NS_PER_S
from envsim.world import World, WorldConfig
from hil import HilError
from hil.scenario import Scenario
from hil.topology import world_config


class RenderError(HilError):
    """A render request that cannot be met; the message says what to type instead."""


@dataclass(frozen=True)
class Rendered:
    """One sensor image (uint16 DN, rows × columns), its bit depth and its truth."""

    image: np.ndarray
    bit_depth: int
    truth: dict[str, Any]


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(value).items()}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return [_jsonable(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN; null means "not defined for this frame"
    return value


def _sunsensor(world: World, i: int, rng: np.random.Generator, opts: dict[str, float]
               ) -> Rendered:
    params = world.sun_params[i]
    r_au = float(np.linalg.norm(world.sim.state.pos_m[i])) / world.sim.constants.au_m
    d = world.sun_direction_sensor(i)
    frame, truth = render_full_frame(d, world.irradiance_w_m2(i), sun_angular_radius_rad(r_au),
                                     params, rng)
    return Rendered(frame.image, params.bit_depth, {
        "sun_direction_sensor": d,
        "distance_au": r_au,
        "saturated_px": frame.saturated_px,
        "exposure_s": frame.exposure_s,
        "sun": truth,
        "params": params,
    })


def _flash(world: World, i: int, rng: np.random.Generator, opts: dict[str, float]
           ) -> Rendered:
    """The sun sensor's flash mode (10 Hz frames), every other sail's LEDs all lit."""
    from envsim.messages_optical import UNTIL_FURTHER_NOTICE, LedEmission
    from envsim.optical import Emitter, OpticalBody, flashes_seen
    from envsim.render.flashes import (
        FlashModeParams,
        flash_background,
        flash_exposure_s,
        render_flash_full_frame,
    )

    mode, params = FlashModeParams(), world.sun_params[i]
    exposure_s = flash_exposure_s(10.0, mode)
    st = world.sim.state
    emitters, lit = [], []
    for j, spec in enumerate(world.cfg.sails):
        if j == i or "led" not in spec.devices:
            continue
        on = LedEmission(0, UNTIL_FURTHER_NOTICE, 0xFF, 100.0, (1.0,) * 8)
        emitters.append(Emitter(OpticalBody.from_arrays(st.pos_m[j], st.attitude[j]), [on]))
        lit.append(spec.name)
    t = world.t_ns
    seen = flashes_seen(emitters, OpticalBody.from_arrays(st.pos_m[i], st.attitude[i]), t,
                        round(exposure_s * NS_PER_S))
    r_au = float(np.linalg.norm(st.pos_m[i])) / world.sim.constants.au_m
    bg = flash_background(world.sun_direction_sensor(i), world.irradiance_w_m2(i),
                          sun_angular_radius_rad(r_au), params, mode, exposure_s, 10.0)
    dirs = np.array([f.direction_sensor for f in seen], dtype=np.float64).reshape(-1, 3)
    fluence = np.array([f.fluence_j_m2 for f in seen], dtype=np.float64)
    image, readout, truth = render_flash_full_frame(dirs, fluence, bg, rng)
    return Rendered(image, params.bit_depth, {
        "mode": "SUN_AND_FLASH flash frame at 10 Hz, threshold 10 dB",
        "exposure_s": exposure_s,
        "lit_sails": lit,
        "note_leds": "every LED of every other sail with an LED array is lit at 100 %",
        "flashes": [dataclasses.asdict(f) for f in seen],
        "flash_truth": truth,
        "events_read_out": int(readout.cutouts.shape[0]) if readout.cutouts.ndim == 3 else 0,
        "flash_mode": mode,
        "params": params,
    })


def _stereo(world: World, i: int, rng: np.random.Generator, opts: dict[str, float],
            camera: int) -> Rendered:
    """One camera of the stereo rig, whole frame, at the pose of ``opts`` (board_deg,
    board_m, pan_a_deg, pan_b_deg; default the power-on pose: 0°, 1 m, 0, 0)."""
    from envsim.render.stereo import RigPose, render_rig, rig_cameras

    pose = RigPose(opts.get("board_deg", 0.0), opts.get("board_m", 1.0),
                   opts.get("pan_a_deg", 0.0), opts.get("pan_b_deg", 0.0))
    frame, truth = render_rig(world.stereo_scene(i), pose, rng)[camera]
    cam = rig_cameras(pose)[camera]
    return Rendered(frame.image, cam.bit_depth, {
        "camera": "AB"[camera],
        "pose": pose,
        "exposure_s": frame.exposure_s,
        "saturated_px": frame.saturated_px,
        "scene": truth.to_dict(),
        "camera_params": cam,
    })


def _shutter(world: World, i: int, rng: np.random.Generator, opts: dict[str, float]
             ) -> Rendered:
    """One frame of sail ``i``'s receive camera on the nearest other sail's shutter box in
    sight, every other shutter open (a checkerboard, top-left open), at the geometry of
    the moment: distance, view angle and sunlight as the bulk link of a run has them."""
    from envsim.bulklink import RECEIVE_FOCAL_PX, box_view
    from envsim.optical import OpticalBody, inertial_from_body
    from envsim.render.shutter import (
        default_receive_camera,
        render_shutter_frames,
        shutter_footprints,
        window_px_for,
    )

    st = world.sim.state
    bank = world.shutter_link.bank
    found, why = [], []
    for j, spec in enumerate(world.cfg.sails):
        if j == i or "shutter" not in spec.devices:
            continue
        face = inertial_from_body(OpticalBody.from_arrays(st.pos_m[j], st.attitude[j]))[:, 2]
        view = box_view(st.pos_m[j], face, st.pos_m[i], world.irradiance_w_m2(j))
        if view is None:
            why.append(f"{spec.name}'s box faces away from it or is unlit")
        else:
            found.append((view.distance_m, spec.name, view))
    if not found:
        me = world.cfg.sails[i].name
        raise RenderError(f"--device shutter: no other sail's shutter box in sight of {me!r}"
                          + (f" ({'; '.join(why)})" if why else
                             " (no other sail carries a shutter bank)"))
    _, sender, view = min(found, key=lambda f: f[0])
    cam = default_receive_camera(window_px_for(view, bank, RECEIVE_FOCAL_PX))
    fp = shutter_footprints(view, bank, cam)
    open_ = np.array([(k // bank.cols + k % bank.cols) % 2 == 0 for k in range(bank.shutters)],
                     np.float64)
    frames = render_shutter_frames(fp, open_[None, :], cam, rng)
    return Rendered(frames.images[0], cam.params.bit_depth, {
        "sender": sender,
        "pattern": "checkerboard: shutter k (row k // cols, column k % cols) open when "
                   "row + column is even",
        "view": view,
        "shutters": [{"index": k, "row": k // bank.cols, "col": k % bank.cols,
                      "open": bool(open_[k]), "centre_px": fp.centres_px[k],
                      "electrons_open": fp.electrons_open[k]} for k in range(bank.shutters)],
        "pitch_px": fp.pitch_px,
        "radiance_open_w_m2_sr": fp.radiance_open_w_m2_sr,
        "saturated_px": frames.truth.saturated_px[0],
        "bank": bank,
        "camera": cam,
    })


Renderer = Callable[[World, int, np.random.Generator, dict[str, float]], Rendered]
RENDERERS: dict[str, Renderer] = {
    "sunsensor": _sunsensor,
    "flash": _flash,
    "stereo-a": lambda w, i, rng, opts: _stereo(w, i, rng, opts, 0),
    "stereo-b": lambda w, i, rng, opts: _stereo(w, i, rng, opts, 1),
    "shutter": _shutter,
}
# Devices that make no image of their own, and where to look instead.
NO_IMAGE = {
    "stereo": "the rig has two cameras: --device stereo-a or stereo-b",
    "led": "an LED array makes no image; its flashes show in the other sails' sun sensors: "
           "--device flash on one of them",
    "actuator": "the attitude actuator makes no image",
    "clock": "the sail clock makes no image",
}
# Renderers of a device's other mode or part: the device the sail must carry.
CARRIER = {"flash": "sunsensor", "stereo-a": "stereo", "stereo-b": "stereo"}
# Renderers that take a pose (``opts``, ``hil render --pose``); the others have none.
POSED = ("stereo-a", "stereo-b")


# Physics steps advanced between progress lines: about half a second of wall time here.
PROGRESS_CHUNK_STEPS = 10_000_000


def render(sc: Scenario, sail: str, device: str, at_s: float,
           opts: dict[str, float] | None = None,
           progress: IO[str] | None = None) -> tuple[Rendered, dict[str, Any]]:
    """Render ``device`` of ``sail`` (name or index) at ``at_s`` sim seconds; ``opts`` are
    the renderer's own settings (the rig's pose for ``stereo-a``/``stereo-b``).

    Advancing the world takes about 1.4 s per simulated year here. It goes in chunks of
    :data:`PROGRESS_CHUNK_STEPS`, between which Ctrl-C stops it; when there are several,
    a line per tenth of the way goes to ``progress`` (if given).

    Returns the image and the sidecar's common part (sail, device, time, body state).
    """
    names = [s["name"] for s in sc.sails]
    if sail.isdigit() and sail not in names:
        if int(sail) >= len(names):
            raise RenderError(f"--sail {sail}: the scenario has {len(names)} sail(s), "
                              f"0 … {len(names) - 1} ({', '.join(names)})")
        sail = names[int(sail)]
    if sail not in names:
        raise RenderError(f"--sail {sail!r}: no such sail; expected one of {', '.join(names)} "
                          "or an index")
    i = names.index(sail)
    kinds = tuple(sc.sails[i]["devices"])
    if device not in RENDERERS:
        hint = f"{NO_IMAGE[device]}; " if device in NO_IMAGE else ""
        raise RenderError(f"--device {device!r}: no renderer; {hint}expected one of "
                          f"{', '.join(sorted(RENDERERS))}")
    if opts and device not in POSED:
        raise RenderError(f"--pose: --device {device} has no pose to set; only "
                          f"{' and '.join(POSED)} (the stereo rig's cameras) take one")
    if CARRIER.get(device, device) not in kinds:
        raise RenderError(f"--device {device!r}: sail {sail!r} does not carry it (its devices: "
                          f"{', '.join(kinds)})")
    if not (math.isfinite(at_s) and at_s >= 0.0):
        raise RenderError(f"--at {at_s!r}: expected sim seconds ≥ 0")
    world = World(WorldConfig.from_dict(world_config(sc, "render", "")))
    steps = int(round(at_s * NS_PER_S) // world.sim.dt_ns)
    _advance(world, steps, progress)
    seed = int(sc.data["run"]["seed"])
    rng = np.random.default_rng([seed, i, world.t_ns])  # one image, one stream: reproducible
    out = RENDERERS[device](world, i, rng, dict(opts or {}))
    st = world.sim.state
    common = {
        "sail": sail,
        "device": device,
        "sim_time_ns": world.t_ns,
        "pos_m": st.pos_m[i],
        "vel_m_s": st.vel_m_s[i],
        "normal_local": st.normal_local[i],
        "seed": [seed, i, world.t_ns],
        "note": "physics only: no flight software ran, the attitude is the scenario's",
    }
    return out, common


def _advance(world: World, steps: int, progress: IO[str] | None) -> None:
    """Step the world's physics ``steps`` times, in chunks (so that Ctrl-C gets in),
    reporting each tenth to ``progress`` when there is more than one chunk."""
    done, shown = 0, 0
    while done < steps:
        n = min(PROGRESS_CHUNK_STEPS, steps - done)
        world.sim.step(n)
        done += n
        tenth = done * 10 // steps
        if tenth > shown and progress is not None and steps > PROGRESS_CHUNK_STEPS:
            shown = tenth
            print(f"hil render: advancing the world: {world.t_ns / NS_PER_S:.0f} of "
                  f"{steps * world.sim.dt_ns / NS_PER_S:.0f} sim s ({100 * done / steps:.0f} %)",
                  file=progress, flush=True)


def write(out_dir: Path, stem: str, rendered: Rendered, common: dict[str, Any]) -> list[Path]:
    """Write ``stem``.png (16-bit if deeper than 8 bits), ``stem``-preview.png and
    ``stem``.json into ``out_dir``; returns the paths."""
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    img = rendered.image
    png = out_dir / f"{stem}.png"
    data = img.astype(np.uint8) if rendered.bit_depth <= 8 else img.astype(np.uint16)
    if not cv2.imwrite(str(png), data):
        raise RenderError(f"could not write {png}")
    lo, hi = float(np.percentile(img, 1.0)), float(img.max())
    stretched = np.clip((img.astype(np.float64) - lo) / max(hi - lo, 1.0), 0.0, 1.0)
    preview = out_dir / f"{stem}-preview.png"
    cv2.imwrite(str(preview), np.round(np.sqrt(stretched) * 255.0).astype(np.uint8))
    sidecar = out_dir / f"{stem}.json"
    meta = {**common, "image": png.name, "preview": preview.name, "width_px": img.shape[1],
            "height_px": img.shape[0], "dtype": str(data.dtype), "bit_depth": rendered.bit_depth,
            "pixel_values": "raw digital numbers (DN), not scaled to the PNG's range",
            "truth": rendered.truth}
    sidecar.write_text(json.dumps(_jsonable(meta), indent=2) + "\n")
    return [png, preview, sidecar]


__all__ = ["POSED", "RENDERERS", "RenderError", "Rendered", "SunSensorParams", "render", "write"]
