"""Device logic, stepped by hand: what each device puts on the bus, checked by the flight
software's independent implementation of the ICD."""

from __future__ import annotations

import itertools

import can
import numpy as np
import pytest

from devices.actuator import ActuatorDevice
from devices.clock import ClockDevice
from devices.icd import dbc_path
from devices.node import NS, AckResult, NodeState, SailClockModel
from devices.sunsensor import SunSensorDevice
from envsim.render.sunsensor import SunSensorParams, render_sun_sensor, sun_angular_radius_rad
from flightsw.icd import Codec

CLOCK = SailClockModel(offset_ns=1000 * NS, drift_ppm=50.0)


def fsw_codec() -> Codec:
    return Codec(dbc_path())


def test_sail_clock_offset_and_drift() -> None:
    assert CLOCK.sail_ns(0) == 1000 * NS
    assert CLOCK.sail_ns(100 * NS) == 1100 * NS + 5_000_000  # 50 ppm of 100 s


def test_two_step_beacon_carries_the_sail_time_of_the_syncs_start_of_frame() -> None:
    clk = ClockDevice(CLOCK)
    outs = clk.on_tick(10 * NS, NS)
    sync = next(o for o in outs if o.msg.arbitration_id == 0x010)
    assert sync.at_ns == 10 * NS
    # The sync won arbitration 37 µs late; its echo shows the real start of frame.
    sof = 10 * NS + 37_000
    sync.msg.timestamp = sof / NS
    (fup,) = clk.on_frame(sync.msg, sof)
    codec = fsw_codec()
    s, f = codec.decode(sync.msg), codec.decode(fup.msg)
    assert s.ok and f.ok and s.signals["Counter"] == f.signals["Counter"]
    sail_t = int(s.signals["Seconds"]) * NS + int(f.signals["Nanoseconds"])
    assert sail_t == CLOCK.sail_ns(sof)


def test_a_sync_held_back_past_what_a_follow_up_can_say_gets_none() -> None:
    # Found by a stuck-dominant bus fault: the queued sync went out 10 s late, its
    # follow-up's 32-bit Nanoseconds overflowed and the clock process died.
    clk = ClockDevice(CLOCK)
    sync = next(o for o in clk.on_tick(10 * NS, NS) if o.msg.arbitration_id == 0x010)
    late = 10 * NS + 10 * NS
    assert CLOCK.sail_ns(late) - CLOCK.sail_ns(10 * NS) // NS * NS > 2**32 - 1
    assert clk.on_frame(sync.msg, late) == []
    assert clk.stale_syncs == 1 and clk.beacons == 0
    # The next sync, on time, is followed up as usual.
    nxt = next(o for o in clk.on_tick(21 * NS, NS) if o.msg.arbitration_id == 0x010)
    (fup,) = clk.on_frame(nxt.msg, 21 * NS + 5_000)
    assert fup.msg.arbitration_id == 0x011


def test_before_its_epoch_the_clock_says_boot_and_sends_no_follow_up() -> None:
    # Found by the soak scenario's first draft (an offset of −200 s): a negative sail time
    # could not be encoded, the clock's tick handler raised on every tick, and the process
    # went on alive and silent. Offsets are ≥ 0 now; a clock step back past the epoch can
    # still get there.
    clk = ClockDevice(SailClockModel(offset_ns=-5 * NS))  # as a step of −5 s at 0 would
    (sync,) = [o for o in clk.on_tick(2 * NS, NS) if o.msg.arbitration_id == 0x010]
    rx = fsw_codec().decode(sync.msg)
    assert rx.ok and rx.signals["ClockStatus"] == 0 and rx.signals["Seconds"] == 0
    assert clk.on_frame(sync.msg, 2 * NS + 1000) == [] and clk.before_epoch == 1
    (ok,) = [o for o in clk.on_tick(6 * NS, NS) if o.msg.arbitration_id == 0x010]
    assert fsw_codec().decode(ok.msg).signals["Seconds"] == 1  # valid again


def turn_cmd(codec: Codec, turn: int, step: float = 0.5) -> can.Message:
    return codec.encode("ACT_TurnCmd", Turn=turn, Step_deg=step)


