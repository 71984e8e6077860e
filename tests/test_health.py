"""flightsw.health: the faults that leave the data flowing, each against its own evidence.

Truth is built independently of the monitor: frames encoded by the devices' own ICD code
(a duplicate is the same frame twice), heartbeats whose uptime restarts, spot sizes as the
sensor's centroiding measured them with and without a blur (128 px and 335 px at 1 AU,
radius 4), and the two clocks of a sail as devices.node.SailClockModel writes them.
"""

from __future__ import annotations

import can
import pytest

from devices.icd import dbc_path, encode_with_crc, load_database
from devices.node import SailClockModel
from flightsw.health import NS, HealthFlag, HealthMonitor
from flightsw.icd import Codec

DB = load_database()


def test_an_error_frame_raises_bus_errors_for_the_hold_time_then_clears() -> None:
    h = HealthMonitor()
    h.on_error_frame(10 * NS)
    assert h.flags(10 * NS) == HealthFlag.BUS_ERRORS
    assert h.flags(12 * NS) == HealthFlag.BUS_ERRORS  # within hold_s = 3 s
    assert h.flags(13 * NS) == HealthFlag.NONE
    report = h.report(11 * NS)
    assert report["ErrorFrames"] == 1 and report["Flags"] == int(HealthFlag.BUS_ERRORS)
    assert h.report(12 * NS)["ErrorFrames"] == 0  # counted per report


def test_a_duplicated_frame_is_an_e2e_error() -> None:
    codec, h = Codec(dbc_path()), HealthMonitor()
    data = encode_with_crc(DB, "SUN_Status", {"Mode": 1, "AckCounter": 0, "AckResult": 0,
                                              "FrameRate_Hz": 10, "FlashMinSnr_dB": 10.0,
                                              "SpotPixels": 128}, 3)
    frame = can.Message(arbitration_id=DB.get_message_by_name("SUN_Status").frame_id,
                        data=data, is_extended_id=False)
    for i in range(2):  # the same frame twice
        codec.decode(frame)
        h.on_e2e_errors(codec.e2e_errors, (5 + i) * NS)
    assert codec.e2e_errors == 1
    assert h.flags(6 * NS) == HealthFlag.E2E_ERRORS and h.report(6 * NS)["E2eErrors"] == 1


def test_an_uptime_that_goes_back_is_a_restart_of_that_device() -> None:
    h = HealthMonitor()
    assert not h.on_heartbeat("SUN_Heartbeat", 0, 1 * NS)  # the first one: no history
    for s in range(1, 15):
        assert not h.on_heartbeat("SUN_Heartbeat", s, (1 + s) * NS)
        assert not h.on_heartbeat("ACT_Heartbeat", s, (1 + s) * NS)
    assert h.on_heartbeat("SUN_Heartbeat", 0, 16 * NS)
    assert h.flags(16 * NS) == HealthFlag.DEVICE_RESET
    r = h.report(16 * NS)
    assert r["DeviceResets"] == 1 and r["LastResetNode"] == 4  # the sun sensor's NodeId


def test_a_blurred_spot_is_degraded_and_a_slowly_growing_one_is_not() -> None:
    h = HealthMonitor()
    t = 0
    for px in [128, 130, 126, 129, 127]:  # warm-up: the reference is their mean
        t += NS
        h.on_spot(px, t)
    assert h.spot_reference_px == pytest.approx(128.0)
    for i in range(600):  # the spot grows by half over ten minutes: the reference follows
        t += NS
        h.on_spot(round(128 * (1 + 0.5 * i / 600)), t)
    assert h.flags(t) == HealthFlag.NONE
    ref = h.spot_reference_px
    assert ref is not None and ref > 180
    for _ in range(20):  # a blur of radius 4 at that size: 335/128 times the spot
        t += NS
        h.on_spot(round(ref * 335 / 128), t)
    assert h.flags(t) == HealthFlag.SPOT_DEGRADED
    assert h.spot_reference_px == ref  # a lasting fault does not become the normal
    assert h.report(t)["SpotRatio"] == pytest.approx(335 / 128, abs=0.06)
    t += NS
    h.on_spot(round(ref), t)
    assert h.flags(t + 3 * NS) == HealthFlag.NONE


def _run_clocks(h: HealthMonitor, beacon: SailClockModel, sensor: SailClockModel,
                seconds: range, rate_hz: int = 1, lose: set[int] | None = None) -> None:
    # Each second: the beacon at the tick (its sail time is the flight software's time),
    # then the records exposed in that second, stamped by the sensor's copy of the clock.
    for s in seconds:
        now = beacon.sail_ns(s * NS)
        for k in range(rate_hz):
            sim = s * NS + k * NS // rate_hz
            if lose and sim in lose:
                continue
            h.on_sun_record(sensor.sail_ns(sim), now)


def test_the_clocks_agreeing_raise_nothing_whatever_their_offset_and_drift() -> None:
    clock = SailClockModel(offset_ns=1000 * NS, drift_ppm=20.0)
    for rate in (1, 10):
        h = HealthMonitor()
        _run_clocks(h, clock, clock, range(0, 100), rate,
                    lose={40 * NS, 41 * NS})  # two ticks' records lost: the next is off-phase
        assert h.flags(100 * NS) == HealthFlag.NONE and h.skew_rate_ppm == 0.0


@pytest.mark.parametrize("rate_hz", [1, 10])
def test_a_drift_change_of_the_beacon_is_seen_within_two_seconds(rate_hz: int) -> None:
    sensor = SailClockModel(offset_ns=1000 * NS, drift_ppm=20.0)
    h = HealthMonitor()
    _run_clocks(h, sensor, sensor, range(0, 15), rate_hz)
    # from 15 s the beacon runs 5000 ppm faster (hil.faults clock_drift): the same time at
    # 15 s, and 5 ms more per second after it
    t15 = sensor.sail_ns(15 * NS)
    fast = SailClockModel(offset_ns=t15 - round(15 * NS * 1.005), drift_ppm=5000.0)
    _run_clocks(h, fast, sensor, range(15, 17), rate_hz)
    assert h.flags(fast.sail_ns(16 * NS)) == HealthFlag.TIME_SKEW
    assert h.report(fast.sail_ns(16 * NS))["SkewRate_ppm"] == pytest.approx(5000, abs=100)


def test_a_clock_step_is_seen_and_clears_once_the_skew_stands_still() -> None:
    sensor = SailClockModel()
    h = HealthMonitor()
    _run_clocks(h, sensor, sensor, range(0, 10))
    stepped = SailClockModel(offset_ns=2 * NS)
    _run_clocks(h, stepped, sensor, range(10, 11))
    assert h.flags(stepped.sail_ns(10 * NS)) == HealthFlag.TIME_SKEW
    _run_clocks(h, stepped, sensor, range(11, 30))  # 10 samples to leave the window, then 3 s
    assert h.flags(stepped.sail_ns(29 * NS)) == HealthFlag.NONE


def test_heartbeats_reordered_by_a_late_bus_are_not_a_restart() -> None:
    h = HealthMonitor()
    for s in [10, 11, 12, 13, 11, 12, 14]:  # frames held back 2.5 s, then released
        assert not h.on_heartbeat("SUN_Heartbeat", s, s * NS)
    assert h.device_resets == 0
