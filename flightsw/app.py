"""The flight software of one sail: a state machine fed by frames, and its process.

:class:`FlightSoftware` is the whole flight program without I/O: ``on_frame(msg)`` returns
the frames to send. Its control step runs once per complete sun record (the sensor's 1 Hz
cycle) and, should the sensor fall silent, once per sail-clock second on the beacon, so the
actuator always hears one ACT_TurnCmd per second. Every time it uses is sail time from the
beacon: it never reads the wall clock, the bus timestamps or anything shared.

:func:`main` is the thin process around it: ``python -m flightsw --config FILE`` (or flags),
opening its bus with ``can.Bus(interface=…, channel=…, **kwargs)``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from flightsw import ConfigError, FlightSoftwareError
from flightsw.behaviours import Behaviours, Decision, Inputs, Layer, Mode, Turn
from flightsw.drivers import (
    NS,
    ActuatorDriver,
    ClockDriver,
    Health,
    HeartbeatMonitor,
    SunRecord,
    SunSensorDriver,
)
from flightsw.icd import Codec

BEHAVIOURS = ("hold-theta", "sun-track", "edge-on")


@dataclass(frozen=True)
class Config:
    """Flight software settings (the bench writes them from the scenario)."""

    dbc: str
    bus: dict[str, Any] = field(default_factory=lambda: {"interface": "virtual",
                                                          "channel": "sail0"})
    behaviour: str = "hold-theta"
    theta_deg: float = -35.3
    start_s: float = 0.0
    tolerance_deg: float = 0.5
    step_deg: float = 0.5
    led_beacon: bool = False  # light every LED at boot (a beacon for other sails)
    read_flashes: bool = False  # put the sun sensor in SUN_AND_FLASH mode at boot
    stereo_track: bool = False  # set the stereo rig tracking (a = b) at boot
    stereo_board_deg: float = 0.0  # … with its board turned this far about the sail normal
    stereo_board_m: float = 1.0  # … and this long

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        """Build and check a config; raises ConfigError naming the bad key."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown config key {unknown[0]!r}; expected: {sorted(known)}")
        if "dbc" not in d:
            raise ConfigError("config needs 'dbc': the path of the devices' DBC file")
        cfg = cls(**d)
        if cfg.behaviour not in BEHAVIOURS:
            raise ConfigError(f"behaviour {cfg.behaviour!r}; expected one of {BEHAVIOURS}")
        if not 0.0 < cfg.step_deg <= 10.0:
            raise ConfigError(f"step_deg {cfg.step_deg}; expected 0 < step_deg ≤ 10")
        if "interface" not in cfg.bus or "channel" not in cfg.bus:
            raise ConfigError("bus needs 'interface' and 'channel' (python-can arguments)")
        return cfg


@dataclass(frozen=True)
class StepLog:
    """One control step, for tests and housekeeping."""

    sail_time_ns: int | None
    decision: Decision
    sun: SunRecord | None


