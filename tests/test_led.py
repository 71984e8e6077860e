"""The LED array's device logic and the sun sensor's flash record, stepped by hand and read
back by the flight software's own implementation of the ICD."""

from __future__ import annotations

import math
from typing import Any

import can
import pytest

from devices.flash_optics import (
    FlashDetection,
    FlashFrameResult,
    flash_record,
    flash_timing,
    sim_ns_at_sail,
    threshold_sigma,
)
from devices.icd import dbc_path
from devices.led import UNTIL_FURTHER_NOTICE, LedDevice, LedState
from devices.node import NS, AckResult, DeviceNode, NodeState, SailClockModel
from envsim.messages_optical import LedEmission
from flightsw.icd import Codec

CLOCK = SailClockModel(offset_ns=5 * NS, drift_ppm=100.0)
ONES = (1.0,) * 8


def _codec() -> Codec:
    return Codec(dbc_path())


def _cmd(codec: Codec, mode: int, pattern: int = 0x0F, pct: float = 100.0,
         duration_us: int = 0) -> can.Message:
    return codec.encode("LED_Cmd", Mode=mode, Pattern=pattern, Intensity_pct=pct,
                        Duration_us=duration_us)


def _status(dev: LedDevice, codec: Codec, sim_ns: int) -> dict[str, float]:
    outs, _ = dev.on_tick(sim_ns, NS)
    (status,) = [o.msg for o in outs if o.msg.arbitration_id == 0x450]
    rx = codec.decode(status)
    assert rx.ok, rx.status
    return rx.signals


def _fresh() -> tuple[LedDevice, Codec]:
    dev, codec = LedDevice(CLOCK, intensity_100_w_sr=(2.0,) * 8), _codec()
    dev.on_tick(0, NS)
    return dev, codec


def test_on_lights_the_pattern_until_the_next_command() -> None:
    dev, codec = _fresh()
    _, e = dev.on_frame(_cmd(codec, 1, pattern=0b1010_0101, pct=50.0), 100_000)
    assert e is not None
    msg = LedEmission(*e)  # the device's emission is the wire message's fields
    assert (msg.sim_time_ns, msg.duration_ns, msg.mask) == (100_000, UNTIL_FURTHER_NOTICE,
                                                            0b1010_0101)
    assert msg.intensity_w_sr(0) == 1.0 and msg.intensity_w_sr(1) == 0.0
    s = _status(dev, codec, NS)
    assert s["State"] == LedState.ON and s["AckResult"] == AckResult.ACCEPTED
    assert s["Pattern"] == 0b1010_0101 and s["Intensity_pct"] == 50.0
    _, off = dev.on_frame(_cmd(codec, 0), 2 * NS)
    assert off is not None and off.mask == 0
    assert _status(dev, codec, 3 * NS)["State"] == LedState.OFF