def test_actuator_reports_one_turning_per_frame_and_acks() -> None:
    act, codec = ActuatorDevice(CLOCK), fsw_codec()
    act.on_tick(0, NS)
    _, a = act.on_frame(turn_cmd(codec, 1), 10_000_000)
    assert a == (0, 1, 0.5)
    _, again = act.on_frame(turn_cmd(codec, 2), 20_000_000)
    assert again is None  # one turning per frame
    _, b = act.on_frame(turn_cmd(codec, 2), NS + 10_000_000)
    assert b == (NS, 2, 0.5)
    status = next(o.msg for o in act.on_tick(2 * NS, NS) if o.msg.arbitration_id == 0x430)
    rx = codec.decode(status)
    assert rx.ok and rx.signals["ExecutedCount"] == 2 and rx.signals["AckResult"] == 1


def test_actuator_acks_the_command_of_the_frame_not_the_later_ones() -> None:
    act, codec = ActuatorDevice(CLOCK), fsw_codec()
    act.on_tick(0, NS)
    act.on_frame(turn_cmd(codec, 1), 10_000_000)
    bad = turn_cmd(codec, 2)
    bad.data = bytearray([bad.data[0] ^ 0xFF, *bad.data[1:]])
    assert act.on_frame(bad, 20_000_000) == ([], None)  # later in the same frame
    assert act.on_frame(turn_cmd(codec, 3), 30_000_000) == ([], None)
    assert act.rejected == 1 and act.ack_result is AckResult.ACCEPTED and act.ack_counter == 0
    status = next(o.msg for o in act.on_tick(NS, NS) if o.msg.arbitration_id == 0x430)
    rx = codec.decode(status)
    assert (rx.signals["LastTurn"], rx.signals["AckCounter"], rx.signals["AckResult"]) == \
        (1, 0, 1)


def test_actuator_says_none_for_a_frame_that_ends_without_a_command() -> None:
    act, codec = ActuatorDevice(CLOCK), fsw_codec()
    act.on_tick(0, NS)
    assert not act.answered(NS)
    _, a = act.on_frame(turn_cmd(codec, 1), 10_000_000)
    assert act.answered(NS), "its process need not wait for the frame's end"
    assert a == (0, 1, 0.5) and act.on_frame_end(NS) is None  # frame 0 was answered
    act.on_tick(NS, NS)
    assert not act.answered(2 * NS)
    assert act.on_frame_end(2 * NS) == (NS, 0, 0.0)  # frame 1: no command came
    assert act.answered(2 * NS)
    assert act.on_frame_end(2 * NS) is None  # once
    _, b = act.on_frame(turn_cmd(codec, 2), 2 * NS + 10_000_000)
    assert b == (2 * NS, 2, 0.5) and act.executed == 2  # frames 0 and 2 turned, 1 did not


def test_actuator_rejects_bad_frames_but_still_reports_the_frame() -> None:
    act, codec = ActuatorDevice(CLOCK), fsw_codec()
    act.on_tick(0, NS)
    bad = turn_cmd(codec, 1)
    bad.data = bytearray([bad.data[0] ^ 0xFF, *bad.data[1:]])
    _, a = act.on_frame(bad, 5_000_000)
    assert a == (0, 0, 0.0) and act.ack_result is AckResult.REJECTED_CRC
    _, r = act.on_frame(turn_cmd(codec, 1, step=30.0), NS + 1)
    assert r == (NS, 0, 0.0) and act.ack_result is AckResult.REJECTED_RANGE


def test_actuator_watchdog_goes_safe_and_recovers() -> None:
    act, codec = ActuatorDevice(CLOCK), fsw_codec()
    act.on_tick(0, NS)
    for k in range(1, 5):
        act.on_tick(k * NS, NS)
    assert act.state is NodeState.SAFE
    _, a = act.on_frame(turn_cmd(codec, 1), 5 * NS)
    assert a == (5 * NS, 0, 0.0) and act.ack_result is AckResult.REJECTED_STATE
    _, b = act.on_frame(turn_cmd(codec, 1), 6 * NS)
    assert b == (6 * NS, 1, 0.5) and act.state is NodeState.OPERATIONAL


def test_nmt_reset_restarts_counters() -> None:
    act, codec = ActuatorDevice(CLOCK), fsw_codec()
    act.on_tick(0, NS)
    first = [o.msg for o in act.on_tick(NS, NS)]
    nmt = codec.encode("NMT_NodeCmd", TargetNodeId=3, Command=1, Magic=0xA55A)
    act.on_frame(nmt, NS + 1)
    assert act.resets == 1
    after = [o.msg for o in act.on_tick(2 * NS, NS)]
    assert [m.data[1] & 0xF for m in after] == [0, 0]  # counters from zero after reset
    assert [m.data[1] & 0xF for m in first] != [0, 0]


