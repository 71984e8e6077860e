"""The sun-sensor CCD: centroids each exposure on board, reports the sun on the bus.

Each exposure (from envsim, :class:`envsim.wire.SunSensorImage`) is processed by
:func:`devices.sunsensor_optics.process_frame`; the result goes out as the two-frame sun
record (SUN_SunAngles, SUN_SunIrradiance with one Counter) ``latency`` after the exposure,
with the exposure time in sail µs. Heartbeat and SUN_Status each second.

SUN_ConfigCmd sets the mode (STANDBY: no sun records; SUN; SUN_AND_FLASH), the CCD frame
rate and the flash threshold; power-on values are SUN, 10 Hz, 10 dB (DBC). A command that
fails its checks, is out of range, or comes while the node is SAFE changes nothing; the
status's AckCounter/AckResult say why, and the rejection is counted.

In SUN_AND_FLASH mode the CCD also takes flash frames at FrameRate_Hz of the sail clock
(:func:`devices.flash_optics.flash_timing`); the node tells the world their timing (an
effect, see :mod:`devices.process`) and turns each flash readout it gets back into a flash
record (SUN_FlashFrame, then one SUN_Flash per flash). A readout arrives at the start of
the world frame after its exposure, so a record goes out at ``latency`` after the later of
the exposure's end and that frame's start; readouts that arrive together leave 2.5 ms
apart, in exposure order.
"""

from __future__ import annotations

import enum
import math

import can
import numpy as np

from devices.flash_optics import (
    FlashDatasheet,
    FlashImageLike,
    detect_flash_image,
    flash_record,
    flash_timing,
    threshold_sigma,
)
from devices.node import NS, AckResult, DeviceNode, NodeState, Out
from devices.sunsensor_optics import SunSensorDatasheet, process_frame

STATUS_OFFSET_NS = 500_000_000
HEARTBEAT_OFFSET_NS = 500_000_000  # housekeeping together, mid-frame: one lockstep round
SNR_MAX_DB = 63.75
CONFIG_ID = 0x0C0
# A flash record is at most 16 frames of ≤ 135 µs: spaced by 2.5 ms, records never overlap.
FLASH_RECORD_SPACING_NS = 2_500_000


class SunMode(enum.IntEnum):
    """SUN_ConfigCmd / SUN_Status Mode."""

    STANDBY = 0
    SUN = 1
    SUN_AND_FLASH = 2