class FlightSoftware:
    """The Sail Agent's flight program, driven by received frames."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.codec = Codec(config.dbc)
        self.clock = ClockDriver()
        self.sun = SunSensorDriver()
        self.hb = HeartbeatMonitor()
        self.act = ActuatorDriver()
        self.behaviours = Behaviours(config.behaviour, config.theta_deg, config.tolerance_deg)
        self.boot_ns: int | None = None
        self.last_step_ns: int | None = None
        self.last_turn_ns: int | None = None
        self.last_heartbeat_s: int | None = None
        self.steps: list[StepLog] = []
        self.keep_steps = 0  # tests set this to keep a history
        self.mode = Mode.BOOT
        self.flash_frames = 0  # flash records heard (the firefly link comes later)
        self.flashes_seen = 0

    # -- the step ------------------------------------------------------------------------
    def _devices_ok(self, now: int | None) -> bool:
        sun_ok = self.sun.health(now, self.boot_ns) is not Health.FAILED
        act_ok = self.hb.health("ACT_Heartbeat", now, self.boot_ns) is not Health.FAILED
        return sun_ok and act_ok and not self.act.status.fault

    def _step(self, record: SunRecord | None) -> list[can.Message]:
        now = self.clock.sail_time_ns
        fresh = record if self.sun.health(now, self.boot_ns) in (Health.FRESH,
                                                                  Health.UNKNOWN) else None
        started = (now is not None and self.boot_ns is not None
                   and now - self.boot_ns >= self.config.start_s * NS)
        d = self.behaviours.decide(Inputs(fresh, self._devices_ok(now), started,
                                          self.config.step_deg))
        # At most one turning per second of sail time (the paper's constraint).
        if d.turn is not Turn.NONE and now is not None and self.last_turn_ns is not None \
                and now - self.last_turn_ns < NS:
            d = Decision(Turn.NONE, d.layer, d.mode, "rate limit: one turning per second")
        if d.turn is not Turn.NONE:
            self.last_turn_ns = now
        self.mode = d.mode if now is not None else Mode.BOOT
        self.last_step_ns = now
        if self.keep_steps:
            self.steps = [*self.steps[-self.keep_steps + 1:], StepLog(now, d, fresh)]
        valid = fresh is not None and fresh.valid
        dist = fresh.sun_distance_au if valid and fresh is not None else None
        return [
            self.codec.encode("ACT_TurnCmd", Turn=int(d.turn), Step_deg=self.config.step_deg),
            self.codec.encode(
                "FSW_Estimates",
                Mode=int(self.mode),
                ThetaEst_deg=max(-163.8, min(163.8, fresh.theta_deg)) if valid and fresh
                else 0.0,
                SunDistEst_AU=min(6.5, dist) if dist is not None else 0.0,
                LastTurn=int(d.turn),
                ThetaValid=int(valid),
                DistValid=int(dist is not None),
                Behaviour=int(d.layer if d.layer is not Layer.NONE else 0),
            ),
        ]

    def _boot_commands(self) -> list[can.Message]:
        """What the configuration asks for once the sail's clock is known."""
        out = []
        if self.config.read_flashes:
            out.append(self.codec.encode("SUN_ConfigCmd", Mode=2, FrameRate_Hz=10,
                                         FlashMinSnr_dB=10.0))
        if self.config.stereo_track:
            c = self.config
            out.append(self.codec.encode("STR_BoardCmd", BoardAngle_deg=c.stereo_board_deg,
                                         BoardLength_m=c.stereo_board_m))
            out.append(self.codec.encode("STR_CameraCmd", Mode=2, PanA_deg=0.0, PanB_deg=0.0))
        if self.config.led_beacon:
            out.append(self.codec.encode("LED_Cmd", Mode=1, Pattern=0xFF, Intensity_pct=100.0,
                                         Duration_us=0))
        return out

    def _heartbeat(self, now: int) -> list[can.Message]:
        assert self.boot_ns is not None
        state = {Mode.SAFE: 2, Mode.BOOT: 0}.get(self.mode, 1)
        return [self.codec.encode("FSW_Heartbeat", NodeId=1, State=state,
                                  Uptime_s=(now - self.boot_ns) // NS, CanTec=0,
                                  E2eErrorCount=min(255, self.codec.e2e_errors))]

    # -- input ---------------------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> list[can.Message]:
        """Consume one received frame; return the frames to send in answer."""
        if msg.is_error_frame or msg.is_remote_frame:
            return []
        rx = self.codec.decode(msg)
        if not rx.ok:
            return []
        now = self.clock.sail_time_ns
        out: list[can.Message] = []
        if self.clock.on_rx(rx):
            now = self.clock.sail_time_ns
            assert now is not None
            if self.boot_ns is None:
                self.boot_ns = now
                out += self._boot_commands()
            second = (now - self.boot_ns) // NS
            if self.last_heartbeat_s != second:
                self.last_heartbeat_s = second
                out += self._heartbeat(now)
            # The sensor fell silent (or never spoke): keep stepping on the beacon, once a
            # second, so the actuator still hears a command every second.
            last_heard = self.sun.last_good_ns if self.sun.last_good_ns is not None \
                else self.boot_ns
            quiet = now - last_heard > 1.5 * NS
            if quiet and (self.last_step_ns is None or now - self.last_step_ns >= NS):
                out += self._step(None)
            return out
        if rx.name == "SUN_FlashFrame":
            self.flash_frames += 1
        elif rx.name == "SUN_Flash":
            self.flashes_seen += 1
        record = self.sun.on_rx(rx, now)
        if record is not None:
            return self._step(record)
        self.hb.on_rx(rx, now)
        self.act.on_rx(rx, now)
        return out


def run(config: Config, bus: can.BusABC, stop: list[bool]) -> None:
    """The flight loop: receive, step, send, until ``stop[0]`` is set."""
    fsw = FlightSoftware(config)
    while not stop[0]:
        msg = bus.recv(timeout=0.5)
        if msg is None:
            continue
        for out in fsw.on_frame(msg):
            # A full or bus-off controller: the next step tries again.
            with contextlib.suppress(can.CanError):
                bus.send(out)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m flightsw``: run one sail's flight software until SIGTERM/SIGINT."""
    p = argparse.ArgumentParser(prog="python -m flightsw", description=__doc__)
    p.add_argument("--config", type=Path, help="JSON config file (keys of flightsw.app.Config)")
    p.add_argument("--dbc", help="the devices' DBC file")
    p.add_argument("--interface", help="python-can interface, e.g. hil, socketcan, virtual")
    p.add_argument("--channel", help="CAN channel, e.g. sail0 or vcan0")
    p.add_argument("--behaviour", choices=BEHAVIOURS)
    p.add_argument("--theta", type=float, dest="theta_deg", help="θ to hold, degrees")
    args = p.parse_args(argv)
    try:
        d: dict[str, Any] = json.loads(args.config.read_text()) if args.config else {}
        if args.dbc:
            d["dbc"] = args.dbc
        for k in ("behaviour", "theta_deg"):
            if getattr(args, k) is not None:
                d[k] = getattr(args, k)
        bus_cfg = dict(d.get("bus", {}))
        if args.interface:
            bus_cfg["interface"] = args.interface
        if args.channel:
            bus_cfg["channel"] = args.channel
        if bus_cfg:
            d["bus"] = bus_cfg
        config = Config.from_dict(d)
    except (OSError, json.JSONDecodeError, TypeError, FlightSoftwareError) as exc:
        print(f"flightsw: {exc}", file=sys.stderr)
        return 2
    stop = [False]

    def _stop(signum: int, frame: object) -> None:
        stop[0] = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    with can.Bus(**config.bus) as bus:
        run(config, bus, stop)
    return 0
