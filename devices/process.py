"""The thin process around a device's logic: its bus, its zenoh session, its loop.

``python -m devices KIND CONFIG.json`` with KIND one of ``clock``, ``actuator``,
``sunsensor``. The config (written by the bench) gives the sail, the run and zenoh
endpoint, the python-can bus arguments, the frame length and the device's parameters.

Frames a device schedules for a later bus time carry it in ``Message.timestamp``; on the
bench's bus (``interface="hil"``) that is the frame's transmit time, as SocketCAN's
SO_TXTIME. After handling a tick the device promises the bus it will send nothing more
before the next tick (``bus.lockstep_ready``), which lets the lockstep arbiter run ahead.
Other buses have neither feature and send at once.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can

from devices.actuator import ActuatorDevice
from devices.clock import ClockDevice
from devices.node import NS, DeviceNode, Out, SailClockModel
from devices.sunsensor import SunSensorDevice

KINDS = ("clock", "actuator", "sunsensor")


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
    raise ValueError(f"unknown device kind {kind!r}; expected one of {', '.join(KINDS)}")


class DeviceProcess:
    """Glue between one device's logic, its CAN bus and the world."""

    def __init__(self, kind: str, cfg: dict[str, Any], bus: can.BusABC,
                 publish_actuation: Callable[[int, int, float], None] | None = None) -> None:
        self.kind = kind
        self.cfg = cfg
        self.bus = bus
        self.frame_ns = int(cfg.get("frame_ns", NS))
        self.logic = make_device(kind, cfg)
        self.lock = threading.Lock()
        self.publish_actuation = publish_actuation
        self.malformed = 0
        self._ready = getattr(bus, "lockstep_ready", None)
        # On a lockstep bench bus, a frame's timestamp is its start of frame in sim time;
        # elsewhere (realtime, SocketCAN) it is not sim time, so use the last tick's.
        self.lockstep = getattr(getattr(bus, "mode", None), "name", "") == "LOCKSTEP"
        self.last_tick_ns = 0

    def send(self, outs: list[Out]) -> None:
        """Send frames, each at its scheduled bus time where the bus supports it."""
        for o in outs:
            if o.at_ns is not None:
                o.msg.timestamp = o.at_ns / NS
            try:
                self.bus.send(o.msg)
            except can.CanError:
                self.logic.rejected += 1  # counted; the bus said no (bus-off, full queue)

    def warm_up(self) -> None:
        """Run the device's compiled on-board processing once on a dark frame, so its
        first real frame costs what every later one does."""
        if isinstance(self.logic, SunSensorDevice):
            import numpy as np

            from devices.sunsensor_optics import process_frame

            ds = self.logic.datasheet
            process_frame(np.full((32, 32), ds.bias_dn, dtype=np.uint16), 0, 0, ds,
                          exposure_s=1e-4)

    def promise(self, until_ns: int) -> None:
        """Tell a lockstep bus we send nothing unprompted before ``until_ns``."""
        if self._ready is not None:
            self._ready(until_ns)

    def on_tick(self, sim_ns: int) -> None:
        """A world frame starts (clock and actuator)."""
        with self.lock:
            self.last_tick_ns = sim_ns
            logic = self.logic
            if isinstance(logic, ClockDevice | ActuatorDevice):
                self.send(logic.on_tick(sim_ns, self.frame_ns))
            self.promise(sim_ns + self.frame_ns)

    def on_image(self, img: Any) -> None:
        """A sun-sensor exposure arrives (sun sensor)."""
        with self.lock:
            self.last_tick_ns = max(self.last_tick_ns, img.sim_time_ns)
            logic = self.logic
            if isinstance(logic, SunSensorDevice):
                self.send(logic.on_image(img.sim_time_ns, img.image(), img.roi_x0, img.roi_y0,
                                         img.exposure_ns, self.frame_ns))
            self.promise(img.sim_time_ns + self.frame_ns)

    def on_frame(self, msg: can.Message) -> None:
        """A frame from the bus."""
        with self.lock:
            sim_ns = round(msg.timestamp * NS) if self.lockstep else self.last_tick_ns
            logic = self.logic
            if isinstance(logic, ActuatorDevice):
                outs, act = logic.on_frame(msg, sim_ns)
                if act is not None and self.publish_actuation is not None:
                    self.publish_actuation(*act)
            elif isinstance(logic, ClockDevice | SunSensorDevice):
                outs = logic.on_frame(msg, sim_ns)
            else:
                outs = []
            self.send(outs)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m devices KIND CONFIG.json``: run one device until SIGTERM/SIGINT."""
    import zenoh

    from envsim.wire import Actuation, ClockTick, SunSensorImage, clock_key, key, zenoh_config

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
        # The world waits for it (lockstep): never dropped, and out at once.
        pub_act = session.declare_publisher(
            key(run, "act", sail, "actuator"), congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE, express=True)

        def publish_actuation(frame_ns: int, turning: int, step_deg: float) -> None:
            pub_act.put(Actuation(frame_ns, turning, step_deg).pack())

        dev = DeviceProcess(kind, cfg, bus, publish_actuation)

        def on_clock(sample: Any) -> None:
            try:
                tick = ClockTick.unpack(bytes(sample.payload))
            except ValueError:
                dev.malformed += 1
                return
            dev.on_tick(tick.sim_time_ns)

        def on_sense(sample: Any) -> None:
            try:
                img = SunSensorImage.unpack(bytes(sample.payload))
            except ValueError:
                dev.malformed += 1
                return
            dev.on_image(img)

        # Handled on zenoh's receiving thread as they arrive (no hand-over to a Python
        # thread: in lockstep every tick waits for the devices' answers).
        subs = []
        if kind in ("clock", "actuator"):
            subs.append(session.declare_subscriber(
                clock_key(run), zenoh.handlers.Callback(on_clock, indirect=False)))
        if kind == "sunsensor":
            subs.append(session.declare_subscriber(
                key(run, "sense", sail, "sunsensor"),
                zenoh.handlers.Callback(on_sense, indirect=False)))
        dev.warm_up()  # load compiled kernels now, not in the first frame
        token = session.liveliness().declare_token(key(run, "proc", cfg["name"]))
        while not stop.is_set():
            msg = bus.recv(timeout=0.2)
            if msg is not None and not msg.is_error_frame:
                dev.on_frame(msg)
        token.undeclare()
        for s in subs:
            s.undeclare()
    return 0
