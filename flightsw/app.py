"""The flight software of one sail: a state machine fed by frames, and its process.

:class:`FlightSoftware` is the whole flight program without I/O: ``on_frame(msg)`` returns
the frames to send. Its control step runs once per complete sun record (the sensor's 1 Hz
cycle) and, should the sensor fall silent, once per sail-clock second on the beacon, so the
actuator always hears one ACT_TurnCmd per second. Every time it uses is sail time from the
beacon: it never reads the wall clock, the bus timestamps or anything shared.

With ``firefly`` on, it also runs the firefly link (:mod:`flightsw.firefly`): the sun
sensor in SUN_AND_FLASH mode at the kernel's frame rate, each complete flash record into
the kernel, then a poll; a poll on each beacon too. A transmission the kernel starts goes to
the LED array whole, as LED_Sequence frames played on the LED's own clock (≤ 320 symbols
each, the first replacing, the rest appended); an abort as the LED_Cmd OFF the kernel
gives. It queues a broadcast hello (its id; an agent's: its LED axis) every
``firefly_hello_s`` (and, if ``firefly_request_to`` is set, a service request to that
sail), answers requests with its id and the number of sails in view, and reports the link
each second in FSW_Link. The messages received are kept in ``link_rx`` (tests read them).

The flight software knows only the beacon's time, and acts only when a frame comes: the
beacon and the flash records (all within a few tens of ms of the beacon) are when it can
start a transmission, so it is at most one beacon period later than the kernel asked for;
the kernel's ``report_latency_ns`` (``firefly_latency_ms``) covers that (FireflyConfig).
Each transmission begins with one dark symbol (``lead_symbols = 1``: the light must not
begin on the lockstep world's frame boundary, FireflyConfig says why), and a sail's first
message contends like any other (``contend_at_boot``): sails boot together on the bench.

With behaviour ``agent`` the control step is the Sail Agent's (:mod:`flightsw.agent`, its
settings in the ``agent`` table): each step it gets the sun fix from the fresh sun record
(None when the sun is out of the sensor's field), every neighbour newly heard on the
firefly link as a contact (bearing from the flash's α, β; range √(I/E) from the calibrated
irradiance; one measurement per message heard) and device health (a lost sun sensor or
actuator: SAFE). Its turning goes out as ACT_TurnCmd with the agent's step, and FSW_Agent
(state, winning layer, configuration, target, nearest contact) follows FSW_Estimates,
whose Behaviour carries the same layer. An agent's hello carries its LED axis alone (its
id is the frame header's source; :func:`flightsw.agent.pack_axis`, stamped as the
transmission starts, the agent holding still until it ends), and a neighbour's hello
gives its contact that axis, so that the agent takes the off-axis cos ψ out of the range.
The sensor's ±60° field is all the agent sees, unless the sensor has a back head
(SUN_BackFlash…): its records are joined with the front head's of the same exposure, and
its bearings turned into the body frame.

:func:`main` is the thin process around it: ``python -m flightsw --config FILE`` (or flags),
opening its bus with ``can.Bus(interface=…, channel=…, **kwargs)``. It exits 0 once stopped
(SIGTERM, SIGINT); 2 for a bad configuration or option (an interface python-can does not
have, a channel the bench's arbiter does not serve); 1 when the bus cannot be opened on this
machine (no SocketCAN in the kernel, no such device, no arbiter): one line on stderr each.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import struct
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from flightsw import ConfigError, FlightSoftwareError
from flightsw.agent import (
    AgentConfig,
    AgentLayer,
    AgentState,
    AgentStep,
    Contact,
    ContactKind,
    SailAgent,
    Senses,
    SunFix,
    Vec,
    pack_axis,
    sun_body_from_fix,
    unpack_axis,
)
from flightsw.behaviours import Behaviours, Decision, Inputs, Layer, Mode, Turn
from flightsw.bulk import MAX_TRANSFER_BYTES, BulkReceiver, BulkSender, SenderPhase
from flightsw.drivers import (
    NS,
    ActuatorDriver,
    ClockDriver,
    FlashRecord,
    FlashRecordDriver,
    Health,
    HeartbeatMonitor,
    StereoDriver,
    StereoRecord,
    SunRecord,
    SunSensorDriver,
    stereo_range_m,
)
from flightsw.firefly import (
    BROADCAST,
    Firefly,
    FireflyConfig,
    LedMode,
    LedSequence,
    MacState,
    Message,
    MsgType,
    Received,
)
from flightsw.health import HealthMonitor
from flightsw.icd import Codec, Rx
from flightsw.plausibility import Plausibility

BEHAVIOURS = ("hold-theta", "sun-track", "edge-on", "agent")
FLASH_RATE_HZ = 10  # the sun sensor's flash frames for the firefly link, by default (100 ms)
# flash-frame rates a symbol of 3 frames is a whole number of µs at (the LED's sequence unit)
FLASH_RATES_HZ = tuple(r for r in range(1, 51) if 1_000_000 % r == 0)
LED_MAX_SYMBOLS = 320  # per LED_Sequence frame (ICD "LED sequences")
HELLO_FIRST_NS = 2 * NS  # first hello after boot: the flash records have begun by then
NEIGHBOUR_VIEW_NS = 600 * NS  # "in view": heard from within this much sail time
LINK_RX_KEEP = 10_000
STEREO_RECORD = ("STR_ImageA", "STR_ImageB", "STR_Angles", "STR_Status")
MAC_STATE_CODE = {MacState.IDLE: 0, MacState.DEFER: 1, MacState.BACKOFF: 2, MacState.YIELD: 3,
                  MacState.TRANSMIT: 4}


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
    firefly: bool = False  # run the firefly link (flash records in, LED sequences out)
    firefly_node_id: int = 1  # this sail's id on the link, 0 … 254 (the bench: index + 1)
    firefly_hello_s: float = 120.0  # a broadcast hello every this many sail s (0: never)
    firefly_request_to: int | None = None  # with each hello, a service request to this id
    firefly_led_w_sr: float | None = None  # senders' calibrated intensity here, for ranges
    firefly_frame_rate_hz: int = FLASH_RATE_HZ  # the sun sensor's flash frames per second
    firefly_latency_ms: float | None = None  # the kernel's report_latency; None: the bench's
    firefly_seed: int = 0  # the back-off draws: seed × 1000 + node id
    agent: dict[str, Any] = field(default_factory=dict)  # AgentConfig fields (behaviour agent)
    plausibility: bool = True  # check the sun records and turnings (flightsw.plausibility)
    bulk_send_at_s: float = 0.0  # a worker: send its survey log this long after boot (0: no)
    bulk_receive: bool = False  # a messenger: receive bulk transfers (START_RX at boot)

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
        cfg._check_firefly()
        if cfg.behaviour == "agent":
            if not cfg.firefly:
                raise ConfigError("behaviour 'agent' needs firefly = true: its neighbours "
                                  "come from the firefly link")
            cfg.agent_config()
        elif cfg.agent:
            raise ConfigError(f"agent {cfg.agent!r} given, but behaviour is "
                              f"{cfg.behaviour!r}; expected behaviour 'agent'")
        return cfg

    def report_latency_ms(self) -> float:
        """The firefly kernel's report latency: ``firefly_latency_ms``, or the lockstep
        bench's, 2000 ms at 10 Hz and 2.5 ms more per extra flash frame a second (each
        queued record's bus time; FireflyConfig gives the whole sum)."""
        if self.firefly_latency_ms is not None:
            return self.firefly_latency_ms
        return 2000.0 + 2.5 * (self.firefly_frame_rate_hz - FLASH_RATE_HZ)

    def agent_config(self) -> AgentConfig:
        """The Sail Agent's config from the ``agent`` table (step: ``step_deg`` unless the
        table sets it); raises ConfigError naming a bad key or value."""
        if not isinstance(self.agent, dict):
            raise ConfigError(f"agent {self.agent!r}; expected a table of AgentConfig fields")
        known = set(AgentConfig.__dataclass_fields__) - {"configurations", "boot_sun_body"}
        unknown = sorted(set(self.agent) - known)
        if unknown:
            raise ConfigError(f"unknown agent key {unknown[0]!r}; expected: {sorted(known)}")
        for k, v in self.agent.items():
            if k in ("rule", "explore"):
                if not isinstance(v, str):
                    raise ConfigError(f"agent.{k} {v!r}; expected a string")
            elif k == "partner":
                if v is not None and (not isinstance(v, int) or isinstance(v, bool)):
                    raise ConfigError(f"agent.partner {v!r}; expected null or a sail id")
            elif k == "k_neighbours":
                if not isinstance(v, int) or isinstance(v, bool):
                    raise ConfigError(f"agent.k_neighbours {v!r}; expected a whole number")
            elif not isinstance(v, int | float) or isinstance(v, bool) or not v >= 0.0:
                raise ConfigError(f"agent.{k} {v!r}; expected a number ≥ 0")
        return AgentConfig(**{"step_deg": self.step_deg, **self.agent})

    def _check_firefly(self) -> None:
        def bad(key: str, expected: str) -> ConfigError:
            return ConfigError(f"{key} {getattr(self, key)!r}; expected {expected}")

        if not isinstance(self.firefly_node_id, int) or not 0 <= self.firefly_node_id < BROADCAST:
            raise bad("firefly_node_id", "an integer 0 … 254 (255 is broadcast)")
        if not 0.0 <= self.firefly_hello_s <= 1e6 or 0.0 < self.firefly_hello_s < 1.0:
            raise bad("firefly_hello_s", "0 (no hellos) or 1 … 1e6 s of sail time")
        r = self.firefly_request_to
        if r is not None and (not isinstance(r, int) or not 0 <= r < BROADCAST
                              or r == self.firefly_node_id):
            raise bad("firefly_request_to", "null or another sail's id, 0 … 254, not "
                      f"this sail's own ({self.firefly_node_id})")
        if self.firefly_led_w_sr is not None and not 0.0 < self.firefly_led_w_sr <= 1e5:
            raise bad("firefly_led_w_sr", "null or a radiant intensity 0 < I ≤ 1e5 W/sr")
        if self.firefly_frame_rate_hz not in FLASH_RATES_HZ:
            raise bad("firefly_frame_rate_hz", f"one of {FLASH_RATES_HZ} Hz (a symbol of three "
                      "frames must be a whole number of µs)")
        if self.firefly_latency_ms is not None and not 0.0 <= self.firefly_latency_ms <= 60_000.0:
            raise bad("firefly_latency_ms", "null or 0 … 60000 ms (records' age plus the "
                      "wait for a frame to act on; null: the bench's, 2000 at 10 Hz)")
        if not isinstance(self.firefly_seed, int) or self.firefly_seed < 0:
            raise bad("firefly_seed", "an integer ≥ 0")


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
        self.plausibility = Plausibility() if config.plausibility else None
        self.health = HealthMonitor()
        self.reconfigured = 0  # configuration commands sent again to a restarted device
        # Bulk data (flightsw.bulk): the worker's survey log (one 20-byte line per sun
        # record: sail ns, α, β, irradiance) goes to the messenger through the shutters.
        self.survey = bytearray()
        self.bulk_tx = BulkSender() if config.bulk_send_at_s > 0 else None
        self.bulk_rx = BulkReceiver() if config.bulk_receive else None
        # Stereo ranging (stereo_track): the paper's a = b method on each stereo record.
        self.stereo = StereoDriver() if config.stereo_track else None
        self.stereo_ranges: list[tuple[int | None, float]] = []  # (sail ns, range m), kept
        self.behaviours = Behaviours(config.behaviour, config.theta_deg, config.tolerance_deg)
        self.agent: SailAgent | None = None
        self.agent_last: AgentStep | None = None
        self._fed_ns: dict[int, int] = {}  # neighbour id → its last_seen_ns given the agent
        if config.behaviour == "agent":
            self.agent = SailAgent(config.agent_config(),
                                   seed=config.firefly_seed * 1000 + config.firefly_node_id)
        self.boot_ns: int | None = None
        self.last_step_ns: int | None = None
        self.last_turn_ns: int | None = None
        self.last_cmd_ns: int | None = None  # the last ACT_TurnCmd, NONE included
        self.hold_commands = 0  # NONE commands sent at the actuator's status (no step then)
        self.commanded_since_status = True  # an ACT_TurnCmd since the last ACT_Status
        self.last_heartbeat_s: int | None = None
        self.steps: list[StepLog] = []
        self.keep_steps = 0  # tests set this to keep a history
        self.mode = Mode.BOOT
        self.flashes = FlashRecordDriver()
        self.back_flashes = FlashRecordDriver(face=1)  # a sensor's back head, if it has one
        self._pending_front: FlashRecord | None = None  # waiting for its back twin
        self.firefly: Firefly | None = None
        if config.firefly:
            self.firefly = Firefly(FireflyConfig(
                node_id=config.firefly_node_id,
                frame_period_ns=NS // config.firefly_frame_rate_hz,
                report_latency_ns=round(config.report_latency_ms() * 1e6),
                seed=config.firefly_seed * 1000 + config.firefly_node_id,
                led_intensity_w_sr=config.firefly_led_w_sr, led_sequences=True,
                lead_symbols=1, contend_at_boot=True,
                # this sail's own turnings move every sender's bearing by a step, two
                # across the dark of a message's longest run of 0s
                gate_deg=0.6 + 2.0 * config.step_deg),
                responder=self._answer,
                stamp=self._stamp if self.agent is not None else None)
        # A neighbour's LED axis from its last hello: id → (its end, sail ns; the axis).
        self._axes: dict[int, tuple[int, Vec]] = {}
        self.link_rx: list[tuple[int, Received]] = []  # (sail ns when decoded, message)
        self.link_rx_count = 0  # all of them, also past what link_rx keeps
        self.link_last: Message | None = None
        self.link_state = MacState.IDLE
        self.next_hello_ns: int | None = None
        self.hellos = 0
        self.led_sequences_sent = 0
        self.led_offs_sent = 0

    @property
    def flash_frames(self) -> int:
        """Complete flash records heard."""
        return self.flashes.records

    @property
    def flashes_seen(self) -> int:
        """Flashes in them."""
        return self.flashes.flashes

    # -- the step ------------------------------------------------------------------------
    def _devices_ok(self, now: int | None) -> bool:
        sun_ok = self.sun.health(now, self.boot_ns) is not Health.FAILED
        act_ok = self.hb.health("ACT_Heartbeat", now, self.boot_ns) is not Health.FAILED
        believed = self.plausibility is None or not self.plausibility.lost()
        return sun_ok and act_ok and not self.act.status.fault and believed

    def _lost(self, now: int | None) -> str:
        lost = []
        if self.sun.health(now, self.boot_ns) is Health.FAILED:
            lost.append("sunsensor")
        if self.hb.health("ACT_Heartbeat", now, self.boot_ns) is Health.FAILED:
            lost.append("actuator")
        if self.act.status.fault:
            lost.append("actuator fault")
        if self.plausibility is not None:
            lost += self.plausibility.lost()
        return ", ".join(lost)

    def _contacts(self) -> tuple[Contact, ...]:
        """The neighbours measured since the last step: bearing from the flash's α, β in
        the sensor frame, range √(I/E) from the calibrated irradiance (its σ: the agent's
        LED-ranging model of the flash chain). A neighbour is given once per new message
        heard from it, so the agent's trackers see each measurement once."""
        if self.firefly is None:
            return ()
        out = []
        for ident, n in sorted(self.firefly.neighbours().items()):
            if n.range_m is None or self._fed_ns.get(ident) == n.last_seen_ns:
                continue
            self._fed_ns[ident] = n.last_seen_ns
            axis = self._axes.get(ident)
            b = sun_body_from_fix(SunFix(n.alpha_deg, n.beta_deg))
            if n.face == 1:  # the back head: x = −e1, y = e2, z = −e3
                b = (-b[0], b[1], -b[2])
            out.append(Contact(ident, ContactKind.SAIL, n.range_m, b, None,
                               axis[1] if axis is not None and axis[0] == n.last_seen_ns
                               else None))
        return tuple(out)

    def _agent_step(self, fresh: SunRecord | None, now: int | None,
                    started: bool) -> Decision:
        """One Sail Agent step from what the devices gave; as a Decision for the loop."""
        assert self.agent is not None
        self.agent_last = None
        if now is None:
            return Decision(Turn.NONE, Layer.NONE, Mode.BOOT, "no sail time yet")
        ok = self._devices_ok(now)
        if not started and ok:
            return Decision(Turn.NONE, Layer.WAIT, Mode.WAIT, "before start")
        sun = None
        if fresh is not None and fresh.valid:
            sun = SunFix(fresh.alpha_deg, fresh.beta_deg, fresh.sun_distance_au)
        hold = self.firefly is not None and self.firefly.transmitting
        st = self.agent.step(Senses(now, sun, self._contacts(), ok,
                                    "" if ok else self._lost(now), hold))
        self.agent_last = st
        mode = Mode.SAFE if st.state is AgentState.SAFE else Mode.TRACK
        return Decision(st.turn, Layer.SAFE if st.layer is AgentLayer.SAFE else Layer.NONE,
                        mode, st.reason)

    def _agent_report(self) -> list[can.Message]:
        a, st = self.agent, self.agent_last
        if a is None or st is None:
            return []
        near = a.nearest()
        target = a.trial.target
        names = [c.name for c in a.config.configurations]
        return [self.codec.encode(
            "FSW_Agent", State=int(st.state), Layer=int(st.layer),
            Config=names.index(st.config) if st.config in names else 15,
            Rule=int(a.config.rule == "knn"),
            Turn=int(st.turn), Tracks=min(15, len(a.tracks)),
            TargetId=target if target is not None and 0 <= target < 255 else 255,
            NearestId=near[0] if near is not None and 0 <= near[0] < 255 else 255,
            NearestRange_m=min(65535.0, max(0.0, near[1])) if near is not None else 65535.0)]

    def _step(self, record: SunRecord | None) -> list[can.Message]:
        now = self.clock.sail_time_ns
        fresh = record if self.sun.health(now, self.boot_ns) in (Health.FRESH,
                                                                  Health.UNKNOWN) else None
        started = (now is not None and self.boot_ns is not None
                   and now - self.boot_ns >= self.config.start_s * NS)
        if self.agent is not None:
            d = self._agent_step(fresh, now, started)
            step_deg = self.agent.config.step_deg
        else:
            d = self.behaviours.decide(Inputs(fresh, self._devices_ok(now), started,
                                              self.config.step_deg))
            step_deg = self.config.step_deg
        # At most one turning per second of sail time (the paper's constraint), and none
        # just after a command: the actuator executes the first command of its cycle only
        # (ICD "States and timeouts"), so a turning sent right after a beacon step's NONE
        # would be acknowledged and never done.
        if d.turn is not Turn.NONE and now is not None and self.last_turn_ns is not None \
                and now - self.last_turn_ns < NS:
            d = Decision(Turn.NONE, d.layer, d.mode, "rate limit: one turning per second")
        if d.turn is not Turn.NONE and now is not None and self.last_cmd_ns is not None \
                and now - self.last_cmd_ns < NS // 2:
            d = Decision(Turn.NONE, d.layer, d.mode,
                         "the actuator took a command this cycle: next one")
        if d.turn is not Turn.NONE:
            self.last_turn_ns = now
            if self.plausibility is not None:
                self.plausibility.on_turn(int(d.turn), step_deg)
        self.mode = d.mode if now is not None else Mode.BOOT
        self.last_step_ns = now
        self.last_cmd_ns = now
        self.commanded_since_status = True
        if self.keep_steps:
            self.steps = [*self.steps[-self.keep_steps + 1:], StepLog(now, d, fresh)]
        valid = fresh is not None and fresh.valid
        dist = fresh.sun_distance_au if valid and fresh is not None else None
        if (self.bulk_tx is not None and self.bulk_tx.phase is SenderPhase.WAITING and valid
                and fresh is not None and now is not None
                and len(self.survey) < MAX_TRANSFER_BYTES):  # the log of one transfer
            self.survey += struct.pack("<qfff", now, fresh.alpha_deg, fresh.beta_deg,
                                       fresh.irradiance_w_m2)
        # The agent's layers (AgentLayer: 5 safe, 7 avoid, 8 attract, 9 explore) share the
        # Behaviour signal with the fixed behaviours' (Layer: 0 … 6).
        behaviour = int(self.agent_last.layer) if self.agent_last is not None else int(
            d.layer if d.layer is not Layer.NONE else 0)
        return [
            self.codec.encode("ACT_TurnCmd", Turn=int(d.turn), Step_deg=step_deg),
            self.codec.encode(
                "FSW_Estimates",
                Mode=int(self.mode),
                ThetaEst_deg=max(-163.8, min(163.8, fresh.theta_deg)) if valid and fresh
                else 0.0,
                SunDistEst_AU=min(6.5, dist) if dist is not None else 0.0,
                LastTurn=int(d.turn),
                ThetaValid=int(valid),
                DistValid=int(dist is not None),
                Behaviour=behaviour,
            ),
            *self._agent_report(),
        ]

    def _boot_commands(self, device: str | None = None) -> list[can.Message]:
        """What the configuration asks for once the sail's clock is known; with ``device``
        (its heartbeat's name) only that device's part, for a device that restarted."""
        out = []
        if (self.config.read_flashes or self.config.firefly) and device in (
                None, "SUN_Heartbeat"):
            out.append(self.codec.encode("SUN_ConfigCmd", Mode=2,
                                         FrameRate_Hz=self.config.firefly_frame_rate_hz,
                                         FlashMinSnr_dB=10.0))
        if self.config.stereo_track and device in (None, "STR_Heartbeat"):
            c = self.config
            out.append(self.codec.encode("STR_BoardCmd", BoardAngle_deg=c.stereo_board_deg,
                                         BoardLength_m=c.stereo_board_m))
            out.append(self.codec.encode("STR_CameraCmd", Mode=2, PanA_deg=0.0, PanB_deg=0.0))
        if self.config.led_beacon and device in (None, "LED_Heartbeat"):
            out.append(self.codec.encode("LED_Cmd", Mode=1, Pattern=0xFF, Intensity_pct=100.0,
                                         Duration_us=0))
        if device is not None:
            return out  # a transfer in flight is the bulk protocol's own to recover
        if self.bulk_rx is not None:
            name, sig = self.bulk_rx.start_command()
            out.append(self.codec.encode(name, **sig))
        return out

    def _ranging(self, st: StereoRecord, now: int | None) -> list[can.Message]:
        """FSW_Ranging for one stereo record: a range only once the rig has converged
        (a = b), from the board length it measured."""
        h = stereo_range_m(st.a_deg, st.b_deg, st.board_m) \
            if st.valid and st.converged and st.board_m is not None else None
        if h is not None:
            self.stereo_ranges = [*self.stereo_ranges[-999:], (now, h)]
        diff = max(-3.2768, min(3.2767, st.a_deg - st.b_deg))
        return [self.codec.encode("FSW_Ranging", StereoValid=int(h is not None),
                                  Converged=int(st.converged),
                                  StereoRange_m=min(167772.15, h) if h is not None else 0.0,
                                  AngleDiff_deg=diff)]

    def _bulk_frames(self, items: list[tuple[str, dict[str, int] | bytes]]
                     ) -> list[can.Message]:
        out = []
        for name, what in items:
            if isinstance(what, bytes):  # a segment: the ICD's byte layout, sliced
                m = self.codec.db.get_message_by_name(name)
                out.append(can.Message(arbitration_id=m.frame_id, data=what,
                                       is_extended_id=False, is_fd=True, bitrate_switch=True))
            else:
                out.append(self.codec.encode(name, **what))
        return out

    def _on_bulk(self, rx: Rx, msg: can.Message, now: int | None) -> list[can.Message]:
        """Feed the bulk sender and receiver; the sender loads one segment per frame."""
        out: list[can.Message] = []
        tx = self.bulk_tx
        if tx is not None:
            if rx.name == "SHU_Status":
                sig = rx.signals
                out += self._bulk_frames(tx.on_status(int(sig["State"]), int(sig["TransferId"]),
                                                      int(sig["TransferResult"])))
            if (tx.phase is SenderPhase.WAITING and now is not None and self.boot_ns is not None
                    and now - self.boot_ns >= self.config.bulk_send_at_s * NS and self.survey):
                tx.start(bytes(self.survey[:MAX_TRANSFER_BYTES]))
            out += self._bulk_frames(tx.pace())
        if self.bulk_rx is not None:
            if rx.name == "SHU_RxSegment":
                self.bulk_rx.on_segment(bytes(msg.data))
            elif rx.name == "SHU_RxEnd":
                sig = rx.signals
                self.bulk_rx.on_end(int(sig["TransferId"]), int(sig["TotalLength_B"]),
                                    int(sig["Crc32"]))
        return out

    def _heartbeat(self, now: int) -> list[can.Message]:
        assert self.boot_ns is not None
        state = {Mode.SAFE: 2, Mode.BOOT: 0}.get(self.mode, 1)
        return [self.codec.encode("FSW_Heartbeat", NodeId=1, State=state,
                                  Uptime_s=(now - self.boot_ns) // NS, CanTec=0,
                                  E2eErrorCount=min(255, self.codec.e2e_errors)),
                self.codec.encode("FSW_Health", **self.health.report(now))]

    # -- the firefly link ------------------------------------------------------------------
    def _in_view(self, now: int | None) -> int:
        if self.firefly is None or now is None:
            return 0
        return sum(1 for n in self.firefly.neighbours().values()
                   if now - n.last_seen_ns <= NEIGHBOUR_VIEW_NS)

    def _answer(self, request: Message) -> bytes:
        """A service request's answer: this sail's id and how many sails it has in view."""
        return bytes([self.config.firefly_node_id,
                      min(255, self._in_view(self.clock.sail_time_ns))])

    def _queue_traffic(self, now: int) -> None:
        ff, c = self.firefly, self.config
        assert ff is not None and self.boot_ns is not None
        if c.firefly_hello_s <= 0.0:
            return
        if self.next_hello_ns is None:
            self.next_hello_ns = self.boot_ns + HELLO_FIRST_NS
        if now < self.next_hello_ns:
            return
        self.next_hello_ns += round(c.firefly_hello_s * NS)
        me = c.firefly_node_id
        # An agent's hello is its LED axis alone, stamped again as it starts (its id is
        # the header's source: 8 symbols fewer); other sails' is their id.
        hello = pack_axis(self.agent.led_axis_s()) if self.agent is not None else bytes([me])
        ff.send(Message(me, BROADCAST, MsgType.DATA, hello, self.hellos & 3), now)
        if c.firefly_request_to is not None:
            ff.send(Message(me, c.firefly_request_to, MsgType.REQUEST, bytes([me]),
                            self.hellos & 3), now)
        self.hellos += 1

    def _is_hello(self, m: Message) -> bool:
        """An agent's hello: a broadcast DATA of its LED axis (2 bytes, pack_axis)."""
        return m.dst == BROADCAST and m.type is MsgType.DATA and len(m.payload) == 2

    def _stamp(self, m: Message) -> Message:
        """A hello starting now states the LED axis now (the agent holds still until it
        ends, see Senses.hold), not when it was queued."""
        if self.agent is None or m.src != self.config.firefly_node_id or not self._is_hello(m):
            return m
        return Message(m.src, m.dst, m.type, pack_axis(self.agent.led_axis_s()), m.seq)

    def _sequence_frames(self, seq: LedSequence) -> list[can.Message]:
        out = []
        for k, chunk in enumerate(seq.chunks(LED_MAX_SYMBOLS)):
            msg = self.codec.encode("LED_Sequence", SymbolPeriod_us=seq.symbol_us,
                                    Append=int(k > 0), Pattern=seq.pattern,
                                    Intensity_pct=seq.intensity_pct, NSymbols=len(chunk))
            word = sum(bit << i for i, bit in enumerate(chunk))
            data = bytearray(msg.data)
            data[8:48] = word.to_bytes(40, "little")
            msg.data = data
            out.append(msg)
        self.led_sequences_sent += 1
        return out

    def _poll(self, now: int) -> list[can.Message]:
        """Poll the kernel at sail time ``now``; the LED frames it asks for."""
        ff = self.firefly
        assert ff is not None
        self.link_state = ff.poll(now)
        out: list[can.Message] = []
        while (seq := ff.next_led_sequence()) is not None:
            out += self._sequence_frames(seq)
        while (cmd := ff.next_led_command(now)) is not None:
            if cmd.mode is LedMode.OFF:
                self.led_offs_sent += 1
            out.append(self.codec.encode("LED_Cmd", Mode=int(cmd.mode), Pattern=cmd.pattern,
                                         Intensity_pct=cmd.intensity_pct,
                                         Duration_us=cmd.duration_us))
        return out

    def _on_front_record(self, rec: FlashRecord, now: int | None) -> list[can.Message]:
        """A front-head record: fed at once, or, once the sensor has shown a back head,
        held until the back head's record of the same exposure (they follow each other
        on the bus) so that the decoder sees each frame once, both heads' flashes in it."""
        out = []
        if self._pending_front is not None:  # its twin never came
            out += self._on_flash_record(self._pending_front, now)
            self._pending_front = None
        if self.back_flashes.records == 0:
            return out + self._on_flash_record(rec, now)
        self._pending_front = rec
        return out

    def _on_back_record(self, rec: FlashRecord, now: int | None) -> list[can.Message]:
        front, self._pending_front = self._pending_front, None
        if front is not None and front.frame_time_ns == rec.frame_time_ns:
            return self._on_flash_record(
                FlashRecord(front.counter, front.frame_time_ns, front.exposure_ns,
                            front.flashes + rec.flashes), now)
        out = self._on_flash_record(front, now) if front is not None else []
        return out + self._on_flash_record(rec, now)

    def _on_flash_record(self, rec: FlashRecord, now: int | None) -> list[can.Message]:
        ff = self.firefly
        if ff is None or now is None:
            return []
        ff.on_flash_frame(rec.frame_time_ns, rec.flashes, exposure_ns=rec.exposure_ns)
        for r in ff.received():
            if self._is_hello(r.msg):
                self._axes[r.msg.src] = (r.end_ns, unpack_axis(r.msg.payload))
            self.link_rx_count += 1
            self.link_last = r.msg
            if len(self.link_rx) < LINK_RX_KEEP:
                self.link_rx.append((now, r))
        return self._poll(now)

    def _link_report(self, now: int) -> list[can.Message]:
        ff = self.firefly
        assert ff is not None
        last = self.link_last
        dec = ff.decoder.counters
        return [self.codec.encode(
            "FSW_Link", MacState=MAC_STATE_CODE[self.link_state],
            TxCompleted=min(255, ff.counters.completed),
            TxAborted=min(255, ff.counters.aborted),
            RxMessages=min(255, self.link_rx_count),
            LastSource=last.src if last is not None else 255,
            LastType=int(last.type) if last is not None else 3,
            LastSeq=last.seq if last is not None else 0,
            Neighbours=min(15, self._in_view(now)),
            ChecksumFailures=min(15, dec.checksum_failures),
            FramingErrors=min(15, dec.framing_errors))]

    # -- input ---------------------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> list[can.Message]:
        """Consume one received frame; return the frames to send in answer."""
        if msg.is_error_frame:
            self.health.on_error_frame(self.clock.sail_time_ns)
            return []
        if msg.is_remote_frame:
            return []
        rx = self.codec.decode(msg)
        self.health.on_e2e_errors(self.codec.e2e_errors, self.clock.sail_time_ns)
        if not rx.ok:
            return []
        now = self.clock.sail_time_ns
        out: list[can.Message] = []
        if rx.name == "SUN_Status":
            self.health.on_spot(int(rx.signals["SpotPixels"]), now)
        elif rx.name.endswith("_Heartbeat") and self.health.on_heartbeat(
                rx.name, int(rx.signals["Uptime_s"]), now):
            # A device restarted: its Counters start again from 0, and its configuration
            # is back to power-on; tell it again what this flight asks of it.
            self.codec.forget_counters()
            again = self._boot_commands(rx.name) if self.boot_ns is not None else []
            self.reconfigured += len(again)
            out += again
        if self.bulk_tx is not None or self.bulk_rx is not None:
            out += self._on_bulk(rx, msg, now)
        if self.clock.on_rx(rx):
            now = self.clock.sail_time_ns
            assert now is not None
            if self.boot_ns is None:
                self.boot_ns = now
                out += self._boot_commands()
            second = (now - self.boot_ns) // NS
            if self.firefly is not None:
                self._queue_traffic(now)
                out += self._poll(now)
            if self.last_heartbeat_s != second:
                self.last_heartbeat_s = second
                out += self._heartbeat(now)
                if self.firefly is not None:
                    out += self._link_report(now)
            # The sensor fell silent (or never spoke): keep stepping on the beacon, once a
            # second, so the actuator still hears a command every second.
            last_heard = self.sun.last_good_ns if self.sun.last_good_ns is not None \
                else self.boot_ns
            quiet = now - last_heard > 1.5 * NS
            if quiet and (self.last_step_ns is None or now - self.last_step_ns >= NS):
                out += self._step(None)
            return out
        if self.stereo is not None and rx.name in STEREO_RECORD:
            st = self.stereo.on_rx(rx)
            return out + (self._ranging(st, now) if st is not None else [])
        if rx.name in ("SUN_FlashFrame", "SUN_Flash"):
            flash = self.flashes.on_rx(rx, now)
            return self._on_front_record(flash, now) if flash is not None else out
        if rx.name in ("SUN_BackFlashFrame", "SUN_BackFlash"):
            flash = self.back_flashes.on_rx(rx, now)
            return self._on_back_record(flash, now) if flash is not None else out
        if self.firefly is not None and now is not None:
            wake = self.firefly.next_wakeup_ns()
            if wake is not None and now >= wake:
                out += self._poll(now)
        record = self.sun.on_rx(rx, now)
        if record is not None:
            self.health.on_sun_record(record.exposure_ns, now)
            if self.plausibility is not None:
                self.plausibility.on_record(record)
            return out + self._step(record)
        self.hb.on_rx(rx, now)
        self.act.on_rx(rx, now)
        if rx.name == "ACT_Status" and now is not None and self.boot_ns is not None:
            if not self.commanded_since_status:
                # No command since the actuator's last status (this cycle's sun record is
                # late or lost, and the sensor is not quiet long enough for a beacon step):
                # its status, mid-cycle, is the deadline for one, or a lockstep world waits
                # out its frame deadline for the actuation.
                self.last_cmd_ns = now
                self.hold_commands += 1
                step = (self.agent.config.step_deg if self.agent is not None
                        else self.config.step_deg)
                out.append(self.codec.encode("ACT_TurnCmd", Turn=int(Turn.NONE),
                                             Step_deg=step))
            self.commanded_since_status = False
        return out


