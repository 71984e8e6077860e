"""The thin process around a device's logic: its bus, its zenoh session, its loop.

``python -m devices KIND CONFIG.json`` with KIND one of ``clock``, ``actuator``,
``sunsensor``, ``led``, ``shutter``, ``stereo``. The config (written by the bench) gives
the sail, the run and zenoh endpoint, the python-can bus arguments, the frame length and
the device's parameters.

Frames a device schedules for a later bus time carry it in ``Message.timestamp``; on the
bench's bus (``interface="hil"``) that is the frame's transmit time, as SocketCAN's
SO_TXTIME. After handling a tick the device promises the bus it will send nothing more
before the next tick (``bus.lockstep_ready``), which lets the lockstep arbiter run ahead.
In real time (the bench's real-time bus, SocketCAN) a frame goes out when the wall clock
reaches its time: the last world tick's arrival plus the sim time from that tick to the
frame, divided by the run's real-time factor (:class:`TimedSender`). So a sun record
scheduled 10 ms after the tick follows the clock's beacon of that tick, as on a real bus,
instead of racing it.

In lockstep on the bench's bus the devices that send on the world's frames (the clock,
the actuator, and those below) take the world's ticks from their bus
(``bus.lockstep_on_tick``): the arbiter relays each one, behind every delivery before its
time, on the device's link, and the main loop handles it from ``recv()``. A zenoh sample
from the world cost the device's process three of zenoh's threads' wake-ups each frame.
Elsewhere (real time, SocketCAN) they subscribe to the world's clock key.

Devices that act on the world other than by turning (their logic has ``take_effects``:
the stereo rig, the LEDs, the shutters) handle the world's ticks in their main loop, in bus
order: on the tick at t they first take every frame their lockstep bus delivers before t
(``wait_bus_time``), then tick, publish their effects and an
:class:`envsim.wire.EffectsDone` mark for t. The world renders frame k only after every
such mark reached the frame's start, so a command sent at any bus time before it is
always in the picture, whatever the processes' timing.

The actuator answers the world once per frame: when the frame's turning command comes, or,
on a lockstep bench bus, when the bus has delivered everything up to the frame's end
without one (a ``TIME`` event, ``wait_bus_time_or_rx``): then NONE. Once the command has
come it stops waiting for the frame's end (``bus.forget_bus_time``), and the arbiter,
which sends a node the ``TIME`` events it waits for only, does not wake it there. A flight
software that is dead, stopped or bus-off costs the world no wall-clock deadline, and the
frame's outcome follows from the bus alone.
"""

from __future__ import annotations

import contextlib
import heapq
import json
import os
import queue
import select
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can

from devices.actuator import ActuatorDevice
from devices.clock import ClockDevice
from devices.fault_hooks import FaultSet, FaultSpec
from devices.led import LedDevice
from devices.node import NS, DeviceNode, Out, SailClockModel
from devices.shutter import ShutterDatasheet, ShutterDevice
from devices.stereo import StereoDevice
from devices.sunsensor import SunSensorDevice

KINDS = ("clock", "actuator", "sunsensor", "led", "shutter", "stereo")
EXIT_INTERNAL_ERROR = 70  # EX_SOFTWARE: a bug in the device logic ended the process
# Devices that act on the world other than by turning; the sun sensor joins them when its
# config says it receives flashes (its flash timing is an effect).
EFFECT_KINDS = ("led", "shutter", "stereo")
CATCH_UP_POLL_S = 0.0005  # a bus without wait_bus_time_or_rx: poll while catching up
CATCH_UP_LIMIT_S = 10.0


def due_mono_ns(at_ns: int, tick_sim_ns: int, tick_mono_ns: int, factor: float) -> int:
    """Real time: the CLOCK_MONOTONIC instant of sim time ``at_ns``, from the tick at sim
    ``tick_sim_ns`` that arrived at ``tick_mono_ns``, the world running ``factor`` times
    faster than the wall clock."""
    return tick_mono_ns + round((at_ns - tick_sim_ns) / factor)