@pytest.mark.parametrize(("alpha_deg", "beta_deg"), [(0.0, 0.0), (-35.3, 0.0), (20.0, -40.0)])
def test_sun_sensor_record_from_a_rendered_exposure(alpha_deg: float, beta_deg: float) -> None:
    ta, tb = np.tan(np.radians(alpha_deg)), np.tan(np.radians(beta_deg))
    d = np.array([ta, tb, 1.0]) / np.sqrt(1 + ta * ta + tb * tb)
    params = SunSensorParams()
    frame, _ = render_sun_sensor(d, 1361.0, sun_angular_radius_rad(1.0), params,
                                 np.random.default_rng(3))
    dev = SunSensorDevice(CLOCK)
    outs = dev.on_image(7 * NS, frame.image, frame.roi_x0, frame.roi_y0,
                        round(frame.exposure_s * NS), NS)
    codec = fsw_codec()
    angles, irr = (codec.decode(o.msg) for o in outs[:2])
    assert angles.ok and irr.ok and angles.signals["Valid"] == 1
    assert angles.signals["Alpha_deg"] == pytest.approx(alpha_deg, abs=0.01)
    assert angles.signals["Beta_deg"] == pytest.approx(beta_deg, abs=0.01)
    assert irr.signals["Irradiance_Wm2"] == pytest.approx(1361.0, rel=0.01)
    assert irr.signals["ExposureTime_us"] == CLOCK.sail_ns(7 * NS) // 1000 % 2**32
    assert outs[0].at_ns == 7 * NS + dev.latency_ns


def _sun_status(dev: SunSensorDevice, codec: Codec, sim_ns: int) -> dict[str, float]:
    frame = np.full((32, 32), 64, dtype=np.uint16)
    outs = dev.on_image(sim_ns, frame, 0, 0, 200_000, NS)
    rx = codec.decode(next(o.msg for o in outs if o.msg.arbitration_id == 0x440))
    assert rx.ok
    return rx.signals


def test_sun_sensor_config_command_sets_mode_rate_threshold_and_acks() -> None:
    dev, codec = SunSensorDevice(CLOCK), fsw_codec()
    st = _sun_status(dev, codec, 0)
    assert (st["Mode"], st["FrameRate_Hz"], st["FlashMinSnr_dB"]) == (1, 10, 10.0)  # power-on
    cmd = codec.encode("SUN_ConfigCmd", Mode=2, FrameRate_Hz=20, FlashMinSnr_dB=12.5)
    dev.on_frame(cmd, NS // 2)
    st = _sun_status(dev, codec, NS)
    assert (st["Mode"], st["FrameRate_Hz"], st["FlashMinSnr_dB"]) == (2, 20, 12.5)
    assert st["AckResult"] == AckResult.ACCEPTED and st["AckCounter"] == cmd.data[1] & 0xF
    # Out of range (frame rate 0): nothing changes, the rejection is acknowledged and counted.
    dev.on_frame(codec.encode("SUN_ConfigCmd", Mode=1, FrameRate_Hz=0, FlashMinSnr_dB=3.0),
                 NS + 1)
    st = _sun_status(dev, codec, 2 * NS)
    assert st["AckResult"] == AckResult.REJECTED_RANGE and st["FrameRate_Hz"] == 20
    assert dev.rejected == 1


class _Readout:
    """An empty flash readout (no events): what SunSensorDevice.on_flash_image needs."""

    def __init__(self, sim_time_ns: int, exposure_ns: int) -> None:
        self.sim_time_ns, self.exposure_ns, self.dropped = sim_time_ns, exposure_ns, 0

    def cutouts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.zeros((0, 5, 5), np.uint16), np.zeros(0, np.int16), np.zeros(0, np.int16))


