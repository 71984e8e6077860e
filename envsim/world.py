"""The world process: the Environment Agent that owns simulated time.

:class:`World` is the pure core — bodies, sensing, actuation, stepping — with no I/O.
:func:`main` wraps it in a zenoh client: each frame it publishes the clock tick and every
sail's sun-sensor image, waits (lockstep) until every sail's actuator has said what turning
it executes for the frame, applies them, steps the physics and publishes the truth.

Lockstep: frame k → k+1 only when every actuation for frame k has arrived, or when the
wall-clock deadline passes (counted, logged in the status as a missed deadline). Real time:
frames are paced at ``realtime_factor`` × the wall clock and the world never waits; an
actuation that comes late applies in the next frame.

``python -m envsim.world CONFIG.json`` (the bench writes the config).
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from envsim import EnvsimError
from envsim.attitude import Turning, cone_angle_rad, theta_rad
from envsim.bulklink import ShutterLink, box_view
from envsim.messages import (
    Actuation,
    BodyTruth,
    EffectsDone,
    SunSensorImage,
    Truth,
    WorldStatus,
)
from envsim.messages_optical import BackFlashImage, FlashImage, FlashSensorConfig, LedEmission
from envsim.messages_shutter import ShutterPattern, ShutterSamples
from envsim.messages_stereo import StereoImage, StereoRigState
from envsim.optical import (
    Emitter,
    FlashGeometry,
    OpticalBody,
    SensorPose,
    inertial_from_body,
    on_intervals,
)
from envsim.physics import drag_lift_components, light_accel, light_coefficients
from envsim.render.flashes import (
    FlashModeParams,
    flash_background,
    flash_exposure_s,
    flash_image_message,
    render_flash_frame,
    render_seen_flashes,
)
from envsim.render.stereo import Asteroid, Led, RigPose, SailMirror, StereoScene, render_rig
from envsim.render.sunsensor import (
    SunSensorParams,
    render_sun_sensor,
    sun_angular_radius_rad,
)
from envsim.sim import NS_PER_S, Simulation

IRRADIANCE_1AU_W_M2 = 1361.0
STATUS_PERIOD_S = 0.1  # wall seconds between progress statuses
HOLD_LIMIT_S = 120.0  # a hold the bench never releases ends after this (wall) and is counted
# The sun sensor's back head (a flash-only CCD on the −e3 face, [sail.sunsensor]
# back_flash): turned 180° about e2, so its axes are x = −e1, y = e2, z = −e3.
BACK_HEAD = SensorPose(rotation_body_from_sensor=(-1.0, 0.0, 0.0, 0.0, 1.0, 0.0,
                                                  0.0, 0.0, -1.0))


@dataclass(frozen=True)
class SailSpec:
    """A sail as the world needs it (from the scenario)."""

    name: str
    r_au: float = 1.0
    phase_deg: float = 0.0
    theta_deg: float = 90.0
    reflectivity: float = 1.0
    devices: tuple[str, ...] = ("sunsensor", "actuator", "clock")
    sunsensor: dict[str, Any] = field(default_factory=dict)
    back_flash: bool = False  # the sun sensor has a back head (flash frames on −e3)


@dataclass(frozen=True)
class BallSpec:
    """An asteroid ball (gravity only); seen by cameras as a sphere of ``radius_m``."""

    name: str
    r_au: float = 1.0
    phase_deg: float = 0.0
    radius_m: float = 20.0
    geometric_albedo: float = 0.15


@dataclass(frozen=True)
class WorldConfig:
    """Everything the world process needs."""

    sails: tuple[SailSpec, ...]
    balls: tuple[BallSpec, ...] = ()
    duration_ns: int = 600 * NS_PER_S
    frame_ns: int = NS_PER_S
    seed: int = 0
    constants: str = "paper"
    integrator: str = "symplectic-euler"
    time_mode: str = "lockstep"
    realtime_factor: float = 1.0
    deadline_ms: float = 5000.0
    run: str = "dev"
    endpoint: str = ""
    flash_link: bool = False  # some sail carries LEDs: the sun sensors read flashes
    # faults of the sun sensors' pictures (the bench's JSON, each with its "sail")
    image_faults: tuple[dict[str, Any], ...] = ()

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WorldConfig:
        """From the JSON the bench writes."""
        d = dict(d)
        d["sails"] = tuple(SailSpec(**{**s, "devices": tuple(s.get("devices", ()))})
                           for s in d["sails"])
        d["balls"] = tuple(BallSpec(**b) for b in d.get("balls", ()))
        d["image_faults"] = tuple(d.get("image_faults", ()))
        return cls(**d)


IMAGE_FAULT_KINDS = ("dead_pixels", "hot_pixels", "stray_light", "saturation", "blur",
                     "dropped_frame")


def image_fault(image: np.ndarray, kind: str, params: dict[str, Any], seed: int,
                sim_ns: int, full_dn: int) -> np.ndarray | None:
    """One fault applied to a sun-sensor ROI (uint16 DN); None when the frame is lost.

    Pure: the pixels a dead/hot fault hits depend on ``seed`` alone (a defect stays where
    it is), a dropped frame's draw on ``seed`` and ``sim_ns``.
    """
    h, w = image.shape
    out = image.astype(np.int64)
    if kind in ("dead_pixels", "hot_pixels"):
        n = min(int(params.get("pixels", 1)), h * w)
        idx = np.random.default_rng([seed, 7]).choice(h * w, size=n, replace=False)
        level = 0 if kind == "dead_pixels" else int(params.get("level_dn") or full_dn)
        out.reshape(-1)[idx] = level
    elif kind == "stray_light":
        # a glint: level_dn at one corner, falling off linearly across the ROI
        ramp = (np.add.outer(np.arange(h), np.arange(w)) / max(1, h + w - 2))
        out += np.round(int(params.get("level_dn", 0)) * (1.0 - ramp)).astype(np.int64)
    elif kind == "saturation":
        level = int(params.get("level_dn") or full_dn)
        out = np.where(out > np.median(out) + 8, level, out)
    elif kind == "blur":
        r = int(params.get("radius_px", 1))
        k = 2 * r + 1
        pad = np.pad(out, r, mode="edge")
        c = np.cumsum(np.cumsum(pad, axis=0), axis=1)
        c = np.pad(c, ((1, 0), (1, 0)))
        out = (c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]) // (k * k)
    elif kind == "dropped_frame":
        draw = np.random.default_rng([seed, 11, sim_ns]).random()
        if draw < float(params.get("probability", 1.0)):
            return None
    return np.clip(out, 0, full_dn).astype(image.dtype)


def _on_circle(sim: Simulation, r_au: float, phase_deg: float) -> tuple[np.ndarray, np.ndarray]:
    r = r_au * sim.constants.au_m
    v = math.sqrt(sim.constants.gm_sun_m3_s2 / r)
    ph = math.radians(phase_deg)
    c, s = math.cos(ph), math.sin(ph)
    return np.array([r * c, r * s, 0.0]), np.array([-v * s, v * c, 0.0])


class World:
    """Bodies, sensors and actuation of one run; stepped by its process wrapper."""

    def __init__(self, cfg: WorldConfig) -> None:
        if cfg.frame_ns % NS_PER_S and NS_PER_S % cfg.frame_ns:
            raise EnvsimError(f"frame_ns {cfg.frame_ns} must divide or be a multiple of 1 s")
        self.cfg = cfg
        self.sim = Simulation(constants=cfg.constants, integrator=cfg.integrator,
                              dt_ns=min(cfg.frame_ns, NS_PER_S))
        self.steps_per_frame = max(1, cfg.frame_ns // NS_PER_S)
        self.names: list[str] = []
        for s in cfg.sails:
            pos, vel = _on_circle(self.sim, s.r_au, s.phase_deg)
            self.sim.add_sail(pos_m=pos, vel_m_s=vel, theta_deg=s.theta_deg,
                              reflectivity=s.reflectivity)
            self.names.append(s.name)
        for b in cfg.balls:
            pos, vel = _on_circle(self.sim, b.r_au, b.phase_deg)
            self.sim.add_ball(pos_m=pos, vel_m_s=vel)
            self.names.append(b.name)
        self.sun_params = [SunSensorParams(**s.sunsensor) for s in cfg.sails]
        self.rngs = [np.random.default_rng([cfg.seed, i]) for i in range(len(cfg.sails))]
        self.turnings = [0] * len(cfg.sails)
        self.steps_deg = [0.0] * len(cfg.sails)
        self.frames = 0
        # The optical channel: each sail's LED emissions (time order), each sun sensor's
        # flash timing, its own noise stream (the sun frames' noise stays as it was), and
        # the glare statistics of its flash frames, kept while the geometry holds.
        n = len(cfg.sails)
        self.led_emissions: list[list[LedEmission]] = [[] for _ in range(n)]
        self.flash_cfg: list[FlashSensorConfig | None] = [None] * n
        self.flash_rngs = [np.random.default_rng([cfg.seed, i, 1]) for i in range(n)]
        self.back_flash = [s.back_flash for s in cfg.sails]
        self.back_flash_rngs = [np.random.default_rng([cfg.seed, i, 2]) for i in range(n)]
        self._flash_bg: dict[tuple[int, int], tuple[Any, Any]] = {}
        self.flash_mode = FlashModeParams()
        # The shutter banks' light link (envsim.bulklink): patterns in, samples out.
        self.shutter_link = ShutterLink(n, cfg.seed)
        # The stereo rigs: each one's latest pose and request, its noise, its pair count.
        self.rig_state: list[StereoRigState | None] = [None] * n
        self.stereo_rngs = [np.random.default_rng([cfg.seed, i, 2]) for i in range(n)]
        self.stereo_pairs = [0] * n
        self.image_faults: list[dict[str, Any]] = [dict(f) for f in cfg.image_faults]
        self.images_faulted = 0

    def add_image_fault(self, sail: str, payload: bytes) -> bool:
        """A fault of sail's sun-sensor picture (the bench's JSON); False if malformed."""
        try:
            d = json.loads(payload)
        except (ValueError, UnicodeDecodeError):
            return False
        if (not isinstance(d, dict) or d.get("kind") not in IMAGE_FAULT_KINDS
                or not isinstance(d.get("start_ns"), int) or sail not in self.names):
            return False
        self.image_faults.append({**d, "sail": sail})
        return True

    def _faulted(self, i: int, image: np.ndarray) -> np.ndarray | None:
        t, name = self.t_ns, self.cfg.sails[i].name
        full = 2 ** int(getattr(self.sun_params[i], "bit_depth", 12) or 12) - 1
        for f in self.image_faults:
            end = f.get("end_ns")
            if f.get("sail") != name or not (f["start_ns"] <= t and (end is None or t < end)):
                continue
            seed = int(f.get("seed", 0)) * 1000 + int(f.get("id", 0))
            got = image_fault(image, f["kind"], dict(f.get("params", {})), seed, t, full)
            self.images_faulted += 1
            if got is None:
                return None
            image = got
        return image

    @property
    def t_ns(self) -> int:
        """Simulated time (ns)."""
        return self.sim.t_ns

    def warm_up(self) -> None:
        """Load the compiled kernels (physics, renderer) before the first frame, on copies
        and a throwaway random stream, so the run's state and noise are untouched."""
        self.sim.step(0)
        if self.cfg.sails:
            render_sun_sensor(np.array([0.0, 0.0, 1.0]), IRRADIANCE_1AU_W_M2,
                              sun_angular_radius_rad(1.0), self.sun_params[0],
                              np.random.default_rng(0))
        if self.cfg.flash_link and self.cfg.sails:
            # The flash path compiled on first use, in the middle of a run (10.3 s of CPU
            # in a 30-s firefly run with a cold cache; a missed deadline in CI): the sun in
            # the field (a guard) and out of it, a faint LED and a bright one, so every
            # kernel of it is loaded.
            exposure = flash_exposure_s(10.0, self.flash_mode)
            rng = np.random.default_rng(0)
            c30, s30 = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
            for sun in ((s30, 0.0, c30), (1.0, 0.0, 0.0)):
                bg = flash_background(np.array(sun), IRRADIANCE_1AU_W_M2,
                                      sun_angular_radius_rad(1.0), self.sun_params[0],
                                      self.flash_mode, exposure, 10.0)
                # (render_seen_flashes is this on the seen flashes' arrays)
                readout, _ = render_flash_frame(
                    np.array([[0.1, 0.05, 1.0], [-0.2, 0.1, 1.0]]),
                    np.array([exposure / 3000.0**2, exposure / 30.0**2]), bg, rng)
                flash_image_message(readout, 0)
        rigs = [i for i, s in enumerate(self.cfg.sails) if "stereo" in s.devices]
        if rigs:  # the rig's kernels compile on first use (a minute with a cold cache)
            scene = StereoScene.at_distance((1.0, 0.0, 0.0), 1.0, asteroid=Asteroid(
                (0.0, 0.0, 1000.0), (20.0, 20.0, 20.0)))
            render_rig(scene, RigPose(0.0, 1.0, 0.0, 0.0), np.random.default_rng(0))

    def sun_direction_sensor(self, i: int) -> np.ndarray:
        """Unit vector to the sun in sail i's body frame (= its sun sensor's frame).

        The local frame's x axis is ŝ (sun → sail), so the sun is at −ŝ; the attitude's rows
        are the local axes in body components: d_body = −R[0, :].
        """
        return np.asarray(-self.sim.state.attitude[i][0, :], dtype=np.float64)

    def irradiance_w_m2(self, i: int) -> float:
        """Solar irradiance at body i (W/m²), inverse-square from 1361 W/m² at 1 AU."""
        r = float(np.linalg.norm(self.sim.state.pos_m[i]))
        return IRRADIANCE_1AU_W_M2 * (self.sim.constants.au_m / r) ** 2

    def sense_sunsensor(self, i: int) -> tuple[SunSensorImage, Any]:
        """Render sail i's sun-sensor exposure at the start of this frame."""
        r_au = float(np.linalg.norm(self.sim.state.pos_m[i])) / self.sim.constants.au_m
        params = self.sun_params[i]
        frame, truth = render_sun_sensor(self.sun_direction_sensor(i), self.irradiance_w_m2(i),
                                         sun_angular_radius_rad(r_au), params, self.rngs[i])
        img = np.ascontiguousarray(frame.image, dtype="<u2")
        if self.image_faults:
            faulted = self._faulted(i, img)
            # a lost exposure travels as an empty ROI: the sensor still answers the frame
            img = (np.zeros((0, 0), dtype="<u2") if faulted is None
                   else np.ascontiguousarray(faulted, dtype="<u2"))
        msg = SunSensorImage(
            sim_time_ns=self.t_ns,
            exposure_ns=round(frame.exposure_s * NS_PER_S),
            roi_x0=frame.roi_x0,
            roi_y0=frame.roi_y0,
            width=img.shape[1],
            height=img.shape[0],
            saturated_px=frame.saturated_px,
            pixels=img.tobytes(),
        )
        return msg, truth

    def apply_effect(self, sail: str, kind: str, payload: bytes) -> bool:
        """A device's effect on the world (rig pose, LED emission…); False if malformed or
        from no such sail or device."""
        handler = EFFECT_DEVICES.get(kind)
        if handler is None or sail not in self.names[:len(self.cfg.sails)]:
            return False
        try:
            handler(self, self.names.index(sail), payload)
        except ValueError:  # WireFormatError and range errors of the message
            return False
        return True

    def add_emission(self, i: int, e: LedEmission) -> None:
        """An LED emission of sail i. It replaces the array's state from its start on, so
        emissions already queued from then on (the rest of an LED sequence) are dropped:
        the list stays in time order."""
        es = self.led_emissions[i]
        while es and es[-1].sim_time_ns >= e.sim_time_ns:
            es.pop()
        es.append(e)

    def set_flash_config(self, i: int, c: FlashSensorConfig) -> None:
        """Sail i's sun sensor set its flash frames (mode, timing, threshold)."""
        self.flash_cfg[i] = c

    def _flash_background(self, i: int, c: FlashSensorConfig, face: int = 0) -> Any:
        key = (self.sim.state.attitude[i].tobytes(), c.exposure_ns, c.threshold_sigma,
               round(self.irradiance_w_m2(i), 3))
        cached = self._flash_bg.get((i, face))
        if cached is not None and cached[0] == key:
            return cached[1]
        r_au = float(np.linalg.norm(self.sim.state.pos_m[i])) / self.sim.constants.au_m
        sun = self.sun_direction_sensor(i)
        if face:
            sun = np.array([-sun[0], sun[1], -sun[2]])  # in the back head's frame
        bg = flash_background(sun, self.irradiance_w_m2(i),
                              sun_angular_radius_rad(r_au), self.sun_params[i],
                              self.flash_mode, c.exposure_ns / NS_PER_S, c.threshold_sigma)
        self._flash_bg[(i, face)] = (key, bg)
        return bg

    def sense_flashes(self, i: int, t0_ns: int, t1_ns: int, face: int = 0) -> list[FlashImage]:
        """Sail i's flash frames whose exposures start in [t0, t1): every other sail's
        LEDs through the optical channel, rendered as its flash-mode readout; ``face`` 1:
        the back head's (:data:`BACK_HEAD`, its own noise stream), as BackFlashImage, or
        nothing if the sail's sensor has none.

        The geometry is the present one (bodies move millimetres between sails' LEDs in a
        frame); attitudes are those that held through the frame.
        """
        c = self.flash_cfg[i]
        if c is None or c.mode != 2 or c.period_ns <= 0 or (face and not self.back_flash[i]):
            return []
        pose, rng, cls = ((BACK_HEAD, self.back_flash_rngs[i], BackFlashImage) if face
                          else (None, self.flash_rngs[i], FlashImage))
        st = self.sim.state
        emitters = [Emitter(OpticalBody.from_arrays(st.pos_m[j], st.attitude[j]),
                            self.led_emissions[j])
                    for j in range(len(self.cfg.sails)) if j != i and self.led_emissions[j]]
        receiver = OpticalBody.from_arrays(st.pos_m[i], st.attitude[i])
        k0 = max(0, -(-(t0_ns - c.first_exposure_ns) // c.period_ns))
        start = c.first_exposure_ns + k0 * c.period_ns
        if start >= t1_ns:
            return []
        out = []
        geometry = FlashGeometry(emitters, receiver, pose)  # the bodies hold still meanwhile
        while start < t1_ns:
            seen = geometry.seen(start, c.exposure_ns)
            readout, _ = render_seen_flashes(seen, self._flash_background(i, c, face), rng)
            out.append(flash_image_message(readout, start, cls))
            start += c.period_ns
        return out

    def sense_flash_heads(self, i: int, t0_ns: int, t1_ns: int) -> list[FlashImage]:
        """:meth:`sense_flashes` of both heads, exposure by exposure: each front readout,
        then the back head's of the same exposure (the device sends their records in that
        order, and the flight software joins the two into one frame)."""
        front = self.sense_flashes(i, t0_ns, t1_ns)
        back = self.sense_flashes(i, t0_ns, t1_ns, face=1)
        if not back:
            return front
        return [img for pair in zip(front, back, strict=True) for img in pair]

    def set_rig_state(self, i: int, state: StereoRigState) -> None:
        """Sail i's stereo rig: its pose and what it asks for in the frame of its time."""
        self.rig_state[i] = state

    def stereo_scene(self, i: int) -> StereoScene:
        """What sail i's rig sees, in its body frame: the sun, the first ball as a sphere,
        the other sails' films and lit LEDs."""
        st = self.sim.state
        to_body = inertial_from_body(OpticalBody.from_arrays(st.pos_m[i], st.attitude[i])).T
        n_sails = len(self.cfg.sails)
        asteroid = None
        if self.cfg.balls:
            b = self.cfg.balls[0]
            asteroid = Asteroid(tuple(to_body @ (st.pos_m[n_sails] - st.pos_m[i])),
                                (b.radius_m,) * 3, geometric_albedo=b.geometric_albedo)
        mirrors, leds = [], []
        t = self.t_ns
        for j in range(n_sails):
            if j == i:
                continue
            rel = tuple(to_body @ (st.pos_m[j] - st.pos_m[i]))
            m_j = inertial_from_body(OpticalBody.from_arrays(st.pos_m[j], st.attitude[j]))
            mirrors.append(SailMirror(rel, tuple(to_body @ m_j[:, 2])))
            lit = sum(sum(iv.intensity_w_sr) for iv in on_intervals(self.led_emissions[j], t,
                                                                    t + 1))
            if lit > 0.0:
                leds.append(Led(rel, lit))
        r_au = float(np.linalg.norm(st.pos_m[i])) / self.sim.constants.au_m
        return StereoScene.at_distance(tuple(self.sun_direction_sensor(i)), r_au,
                                       asteroid=asteroid, leds=tuple(leds),
                                       mirrors=tuple(mirrors))

    def sense_stereo(self, i: int) -> list[StereoImage]:
        """Sail i's rig pair for this frame, if its rig asked for one (A, then B)."""
        rs = self.rig_state[i]
        if rs is None or not rs.capture or rs.sim_time_ns != self.t_ns:
            return []
        pose = RigPose(rs.board_angle_deg, rs.board_length_m, rs.pan_a_deg, rs.pan_b_deg)
        windows = tuple(None if w[2] == 0 else w for w in (rs.window_a, rs.window_b))
        pair = render_rig(self.stereo_scene(i), pose, self.stereo_rngs[i],
                          windows=windows, exposure_s=rs.exposure_ns / NS_PER_S)  # type: ignore[arg-type]
        self.stereo_pairs[i] += 1
        out = []
        for camera, (frame, _truth) in enumerate(pair):
            img = np.ascontiguousarray(frame.image, dtype="<u2")
            out.append(StereoImage(self.t_ns, camera, rs.exposure_ns, self.stereo_pairs[i],
                                   frame.roi_x0, frame.roi_y0, img.shape[1], img.shape[0],
                                   frame.saturated_px, img.tobytes()))
        return out

    def sense_shutter(self, j: int, t0_ns: int, t1_ns: int) -> list[ShutterSamples]:
        """What sail j's receive camera saw of every other sail's sending shutter box in
        [t0, t1) (envsim.bulklink), in the present geometry."""
        st = self.sim.state
        out = []
        for i in self.shutter_link.active(t0_ns, t1_ns):
            if i == j:
                continue
            face = inertial_from_body(OpticalBody.from_arrays(st.pos_m[i], st.attitude[i]))[:, 2]
            view = box_view(st.pos_m[i], face, st.pos_m[j], self.irradiance_w_m2(i))
            got = self.shutter_link.sense(j, i, t0_ns, t1_ns, view)
            if got is not None:
                out.append(got)
        return out

    def prune_emissions(self, before_ns: int) -> None:
        """Forget emissions that ended before ``before_ns`` (keep the last one before it)."""
        for es in self.led_emissions:
            while len(es) > 1 and es[1].sim_time_ns <= before_ns:
                es.pop(0)

    def actuate(self, i: int, turning: int, step_deg: float) -> None:
        """Record the turning sail i's actuator executes this frame (applied by step)."""
        self.turnings[i] = turning
        self.steps_deg[i] = step_deg

    def truth(self, sun_truths: dict[int, Any], missed: int = 0) -> Truth:
        """Every body's true state at the start of this frame, with the turning it gets."""
        return self.truth_of(self.snapshot(sun_truths, missed))

    def snapshot(self, sun_truths: dict[int, Any], missed: int = 0) -> _Snapshot:
        """What :meth:`truth_of` needs, copied now (cheap), so the truth of this frame can
        be built after the next has begun."""
        s = self.sim.state
        return _Snapshot(s.t_ns, s.pos_m.copy(), s.vel_m_s.copy(), s.normal_local.copy(),
                         s.light_k_m_s2.copy(), s.reflectivity.copy(), list(self.turnings),
                         dict(sun_truths), missed)

    def truth_of(self, snap: _Snapshot) -> Truth:
        """The :class:`Truth` of a :meth:`snapshot`."""
        coef = light_coefficients(snap.normal_local, snap.light_k_m_s2, snap.reflectivity)
        a_light = light_accel(snap.pos_m, coef, self.sim.constants.au_m)
        drag, lift = drag_lift_components(snap.pos_m, a_light)
        normals = snap.normal_local
        thetas = np.degrees(theta_rad(normals))
        cones = np.degrees(cone_angle_rad(normals))
        # One conversion per array, not per element (same float values as float(x)).
        pos, vel, nrm = snap.pos_m.tolist(), snap.vel_m_s.tolist(), normals.tolist()
        thetas_l, cones_l, drag_l, lift_l = (thetas.tolist(), cones.tolist(), drag.tolist(),
                                             lift.tolist())
        au_m = self.sim.constants.au_m
        turnings = snap.turnings
        bodies = []
        for i, name in enumerate(self.names):
            st = snap.sun_truths.get(i)
            visible = st is not None and bool(st.visible)
            r = float(np.linalg.norm(snap.pos_m[i]))
            bodies.append(BodyTruth(
                name, tuple(pos[i]), tuple(vel[i]), tuple(nrm[i]),
                thetas_l[i], cones_l[i], drag_l[i], lift_l[i],
                turnings[i] if i < len(turnings) else 0,
                visible,
                math.degrees(st.alpha_rad) if st is not None and visible else 0.0,
                math.degrees(st.beta_rad) if st is not None and visible else 0.0,
                IRRADIANCE_1AU_W_M2 * (au_m / r) ** 2,
            ))
        return Truth(snap.t_ns, tuple(bodies), snap.missed)

    def step(self) -> None:
        """Apply this frame's turnings (the paper's one per second), then advance one frame."""
        for i, turning in enumerate(self.turnings):
            if turning:
                self.sim.turn(i, Turning(turning), self.steps_deg[i])
        self.sim.step(self.steps_per_frame)
        self.turnings = [0] * len(self.cfg.sails)
        self.frames += 1


@dataclass(frozen=True)
class _Snapshot:
    """The state a frame's truth is made of (see :meth:`World.snapshot`)."""

    t_ns: int
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    normal_local: np.ndarray
    light_k_m_s2: np.ndarray
    reflectivity: np.ndarray
    turnings: list[int]
    sun_truths: dict[int, Any]
    missed: int


# Devices that act on the world other than by turning: kind → what the world does with one
# of their effect messages (see envsim.messages.EffectsDone for the protocol).
EFFECT_DEVICES: dict[str, Callable[[World, int, bytes], None]] = {
    "led": lambda w, i, payload: w.add_emission(i, LedEmission.unpack(payload)),
    "sunsensor": lambda w, i, payload: w.set_flash_config(i, FlashSensorConfig.unpack(payload)),
    "stereo": lambda w, i, payload: w.set_rig_state(i, StereoRigState.unpack(payload)),
    "shutter": lambda w, i, payload: w.shutter_link.add(i, ShutterPattern.unpack(payload)),
}


# -- process ---------------------------------------------------------------------------------
class _Mailbox:
    """What the devices send the world, from zenoh callbacks: actuations keyed by frame
    time, other effects in arrival order, and each effect device's done mark."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.by_frame: dict[int, dict[str, Actuation]] = {}
        self.effects: list[tuple[str, str, bytes]] = []
        self.done: dict[tuple[str, str], int] = {}
        self.malformed = 0
        self.started = False
        # Frames the bench holds the world before (a process it restarts must be up first:
        # a restart's gap is then the same in sim time whatever the wall clock did).
        self.holds: set[int] = set()

    def put(self, sail: str, a: Actuation) -> None:
        with self.cond:
            self.by_frame.setdefault(a.sim_time_ns, {}).setdefault(sail, a)
            self.cond.notify_all()

    def put_effect(self, sail: str, kind: str, payload: bytes) -> None:
        with self.cond:
            self.effects.append((sail, kind, payload))

    def put_done(self, sail: str, kind: str, t_ns: int) -> None:
        with self.cond:
            self.done[(sail, kind)] = max(t_ns, self.done.get((sail, kind), -1))
            self.cond.notify_all()

    def take_effects(self) -> list[tuple[str, str, bytes]]:
        with self.cond:
            out, self.effects = self.effects, []
        return out


def _late(t_ns: int, deadline_ms: float, waited_for: list[str]) -> None:
    """Say on stderr (the run's logs/world.log) which answers a missed deadline lacked."""
    print(f"world: frame at {t_ns / 1e9:.3f} s: deadline ({deadline_ms:g} ms of wall time) "
          f"missed waiting for {', '.join(waited_for) or 'nothing'}", file=sys.stderr,
          flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m envsim.world CONFIG.json``."""
    import zenoh

    from envsim.wire import (
        ClockTick,
        clock_key,
        direct_callback,
        key,
        tick_sent_at,
        zenoh_config,
    )

    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m envsim.world CONFIG.json", file=sys.stderr)
        return 2
    cfg = WorldConfig.from_dict(json.loads(Path(args[0]).read_text()))
    world = World(cfg)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    box = _Mailbox()
    # The main thread and zenoh's thread (actuations) hand over every frame; CPython's
    # default 5 ms switch interval would make each hand-over wait for the GIL.
    sys.setswitchinterval(1e-4)
    with zenoh.open(zenoh_config(connect=[cfg.endpoint], mode="client")) as session:
        run = cfg.run
        # Nothing may be lost (zenoh's default congestion control drops under load, and a
        # lost tick or exposure stalls a lockstep frame until its deadline): BLOCK, and
        # reliable. Ticks and exposures start every frame: out at once (express), not
        # batched with what follows. Truth and status are for the recorder.
        def publisher(key_expr: str, express: bool = False) -> Any:
            return session.declare_publisher(
                key_expr, congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE, express=express)

        pub_clock = publisher(clock_key(run), express=True)
        pub_truth = publisher(key(run, "truth"))
        pub_status = publisher(key(run, "world", "status"))
        # "I am waiting before frame t": the bench does what must land between two frames
        # (a process fault), then releases t.
        pub_held = publisher(key(run, "ctl", "held"), express=True)
        pub_sense = {s.name: publisher(key(run, "sense", s.name, "sunsensor"), express=True)
                     for s in cfg.sails if "sunsensor" in s.devices}

        def on_act(sample: Any) -> None:
            sail = str(sample.key_expr).split("/")[-2]
            try:
                box.put(sail, Actuation.unpack(bytes(sample.payload)))
            except ValueError:
                box.malformed += 1

        def on_start(sample: Any) -> None:
            with box.cond:
                box.started = True
                box.cond.notify_all()

        effect_devices = [(s.name, k) for s in cfg.sails for k in s.devices
                          if k in EFFECT_DEVICES and (k != "sunsensor" or cfg.flash_link)]
        pub_stereo = {s.name: publisher(key(run, "sense", s.name, "stereo"), express=True)
                      for s in cfg.sails if "stereo" in s.devices}
        pub_shutter = {s.name: publisher(key(run, "sense", s.name, "shutter"))
                       for s in cfg.sails if "shutter" in s.devices}
        # Flash readouts go on the sun sensor's own key, before its sun image: one key, one
        # order, so the device handles a frame's readouts before the frame's sun image.
        flash_to = {s.name for s in cfg.sails if "sunsensor" in s.devices and cfg.flash_link}

        def on_effect(sample: Any) -> None:
            parts = str(sample.key_expr).split("/")
            payload = bytes(sample.payload)
            if payload[:1] == bytes([EffectsDone.KIND]):
                try:
                    box.put_done(parts[-2], parts[-1], EffectsDone.unpack(payload).sim_time_ns)
                except ValueError:
                    box.malformed += 1
            else:
                box.put_effect(parts[-2], parts[-1], payload)

        subs = [session.declare_subscriber(key(run, "act", "*", "actuator"),
                                           direct_callback(on_act)),
                session.declare_subscriber(key(run, "ctl", "start"), on_start)]

        def on_hold(sample: Any) -> None:
            payload = bytes(sample.payload)
            if len(payload) != 8:
                box.malformed += 1
                return
            t_hold = int.from_bytes(payload, "little", signed=True)
            with box.cond:
                if str(sample.key_expr).endswith("/hold"):
                    box.holds.add(t_hold)
                else:
                    box.holds.discard(t_hold)
                box.cond.notify_all()

        subs.append(session.declare_subscriber(key(run, "ctl", "hold"), on_hold))
        subs.append(session.declare_subscriber(key(run, "ctl", "release"), on_hold))
        holds_expired = 0

        def on_image_fault(sample: Any) -> None:
            sail = str(sample.key_expr).split("/")[-2]
            with box.cond:  # the main loop renders under the same lock's protection
                if not world.add_image_fault(sail, bytes(sample.payload)):
                    box.malformed += 1

        subs.append(session.declare_subscriber(key(run, "ctl", "fault", "*", "image"),
                                               on_image_fault))
        for kind in sorted({k for _, k in effect_devices}):
            subs.append(session.declare_subscriber(
                key(run, "act", "*", kind), direct_callback(on_effect)))
        world.warm_up()
        token = session.liveliness().declare_token(key(run, "proc", "world"))
        with box.cond:
            while not box.started and not stop.is_set():
                box.cond.wait(0.1)
        actuated = [i for i, s in enumerate(cfg.sails) if "actuator" in s.devices]
        n_frames = -(-cfg.duration_ns // cfg.frame_ns)
        missed = 0

        status_at = [0.0]  # wall time of the last progress status

        def publish_record(snap: _Snapshot, t_ns: int, frames: int, missed_now: int) -> None:
            pub_truth.put(world.truth_of(snap).pack())
            # Progress for the launcher's bar (it redraws 5 times a second): 10 a second is
            # plenty, and one message a frame fewer. The last status is always sent.
            now = time.monotonic()
            if now - status_at[0] >= STATUS_PERIOD_S:
                status_at[0] = now
                pub_status.put(WorldStatus(t_ns, frames, missed_now, False).pack())

        record: tuple[_Snapshot, int, int, int] | None = None
        wall0 = time.monotonic()
        for k in range(n_frames):
            if stop.is_set():
                break
            t = world.t_ns
            with box.cond:
                guard = time.monotonic() + HOLD_LIMIT_S
                if t in box.holds:
                    pub_held.put(t.to_bytes(8, "little", signed=True))
                while t in box.holds and not stop.is_set():
                    if time.monotonic() > guard:
                        holds_expired += 1
                        box.holds.discard(t)
                        break
                    box.cond.wait(0.1)
            # Real time: the bench dates the buses' frames (wall clock) by when ticks went out.
            pub_clock.put(ClockTick(t).pack(), attachment=None if cfg.time_mode == "lockstep"
                          else tick_sent_at(time.monotonic_ns()))
            if effect_devices and cfg.time_mode == "lockstep":
                # What the rig, the LEDs, the shutters did before t is in this frame's
                # picture: wait for each one's done mark (their buses got to t).
                deadline = time.monotonic() + cfg.deadline_ms / 1000.0
                with box.cond:
                    while not stop.is_set() and any(box.done.get(d, -1) < t
                                                     for d in effect_devices):
                        left = deadline - time.monotonic()
                        if left <= 0:
                            missed += 1
                            _late(t, cfg.deadline_ms, [f"{s} {k}" for s, k in effect_devices
                                                       if box.done.get((s, k), -1) < t])
                            break
                        box.cond.wait(left)
            for sail, kind, payload in box.take_effects():
                if not world.apply_effect(sail, kind, payload):
                    box.malformed += 1
            # Flash frames exposed during the frame that just ended (their LED commands are
            # all in now), read out at this frame's start; before the sun image, in order.
            if flash_to and t > 0:
                for i, s in enumerate(cfg.sails):
                    if s.name in flash_to:
                        for flash in world.sense_flash_heads(i, t - cfg.frame_ns, t):
                            pub_sense[s.name].put(flash.pack())
                world.prune_emissions(t - cfg.frame_ns)
            if pub_shutter and t > 0:
                # What each receive camera saw of the frame that just ended (every sender's
                # patterns of it are in: their done marks came).
                for i, s in enumerate(cfg.sails):
                    if s.name in pub_shutter:
                        for smp in world.sense_shutter(i, t - cfg.frame_ns, t):
                            pub_shutter[s.name].put(smp.pack())
                world.shutter_link.prune(t - cfg.frame_ns)
            for i, s in enumerate(cfg.sails):
                if s.name in pub_stereo:
                    for simg in world.sense_stereo(i):
                        pub_stereo[s.name].put(simg.pack())
            sun_truths = {}
            for i, s in enumerate(cfg.sails):
                if s.name in pub_sense:
                    with box.cond:  # image faults arrive on zenoh's thread
                        img, st = world.sense_sunsensor(i)
                    sun_truths[i] = st
                    pub_sense[s.name].put(img.pack())
            if record is not None:
                # The record of the frame before, made while this one runs (it is not on
                # the way from one tick to the next).
                publish_record(*record)
                record = None
            if cfg.time_mode == "lockstep":
                deadline = time.monotonic() + cfg.deadline_ms / 1000.0
                with box.cond:
                    while not stop.is_set():
                        got = box.by_frame.get(t, {})
                        if all(cfg.sails[i].name in got for i in actuated):
                            break
                        left = deadline - time.monotonic()
                        if left <= 0:
                            missed += 1
                            _late(t, cfg.deadline_ms, [f"{cfg.sails[i].name} actuator"
                                                       for i in actuated
                                                       if cfg.sails[i].name not in got])
                            break
                        box.cond.wait(left)
                    acts = box.by_frame.pop(t, {})
            else:
                frame_end = wall0 + (k + 1) * cfg.frame_ns / NS_PER_S / cfg.realtime_factor
                stop.wait(max(0.0, frame_end - time.monotonic()))
                with box.cond:
                    acts = {}
                    for ft in sorted(f for f in box.by_frame if f <= t):
                        acts.update(box.by_frame.pop(ft))
            for i in actuated:
                a = acts.get(cfg.sails[i].name)
                if a is not None:
                    world.actuate(i, a.turning, a.step_deg)
            snap = world.snapshot(sun_truths, missed)
            world.step()
            record = (snap, world.t_ns, world.frames, missed)
        if record is not None:
            publish_record(*record)
        done = world.t_ns >= cfg.duration_ns
        pub_status.put(WorldStatus(world.t_ns, world.frames, missed, done,
                                   "finished" if done else "stopped").pack())
        token.undeclare()
        for sub in subs:
            sub.undeclare()
    # One line for the bench's summary: what this process refused (malformed payloads).
    print("STATS " + json.dumps({"malformed_payloads": box.malformed,
                                 "images_faulted": world.images_faulted,
                                 "holds_expired": holds_expired,
                                 "shutter_frames_sent": world.shutter_link.samples_sent,
                                 "shutter_box_unseen": world.shutter_link.unseen}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
