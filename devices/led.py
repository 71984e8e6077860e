"""The LED array: up to 8 LEDs for the firefly link, switched as commanded on the bus.

LED_Cmd (E2E-checked, acting on receipt) sets the array: OFF; ON (the Pattern's LEDs lit at
Intensity_pct until the next command); PULSE (lit for Duration_us, then off). The device
tells the world what it emits as an :class:`Emission` (the process publishes it as
``envsim.wire.LedEmission`` on ``act/<sail>/led``): from the instant of receipt, which LEDs,
at what percent of each LED's calibrated on-axis intensity, for how long in sim time. A
pulse is timed by the LED's own crystal, the sail clock: Duration_us of sail time lasts
Duration_us / (1 + drift) of sim time.

LED_Sequence (CAN FD, no E2E; ICD "LED sequences") hands the array an on-off pattern of up to
320 symbols, played on the LED's own clock from receipt (Append 0) or from the end of the
sequence playing now (Append 1): one emission per lit run, all published at once, timed in
sim time by the sail clock's drift. The world keeps emissions in time order and an emission
replaces everything from its start on, so any later LED_Cmd, SAFE or reset cancels the rest.

Commands are checked in this order (AckResult in LED_Status): Crc, Counter (E2E, counted);
range — Mode 0 … 2, Intensity_pct ≤ 100, a PULSE needs Duration_us ≥ 1 and a non-zero
Pattern (REJECTED_RANGE, counted); state — only an OPERATIONAL node obeys (REJECTED_STATE,
counted). Failed LEDs (fault injection, :meth:`LedDevice.fail`) stay dark whatever the
Pattern, are reported in FailedLeds, and raise an LED_Emcy; with every LED failed the node
is in FAULT.

SAFE (NMT ENTER_SAFE, or FSW_Heartbeat missing for 3 s, ICD "States and timeouts") turns
the LEDs off. A SAFE entered for a lost FSW heartbeat ends when the heartbeat returns (the
LEDs stay off until commanded); one entered by NMT ends with NMT ENTER_OPERATIONAL.
RESET_NODE reboots the array (LEDs off, PulseCount 0); RESET_COMMUNICATION restarts the
counters only. LED_Status and the heartbeat go out each second.
"""

from __future__ import annotations

import bisect
import enum
import math
from collections.abc import Sequence
from typing import NamedTuple

import can

from devices.node import NS, AckResult, Checked, DeviceNode, NodeState, Out

__all__ = ["UNTIL_FURTHER_NOTICE", "Emission", "LedDevice", "LedMode", "LedState"]

STATUS_OFFSET_NS = 500_000_000
HEARTBEAT_OFFSET_NS = 500_000_000  # housekeeping together, mid-frame: one lockstep round
FSW_WATCHDOG_NS = 3 * NS
UNTIL_FURTHER_NOTICE = -1
N_LEDS = 8
EMCY_DEVICE_SPECIFIC = 0xFF00
EMCY_NO_ERROR = 0x0000


class LedMode(enum.IntEnum):
    """LED_Cmd Mode."""

    OFF = 0
    ON = 1
    PULSE = 2


class LedState(enum.IntEnum):
    """LED_Status State."""

    OFF = 0
    ON = 1
    PULSING = 2
    FAULT = 3


class Emission(NamedTuple):
    """What the array emits from ``sim_time_ns`` until the next emission (fields and order
    of ``envsim.wire.LedEmission``: ``LedEmission(*emission)``).

    ``duration_ns`` is sim time, or :data:`UNTIL_FURTHER_NOTICE`; ``mask`` the lit LEDs
    (failed ones left out); ``intensity_100_w_sr`` each LED's calibrated on-axis radiant
    intensity at 100 % (W/sr).
    """

    sim_time_ns: int
    duration_ns: int
    mask: int
    intensity_pct: float
    intensity_100_w_sr: tuple[float, ...]