def test_pulse_is_timed_by_the_sail_clock_and_counted() -> None:
    dev, codec = _fresh()
    t = 10_000_000
    _, e = dev.on_frame(_cmd(codec, 2, duration_us=50_000), t)
    assert e is not None
    # 50 ms of sail time at +100 ppm lasts 50 ms / 1.0001 of sim time
    assert e.duration_ns == round(50_000_000 / 1.0001)
    assert dev.state_at(t + e.duration_ns - 1) is LedState.PULSING
    assert dev.state_at(t + e.duration_ns) is LedState.OFF
    dev.on_frame(_cmd(codec, 2, duration_us=1_000), NS // 2)
    assert _status(dev, codec, NS)["PulseCount"] == 2


@pytest.mark.parametrize(("mode", "pct", "duration_us", "pattern"),
                         [(3, 50.0, 0, 1), (1, 100.5, 0, 1), (2, 50.0, 0, 1), (2, 50.0, 10, 0)])
def test_out_of_range_commands_are_rejected_and_counted(mode: int, pct: float,
                                                         duration_us: int, pattern: int) -> None:
    dev, codec = _fresh()
    msg = codec.encode("LED_Cmd", Mode=mode, Pattern=pattern, Intensity_pct=pct,
                       Duration_us=duration_us)
    _, e = dev.on_frame(msg, 1000)
    assert e is None and dev.rejected == 1
    s = _status(dev, codec, NS)
    assert s["AckResult"] == AckResult.REJECTED_RANGE and s["State"] == LedState.OFF
    assert s["AckCounter"] == msg.data[1] & 0xF


def test_crc_and_counter_errors_are_rejected_and_counted() -> None:
    dev, codec = _fresh()
    good = _cmd(codec, 1)
    bad = can.Message(arbitration_id=good.arbitration_id,
                      data=bytes([good.data[0] ^ 0x55, *good.data[1:]]), is_extended_id=False)
    assert dev.on_frame(bad, 1000)[1] is None
    assert dev.ack_result is AckResult.REJECTED_CRC
    assert dev.on_frame(good, 2000)[1] is not None
    assert dev.on_frame(good, 3000)[1] is None  # the same Counter again: stale
    assert dev.ack_result is AckResult.REJECTED_COUNTER
    hb = next(o.msg for o in dev.on_tick(NS, NS)[0] if o.msg.arbitration_id == 0x705)
    assert codec.decode(hb).signals["E2eErrorCount"] == 2 and dev.rejected == 2


def test_safe_turns_the_leds_off_and_refuses_commands() -> None:
    dev, codec = _fresh()
    dev.on_frame(_cmd(codec, 1), 1000)
    _, e = dev.on_frame(codec.encode("NMT_NodeCmd", TargetNodeId=5, Command=3, Magic=0xA55A),
                        2000)
    assert e is not None and e.mask == 0 and dev.state is NodeState.SAFE
    assert dev.on_frame(_cmd(codec, 1), 3000)[1] is None
    assert dev.ack_result is AckResult.REJECTED_STATE
    dev.on_frame(codec.encode("NMT_NodeCmd", TargetNodeId=0, Command=4, Magic=0xA55A), 4000)
    assert dev.on_frame(_cmd(codec, 1), 5000)[1] is not None


def test_lost_flight_computer_heartbeat_puts_the_array_in_safe() -> None:
    dev, codec = _fresh()
    dev.on_frame(codec.encode("FSW_Heartbeat", NodeId=1, State=1), NS // 2)
    dev.on_frame(_cmd(codec, 1), NS)
    assert dev.on_tick(3 * NS, NS)[1] is None  # 2.5 s without: still fine
    outs, e = dev.on_tick(4 * NS, NS)
    assert e is not None and e.mask == 0 and dev.state is NodeState.SAFE
    hb = next(o.msg for o in outs if o.msg.arbitration_id == 0x705)
    assert codec.decode(hb).signals["State"] == NodeState.SAFE
    dev.on_frame(codec.encode("FSW_Heartbeat", NodeId=1, State=1), 4 * NS + 10)
    assert dev.state is NodeState.OPERATIONAL and dev.state_at(5 * NS) is LedState.OFF


def test_reset_node_reboots_the_array_dark() -> None:
    dev, codec = _fresh()
    dev.on_frame(_cmd(codec, 2, duration_us=10**6), 1000)
    _, e = dev.on_frame(codec.encode("NMT_NodeCmd", TargetNodeId=5, Command=1, Magic=0xA55A),
                        2000)
    assert e is not None and e.mask == 0 and dev.resets == 1
    outs, _ = dev.on_tick(NS, NS)
    assert [o.msg.data[1] & 0xF for o in outs] == [0, 0]  # counters from zero
    codec.forget_counters()
    assert codec.decode(outs[1].msg).signals["PulseCount"] == 0


def test_failed_leds_stay_dark_and_raise_an_emergency() -> None:
    dev, codec = _fresh()
    dev.on_frame(_cmd(codec, 1, pattern=0xFF), 1000)
    outs, e = dev.fail(0b0000_0011, 2000)
    assert e is not None and e.mask == 0b1111_1100 and e.sim_time_ns == 2000
    emcy = codec.decode(outs[0].msg)
    assert emcy.ok and emcy.signals["Detail"] == 0b11 and emcy.signals["ErrorCode"] == 0xFF00
    _, e2 = dev.on_frame(_cmd(codec, 1, pattern=0b0000_0111), 3000)
    assert e2 is not None and e2.mask == 0b0000_0100
    assert _status(dev, codec, NS)["FailedLeds"] == 0b11
    dev.fail(0xFF, NS + 1)
    assert dev.state is NodeState.FAULT
    assert _status(dev, codec, 2 * NS)["State"] == LedState.FAULT


def test_flash_record_frames_read_back_by_the_flight_software() -> None:
    node = DeviceNode(CLOCK)
    node.NAME, node.NODE_ID = "SUNSENSOR", 4
    flashes = tuple(
        FlashDetection(alpha_rad=math.radians(a), beta_rad=math.radians(b),
                       irradiance_w_m2=10 ** (db / 10), snr=20.0, signal_e=1e4,
                       centroid_x_px=0.0, centroid_y_px=0.0, saturated=False)
        for a, b, db in ((12.346, -3.2, -60.0), (-59.99, 45.0, -83.25), (70.0, 0.0, -300.0)))
    result = FlashFrameResult(exposure_s=0.065535, flashes=flashes, events=3, merged=0,
                              dropped=0)
    t_mid = CLOCK.sail_ns(123 * NS) + 32_767_500
    codec = _codec()
    for _ in range(2):  # twice: the Counter moves on, the secondary frames follow it
        msgs = flash_record(node, result, t_mid)
        assert [m.arbitration_id for m in msgs] == [0x242] + [0x243] * 3
        rx = [codec.decode(m) for m in msgs]
        assert all(r.ok for r in rx[:1])
        head = rx[0].signals
        assert head["FlashCount"] == 3 and head["Exposure_us"] == 65535
        assert head["FrameTime_us"] == (t_mid // 1000) % 2**32
        counters = {m.data[1] & 0xF for m in msgs}
        assert len(counters) == 1
        sun_flash = codec.db.get_message_by_name("SUN_Flash")
        flash: list[Any] = [sun_flash.decode(bytes(m.data)) for m in msgs[1:]]
        assert [f["FlashIndex"] for f in flash] == [0, 1, 2]
        assert flash[0]["Alpha_deg"] == pytest.approx(12.346, abs=0.001)
        assert flash[0]["Beta_deg"] == pytest.approx(-3.2, abs=0.001)
        assert flash[1]["Irradiance_dBWm2"] == pytest.approx(-83.25, abs=0.005)
        assert flash[2]["Alpha_deg"] == pytest.approx(60.0) and flash[2][
            "Irradiance_dBWm2"] == pytest.approx(-250.0)


def test_flash_frames_run_on_the_sail_clock() -> None:
    clock = SailClockModel(offset_ns=123_456_789, drift_ppm=-100.0)
    timing = flash_timing(clock, 10, 5 * NS)
    # the first frame starts on a whole 100 ms of sail time, at or after 5 s of sim time
    start_sail = clock.sail_ns(timing.first_exposure_ns)
    assert start_sail % 100_000_000 == 0
    assert timing.first_exposure_ns >= 5 * NS
    assert clock.sail_ns(timing.first_exposure_ns - 1) < start_sail
    assert timing.period_ns == round(100_000_000 / (1 - 1e-4))
    assert timing.exposure_ns == round(65_535_000 / (1 - 1e-4))
    ten_s = sim_ns_at_sail(clock, start_sail + 10 * NS) - timing.first_exposure_ns
    assert ten_s == pytest.approx(100 * timing.period_ns, abs=100)
    assert threshold_sigma(10.0) == pytest.approx(10.0) and threshold_sigma(7.0) == \
        pytest.approx(5.0119, rel=1e-4)
    assert flash_timing(clock, 20, 0).exposure_ns == round(49_000_000 / (1 - 1e-4))


# -- LED_Sequence ------------------------------------------------------------------------------
def _seq(codec: Codec, bits: str, period_us: int = 100_000, append: int = 0,
         pattern: int = 0x03, pct: float = 100.0) -> can.Message:
    """LED_Sequence with symbols given as a string of 0/1, symbol 0 first."""
    word = sum(1 << k for k, b in enumerate(bits) if b == "1")
    words = {f"Symbols{i}": (word >> (64 * i)) & (2**64 - 1) for i in range(5)}
    return codec.encode("LED_Sequence", SymbolPeriod_us=period_us, Append=append,
                        Pattern=pattern, Intensity_pct=pct, NSymbols=len(bits), **words)


def _sail_us_to_sim_ns(us: int) -> int:
    return round(us * 1000 / (1.0 + CLOCK.drift_ppm * 1e-6))


def test_sequence_lights_each_run_of_ones_on_the_sail_clock() -> None:
    dev, codec = _fresh()
    t0 = 3 * NS + 123
    _, es = dev.on_frame(_seq(codec, "0110111001"), t0)
    assert isinstance(es, list)
    msgs = [LedEmission(*e) for e in es]
    # dark from receipt, then runs [1, 3), [4, 7), [9, 10) of 100 ms symbols (sail time)
    p = 100_000
    assert [(m.sim_time_ns - t0, m.duration_ns, m.mask) for m in msgs] == [
        (0, UNTIL_FURTHER_NOTICE, 0),
        (_sail_us_to_sim_ns(1 * p), _sail_us_to_sim_ns(3 * p) - _sail_us_to_sim_ns(p), 0x03),
        (_sail_us_to_sim_ns(4 * p), _sail_us_to_sim_ns(7 * p) - _sail_us_to_sim_ns(4 * p), 0x03),
        (_sail_us_to_sim_ns(9 * p), _sail_us_to_sim_ns(10 * p) - _sail_us_to_sim_ns(9 * p), 0x03),
    ]
    assert dev.state_at(t0 + _sail_us_to_sim_ns(150_000)) is LedState.PULSING
    assert dev.state_at(t0 + _sail_us_to_sim_ns(350_000)) is LedState.PULSING  # between runs
    assert dev.state_at(t0 + _sail_us_to_sim_ns(1_000_000) + 1) is LedState.OFF
    assert dev.pulse_count == 3


def test_appended_sequence_starts_where_the_last_one_ends() -> None:
    dev, codec = _fresh()
    t0 = 2 * NS
    dev.on_frame(_seq(codec, "1100"), t0)
    _, es = dev.on_frame(_seq(codec, "101", append=1), t0 + 1_000)
    assert isinstance(es, list)
    starts = [e.sim_time_ns - t0 for e in es]
    p = 100_000
    end = _sail_us_to_sim_ns(4 * p)
    assert starts == [end, end + _sail_us_to_sim_ns(2 * p)]
    # Appending after the end: it starts on receipt.
    late = t0 + 5 * NS
    _, es = dev.on_frame(_seq(codec, "1", append=1), late)
    assert es is not None and (es[0] if isinstance(es, list) else es).sim_time_ns == late


def test_a_command_cancels_the_rest_of_a_sequence_in_the_device_and_in_the_world() -> None:
    from envsim.world import World, WorldConfig

    dev, codec = _fresh()
    t0 = NS
    _, es = dev.on_frame(_seq(codec, "1010101010"), t0)
    assert isinstance(es, list) and len(es) == 5
    world = World(WorldConfig.from_dict({"sails": [{"name": "a"}, {"name": "b"}]}))
    for e in es:
        world.add_emission(0, LedEmission(*e))
    cut = t0 + _sail_us_to_sim_ns(250_000)
    _, off = dev.on_frame(_cmd(codec, 0), cut)
    assert off is not None and off.mask == 0
    world.add_emission(0, LedEmission(*off))
    starts = [e.sim_time_ns for e in world.led_emissions[0]]
    assert starts == [es[0].sim_time_ns, es[1].sim_time_ns, cut]  # runs 3 … 5 are gone
    assert dev.state_at(cut + 1) is LedState.OFF
    assert [e.sim_time_ns for e in dev.schedule][-1] == cut


@pytest.mark.parametrize("kwargs", [dict(period_us=99), dict(pattern=0),
                                    dict(bits=""), dict(bits="1" * 321)])
def test_out_of_range_sequences_are_refused_and_counted(kwargs: dict[str, Any]) -> None:
    dev, codec = _fresh()
    bits = kwargs.pop("bits", "101")
    if len(bits) > 320 or not bits:
        # The DBC's range stops a driver from encoding it: forge the frame by hand.
        good = _seq(codec, "101", **kwargs)
        data = bytearray(good.data)
        data[6:8] = len(bits).to_bytes(2, "little")
        msg = can.Message(arbitration_id=good.arbitration_id, data=bytes(data), is_fd=True,
                          is_extended_id=False)
    else:
        msg = _seq(codec, bits, **kwargs)
    _, es = dev.on_frame(msg, NS)
    assert es is None and dev.rejected == 1 and dev.schedule == []


def test_a_failed_led_leaves_the_rest_of_a_sequence_without_it() -> None:
    dev, codec = _fresh()
    t0 = NS
    dev.on_frame(_seq(codec, "1010", pattern=0b11), t0)
    _, es = dev.fail(0b01, t0 + 50_000_000)  # during the first run
    assert isinstance(es, list)
    assert [(e.sim_time_ns - t0, e.mask) for e in es] == [
        (50_000_000, 0b10), (_sail_us_to_sim_ns(200_000), 0b10)]
    _, es = dev.fail(0b10, t0 + 150_000_000)  # between runs: the last run goes too
    assert es is not None and not isinstance(es, list) and es.mask == 0