class TimedSender:
    """Real time: frames held until their instant on CLOCK_MONOTONIC, then sent (``send``),
    in time order, those due at one instant in the order they were queued. One thread,
    which sleeps until the next is due; frames still held when it closes are dropped."""

    def __init__(self, send: Callable[[can.Message], None]) -> None:
        self._send = send
        self._heap: list[tuple[int, int, can.Message]] = []
        self._seq = 0
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="timed-tx", daemon=True)
        self._thread.start()

    def put(self, due_mono_ns: int, msg: can.Message) -> None:
        with self._cond:
            heapq.heappush(self._heap, (due_mono_ns, self._seq, msg))
            self._seq += 1
            self._cond.notify()

    def held(self) -> int:
        with self._cond:
            return len(self._heap)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed:
                    wait_ns = self._heap[0][0] - time.monotonic_ns() if self._heap else None
                    if wait_ns is not None and wait_ns <= 0:
                        break
                    self._cond.wait(None if wait_ns is None else wait_ns / 1e9)
                if self._closed:
                    return
                msg = heapq.heappop(self._heap)[2]
            self._send(msg)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=5.0)


def make_device(kind: str, cfg: dict[str, Any]) -> DeviceNode:
    """The logic object for ``kind`` from its config."""
    clock = SailClockModel(int(cfg.get("clock_offset_ns", 0)), float(cfg.get("clock_drift_ppm",
                                                                               0.0)))
    params = dict(cfg.get("params", {}))
    frame_ns = int(cfg.get("frame_ns", NS))
    if kind == "clock":
        return ClockDevice(clock, beacon_ns=int(params.get("beacon_ms", 1000)) * 1_000_000)
    if kind == "actuator":
        return ActuatorDevice(clock, frame_ns=frame_ns,
                              max_step_deg=float(params.get("max_step_deg", 5.0)))
    if kind == "sunsensor":
        return SunSensorDevice(clock, latency_ns=round(float(params.get("latency_ms", 10.0))
                                                       * 1e6))
    if kind == "led":
        return LedDevice(clock, intensity_100_w_sr=tuple(params.get("intensity_w_sr",
                                                                    [1.0] * 8)),
                         failed_mask=int(params.get("failed_mask", 0)))
    if kind == "stereo":
        return StereoDevice(clock, board_length_m=float(params.get("board_length_m", 1.0)),
                            latency_ns=round(float(params.get("latency_ms", 20.0)) * 1e6),
                            exposure_s=float(params.get("exposure_us", 200.0)) * 1e-6,
                            track_roi_px=int(params.get("track_roi_px", 0)))
    if kind == "shutter":
        sheet = {k: params[k] for k in ShutterDatasheet.__dataclass_fields__ if k in params}
        return ShutterDevice(clock, datasheet=ShutterDatasheet(**sheet))
    raise ValueError(f"unknown device kind {kind!r}; expected one of {', '.join(KINDS)}")


def warm_up_logic(logic: DeviceNode) -> None:
    """Run the device's compiled on-board processing once on dark frames (and, for the
    sun sensor, flash readouts), so its first real frame costs what every later one does."""
    import numpy as np

    def frames(h: int, w: int, dn: int) -> list[np.ndarray]:
        # Both array types numba compiles for: a writable one, and a read-only one as
        # the wire gives it (np.frombuffer). Warmed with the writable one only, a
        # device compiled for ~4 s in the middle of the run, on its first real frame,
        # and the lockstep world missed a deadline (a stereo run that did not repeat).
        a = np.full((h, w), dn, dtype=np.uint16)
        ro = np.frombuffer(a.tobytes(), dtype=np.uint16).reshape(h, w)
        return [a, ro]

    if isinstance(logic, SunSensorDevice):
        from devices.sunsensor_optics import process_frame

        ds = logic.datasheet
        for img in frames(32, 32, ds.bias_dn):
            process_frame(img, 0, 0, ds, exposure_s=1e-4)
        # The flash path too, on readouts as the wire gives them (without it, a sensor
        # compiled for 2.6 s of CPU on its first flash frame with a cold cache)
        from devices.flash_optics import detect_flash_image
        from envsim.wire import FlashImage

        fs = logic.flash_datasheet
        c = 7
        yy, xx = np.mgrid[0:c, 0:c]
        spot = fs.bias_dn + 400.0 * np.exp(-((xx - 3) ** 2 + (yy - 3) ** 2) / 2.0)
        for cut in (np.zeros((0, c, c), np.uint16), spot.astype(np.uint16)[None]):
            n = cut.shape[0]
            msg = FlashImage.from_arrays(0, 100_000, 10.0, cut, np.full(n, 100),
                                         np.full(n, 80), 0, (0.0, 0.0, 0.0), c)
            detect_flash_image(FlashImage.unpack(msg.pack()), fs)
    if isinstance(logic, StereoDevice):
        from devices.stereo_optics import measure_target

        sheet = logic.datasheet
        for img in frames(sheet.height_px, sheet.width_px, sheet.bias_dn):
            measure_target(img, 0, 0, sheet, None)