def test_flash_records_leave_in_exposure_order_also_past_the_frame_end() -> None:
    # 20 Hz: a world frame's 20 readouts come at its end, the last one straddling it. It is
    # ready 19 ms after the frame end, while the others still queue 2.5 ms apart (47.5 ms):
    # it must go out behind them, not between (the decoder drops a frame that comes late).
    dev, codec = SunSensorDevice(SailClockModel()), fsw_codec()
    _sun_status(dev, codec, 0)
    dev.on_frame(codec.encode("SUN_ConfigCmd", Mode=2, FrameRate_Hz=20, FlashMinSnr_dB=10.0), 1)
    outs = [o for k in range(20)
            for o in dev.on_flash_image(_Readout(20_000_000 + k * 50_000_000, 49_000_000), NS)]
    heads = sorted((o.at_ns or 0, codec.decode(o.msg).signals["FrameTime_us"]) for o in outs
                   if o.msg.arbitration_id == 0x242)
    times = [t for _, t in heads]
    assert len(times) == 20 and times == sorted(times)
    ats = [at for at, _ in heads]
    assert ats[0] == NS + dev.latency_ns
    assert all(b - a >= 2_500_000 for a, b in itertools.pairwise(ats))


def test_sun_sensor_standby_stops_sun_records_and_safe_rejects_config() -> None:
    dev, codec = SunSensorDevice(CLOCK), fsw_codec()
    _sun_status(dev, codec, 0)
    dev.on_frame(codec.encode("SUN_ConfigCmd", Mode=0, FrameRate_Hz=10, FlashMinSnr_dB=10.0), 1)
    frame = np.full((32, 32), 64, dtype=np.uint16)
    ids = [o.msg.arbitration_id for o in dev.on_image(NS, frame, 0, 0, 200_000, NS)]
    assert 0x240 not in ids and 0x241 not in ids and 0x440 in ids and 0x704 in ids
    dev.on_frame(codec.encode("NMT_NodeCmd", TargetNodeId=4, Command=3, Magic=0xA55A), NS + 1)
    dev.on_frame(codec.encode("SUN_ConfigCmd", Mode=1, FrameRate_Hz=10, FlashMinSnr_dB=10.0),
                 NS + 2)
    st = _sun_status(dev, codec, 2 * NS)
    assert st["AckResult"] == AckResult.REJECTED_STATE and st["Mode"] == 0
    # A bad Crc is acknowledged as such.
    bad = codec.encode("SUN_ConfigCmd", Mode=1, FrameRate_Hz=10, FlashMinSnr_dB=10.0)
    bad.data = bytearray([bad.data[0] ^ 0x55, *bad.data[1:]])
    dev.on_frame(bad, 2 * NS + 1)
    assert _sun_status(dev, codec, 3 * NS)["AckResult"] == AckResult.REJECTED_CRC
    # NMT reset: power-on configuration again.
    dev.on_frame(codec.encode("NMT_NodeCmd", TargetNodeId=4, Command=1, Magic=0xA55A), 3 * NS + 1)
    assert _sun_status(dev, codec, 4 * NS)["Mode"] == 1


def test_real_time_frames_wait_for_their_instant_and_keep_their_order() -> None:
    """TimedSender: each frame goes when CLOCK_MONOTONIC reaches its instant, never before;
    in time order, and those due together in the order they were queued."""
    import threading
    import time

    from devices.process import TimedSender, due_mono_ns

    # 10 ms of sim after a tick that came at t0, the world at 4x: 2.5 ms of wall later
    assert due_mono_ns(5_010_000_000, 5_000_000_000, 7_000, 4.0) == 7_000 + 2_500_000
    sent: list[tuple[int, int]] = []
    done = threading.Event()

    def send(msg: can.Message) -> None:
        sent.append((msg.arbitration_id, time.monotonic_ns()))
        if len(sent) == 4:
            done.set()

    tx = TimedSender(send)
    t0 = time.monotonic_ns()
    due = {1: t0 + 30_000_000, 2: t0 + 10_000_000, 3: t0 + 20_000_000, 4: t0 + 20_000_000}
    try:
        for frame_id, at in due.items():
            tx.put(at, can.Message(arbitration_id=frame_id))
        assert done.wait(5.0), sent
    finally:
        tx.close()
    assert [i for i, _ in sent] == [2, 3, 4, 1]
    assert all(t >= due[i] for i, t in sent)
    assert tx.held() == 0


def test_frames_held_when_the_sender_closes_are_dropped_not_sent() -> None:
    import time

    from devices.process import TimedSender

    sent: list[can.Message] = []
    tx = TimedSender(sent.append)
    tx.put(time.monotonic_ns() + 60 * NS, can.Message(arbitration_id=1))
    tx.close()
    assert sent == [] and tx.held() == 1