class SunSensorDevice(DeviceNode):
    """Logic of the SUNSENSOR node."""

    NAME = "SUNSENSOR"
    NODE_ID = 4
    HEARTBEAT = "SUN_Heartbeat"

    def __init__(self, *args: object, latency_ns: int = 10_000_000,
                 datasheet: SunSensorDatasheet | None = None, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.latency_ns = latency_ns
        self.datasheet = datasheet if datasheet is not None else SunSensorDatasheet()
        self.records = 0
        self.last_status = ""
        self.last_spot_px = 0  # pixels of the last spot found (SUN_Status.SpotPixels)
        self.mode = SunMode.SUN
        self.frame_rate_hz = 10
        self.flash_min_snr_db = 10.0
        self.ack_counter = 0
        self.ack_result = AckResult.NONE
        self.flash_datasheet = FlashDatasheet()
        self.flash_records = 0
        self._flash_next_ns = 0  # the earliest start of the next flash record
        # Flash-frame timing for the world: (sim ns, mode, first exposure, period, exposure,
        # threshold σ), queued until the process publishes it.
        self.pending_effects: list[tuple[int, int, int, int, int, float]] = []

    def boot(self, sim_ns: int) -> None:
        """Power-on or reset: the configuration returns to its power-on values."""
        was_flashing = self.boot_sim_ns is not None and self.mode == SunMode.SUN_AND_FLASH
        super().boot(sim_ns)
        self.mode, self.frame_rate_hz, self.flash_min_snr_db = SunMode.SUN, 10, 10.0
        self.last_spot_px = 0
        if was_flashing:
            self._flash_effect(sim_ns)

    def _flash_effect(self, sim_ns: int) -> None:
        k = threshold_sigma(self.flash_min_snr_db)
        if self.mode == SunMode.SUN_AND_FLASH:
            t = flash_timing(self.clock, self.frame_rate_hz, sim_ns, self.flash_datasheet)
            self.pending_effects.append((sim_ns, int(self.mode), t.first_exposure_ns,
                                         t.period_ns, t.exposure_ns, k))
        else:
            self.pending_effects.append((sim_ns, int(self.mode), 0, 0, 0, k))

    def take_effects(self) -> list[tuple[int, int, int, int, int, float]]:
        """The flash timings set since the last call (for the world), oldest first."""
        out, self.pending_effects = self.pending_effects, []
        return out

    def on_flash_image(self, image: FlashImageLike, now_ns: int, face: int = 0) -> list[Out]:
        """A flash readout (exposure at ``image.sim_time_ns``) arriving at sim ``now_ns``:
        the flash record, at ``latency`` after the later of the exposure's end and now;
        ``face`` 1 for the back head's readout (its record on SUN_BackFlash…)."""
        if self.mode != SunMode.SUN_AND_FLASH or self.state not in (NodeState.OPERATIONAL,
                                                                    NodeState.SAFE):
            return []
        result = detect_flash_image(image, self.flash_datasheet)
        mid = self.clock.sail_ns(image.sim_time_ns + image.exposure_ns // 2)
        base = max(image.sim_time_ns + image.exposure_ns, now_ns) + self.latency_ns
        # Readouts that come together leave one record after the other (a record's frames
        # back to back, ICD "Multi-frame records"), not interleaved by arbitration, and in
        # the order of their exposures: a readout whose exposure ended after the others'
        # (the one that straddled the world's frame end) queues behind them, never between.
        at = max(base, self._flash_next_ns)
        self._flash_next_ns = at + FLASH_RECORD_SPACING_NS
        self.flash_records += 1
        return [Out(m, at) for m in flash_record(self, result, mid, face)]

    def on_image(self, sim_ns: int, image: np.ndarray, roi_x0: int, roi_y0: int,
                 exposure_ns: int, frame_ns: int) -> list[Out]:
        """One exposure in: the sun record, then heartbeat and status, as scheduled frames."""
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
        out: list[Out] = []
        if self.state in (NodeState.OPERATIONAL, NodeState.SAFE) and self.mode != SunMode.STANDBY:
            m = process_frame(image, roi_x0, roi_y0, self.datasheet, exposure_s=exposure_ns / NS)
            self.last_status = m.reason
            self.last_spot_px = m.spot_px
            valid = m.valid
            snr_db = 10.0 * math.log10(m.snr) if m.snr > 0 and math.isfinite(m.snr) else 0.0
            angles = self.encode(
                "SUN_SunAngles",
                Valid=int(valid),
                Saturated=int(m.saturated),
                Glare=int(m.glare),
                Alpha_deg=_clamp(math.degrees(m.alpha_rad), 60.0) if valid else 0.0,
                Beta_deg=_clamp(math.degrees(m.beta_rad), 60.0) if valid else 0.0,
                SpotSnr_dB=min(SNR_MAX_DB, max(0.0, snr_db)),
            )
            irr = m.irradiance_w_m2 if m.irradiance_valid else 0.0
            record = self.encode(
                "SUN_SunIrradiance",
                counter=self.last_counter("SUN_SunAngles"),
                Irradiance_Wm2=min(3000.0, max(0.0, irr)),
                ExposureTime_us=(self.clock.sail_ns(sim_ns) // 1000) % 2**32,
            )
            at = sim_ns + self.latency_ns
            out += [Out(angles, at), Out(record, at)]
            self.records += 1
        status = self.encode("SUN_Status", Mode=int(self.mode), AckCounter=self.ack_counter,
                             AckResult=int(self.ack_result), FrameRate_Hz=self.frame_rate_hz,
                             FlashMinSnr_dB=self.flash_min_snr_db,
                             SpotPixels=min(65535, self.last_spot_px))
        out += [Out(self.heartbeat(sim_ns), sim_ns + HEARTBEAT_OFFSET_NS),
                Out(status, sim_ns + STATUS_OFFSET_NS)]
        return out

    def on_frame(self, msg: can.Message, sim_ns: int) -> list[Out]:
        """Frames addressed to the sensor: NMT and SUN_ConfigCmd."""
        if msg.arbitration_id not in (0x000, CONFIG_ID):
            return []
        c = self.check(msg)
        if c is None or self.on_nmt(c, sim_ns):
            return []
        result = c.result
        if result is AckResult.ACCEPTED:
            mode, rate = int(c.signals["Mode"]), int(c.signals["FrameRate_Hz"])
            snr_db = float(c.signals["FlashMinSnr_dB"])
            if not (0 <= mode <= 2 and 1 <= rate <= 1000 and 0.0 <= snr_db <= 63.75):
                result = AckResult.REJECTED_RANGE
            elif self.state is not NodeState.OPERATIONAL:
                result = AckResult.REJECTED_STATE
            else:
                was = (self.mode, self.frame_rate_hz, self.flash_min_snr_db)
                self.mode, self.frame_rate_hz, self.flash_min_snr_db = SunMode(mode), rate, snr_db
                if was != (self.mode, self.frame_rate_hz, self.flash_min_snr_db) and (
                        SunMode.SUN_AND_FLASH in (was[0], self.mode)):
                    self._flash_effect(sim_ns)
        if result is not AckResult.ACCEPTED:
            self.rejected += 1
        self.ack_counter, self.ack_result = max(c.counter, 0), result
        return []


def _clamp(x: float, limit: float) -> float:
    return max(-limit, min(limit, x)) if math.isfinite(x) else 0.0