class DeviceProcess:
    """Glue between one device's logic, its CAN bus and the world."""

    def __init__(self, kind: str, cfg: dict[str, Any], bus: can.BusABC,
                 publish_actuation: Callable[[int, int, float], None] | None = None,
                 publish_effect: Callable[[bytes], None] | None = None,
                 publish_done: Callable[[int], None] | None = None) -> None:
        self.kind = kind
        self.cfg = cfg
        self.bus = bus
        self.frame_ns = int(cfg.get("frame_ns", NS))
        self.logic = make_device(kind, cfg)
        self.lock = threading.Lock()
        self.publish_actuation = publish_actuation
        self.publish_effect = publish_effect
        self.publish_done = publish_done
        # Ticks handled in bus order in the main loop (see the module docstring).
        self.synced = kind in EFFECT_KINDS or bool(cfg.get("flash_receiver", False))
        self.pending: list[Any] = []  # effects the logic returned, not yet published
        self.catch_up_timeouts = 0
        self.malformed = 0
        self._ready = getattr(bus, "lockstep_ready", None)
        # On a lockstep bench bus, a frame's timestamp is its start of frame in sim time;
        # elsewhere (realtime, SocketCAN) it is not sim time, so use the last tick's.
        self.lockstep = getattr(getattr(bus, "mode", None), "name", "") == "LOCKSTEP"
        self.last_tick_ns = 0
        # Real time: frames scheduled after the tick wait for their wall-clock instant.
        factor = cfg.get("realtime_factor")
        self.realtime_factor = None if self.lockstep or not factor else float(factor)
        self.tick_mono_ns: int | None = None  # when the tick at last_tick_ns arrived
        self.timed = TimedSender(self._send_held) if self.realtime_factor else None
        # Faults this device applies to itself (declared in the config, or injected on its
        # control key): see devices.fault_hooks.
        self.faults = FaultSet(self.logic.db, [FaultSpec.from_json(d)
                                               for d in cfg.get("faults", [])])
        self.fault_transitions = 0

    def add_fault(self, payload: bytes) -> None:
        """A fault from the control key (raises ValueError if malformed)."""
        with self.lock:
            self.faults.add_json(payload)

    def advance_faults(self, sim_ns: int) -> None:
        """Apply the state changes of faults that began or ended by ``sim_ns`` (call with
        the lock held, before the logic handles the event at ``sim_ns``)."""
        if not self.faults.specs:
            return
        for spec, began in self.faults.transitions(sim_ns):
            self.fault_transitions += 1
            t = spec.start_ns if began else (spec.end_ns or sim_ns)
            logic: Any = self.logic
            if spec.kind == "reboot" and not began:
                logic.boot(t)  # back from a fresh boot: counters, configuration
                if isinstance(logic, ActuatorDevice):
                    logic.last_valid_ns = t
            elif spec.kind in ("clock_step", "clock_drift") and isinstance(logic, ClockDevice):
                c = logic.clock
                drift = c.drift_ppm
                if spec.kind == "clock_drift":
                    drift = spec.param("drift_ppm", 0.0) if began else self._base_drift()
                step = int(spec.param("step_ns", 0)) if spec.kind == "clock_step" and began \
                    else 0
                # continuous sail time at t (plus the step), then the new rate
                now_sail = c.sail_ns(t) + step
                logic.clock = SailClockModel(now_sail - t - round(t * drift * 1e-6), drift)
            elif spec.kind == "led_out" and began and isinstance(logic, LedDevice):
                self.send(self._outs(logic.fail(int(spec.param("mask", 1)), t)))

    def _base_drift(self) -> float:
        return float(self.cfg.get("clock_drift_ppm", 0.0))

    def _tick_at(self, sim_ns: int) -> None:
        """The world's frame at ``sim_ns`` has begun (a tick or a frame's image came)."""
        if sim_ns > self.last_tick_ns or self.tick_mono_ns is None:
            self.last_tick_ns = sim_ns
            self.tick_mono_ns = time.monotonic_ns()

    def send(self, outs: list[Out]) -> None:
        """Send frames, each at its scheduled bus time where the bus supports it; in real
        time, each when the wall clock reaches its scheduled time."""
        outs = self.faults.filter(outs, self.last_tick_ns)
        for o in outs:
            if o.at_ns is not None:
                o.msg.timestamp = o.at_ns / NS
                if self.timed is not None and self.tick_mono_ns is not None:
                    assert self.realtime_factor is not None
                    due = due_mono_ns(o.at_ns, self.last_tick_ns, self.tick_mono_ns,
                                      self.realtime_factor)
                    if due > time.monotonic_ns():
                        self.timed.put(due, o.msg)
                        continue
            self._send_now(o.msg)

    def _send_now(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError:
            self.logic.rejected += 1  # counted; the bus said no (bus-off, full queue)

    def _send_held(self, msg: can.Message) -> None:
        """A held frame's instant came (TimedSender's thread)."""
        with self.lock:
            self._send_now(msg)

    def close(self) -> None:
        """Stop sending held frames (real time; the rest are dropped)."""
        if self.timed is not None:
            self.timed.close()

    def warm_up(self) -> None:
        """Load the device's compiled on-board processing now (:func:`warm_up_logic`)."""
        warm_up_logic(self.logic)

    def promise(self, until_ns: int) -> None:
        """Tell a lockstep bus we send nothing unprompted before ``until_ns``."""
        if self._ready is not None:
            self._ready(until_ns)

    def on_tick(self, sim_ns: int) -> None:
        """A world frame starts (clock and actuator)."""
        with self.lock:
            self.last_tick_ns = sim_ns
            self.tick_mono_ns = time.monotonic_ns()
            self.advance_faults(sim_ns)
            logic = self.logic
            if isinstance(logic, ClockDevice | ActuatorDevice):
                self.send(logic.on_tick(sim_ns, self.frame_ns))
            self.promise(sim_ns + self.frame_ns)

    def on_frame_end(self, end_ns: int) -> None:
        """Lockstep, actuator: every frame up to ``end_ns``, a frame's end, is delivered
        (and taken: call after draining the bus); a frame without a command is NONE."""
        with self.lock:
            logic = self.logic
            if isinstance(logic, ActuatorDevice) and self.publish_actuation is not None:
                act = logic.on_frame_end(end_ns)
                if act is not None:
                    self.publish_actuation(*self.faults.actuation(act))

    def answered(self, end_ns: int) -> bool:
        """Actuator: whether the frame that ends at ``end_ns`` has had its turning reported
        to the world (its command came), so its end need not be waited for."""
        logic = self.logic
        return isinstance(logic, ActuatorDevice) and logic.answered(end_ns)

    def catch_up(self, t_ns: int, limit_s: float = CATCH_UP_LIMIT_S) -> None:
        """Take every frame a lockstep bus delivers before ``t_ns`` (other buses: none)."""
        wait = getattr(self.bus, "wait_bus_time", None)
        if not (self.lockstep and wait is not None and t_ns > 0):
            return
        # Woken by frames or by the bus time, whichever comes (no polling); a bus without
        # that wait is polled.
        wait_either = getattr(self.bus, "wait_bus_time_or_rx", None)
        give_up = time.monotonic() + limit_s
        while not wait(t_ns, 0):
            left = give_up - time.monotonic()
            if left <= 0:
                self.catch_up_timeouts += 1  # the bus never got there: counted, go on
                break
            if wait_either is not None:
                wait_either(t_ns, left)
                self.take_queued()
                continue
            msg = self.bus.recv(timeout=CATCH_UP_POLL_S)
            if msg is not None and not msg.is_error_frame:
                self.on_frame(msg)
        self.take_queued()

    def take_queued(self) -> None:
        """Handle every frame already queued on the bus, without waiting for more."""
        while (msg := self.bus.recv(timeout=0)) is not None:
            if not msg.is_error_frame:
                self.on_frame(msg)

    def _outs(self, result: Any) -> list[Out]:
        """Frames of a logic call; effects it returned beside them are kept for the world."""
        if not isinstance(result, tuple):
            return list(result)
        outs, effect = result
        if isinstance(effect, list):
            self.pending.extend(effect)
        elif effect is not None:
            self.pending.append(effect)
        return list(outs)

    def on_tick_synced(self, sim_ns: int) -> None:
        """A world frame starts, for a device with effects: catch up, tick, publish."""
        self.catch_up(sim_ns)
        with self.lock:
            self._tick_at(sim_ns)
            self.advance_faults(sim_ns)
            logic: Any = self.logic
            if not isinstance(logic, SunSensorDevice):
                self.send(self._outs(logic.on_tick(sim_ns, self.frame_ns)))
            if callable(getattr(logic, "take_effects", None)):
                self.pending.extend(logic.take_effects())
            if self.publish_effect is not None:
                for effect in self.pending:
                    self.publish_effect(self.faults.emission(effect))
            self.pending.clear()
            if self.publish_done is not None:
                self.publish_done(sim_ns)
            # Image-driven devices promise once their images are in: the sun sensor after its
            # sun image, the rig after the pair it asked for (it answers them on the bus).
            waits_for_images = isinstance(logic, SunSensorDevice) or (
                isinstance(logic, StereoDevice) and sim_ns in logic.exposed)
            if not waits_for_images:
                self.promise(sim_ns + self.frame_ns)

    def on_stereo_image(self, img: Any) -> None:
        """One rig camera's exposure arrives (camera A, then B, on one key)."""
        with self.lock:
            if isinstance(self.logic, StereoDevice):
                self.send(self.logic.on_stereo_image(img.sim_time_ns, img.camera, img.image(),
                                                     img.roi_x0, img.roi_y0, img.exposure_ns,
                                                     img.frame_counter))
            if img.camera == 1:
                self.promise(img.sim_time_ns + self.frame_ns)

    def on_flash_image(self, img: Any, face: int = 0) -> None:
        """A flash readout arrives (sun sensor in SUN_AND_FLASH mode; ``face`` 1: from its
        back head)."""
        with self.lock:
            if isinstance(self.logic, SunSensorDevice):
                self.send(self.logic.on_flash_image(img, self.last_tick_ns, face))

    def on_shutter_rx(self, msg: Any) -> None:
        """What the messenger's receive camera saw (frames, samples or slot bits)."""
        with self.lock:
            logic = self.logic
            if not isinstance(logic, ShutterDevice):
                return
            kind = type(msg).__name__
            if kind == "ShutterFrames":
                outs = logic.on_rx_frames(msg.sim_time_ns, msg.images(), msg.frame_period_ps)
            elif kind == "ShutterSamples":
                outs = logic.on_rx_samples(msg.sim_time_ns, msg.samples(), msg.frame_period_ps)
            else:
                outs = logic.on_rx_bits(msg.sim_time_ns, msg.slots(), msg.slot_period_ps)
            self.send(outs)

    def on_image(self, img: Any) -> None:
        """A sun-sensor exposure arrives (sun sensor)."""
        with self.lock:
            self._tick_at(img.sim_time_ns)
            self.advance_faults(img.sim_time_ns)
            logic = self.logic
            if img.width == 0 or img.height == 0:
                pass  # the exposure was lost on its way (an image fault): nothing to report
            elif isinstance(logic, SunSensorDevice):
                self.send(logic.on_image(img.sim_time_ns, img.image(), img.roi_x0, img.roi_y0,
                                         img.exposure_ns, self.frame_ns))
            self.promise(img.sim_time_ns + self.frame_ns)

    def on_frame(self, msg: can.Message) -> None:
        """A frame from the bus."""
        with self.lock:
            sim_ns = round(msg.timestamp * NS) if self.lockstep else self.last_tick_ns
            self.advance_faults(sim_ns)
            logic = self.logic
            if isinstance(logic, ActuatorDevice):
                outs, act = logic.on_frame(msg, sim_ns)
                if act is not None and self.publish_actuation is not None:
                    self.publish_actuation(*self.faults.actuation(act))
            else:
                outs = self._outs(logic.on_frame(msg, sim_ns))  # type: ignore[attr-defined]
            self.send(outs)


def _wait_readable(bus: can.BusABC, wake_fd: int, timeout_s: float) -> None:
    """Until the bus has a frame or the wake pipe a byte (or ``timeout_s``)."""
    try:
        fds = [bus.fileno(), wake_fd]
    except NotImplementedError:  # e.g. python-can's virtual bus: poll it
        fds, timeout_s = [wake_fd], min(timeout_s, 0.001)
    select.select(fds, [], [], timeout_s)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m devices KIND CONFIG.json``: run one device until SIGTERM/SIGINT."""
    import zenoh

    from envsim.wire import (
        Actuation,
        BackFlashImage,
        ClockTick,
        EffectsDone,
        FlashImage,
        FlashSensorConfig,
        LedEmission,
        ShutterBits,
        ShutterFrames,
        ShutterPattern,
        ShutterSamples,
        StereoImage,
        SunSensorImage,
        WireFormatError,
        clock_key,
        direct_callback,
        key,
        zenoh_config,
    )

    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 2 or args[0] not in KINDS:
        print(f"usage: python -m devices {{{','.join(KINDS)}}} CONFIG.json", file=sys.stderr)
        return 2
    kind, cfg = args[0], json.loads(Path(args[1]).read_text())
    run, sail = cfg["run"], cfg["sail"]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(zenoh_config(connect=[cfg["endpoint"]], mode="client")) as session, \
            can.Bus(**cfg["bus"]) as bus:
        # The world waits for these (lockstep): never dropped (zenoh's default drops under
        # load), and out at once (express). Effects and their done mark go on one key: zenoh
        # keeps one publisher's order.
        pub_act = session.declare_publisher(
            key(run, "act", sail, "actuator"), congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE, express=True)
        pub_effect = session.declare_publisher(
            key(run, "act", sail, kind), congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE, express=True)

        def publish_actuation(frame_ns: int, turning: int, step_deg: float) -> None:
            pub_act.put(Actuation(frame_ns, turning, step_deg).pack())

        def pack_effect(effect: Any) -> bytes:
            if isinstance(effect, bytes):  # packed by the logic itself (the rig)
                return effect
            if kind == "led":
                return LedEmission(*effect).pack()
            if kind == "sunsensor":
                return FlashSensorConfig(*effect).pack()
            if effect.slots.size == 0:  # shutter: all closed from then on
                return ShutterPattern.stop(effect.sim_time_ns, effect.shutters).pack()
            return ShutterPattern.from_slots(effect.sim_time_ns, effect.slot_period_ps,
                                             effect.slots, effect.coding, effect.transfer_id,
                                             effect.seq).pack()

        dev = DeviceProcess(kind, cfg, bus, publish_actuation,
                            publish_effect=lambda e: pub_effect.put(pack_effect(e)),
                            publish_done=lambda t: pub_effect.put(EffectsDone(t).pack()))
        ticks: queue.SimpleQueue[int] = queue.SimpleQueue()
        wake_r, wake_w = os.pipe()
        os.set_blocking(wake_r, False)
        os.set_blocking(wake_w, False)

        def wake() -> None:
            # A byte wakes the main loop's select; a full pipe (bytes the loop has not read
            # yet, as while the actuator waits on its bus) wakes it as well.
            with contextlib.suppress(BlockingIOError):
                os.write(wake_w, b"\x01")
        # Lockstep actuator: the end of each ticked frame, which the main loop waits for on
        # the bus, frames and bus time in one wait (see the module docstring).
        wait_bus_time = getattr(bus, "wait_bus_time", None)
        wait_either = getattr(bus, "wait_bus_time_or_rx", None)
        watch = (kind == "actuator" and dev.lockstep and wait_bus_time is not None
                 and wait_either is not None)
        frame_ends: queue.SimpleQueue[int] = queue.SimpleQueue()
        forget_bus_time = getattr(bus, "forget_bus_time", None)

        def on_world_tick(t: int, from_bus: bool) -> None:
            # From the world on zenoh's thread, or relayed by the lockstep bus from recv()
            # on the main loop's thread (which looks at its queues before it waits: no wake).
            if dev.synced:  # handled by the main loop, in bus order
                ticks.put(t)
            else:
                dev.on_tick(t)
                if watch:
                    frame_ends.put(t + dev.frame_ns)
            if not from_bus and (dev.synced or watch):
                wake()

        def on_clock(sample: Any) -> None:
            try:
                tick = ClockTick.unpack(bytes(sample.payload))
            except ValueError:
                dev.malformed += 1
                return
            on_world_tick(tick.sim_time_ns, False)

        def on_bus_tick(t: int) -> None:
            try:
                on_world_tick(t, True)
            except Exception:
                crashed.append(traceback.format_exc())  # as zenoh's callbacks (direct())
                stop.set()

        def on_sense(payload: bytes) -> None:
            try:
                if payload[:1] == bytes([FlashImage.KIND]):
                    dev.on_flash_image(FlashImage.unpack(payload))
                elif payload[:1] == bytes([BackFlashImage.KIND]):
                    dev.on_flash_image(BackFlashImage.unpack(payload), face=1)
                else:
                    dev.on_image(SunSensorImage.unpack(payload))
            except ValueError:
                dev.malformed += 1

        rx_kinds = {c.KIND: c for c in (ShutterFrames, ShutterSamples, ShutterBits)}

        def on_shutter(payload: bytes) -> None:
            cls = rx_kinds.get(payload[0]) if payload else None
            try:
                if cls is None:
                    raise WireFormatError("not a shutter receive message")
                msg = cls.unpack(payload)
            except ValueError:
                dev.malformed += 1
                return
            dev.on_shutter_rx(msg)

        def on_stereo(payload: bytes) -> None:
            try:
                img = StereoImage.unpack(payload)
            except ValueError:
                dev.malformed += 1
                return
            dev.on_stereo_image(img)

        # Handled on zenoh's receiving thread as they arrive (no hand-over to a Python
        # thread: in lockstep every tick waits for the devices' answers).
        subs = []
        crashed: list[str] = []

        def direct(cb: Callable[[Any], None]) -> Any:
            # A bug in the device's logic must not leave a process that is alive and
            # silent (zenoh prints a callback's exception and goes on): it ends the device,
            # and the bench reports a death with its exit code and this traceback.
            def guarded(sample: Any) -> None:
                try:
                    cb(sample)
                except Exception:
                    crashed.append(traceback.format_exc())
                    stop.set()
                    wake()

            return direct_callback(guarded)

        def of_payload(cb: Callable[[bytes], None]) -> Any:
            return direct(lambda sample: cb(bytes(sample.payload)))

        if kind == "stereo":
            subs.append(session.declare_subscriber(key(run, "sense", sail, "stereo"),
                                                   of_payload(on_stereo)))
        if kind == "shutter":
            subs.append(session.declare_subscriber(key(run, "sense", sail, "shutter"),
                                                   of_payload(on_shutter)))
        if kind in ("clock", "actuator") or dev.synced:
            # Lockstep on the bench's bus: the world's ticks come relayed on the bus, in
            # bus order, one link message each (a zenoh sample cost this process three of
            # zenoh's threads' wake-ups); elsewhere from the world's clock key.
            relay = getattr(bus, "lockstep_on_tick", None) if dev.lockstep else None
            if relay is not None and relay(on_bus_tick):
                bus.barrier()  # type: ignore[attr-defined]  # before our token: frame 0
            else:
                subs.append(session.declare_subscriber(clock_key(run), direct(on_clock)))
        if kind == "sunsensor":
            subs.append(session.declare_subscriber(key(run, "sense", sail, "sunsensor"),
                                                   of_payload(on_sense)))

        def on_fault(payload: bytes) -> None:
            try:
                dev.add_fault(payload)
            except ValueError:
                dev.malformed += 1

        # Faults injected during the run (hil.faults), applied at their sim time.
        subs.append(session.declare_subscriber(key(run, "ctl", "fault", sail, kind),
                                               of_payload(on_fault)))

        if watch and wait_bus_time is not None:
            # TIME events from the first frame on: asked for, and known to the arbiter,
            # before this device says it is up (and so before the world's first tick).
            wait_bus_time(0, 0)
            bus.barrier()  # type: ignore[attr-defined]
        dev.warm_up()  # load compiled kernels now, not in the first frame
        token = session.liveliness().declare_token(key(run, "proc", cfg["name"]))
        pending_end: int | None = None  # watch: the frame end waited for
        while not stop.is_set():
            if not (dev.synced or watch):
                msg = bus.recv(timeout=0.2)
                if msg is not None and not msg.is_error_frame:
                    dev.on_frame(msg)
                continue
            msg = bus.recv(timeout=0)
            if msg is not None:
                if not msg.is_error_frame:
                    dev.on_frame(msg)
                    if pending_end is not None and dev.answered(pending_end):
                        # The frame's command came: the world has its turning, and the
                        # bus need not wake us at the frame's end (the word goes with
                        # our Idle).
                        pending_end = None
                        if forget_bus_time is not None:
                            forget_bus_time()
                continue
            if watch and pending_end is None:
                with contextlib.suppress(queue.Empty):
                    pending_end = frame_ends.get_nowait()
                if pending_end is not None and dev.answered(pending_end):
                    pending_end = None
                    continue
            if pending_end is not None:
                assert wait_either is not None
                # Woken by the frames on the way to the frame's end or by its TIME event
                # (on zenoh's thread, no thread in between).
                if wait_either(pending_end, 0.2):
                    dev.take_queued()  # the frames up to the end came before its TIME event
                    dev.on_frame_end(pending_end)
                    pending_end = None
                continue
            if ticks.empty():
                _wait_readable(bus, wake_r, 0.2)
                with contextlib.suppress(BlockingIOError):
                    os.read(wake_r, 4096)
            while True:
                try:
                    t = ticks.get_nowait()
                except queue.Empty:
                    break
                dev.on_tick_synced(t)
        token.undeclare()
        for s in subs:
            s.undeclare()
        dev.close()
    if crashed:
        print(f"{cfg['name']}: internal error, the device stops:\n{crashed[0]}",
              file=sys.stderr, flush=True)
        return EXIT_INTERNAL_ERROR
    # One line for the bench's summary: what this device refused, by kind.
    print("STATS " + json.dumps({"malformed_payloads": dev.malformed,
                                 "e2e_errors": dev.logic.e2e_errors,
                                 "rejected": dev.logic.rejected,
                                 "fault_frames_dropped": dev.faults.dropped,
                                 "fault_frames_edited": dev.faults.edited}), flush=True)
    return 0