class LedDevice(DeviceNode):
    """Logic of the LED node."""

    NAME = "LED"
    NODE_ID = 5
    HEARTBEAT = "LED_Heartbeat"
    CMD_ID = 0x0D0
    SEQ_ID = 0x550
    MAX_SYMBOLS = 320
    MIN_SYMBOL_US = 100
    NMT_ID = 0x000
    FSW_HEARTBEAT_ID = 0x701

    def __init__(self, *args: object, intensity_100_w_sr: Sequence[float] = (1.0,) * N_LEDS,
                 failed_mask: int = 0, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        intensity = tuple(float(i) for i in intensity_100_w_sr)
        if len(intensity) != N_LEDS or not all(math.isfinite(i) and i >= 0.0
                                               for i in intensity):
            raise ValueError(
                f"LedDevice intensity_100_w_sr = {intensity_100_w_sr!r}: expected 8 values "
                "≥ 0 W/sr (each LED's calibrated on-axis intensity at 100 %)")
        if not 0 <= failed_mask <= 0xFF:
            raise ValueError(f"LedDevice failed_mask = {failed_mask!r}: expected 0 … 255")
        self.intensity_100_w_sr = intensity
        self.failed_mask = failed_mask
        # What the array does, in time order (future runs of a sequence included); each
        # emission holds from its start until the next one.
        self.schedule: list[Emission] = []
        self.seq_end_ns: int | None = None  # where the last sequence accepted ends
        self.sequences = 0
        self.last_pattern = 0
        self.last_intensity_pct = 0.0
        self.pulse_count = 0
        self.ack_counter = 0
        self.ack_result = AckResult.NONE
        self.commands = 0
        self.last_fsw_ns: int | None = None
        self.safe_by_watchdog = False

    # -- what the array does -----------------------------------------------------------------
    @property
    def emission(self) -> Emission | None:
        """The emission set last (the end of the schedule), or None."""
        return self.schedule[-1] if self.schedule else None

    def emission_at(self, sim_ns: int) -> Emission | None:
        """The emission in force at ``sim_ns`` (the last one started by then), or None."""
        k = bisect.bisect_right([e.sim_time_ns for e in self.schedule], sim_ns)
        return self.schedule[k - 1] if k else None

    def _replace(self, emissions: list[Emission]) -> list[Emission]:
        """Emissions from the first one's start on replace the schedule's (as the world
        does with them); returns them."""
        if emissions:
            t0 = emissions[0].sim_time_ns
            self.schedule = [e for e in self.schedule if e.sim_time_ns < t0] + emissions
            # Emissions that ended long ago are of no more use.
            while len(self.schedule) > 1 and self.schedule[1].sim_time_ns <= t0:
                self.schedule.pop(0)
        return emissions

    def _pending_after(self, sim_ns: int) -> bool:
        return bool(self.schedule) and self.schedule[-1].sim_time_ns > sim_ns

    def state_at(self, sim_ns: int) -> LedState:
        """The array's state at ``sim_ns`` (LED_Status State)."""
        if self.state is NodeState.FAULT:
            return LedState.FAULT
        e = self.emission_at(sim_ns)
        if self.seq_end_ns is not None and sim_ns < self.seq_end_ns and e is not None and (
                e.duration_ns != UNTIL_FURTHER_NOTICE):
            return LedState.PULSING  # between the lit runs of a sequence as well
        if e is None or e.mask == 0 or e.intensity_pct <= 0.0 or sim_ns < e.sim_time_ns:
            return LedState.OFF
        if e.duration_ns == UNTIL_FURTHER_NOTICE:
            return LedState.ON
        return LedState.PULSING if sim_ns < e.sim_time_ns + e.duration_ns else LedState.OFF

    def _sim_duration_ns(self, sail_us: int) -> int:
        # The pulse is timed by the sail's crystal: sail time runs (1 + drift) × sim time.
        return max(1, round(sail_us * 1000 / (1.0 + self.clock.drift_ppm * 1e-6)))

    # -- bus ---------------------------------------------------------------------------------
    def on_tick(self, sim_ns: int, frame_ns: int) -> tuple[list[Out], Emission | None]:
        """Heartbeat and LED_Status for the frame that starts at ``sim_ns``; the FSW
        heartbeat watchdog. Returns frames and, if the LEDs change, the emission."""
        emission = None
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
        if self.last_fsw_ns is None:
            self.last_fsw_ns = self.boot_sim_ns
        if (self.state is NodeState.OPERATIONAL and self.last_fsw_ns is not None
                and sim_ns - self.last_fsw_ns > FSW_WATCHDOG_NS):
            self.state = NodeState.SAFE
            self.safe_by_watchdog = True
            emission = self._lights_out(sim_ns)
        at = sim_ns + STATUS_OFFSET_NS
        status = self.encode("LED_Status", State=int(self.state_at(at)),
                             AckCounter=self.ack_counter, AckResult=int(self.ack_result),
                             Pattern=self.last_pattern, Intensity_pct=self.last_intensity_pct,
                             FailedLeds=self.failed_mask, PulseCount=self.pulse_count % 65536)
        return ([Out(self.heartbeat(sim_ns), sim_ns + HEARTBEAT_OFFSET_NS), Out(status, at)],
                emission)

    def on_frame(self, msg: can.Message, sim_ns: int
                 ) -> tuple[list[Out], Emission | list[Emission] | None]:
        """A frame from the bus (``sim_ns`` its start of frame); returns frames to send and,
        if the LEDs change, the emission."""
        if msg.arbitration_id == self.FSW_HEARTBEAT_ID:
            return self._on_fsw_heartbeat(msg, sim_ns)
        if msg.arbitration_id == self.SEQ_ID:
            return [], self._on_sequence(msg, sim_ns)
        if msg.arbitration_id not in (self.CMD_ID, self.NMT_ID):
            return [], None
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
        c = self.check(msg)
        if c is None:
            return [], None
        if c.name == "NMT_NodeCmd":
            return [], self._on_nmt(c, sim_ns)
        self.commands += 1
        result = c.result
        s = c.signals
        if result is AckResult.ACCEPTED:
            mode, pct, duration_us = int(s["Mode"]), float(s["Intensity_pct"]), \
                int(s["Duration_us"])
            pattern = int(s["Pattern"])
            if mode not in (0, 1, 2) or not 0.0 <= pct <= 100.0 or (
                    mode == LedMode.PULSE and (duration_us < 1 or pattern == 0)):
                result = AckResult.REJECTED_RANGE
            elif self.state is not NodeState.OPERATIONAL:
                result = AckResult.REJECTED_STATE
        self.ack_counter, self.ack_result = max(c.counter, 0), result
        if result is not AckResult.ACCEPTED:
            self.rejected += 1
            return [], None
        self.last_pattern, self.last_intensity_pct = pattern, pct
        lit = pattern & ~self.failed_mask
        if mode == LedMode.OFF or lit == 0 or pct <= 0.0:
            return [], self._lights_out(sim_ns)
        duration = UNTIL_FURTHER_NOTICE if mode == LedMode.ON else self._sim_duration_ns(
            duration_us)
        if mode == LedMode.PULSE:
            self.pulse_count += 1
        self.seq_end_ns = None
        (e,) = self._replace([Emission(sim_ns, duration, lit, pct, self.intensity_100_w_sr)])
        return [], e

    def _on_sequence(self, msg: can.Message, sim_ns: int) -> list[Emission] | None:
        """LED_Sequence: the emissions of its lit runs, or None if refused (counted)."""
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
        c = self.check(msg)
        if c is None or c.result is not AckResult.ACCEPTED:
            return None
        s = c.signals
        period_us, n = int(s["SymbolPeriod_us"]), int(s["NSymbols"])
        pattern, pct = int(s["Pattern"]), float(s["Intensity_pct"])
        if (period_us < self.MIN_SYMBOL_US or not 1 <= n <= self.MAX_SYMBOLS or pattern == 0
                or not 0.0 <= pct <= 100.0 or self.state is not NodeState.OPERATIONAL):
            self.rejected += 1
            return None
        self.sequences += 1
        bits = int.from_bytes(bytes(msg.data)[8:48], "little")
        start = sim_ns
        if int(s["Append"]) and self.seq_end_ns is not None and self.seq_end_ns > sim_ns:
            start = self.seq_end_ns
        lit = pattern & ~self.failed_mask

        def at(k: int) -> int:  # symbol k's start in sim time, on the LED's crystal
            return start + self._sim_duration_ns(k * period_us) if k else start

        out: list[Emission] = []
        k = 0
        while k < n:
            if not (bits >> k) & 1:
                k += 1
                continue
            j = k
            while j < n and (bits >> j) & 1:
                j += 1
            if lit and pct > 0.0:
                out.append(Emission(at(k), at(j) - at(k), lit, pct, self.intensity_100_w_sr))
                self.pulse_count += 1
            k = j
        self.seq_end_ns = at(n)
        if start == sim_ns and not out:
            # Replacing with a dark sequence: the array goes dark now.
            out.append(Emission(sim_ns, UNTIL_FURTHER_NOTICE, 0, 0.0, self.intensity_100_w_sr))
        if start == sim_ns and out and out[0].sim_time_ns > sim_ns:
            # Replace from receipt on: dark until the first lit run.
            out.insert(0, Emission(sim_ns, UNTIL_FURTHER_NOTICE, 0, 0.0,
                                   self.intensity_100_w_sr))
        return self._replace(out) or None

    def fail(self, mask: int, sim_ns: int) -> tuple[list[Out], Emission | list[Emission] | None]:
        """Fault injection: the LEDs in ``mask`` fail now (they go dark and stay dark).

        Returns the LED_Emcy (the failed mask in Detail; FAULT when none is left) and the
        emission(s) without them, if the array was lit or a sequence is still to play.
        """
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
        new = mask & ~self.failed_mask & 0xFF
        if not new:
            return [], None
        self.failed_mask |= new
        if self.failed_mask == 0xFF:
            self.state = NodeState.FAULT
        emcy = self.encode("LED_Emcy", State=int(self.state), ErrorCode=EMCY_DEVICE_SPECIFIC,
                           ErrorRegister=0x01, Detail=self.failed_mask)
        e = self.emission_at(sim_ns)
        keep = ~self.failed_mask
        lit_now = e is not None and self.state_at(sim_ns) in (LedState.ON, LedState.PULSING)
        future = [f for f in self.schedule if f.sim_time_ns > sim_ns]
        if not ((lit_now and e is not None and e.mask & new)
                or any(f.mask & new for f in future)):
            return [Out(emcy)], None
        # From now on without the failed LEDs: what is lit now, and the runs still to come
        # (the emission at sim_ns replaces them in the world, so they are sent again).
        now = Emission(sim_ns, UNTIL_FURTHER_NOTICE, 0, 0.0, self.intensity_100_w_sr)
        if lit_now and e is not None and e.mask & keep:
            left = e.duration_ns if e.duration_ns == UNTIL_FURTHER_NOTICE else max(
                1, e.sim_time_ns + e.duration_ns - sim_ns)
            now = Emission(sim_ns, left, e.mask & keep, e.intensity_pct, e.intensity_100_w_sr)
        emissions = self._replace(
            [now] + [f._replace(mask=f.mask & keep) for f in future if f.mask & keep])
        return [Out(emcy)], emissions[0] if len(emissions) == 1 else emissions

    # -- helpers -------------------------------------------------------------------------------
    def _lights_out(self, sim_ns: int) -> Emission | None:
        """All LEDs off from ``sim_ns``; None when nothing was lit (no news for the world)."""
        lit = self.state_at(sim_ns) in (LedState.ON, LedState.PULSING) or self._pending_after(
            sim_ns)
        self.seq_end_ns = None
        (e,) = self._replace([Emission(sim_ns, UNTIL_FURTHER_NOTICE, 0, 0.0,
                                       self.intensity_100_w_sr)])
        return e if lit else None

    def _on_fsw_heartbeat(self, msg: can.Message, sim_ns: int) -> tuple[list[Out],
                                                                         Emission | None]:
        c = self.check(msg)
        if c is None or c.result is not AckResult.ACCEPTED:
            return [], None
        self.last_fsw_ns = sim_ns
        if self.state is NodeState.SAFE and self.safe_by_watchdog:
            self.state = NodeState.OPERATIONAL  # the flight computer is back; LEDs stay off
            self.safe_by_watchdog = False
        return [], None

    def _on_nmt(self, c: Checked, sim_ns: int) -> Emission | None:
        if c.result is not AckResult.ACCEPTED:
            return None
        s = c.signals
        if int(s["Magic"]) != 0xA55A or int(s["TargetNodeId"]) not in (0, self.NODE_ID):
            return None
        command = int(s["Command"])
        if command == 1:  # RESET_NODE: the array reboots dark
            emission = self._lights_out(sim_ns)
            self.pulse_count = 0
            self.last_pattern, self.last_intensity_pct = 0, 0.0
            self.ack_counter, self.ack_result = 0, AckResult.NONE
            self.safe_by_watchdog = False
            self.on_nmt(c, sim_ns)
            self.last_fsw_ns = sim_ns
            if self.failed_mask == 0xFF:
                self.state = NodeState.FAULT
            return emission
        if command == 3:  # ENTER_SAFE
            self.on_nmt(c, sim_ns)
            self.safe_by_watchdog = False
            return self._lights_out(sim_ns)
        if command == 4 and self.failed_mask == 0xFF:
            return None  # no LED left: the node stays in FAULT
        self.on_nmt(c, sim_ns)  # RESET_COMMUNICATION, ENTER_OPERATIONAL
        if command == 4:
            self.safe_by_watchdog = False
            self.last_fsw_ns = sim_ns
        return None