def run(config: Config, bus: can.BusABC, stop: list[bool]) -> None:
    """The flight loop: receive, step, send, until ``stop[0]`` is set."""
    fsw = FlightSoftware(config)
    # The controller takes only the ICD's frames for the flight software: foreign traffic
    # (a babbling node's) never reaches it, nor, on a lockstep bench bus, asks it to answer.
    bus.set_filters(fsw.codec.rx_filters())
    while not stop[0]:
        msg = bus.recv(timeout=0.5)
        if msg is None:
            continue
        for out in fsw.on_frame(msg):
            # A full or bus-off controller: the next step tries again.
            with contextlib.suppress(can.CanError):
                bus.send(out)
    # One line for the bench's summary (hil.launcher reads the last STATS line of a log).
    p = fsw.plausibility
    stats: dict[str, Any] = {"incomplete_sun_records": fsw.sun.incomplete_records,
                             "hold_commands": fsw.hold_commands,
                             "plausibility_alarms": dict(p.alarms) if p else None,
                             "error_frames_seen": fsw.health.error_frames,
                             "device_resets_seen": fsw.health.device_resets,
                             "reconfigured": fsw.reconfigured}
    if fsw.bulk_tx is not None:
        stats["bulk_sent"] = {"phase": fsw.bulk_tx.phase.value, "bytes": len(fsw.bulk_tx.data),
                              "crc32": fsw.bulk_tx.crc32(), "failure": fsw.bulk_tx.failure}
    if fsw.bulk_rx is not None:
        stats["bulk_received"] = [{"transfer_id": r.transfer_id, "bytes": r.length,
                                   "complete": r.complete, "crc_ok": r.crc_ok,
                                   "crc32": r.sender_crc32} for r in fsw.bulk_rx.received]
    print("STATS " + json.dumps(stats), flush=True)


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
    bus = open_bus(config.bus)
    if isinstance(bus, int):
        return bus
    with bus:
        run(config, bus, stop)
    return 0


def open_bus(bus_cfg: dict[str, Any]) -> can.BusABC | int:
    """The bus of ``bus_cfg`` (python-can's arguments), or the exit status after one line on
    stderr saying why it cannot be opened: 2 for an interface python-can does not have here
    or a setting the interface refuses (a ValueError: a bench bus's unknown channel), 1 for
    anything else the driver or the OS says (no SocketCAN in the kernel, no such device, no
    arbiter at the endpoint): a condition of the machine, not of the options."""
    where = f"interface {bus_cfg.get('interface')}, channel {bus_cfg.get('channel')}"
    try:
        return can.Bus(**bus_cfg)
    except can.CanInterfaceNotImplementedError as exc:
        print(f"flightsw: cannot open the CAN bus ({where}): {exc}; expected an interface "
              "python-can has here, e.g. socketcan or virtual", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"flightsw: cannot open the CAN bus ({where}): {exc}", file=sys.stderr)
        return 2
    except (OSError, can.CanError) as exc:
        print(f"flightsw: cannot open the CAN bus ({where}): {exc}", file=sys.stderr)
        return 1
