"""Bus and device health that neither a timeout nor a plausibility check sees.

Some faults leave the data flowing and right, yet a flight computer must notice them: the
bus retransmits a corrupted frame (the data arrives, but error frames go by), a frame comes
twice (its rolling counter repeats), a device restarts between two of its cycles (its
heartbeat's uptime goes back, and it has forgotten its configuration), or the sun spot
swells by half or more (a defocus or a smear: the centroid stays, the margin is gone), or
the sail clock changes its rate or steps (the beacon's time leaves the sun sensor's stamps).

:class:`HealthMonitor` watches for each and reports it as a flag in FSW_Health, once a
second, with the counts behind it. Flags are raised for evidence within the last
``hold_s`` seconds of sail time (a fault that clears is cleared as many seconds later), and
none of them changes the sail's mode: these faults are tolerated, and told.

The clock check: the flight software's time is the beacon's, the sun sensor stamps each
exposure with its own copy of the sail time (ICD, Time). The first sun record after each
beacon was exposed at the beacon's tick, so its *skew* (beacon time − exposure stamp) is
the same every second while the two agree, whatever the sail's own offset and drift. A
skew that moves by more than ``skew_limit_ppm`` over a second, or over the last ten, is a
rate change or a step of one of the two clocks, or records that come late (a record that
misses its beacon's second skews by a whole second): the flag says the two times disagree,
not which is wrong. A skew that stands still again, at any value, clears it.

A restart: a heartbeat's uptime lower than the one before, and at most
``reset_uptime_s`` (a fresh device's). Heartbeats that a late bus reorders go back by a
second or two from a long uptime; they are not restarts.

The spot's reference size follows the spot slowly (its apparent size changes with the sun
distance and the incidence), and stands still while the spot is flagged, so a lasting
fault does not become the new normal.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

NS = 1_000_000_000


class HealthFlag(enum.IntFlag):
    """FSW_Health.Flags."""

    NONE = 0
    BUS_ERRORS = 1  # error frames on the bus (corrupted frames, retransmitted)
    E2E_ERRORS = 2  # frames refused by the E2E checks (CRC, repeated counter, DLC)
    DEVICE_RESET = 4  # a device restarted: its heartbeat's uptime went back
    SPOT_DEGRADED = 8  # the sun spot is SPOT_RATIO times its reference size or more
    TIME_SKEW = 16  # the beacon's time moves against the sun sensor's exposure stamps


# The heartbeat's node ids (ICD): which device LastResetNode names.
HEARTBEAT_NODE = {"CLK_Heartbeat": 2, "ACT_Heartbeat": 3, "SUN_Heartbeat": 4,
                  "LED_Heartbeat": 5, "STR_Heartbeat": 6, "SHU_Heartbeat": 7}


@dataclass
class HealthMonitor:
    """Counts the evidence of each flag; :meth:`report` gives one FSW_Health's signals."""

    hold_s: float = 3.0
    spot_ratio: float = 1.5  # a spot this many times its reference is degraded
    spot_tau_records: int = 60  # the reference follows the spot with this time constant
    spot_warmup_records: int = 5  # the first records only set the reference
    skew_limit_ppm: float = 200.0  # a skew moving faster than this: the times disagree
    reset_uptime_s: int = 2  # a restarted device's heartbeat shows at most this uptime
    phase_tolerance_ns: int = 2_000_000  # a sample's exposure: whole seconds after the last
    error_frames: int = 0  # in total
    e2e_errors: int = 0  # in total, as the codec counted them
    device_resets: int = 0  # in total
    last_reset_node: int = 0
    spot_reference_px: float | None = None
    spot_px: int = 0
    _last: dict[HealthFlag, int] = field(default_factory=dict)  # flag → sail ns of evidence
    _uptime: dict[str, int] = field(default_factory=dict)  # heartbeat → its last Uptime_s
    _spot_records: int = 0
    _skews: list[tuple[int, int]] = field(default_factory=list)  # (beacon ns, skew ns)
    _beacon_sampled: int | None = None  # the beacon whose first sun record was taken
    _last_exposure: int | None = None  # the last sample's exposure stamp
    _off_phase: int = 0  # records skipped in a row for their phase
    skew_rate_ppm: float = 0.0  # the skew's rate over the last samples
    _report_e2e: int = 0  # e2e_errors at the last report
    _report_errors: int = 0  # error_frames at the last report

    def _evidence(self, flag: HealthFlag, now_ns: int | None) -> None:
        if now_ns is not None:
            self._last[flag] = now_ns

    def on_error_frame(self, now_ns: int | None) -> None:
        """An error frame went by on the bus."""
        self.error_frames += 1
        self._evidence(HealthFlag.BUS_ERRORS, now_ns)

    def on_e2e_errors(self, total: int, now_ns: int | None) -> None:
        """The codec's E2E error count, after a frame; evidence when it grew."""
        if total > self.e2e_errors:
            self._evidence(HealthFlag.E2E_ERRORS, now_ns)
        self.e2e_errors = total

    def on_heartbeat(self, name: str, uptime_s: int, now_ns: int | None) -> bool:
        """A device's heartbeat; True when it shows that the device restarted."""
        last = self._uptime.get(name)
        self._uptime[name] = uptime_s
        if last is None or uptime_s >= last or uptime_s > self.reset_uptime_s:
            return False
        self.device_resets += 1
        self.last_reset_node = HEARTBEAT_NODE.get(name, 0)
        self._evidence(HealthFlag.DEVICE_RESET, now_ns)
        return True

    def on_spot(self, spot_px: int, now_ns: int | None) -> None:
        """The sun spot's size in pixels (SUN_Status.SpotPixels; 0: no spot)."""
        self.spot_px = spot_px
        if spot_px <= 0:
            return
        self._spot_records += 1
        ref = self.spot_reference_px
        if ref is None or self._spot_records <= self.spot_warmup_records:
            # the warm-up: the reference is the mean of the first records
            n = self._spot_records
            self.spot_reference_px = spot_px if ref is None else ref + (spot_px - ref) / n
            return
        if spot_px >= self.spot_ratio * ref:
            self._evidence(HealthFlag.SPOT_DEGRADED, now_ns)
            return
        self.spot_reference_px = ref + (spot_px - ref) / self.spot_tau_records

    def on_sun_record(self, exposure_ns: int, now_ns: int | None) -> None:
        """A sun record stamped ``exposure_ns`` (sail ns) received at beacon time
        ``now_ns``; only the first after each beacon is a sample of the skew."""
        if now_ns is None or now_ns == self._beacon_sampled:
            return
        if self._last_exposure is not None:
            # the same phase as the samples before, whole beacon periods on in the
            # sensor's time (a record lost at the tick makes the next one first: skip it)
            d = (exposure_ns - self._last_exposure) % NS
            if min(d, NS - d) > self.phase_tolerance_ns:
                self._off_phase += 1
                if self._off_phase < 5:
                    return
                self._skews = []  # the cadence changed: start again
        self._off_phase = 0
        self._beacon_sampled = now_ns
        self._last_exposure = exposure_ns
        self._skews = [*self._skews[-10:], (now_ns, now_ns - exposure_ns)]
        if len(self._skews) < 2:
            return
        t1, s1 = self._skews[-1]
        rate = 0.0
        for t0, s0 in (self._skews[-2], self._skews[0]):
            if t1 > t0:
                r = (s1 - s0) / (t1 - t0) * 1e6
                rate = r if abs(r) > abs(rate) else rate
        self.skew_rate_ppm = rate
        if abs(rate) > self.skew_limit_ppm:
            self._evidence(HealthFlag.TIME_SKEW, now_ns)

    def flags(self, now_ns: int | None) -> HealthFlag:
        """The flags with evidence in the last ``hold_s`` seconds."""
        out = HealthFlag.NONE
        if now_ns is None:
            return out
        for flag, t in self._last.items():
            if now_ns - t < self.hold_s * NS:
                out |= flag
        return out

    def report(self, now_ns: int | None) -> dict[str, Any]:
        """FSW_Health's signals (Crc and Counter aside); the per-report counts restart."""
        e2e, errors = self.e2e_errors - self._report_e2e, self.error_frames - self._report_errors
        self._report_e2e, self._report_errors = self.e2e_errors, self.error_frames
        ref = self.spot_reference_px
        ppm = max(-12800.0, min(12700.0, round(self.skew_rate_ppm / 100.0) * 100.0))
        return {"Flags": int(self.flags(now_ns)), "ErrorFrames": min(255, errors),
                "SkewRate_ppm": ppm,
                "E2eErrors": min(255, e2e), "DeviceResets": min(255, self.device_resets),
                "LastResetNode": self.last_reset_node,
                "SpotRatio": 0.0 if not ref or not self.spot_px
                else min(25.5, round(self.spot_px / ref, 1))}
