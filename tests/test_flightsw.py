"""Flight software component tests: one FlightSoftware, frames in by hand, no processes.

Input frames are built with the devices' encoder (devices.icd), so the flight code's own
implementation of the ICD is checked against the other side's.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can
import pytest

from devices.icd import dbc_path, encode_with_crc, load_database
from flightsw import ConfigError
from flightsw.agent import SunFix, pack_axis, sun_body_from_fix, unpack_axis
from flightsw.app import FLASH_RATES_HZ, Config, FlightSoftware
from flightsw.behaviours import Layer, Mode, Turn
from flightsw.drivers import FlashRecord, FlashRecordDriver
from flightsw.firefly import BROADCAST, LedSequence, Message, MsgType, encode_symbols
from flightsw.icd import Codec, RxStatus, crc8
from flightsw.plausibility import STUCK_RECORDS
from hil import scenario

DB = load_database()
NS = 1_000_000_000


class Sail:
    """Builds the frames a sail's devices would send."""

    def __init__(self) -> None:
        self.counter: dict[str, int] = {}

    def frame(self, name: str, counter: int | None = None, **signals: float) -> can.Message:
        m = DB.get_message_by_name(name)
        if counter is None:
            counter = self.counter.get(name, -1) + 1 & 0xF
            self.counter[name] = counter
        if "Crc" in [s.name for s in m.signals]:
            data = encode_with_crc(DB, name, signals, counter)
        else:
            data = m.encode({"Counter": counter, **signals})
        return can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False)

    def beacon(self, t_ns: int) -> list[can.Message]:
        sync = self.frame("CLK_TimeSync", ClockStatus=1, Seconds=t_ns // NS)
        c = self.counter["CLK_TimeSync"]
        fup = self.frame("CLK_TimeFollowUp", counter=c, Nanoseconds=t_ns % NS)
        return [sync, fup]

    def sun(self, alpha: float, beta: float = 0.0, irr: float = 1361.0, valid: int = 1,
            t_us: int = 0) -> list[can.Message]:
        a = self.frame("SUN_SunAngles", Valid=valid, Saturated=0, Glare=0, Alpha_deg=alpha,
                       Beta_deg=beta, SpotSnr_dB=40.0)
        c = self.counter["SUN_SunAngles"]
        b = self.frame("SUN_SunIrradiance", counter=c, Irradiance_Wm2=irr,
                       ExposureTime_us=t_us % 2**32)
        return [a, b]

    def heartbeat(self, name: str, node_id: int) -> can.Message:
        return self.frame(name, NodeId=node_id, State=1, Uptime_s=1, CanTec=0,
                          E2eErrorCount=0)


def make(behaviour: str = "hold-theta", theta: float = -35.3, start_s: float = 0.0,
         step: float = 0.5, plausibility: bool = False) -> FlightSoftware:
    # The hand-made records here are noiseless, which the plausibility checks rightly call
    # a stuck sensor: they are off unless a test is about them.
    fsw = FlightSoftware(Config(dbc=str(dbc_path()), behaviour=behaviour, theta_deg=theta,
                                start_s=start_s, step_deg=step, plausibility=plausibility))
    fsw.keep_steps = 1000
    return fsw


def feed(fsw: FlightSoftware, frames: list[can.Message]) -> list[can.Message]:
    out: list[can.Message] = []
    for f in frames:
        out += fsw.on_frame(f)
    return out


def turn_of(out: list[can.Message]) -> Turn:
    codec = Codec(dbc_path())
    (cmd,) = [m for m in out if m.arbitration_id == 0x0B0]
    rx = codec.decode(cmd)
    assert rx.ok
    return Turn(int(rx.signals["Turn"]))


def second(sail: Sail, fsw: FlightSoftware, t_s: int, alpha: float | None,
           beta: float = 0.0) -> list[can.Message]:
    out = feed(fsw, sail.beacon(t_s * NS))
    out += feed(fsw, [sail.heartbeat("ACT_Heartbeat", 3)])
    if alpha is not None:
        out += feed(fsw, sail.sun(alpha, beta, t_us=t_s * 1_000_000))
    return out


def test_crc8_check_values_from_the_icd() -> None:
    assert crc8(b"123456789") == 0x4B
    assert crc8(b"") == 0x00
    # ICD worked example: ACT_TurnCmd CW, 1.00°, Counter 5 → 17 25 64 00.
    msg = Codec(dbc_path()).encode("ACT_TurnCmd", counter=5, Turn=2, Step_deg=1.0)
    assert bytes(msg.data).hex() == "17256400"


def test_sail_time_comes_from_the_two_step_beacon() -> None:
    fsw, sail = make(), Sail()
    feed(fsw, sail.beacon(86_400_250_000_000))
    assert fsw.clock.sail_time_ns == 86_400_250_000_000
    # A follow-up with another counter is not paired.
    sync = sail.frame("CLK_TimeSync", ClockStatus=1, Seconds=86_401)
    fup = sail.frame("CLK_TimeFollowUp", counter=(sail.counter["CLK_TimeSync"] + 3) % 16,
                     Nanoseconds=0)
    feed(fsw, [sync, fup])
    assert fsw.clock.sail_time_ns == 86_400_250_000_000


def test_one_command_per_sun_record_and_estimates_reported() -> None:
    fsw, sail = make(theta=-35.3), Sail()
    out = second(sail, fsw, 1000, alpha=30.0)  # θ = −30°: needs CW to reach −35.3
    ids = sorted(m.arbitration_id for m in out)
    assert ids == [0x0B0, 0x410, 0x414, 0x701]  # turn command, estimates, health, heartbeat
    assert turn_of(out) is Turn.CW
    est = Codec(dbc_path()).decode(next(m for m in out if m.arbitration_id == 0x410))
    assert est.signals["ThetaEst_deg"] == pytest.approx(-30.0, abs=0.005)
    assert est.signals["SunDistEst_AU"] == pytest.approx(1.0, abs=1e-4)
    assert est.signals["Mode"] == Mode.HOLD


@pytest.mark.parametrize(
    ("alpha", "beta", "want"),
    [(30.0, 0.0, Turn.CW), (40.0, 0.0, Turn.CC), (35.3, 0.0, Turn.NONE),
     (35.3, 5.0, Turn.UP), (35.3, -5.0, Turn.DOWN)],
)
def test_hold_theta_servo_directions(alpha: float, beta: float, want: Turn) -> None:
    fsw, sail = make(theta=-35.3), Sail()
    assert turn_of(second(sail, fsw, 10, alpha, beta)) is want


def test_a_stuck_sun_sensor_sends_the_sail_safe_and_a_live_one_brings_it_back() -> None:
    fsw, sail = make(plausibility=True), Sail()
    noise = iter([0.0, 0.004, -0.003, 0.002, 0.005, -0.004, 0.001, -0.002, 0.003, -0.001] * 3)
    for t in range(10, 14):
        second(sail, fsw, t, alpha=35.3 + next(noise))
    assert fsw.mode is Mode.HOLD
    for t in range(14, 14 + STUCK_RECORDS):
        second(sail, fsw, t, alpha=35.3)  # the same record again and again
    assert fsw.mode is Mode.SAFE and "stuck" in fsw._lost(fsw.clock.sail_time_ns)
    t0 = 14 + STUCK_RECORDS
    for t in range(t0, t0 + fsw.plausibility.hold_records):  # type: ignore[union-attr]
        second(sail, fsw, t, alpha=35.3 + next(noise))
    assert fsw.mode is Mode.HOLD


def test_a_turning_the_sensor_never_sees_sends_the_sail_safe() -> None:
    fsw, sail = make(plausibility=True), Sail()
    wiggle = [0.0, 0.004, -0.003, 0.002, 0.005, -0.004, 0.001, -0.002]
    turns = []
    for k, t in enumerate(range(10, 18)):
        turns.append(turn_of(second(sail, fsw, t, alpha=30.0 + wiggle[k])))  # θ −30: CW
        if fsw.mode is Mode.SAFE:
            break
    assert turns[:2] == [Turn.CW, Turn.CW] and fsw.mode is Mode.SAFE
    assert "actuator: commanded turning not seen" in fsw._lost(fsw.clock.sail_time_ns)


def test_no_turning_right_after_a_beacon_step_the_actuator_would_drop_it() -> None:
    # The sensor was quiet: the beacon steps (a NONE command) just before the first record
    # comes back; a turning sent then would be the actuator's second command of its cycle.
    fsw, sail = make(), Sail()
    for t in range(100, 106):  # no sun record: SEARCH, then SAFE (the sensor is lost)
        out = second(sail, fsw, t, alpha=None)
    assert fsw.mode is Mode.SAFE and turn_of(out) is Turn.NONE  # stepped on the beacon
    assert turn_of(feed(fsw, sail.sun(30.0, t_us=105_010_000))) is Turn.NONE
    assert fsw.mode is Mode.HOLD  # the sensor is back …
    assert fsw.steps[-1].decision.reason.startswith("the actuator took a command")
    assert turn_of(second(sail, fsw, 106, alpha=30.0)) is Turn.CW  # … the turning: next cycle


def test_stereo_ranging_by_the_isosceles_triangle_once_converged() -> None:
    fsw = FlightSoftware(Config(dbc=str(dbc_path()), behaviour="edge-on", stereo_track=True,
                                plausibility=False))
    sail, codec = Sail(), Codec(dbc_path())
    feed(fsw, sail.beacon(100 * NS))
    feed(fsw, [sail.frame("STR_Status", RigState=2, CamAckCounter=0, CamAckResult=1,
                          BoardAckCounter=0, BoardAckResult=1, BoardAngle_deg=90.0,
                          BoardLength_m=1.0)])
    a = math.degrees(math.atan(0.5 / 1000.0))  # a target 1 km off the board's middle

    def record(conv: int, b: float) -> dict[str, Any]:
        ra = sail.frame("STR_ImageA", Valid=1, X_px=0.0, Y_px=0.0, FrameCounter=1)
        c = sail.counter["STR_ImageA"]
        rb = sail.frame("STR_ImageB", counter=c, Valid=1, X_px=0.0, Y_px=0.0, FrameCounter=1)
        ang = sail.frame("STR_Angles", counter=c, Valid=1, Converged=conv, AngleA_deg=a,
                         AngleB_deg=b)
        (out,) = [m for m in feed(fsw, [ra, rb, ang]) if m.arbitration_id == 0x413]
        rx = codec.decode(out)
        assert rx.ok
        return dict(rx.signals)

    far = record(0, a + 0.5)  # still turning: no range
    assert far["StereoValid"] == 0 and far["AngleDiff_deg"] == pytest.approx(-0.5, abs=1e-4)
    got = record(1, a)
    assert got["StereoValid"] == 1
    # h = B / (2 tan a), to the angles' 0.0001° resolution: ±1 m at 1 km
    assert got["StereoRange_m"] == pytest.approx(1000.0, abs=2.0)
    assert fsw.stereo_ranges[-1][1] == pytest.approx(1000.0, abs=2.0)


def test_a_cycle_without_its_sun_record_still_commands_the_actuator() -> None:
    # Without it, a lockstep world waited out its whole frame deadline (5 s of wall time)
    # for the actuation of every frame whose record was lost.
    fsw, sail = make(), Sail()
    status = {"LastTurn": 0, "AckCounter": 0, "AckResult": 1, "Busy": 0, "Fault": 0,
              "LastStep_deg": 0.0, "ExecutedCount": 0}
    second(sail, fsw, 100, alpha=35.3)  # a record: the step commanded this cycle
    assert [m for m in feed(fsw, [sail.frame("ACT_Status", **status)])
            if m.arbitration_id == 0x0B0] == []
    second(sail, fsw, 101, alpha=None)  # its record lost; not quiet long enough to step
    out = feed(fsw, [sail.frame("ACT_Status", **status)])
    assert turn_of(out) is Turn.NONE and fsw.hold_commands == 1
    second(sail, fsw, 102, alpha=35.3)  # the record is back: its step commands the cycle
    assert [m for m in feed(fsw, [sail.frame("ACT_Status", **status)])
            if m.arbitration_id == 0x0B0] == [] and fsw.hold_commands == 1


def test_search_when_the_sun_is_out_of_view_then_rate_limit() -> None:
    fsw, sail = make(), Sail()
    assert turn_of(second(sail, fsw, 10, None) + feed(fsw, sail.sun(0, valid=0))) is Turn.CC
    # A second record in the same sail second may not turn again.
    assert turn_of(feed(fsw, sail.sun(0, valid=0))) is Turn.NONE
    assert fsw.steps[-1].decision.reason.startswith("rate limit")


def test_wait_before_start_then_sun_track() -> None:
    fsw, sail = make(behaviour="sun-track", start_s=5.0), Sail()
    for t in range(100, 105):
        assert turn_of(second(sail, fsw, t, alpha=10.0)) is Turn.NONE
        assert fsw.steps[-1].decision.layer is Layer.WAIT
    assert turn_of(second(sail, fsw, 105, alpha=10.0)) is Turn.CC  # θ = −10 → raise to 0
    assert fsw.steps[-1].decision.layer is Layer.SUN_TRACK


def test_distance_from_irradiance_inverse_square() -> None:
    fsw, sail = make(), Sail()
    second(sail, fsw, 1, None)
    feed(fsw, sail.sun(30.0, irr=1361.0 / 3.3**2, t_us=1_000_000))
    assert fsw.steps[-1].sun is not None
    assert fsw.steps[-1].sun.sun_distance_au == pytest.approx(3.3, rel=1e-3)


def test_lost_sun_sensor_goes_safe_and_steps_on_the_beacon() -> None:
    fsw, sail = make(), Sail()
    second(sail, fsw, 1, alpha=30.0)
    outs = [second(sail, fsw, t, alpha=None) for t in range(2, 7)]
    assert fsw.steps[-1].decision.reason == "a needed device is lost"
    # One command a second even with the sensor silent, and SAFE once it counts as failed.
    assert all(sum(m.arbitration_id == 0x0B0 for m in o) == 1 for o in outs[1:])
    assert fsw.mode is Mode.SAFE and turn_of(outs[-1]) is Turn.NONE


def test_bad_frames_are_counted_not_raised() -> None:
    fsw, sail = make(), Sail()
    good = sail.sun(30.0)[0]
    bad_crc = can.Message(arbitration_id=good.arbitration_id,
                          data=bytes([good.data[0] ^ 1, *good.data[1:]]), is_extended_id=False)
    short = can.Message(arbitration_id=good.arbitration_id, data=b"\x00", is_extended_id=False)
    unknown = can.Message(arbitration_id=0x7EE, data=b"", is_extended_id=False)
    assert feed(fsw, [bad_crc, short, unknown, good, good]) == []
    assert fsw.codec.e2e_errors == 3  # CRC, DLC, then the repeated counter
    assert Codec(dbc_path()).decode(unknown).status is RxStatus.UNKNOWN_ID


def test_the_controller_takes_what_the_icd_addresses_to_the_flight_software() -> None:
    # Truth: the ICD's message table (devices/ICD.md), receiver FSW, or "all" from another
    # node; not the DBC the filters are made from.
    want = set()
    for line in (Path(dbc_path()).parent / "ICD.md").read_text().splitlines():
        cells = [c.strip() for c in line.split("|")]
        if len(cells) > 4 and cells[1].startswith("0x"):
            sender, receiver = cells[3], cells[4]
            if receiver == "FSW" or (receiver == "all" and sender != "FSW"):
                want.add(int(cells[1], 16))
    filters = Codec(dbc_path()).rx_filters()
    assert {f["can_id"] for f in filters} == want
    assert {0x010, 0x011, 0x240, 0x430, 0x702} <= want and not want & {0x000, 0x0B0, 0x701}
    assert all(f["can_mask"] == 0x7FF and f.get("extended") is False for f in filters)
    with can.Bus(interface="virtual", channel="fsw-filters", can_filters=filters) as fsw, \
            can.Bus(interface="virtual", channel="fsw-filters") as other:
        for ident in (0x001, 0x0B0, 0x240):  # a babbler's, the FSW's own command, a record
            other.send(can.Message(arbitration_id=ident, data=bytes(8), is_extended_id=False))
        got = [m.arbitration_id for m in iter(lambda: fsw.recv(0.1), None)]
    assert got == [0x240]


def test_edge_on_turns_away_then_counts_blind_steps() -> None:
    fsw, sail = make(behaviour="edge-on", step=1.0), Sail()
    assert turn_of(second(sail, fsw, 10, alpha=50.0)) is Turn.CW  # θ = −50: away from sun
    blind = [turn_of(second(sail, fsw, t, None) + feed(fsw, sail.sun(0, valid=0)))
             for t in range(11, 11 + 31)]
    # The sensor sees ±60°; the remaining 30° to edge-on are counted in 1° steps.
    assert blind[:30] == [Turn.CW] * 30 and blind[30] is Turn.NONE


def test_lost_actuator_heartbeat_goes_safe() -> None:
    fsw, sail = make(), Sail()
    for t in range(1, 6):
        out = feed(fsw, sail.beacon(t * NS)) + feed(fsw, sail.sun(30.0, t_us=t * 10**6))
    assert fsw.mode is Mode.SAFE and turn_of(out) is Turn.NONE
    out = second(sail, fsw, 6, alpha=30.0)
    assert fsw.mode is Mode.HOLD and turn_of(out) is Turn.CW


def test_bad_config_is_refused_with_the_key() -> None:
    with pytest.raises(ConfigError, match="behaviour"):
        Config.from_dict({"dbc": "x", "behaviour": "dance"})
    with pytest.raises(ConfigError, match="unknown config key 'thetaa'"):
        Config.from_dict({"dbc": "x", "thetaa": 1})
    with pytest.raises(ConfigError, match="cannot load the DBC"):
        FlightSoftware(Config(dbc="/nonexistent.dbc"))


# ---- the firefly link (flash records in, LED sequences out) ----------------------------


FRAME_NS = 100_000_000  # 10 Hz flash frames
EXPOSURE_US = 65_535
LIT_DBW = -68.0  # a whole exposure of another sail's LEDs at a few km


def flash_record(sail: Sail, frame_start_ns: int, flashes: list[tuple[float, float, float]],
                 exposure_us: int = EXPOSURE_US, back: bool = False) -> list[can.Message]:
    """SUN_FlashFrame + one SUN_Flash per (α, β, dBW/m²), FrameTime at mid-exposure (the
    back head's SUN_BackFlashFrame + SUN_BackFlash with ``back``)."""
    head_name, flash_name = (("SUN_BackFlashFrame", "SUN_BackFlash") if back
                             else ("SUN_FlashFrame", "SUN_Flash"))
    mid_us = (frame_start_ns // 1000 + exposure_us // 2) % 2**32
    head = sail.frame(head_name, FlashCount=len(flashes), FrameTime_us=mid_us,
                      Exposure_us=exposure_us)
    c = sail.counter[head_name]
    return [head] + [sail.frame(flash_name, counter=c, FlashIndex=i, Alpha_deg=a, Beta_deg=b,
                                Irradiance_dBWm2=e) for i, (a, b, e) in enumerate(flashes)]


def make_link(**kw: object) -> FlightSoftware:
    cfg = {"dbc": str(dbc_path()), "behaviour": "edge-on", "firefly": True,
           "plausibility": False, **kw}  # noiseless records (see make)
    return FlightSoftware(Config.from_dict(cfg))


def lit_share(intervals: list[tuple[int, int]], s: int, e: int) -> float:
    return sum(max(0, min(e, b) - max(s, a)) for a, b in intervals) / (e - s)


def lit_intervals(symbols: Sequence[int], start_ns: int) -> list[tuple[int, int]]:
    """The lit intervals of an on-off symbol stream of 0.3 s symbols from ``start_ns``."""
    return [(start_ns + k * 300_000_000, start_ns + (k + 1) * 300_000_000)
            for k, b in enumerate(symbols) if b]


def link_second(sail: Sail, fsw: FlightSoftware, t_ns: int,
                light: Sequence[tuple[float, list[tuple[int, int]]]] = ()) -> list[can.Message]:
    """One bench second as the flight software sees it: the beacon at ``t_ns`` (sail time),
    then the ten flash records of the second before it; ``light`` lists (α, lit intervals)
    of other sails' LEDs."""
    out = feed(fsw, sail.beacon(t_ns))
    for k in range(10):
        s = t_ns - NS + k * FRAME_NS
        e = s + EXPOSURE_US * 1000
        fl = [(alpha, 0.0, LIT_DBW + 10 * math.log10(f)) for alpha, ivs in light
              if (f := lit_share(ivs, s, e)) > 0.02]
        out += feed(fsw, flash_record(sail, s, fl))
    return out


def sequences(out: list[can.Message]) -> list[dict[str, Any]]:
    """LED_Sequence frames: header signals, and the 320 symbols as one int (bit k)."""
    m_seq = load_database().get_message_by_name("LED_Sequence")
    got: list[dict[str, Any]] = []
    for m in out:
        if m.arbitration_id == 0x550:
            head = m_seq.decode(bytes(m.data[:8]) + bytes(40), decode_choices=False)
            assert isinstance(head, dict)
            got.append({**head, "bits": int.from_bytes(bytes(m.data[8:48]), "little")})
    return got


def link_report(out: list[can.Message]) -> dict[str, Any]:
    (m,) = [m for m in out if m.arbitration_id == 0x411]
    rx = Codec(dbc_path()).decode(m)
    assert rx.ok
    return rx.signals


def test_flash_records_are_assembled_and_incomplete_ones_dropped() -> None:
    drv, sail, codec = FlashRecordDriver(), Sail(), Codec(dbc_path())
    now = 4_294_967_296_000 + 500_000_000  # sail time just past a 2^32 µs wrap

    def rx(frames: list[can.Message]) -> list[FlashRecord]:
        got = [drv.on_rx(codec.decode(f), now) for f in frames]
        return [g for g in got if g is not None]

    before_wrap = now - 700_000_000  # FrameTime_us wraps between this frame and the beacon
    (rec,) = rx(flash_record(sail, before_wrap, [(-45.0, 0.0, -68.0), (10.0, 2.0, -70.0)]))
    assert rec.frame_time_ns == (before_wrap // 1000 + EXPOSURE_US // 2) * 1000
    assert rec.exposure_ns == EXPOSURE_US * 1000
    assert [f.alpha_deg for f in rec.flashes] == [-45.0, 10.0]
    # A header whose second flash never came, then a complete empty record.
    part = flash_record(sail, now - 600_000_000, [(-45.0, 0.0, -68.0), (1.0, 0.0, -68.0)])
    assert rx(part[:2]) == []
    assert len(rx(flash_record(sail, now - 500_000_000, []))) == 1 and drv.dropped == 1
    # Flashes of a lost header: one record dropped, however many flashes it had.
    part = flash_record(sail, now - 400_000_000, [(-45.0, 0.0, -68.0), (1.0, 0.0, -68.0)])
    assert rx(part[1:]) == [] and drv.dropped == 2
    # A flash out of order (index 1 before 0).
    part = flash_record(sail, now - 300_000_000, [(-45.0, 0.0, -68.0), (1.0, 0.0, -68.0)])
    assert rx([part[0], part[2], part[1]]) == [] and drv.dropped == 3
    assert drv.records == 2 and drv.flashes == 2


def test_firefly_config_is_checked_with_the_key() -> None:
    for key, value in (("firefly_node_id", 255), ("firefly_hello_s", 0.5),
                       ("firefly_request_to", 1), ("firefly_led_w_sr", -1.0),
                       ("firefly_latency_ms", -1.0), ("firefly_seed", -3),
                       ("firefly_frame_rate_hz", 30)):
        with pytest.raises(ConfigError, match=key):
            Config.from_dict({"dbc": "x", "firefly": True, key: value})


def test_flash_frame_rate_sets_the_symbol_and_the_bench_latency() -> None:
    # 30 Hz is refused above: three 33.3 ms frames are no whole number of µs.
    assert FLASH_RATES_HZ == scenario.FLASH_RATES_HZ  # the schema offers what the app takes
    assert 20 in FLASH_RATES_HZ and 30 not in FLASH_RATES_HZ
    fsw = make_link(firefly_node_id=4, firefly_frame_rate_hz=20)
    assert fsw.firefly is not None
    assert fsw.firefly.config.symbol_ns == 150_000_000
    # 2.5 ms of bus per record and second more than at 10 Hz; an explicit latency wins.
    assert fsw.firefly.config.report_latency_ns == 2_025_000_000
    assert Config.from_dict({"dbc": "x", "firefly_frame_rate_hz": 20,
                             "firefly_latency_ms": 1500.0}).report_latency_ms() == 1500.0
    out = link_second(Sail(), fsw, 5000 * NS)
    (cfg,) = [Codec(dbc_path()).decode(m).signals for m in out if m.arbitration_id == 0x0C0]
    assert cfg["Mode"] == 2 and cfg["FrameRate_Hz"] == 20


def test_boot_sets_flash_mode_then_a_hello_goes_out_as_one_led_sequence() -> None:
    fsw, sail = make_link(firefly_node_id=4, firefly_hello_s=100.0), Sail()
    t0 = 5000 * NS
    out = link_second(sail, fsw, t0)
    (cfg,) = [Codec(dbc_path()).decode(m).signals for m in out if m.arbitration_id == 0x0C0]
    assert cfg["Mode"] == 2 and cfg["FrameRate_Hz"] == 10
    sent, reports = [], []
    for s in range(1, 45):
        out = link_second(sail, fsw, t0 + s * NS)
        sent += [(s, q) for q in sequences(out)]
        reports.append((s, link_report(out)))
    # Sails that boot together must not all send at once: the first message waits the
    # contention offset (4.7 s) after the first poll (the boot beacon), then its drawn
    # back-off slots.
    ((s_tx, seq),) = sent
    assert s_tx >= 4.7
    want = (0, *encode_symbols(Message(4, BROADCAST, MsgType.DATA, bytes([4]))))
    assert seq["Append"] == 0 and seq["SymbolPeriod_us"] == 300_000
    assert seq["NSymbols"] == len(want)
    assert [(seq["bits"] >> k) & 1 for k in range(len(want))] == list(want)
    # It ends len × 0.3 s later: from then on the link report counts it sent.
    end_s = s_tx + 0.3 * len(want)
    assert end_s < 44
    assert all(r["TxCompleted"] == int(s >= end_s) for s, r in reports), end_s
    assert {r["MacState"] for s, r in reports if s_tx <= s < end_s} == {4}  # TRANSMIT


def test_chunks_of_320_symbols_the_rest_appended() -> None:
    fsw = make_link()
    symbols = tuple((k * 7 + k // 3) % 2 for k in range(700))
    frames = fsw._sequence_frames(LedSequence(0, 300_000, symbols))
    seqs = sequences(frames)
    assert [(q["Append"], q["NSymbols"]) for q in seqs] == [(0, 320), (1, 320), (1, 60)]
    got = [(q["bits"] >> k) & 1 for q in seqs for k in range(int(q["NSymbols"]))]
    assert tuple(got) == symbols and all(f.is_fd and len(f.data) == 48 for f in frames)


def test_a_message_in_the_light_is_received_and_reported() -> None:
    fsw, sail = make_link(firefly_hello_s=0.0, firefly_led_w_sr=4.0), Sail()
    t0 = 700 * NS
    msg = Message(2, BROADCAST, MsgType.DATA, b"\x02", seq=1)
    symbols = encode_symbols(msg)
    start = t0 + 5 * NS + 50_000_000
    ivs = lit_intervals(symbols, start)
    reports = []
    for s in range(0, 35):
        out = link_second(sail, fsw, t0 + s * NS, [(-45.0, ivs)])
        reports.append(link_report(out))
    assert [(r.msg, r.alpha_deg) for _, r in fsw.link_rx] == [(msg, pytest.approx(-45.0))]
    last = reports[-1]
    assert (last["RxMessages"], last["LastSource"], last["LastType"], last["LastSeq"],
            last["Neighbours"], last["ChecksumFailures"], last["FramingErrors"]) == (
        1, 2, 0, 1, 1, 0, 0)
    assert reports[0]["LastSource"] == 255 and reports[0]["LastType"] == 3  # none yet
    # The range from the calibrated intensity: sqrt(4 W/sr / E).
    assert fsw.firefly is not None
    nb = fsw.firefly.neighbours()[2]
    assert nb.range_m == pytest.approx(math.sqrt(4.0 / 10 ** (LIT_DBW / 10)), rel=0.05)


def test_light_that_began_first_aborts_the_sequence_with_led_off() -> None:
    fsw, sail = make_link(firefly_hello_s=100.0, firefly_node_id=1), Sail()
    t0 = 900 * NS
    s_tx = None
    for s in range(0, 40):
        out = link_second(sail, fsw, t0 + s * NS)
        if sequences(out):
            s_tx = s
            break
    assert s_tx is not None
    # Another sail lit at the same beacon: its light began before this sail's first
    # symbol (the dark lead), so this one lost and stops its LEDs.
    other = [(t0 + s_tx * NS + 2_000_000, t0 + (s_tx + 5) * NS)]
    out = link_second(sail, fsw, t0 + (s_tx + 1) * NS, [(30.0, other)])
    offs = [Codec(dbc_path()).decode(m).signals for m in out if m.arbitration_id == 0x0D0]
    assert [o["Mode"] for o in offs] == [0]
    out = link_second(sail, fsw, t0 + (s_tx + 2) * NS, [(30.0, other)])
    rep = link_report(out)
    assert (rep["TxAborted"], rep["TxCompleted"]) == (1, 0)


# ---- the Sail Agent in the flight software (behaviour "agent") --------------------------


def make_agent(**kw: object) -> FlightSoftware:
    cfg = {"dbc": str(dbc_path()), "behaviour": "agent", "firefly": True,
           "firefly_hello_s": 0.0, "firefly_led_w_sr": 4.0,
           "plausibility": False, **kw}  # noiseless records (see make)
    return FlightSoftware(Config.from_dict(cfg))


def decoded(out: list[can.Message], frame_id: int) -> list[dict[str, Any]]:
    codec = Codec(dbc_path())
    got = []
    for m in out:
        if m.arbitration_id == frame_id:
            rx = codec.decode(m)
            assert rx.ok
            got.append(rx.signals)
    return got


def test_agent_config_is_checked_with_the_key() -> None:
    base = {"dbc": "x", "behaviour": "agent", "firefly": True}
    with pytest.raises(ConfigError, match="firefly"):
        Config.from_dict({**base, "firefly": False})
    with pytest.raises(ConfigError, match="'radius'"):
        Config.from_dict({**base, "agent": {"radius": 3.0}})
    with pytest.raises(ConfigError, match="rule 'nearest'"):
        Config.from_dict({**base, "agent": {"rule": "nearest"}})
    with pytest.raises(ConfigError, match="close_radius_m"):
        Config.from_dict({**base, "agent": {"close_radius_m": 9000.0}})
    with pytest.raises(ConfigError, match=r"agent\.eval_s"):
        Config.from_dict({**base, "agent": {"eval_s": "long"}})
    with pytest.raises(ConfigError, match="behaviour is 'edge-on'"):
        Config.from_dict({**base, "behaviour": "edge-on", "agent": {"rule": "knn"}})
    # The agent's step is the sail's turning step unless its table sets one.
    assert Config.from_dict({**base, "step_deg": 2.0}).agent_config().step_deg == 2.0
    assert Config.from_dict({**base, "agent": {"step_deg": 0.5}}).agent_config().step_deg \
        == 0.5


def test_agent_steps_once_per_sun_record_and_reports_its_layer() -> None:
    fsw, sail = make_agent(step_deg=2.0), Sail()
    layers, turns = [], []
    for t in range(1, 40):
        # the sun at 30° in the sensor: the sail faces it, nothing else in view
        out = second(sail, fsw, 100 + t, 30.0)
        (cmd,) = decoded(out, 0x0B0)
        (est,) = decoded(out, 0x410)
        (ag,) = decoded(out, 0x412)
        assert cmd["Step_deg"] == 2.0 and int(cmd["Turn"]) == int(ag["Turn"])
        assert est["Behaviour"] == ag["Layer"] == 9  # explore
        assert ag["State"] == 1 and ag["Rule"] == 1 and ag["Tracks"] == 0
        assert ag["NearestId"] == 255 and ag["NearestRange_m"] == 65535
        layers.append(ag["Layer"])
        turns.append(int(cmd["Turn"]))
    assert set(layers) == {9}
    # explore holds coast (edge-on) with nothing in view: from a 30° sun it turns away
    assert turns[0] != int(Turn.NONE)


def test_a_neighbour_heard_in_the_light_becomes_the_agents_contact() -> None:
    fsw, sail = make_agent(), Sail()
    t0 = 700 * NS
    msg = Message(2, BROADCAST, MsgType.DATA, b"\x02", seq=1)
    start = t0 + 5 * NS + 50_000_000
    ivs = lit_intervals(encode_symbols(msg), start)
    reports = []
    for s in range(0, 35):
        out = link_second(sail, fsw, t0 + s * NS, [(-45.0, ivs)])
        out += feed(fsw, [sail.heartbeat("ACT_Heartbeat", 3)])
        out += feed(fsw, sail.sun(20.0, t_us=(t0 // 1000 + s * 1_000_000)))
        reports += decoded(out, 0x412)
    assert len(reports) >= 34  # one per control step
    r_true = math.sqrt(4.0 / 10 ** (LIT_DBW / 10))  # √(I/E), 5 km
    last = reports[-1]
    assert (last["Tracks"], last["NearestId"]) == (1, 2)
    assert last["NearestRange_m"] == pytest.approx(r_true, rel=0.05)
    assert last["Layer"] == 8  # attract: a sail inside the 8 km attraction sphere
    assert reports[0]["Tracks"] == 0 and reports[0]["Layer"] == 9
    assert fsw.agent is not None
    (tr,) = fsw.agent.tracks.values()
    # the bearing: α = −45° in the sensor frame, so the contact is in the sail's −e1 half
    assert tr.updates == 1  # one message heard: one measurement, not one per step


def test_agent_goes_safe_only_when_a_device_is_lost() -> None:
    fsw, sail = make_agent(), Sail()
    for t in range(1, 6):
        (ag,) = decoded(second(sail, fsw, t, 10.0), 0x412)
        assert ag["State"] != 3
    # the sun sensor falls silent: the flight software steps on the beacon, then SAFE
    states = []
    for t in range(6, 20):
        for ag in decoded(second(sail, fsw, t, None), 0x412):
            states.append(ag["State"])
    assert states[-1] == 3 and 3 in states
    (est,) = decoded(second(sail, fsw, 20, None), 0x410)
    assert est["Mode"] == int(Mode.SAFE) and est["Behaviour"] == 5


def test_an_agents_hello_states_its_led_axis_and_it_holds_still_while_sending() -> None:
    fsw, sail = make_agent(firefly_node_id=4, firefly_hello_s=100.0), Sail()
    t0 = 5000 * NS
    assert fsw.agent is not None and fsw.firefly is not None
    sent, turns_while_sending = [], []
    for s in range(0, 60):
        out = link_second(sail, fsw, t0 + s * NS)
        out += feed(fsw, [sail.heartbeat("ACT_Heartbeat", 3)])
        axis_before = fsw.agent.led_axis_s()
        out += feed(fsw, sail.sun(30.0, t_us=(t0 // 1000 + s * 1_000_000)))
        seqs = sequences(out)
        if seqs:
            sent.append((axis_before, fsw.firefly.log[-1].msg, seqs[0]))
        if fsw.firefly.transmitting and 0x0B0 in {m.arbitration_id for m in out}:
            turns_while_sending.append(turn_of(out))
    ((axis, msg, seq),) = sent
    # The payload: its LED axis as it was when the light began (the agent had been turning
    # away from the 30° sun until then); its id is the header's source.
    assert msg.src == 4 and msg.payload == pack_axis(axis)
    want = (0, *encode_symbols(msg))
    assert [(seq["bits"] >> k) & 1 for k in range(len(want))] == list(want)
    assert turns_while_sending and set(turns_while_sending) == {Turn.NONE}


def test_a_hello_with_an_axis_corrects_the_contacts_led_range() -> None:
    fsw, sail = make_agent(), Sail()
    t0 = 700 * NS
    axis = (0.0, math.cos(math.radians(60.0)), math.sin(math.radians(60.0)))
    msg = Message(2, BROADCAST, MsgType.DATA, pack_axis(axis), seq=1)
    start = t0 + 5 * NS + 50_000_000
    ivs = lit_intervals(encode_symbols(msg), start)
    for s in range(0, 40):
        link_second(sail, fsw, t0 + s * NS, [(-45.0, ivs)])
        feed(fsw, [sail.heartbeat("ACT_Heartbeat", 3)])
        feed(fsw, sail.sun(20.0, t_us=(t0 // 1000 + s * 1_000_000)))
    assert fsw.agent is not None and fsw.firefly is not None
    raw = fsw.firefly.neighbours()[2].range_m
    assert raw is not None
    (tr,) = fsw.agent.tracks.values()
    cos_psi = abs(sum(a * b for a, b in zip(unpack_axis(pack_axis(axis)), tr.bearing_s,
                                            strict=True)))
    assert 0.2 < cos_psi < 0.95
    assert tr.range_m == pytest.approx(raw * math.sqrt(cos_psi), rel=1e-3)


def test_a_hello_seen_by_the_back_head_is_one_frame_with_the_front_and_flips_the_bearing(
        ) -> None:
    """Front and back records of one exposure are fed to the decoder as one frame: a
    message flashed behind the sail (back head α = 20°) decodes once, from face 1, and
    the agent's contact lies on the back side (body z < 0, x mirrored)."""
    fsw, sail = make_agent(), Sail()
    t0 = 700 * NS
    msg = Message(2, BROADCAST, MsgType.DATA, b"\x02", seq=1)
    start = t0 + 5 * NS + 50_000_000
    ivs = lit_intervals(encode_symbols(msg), start)
    for sec in range(0, 35):
        t_ns = t0 + sec * NS
        feed(fsw, sail.beacon(t_ns))
        for k in range(10):
            s = t_ns - NS + k * FRAME_NS
            e = s + EXPOSURE_US * 1000
            lit = lit_share(ivs, s, e)
            back = [(20.0, 0.0, LIT_DBW + 10 * math.log10(lit))] if lit > 0.02 else []
            feed(fsw, flash_record(sail, s, []))
            feed(fsw, flash_record(sail, s, back, back=True))
        feed(fsw, [sail.heartbeat("ACT_Heartbeat", 3)])
        feed(fsw, sail.sun(20.0, t_us=(t0 // 1000 + sec * 1_000_000)))
    assert fsw.firefly is not None and fsw.agent is not None
    assert fsw.flashes.records == fsw.back_flashes.records == 350
    assert fsw.firefly.decoder.counters.frames == 350  # one decoder frame per exposure
    assert [r.msg for _, r in fsw.link_rx] == [msg] and fsw.link_rx[0][1].face == 1
    assert fsw.firefly.neighbours()[2].face == 1
    contact = fsw.agent.tracks[2]  # (the agent has not turned since: the frame is its)
    b = sun_body_from_fix(SunFix(20.0, 0.0))
    assert contact.bearing_s == pytest.approx(
        fsw.agent._frame.to_s((-b[0], b[1], -b[2])), abs=1e-6)


def test_a_restarted_sun_sensor_is_told_its_configuration_again() -> None:
    # The sensor's power-on mode is SUN; a flash-reading flight asked for SUN_AND_FLASH at
    # boot, and must ask again when the sensor restarts (its uptime goes back), once.
    fsw = FlightSoftware(Config(dbc=str(dbc_path()), behaviour="hold-theta",
                                read_flashes=True))
    sail = Sail()

    def config_cmds(out: list[can.Message]) -> list[dict[str, Any]]:
        codec = Codec(dbc_path())
        return [codec.decode(m).signals for m in out if m.arbitration_id == 0x0C0]

    boot = feed(fsw, sail.beacon(1 * NS))
    assert [c["Mode"] for c in config_cmds(boot)] == [2]
    out: list[can.Message] = []
    for s, uptime in [(2, 1), (3, 2), (4, 3), (5, 0), (6, 1)]:  # restarted at 5 s
        out += feed(fsw, sail.beacon(s * NS))
        out += feed(fsw, [sail.frame("SUN_Heartbeat", counter=0, NodeId=4, State=1,
                                     Uptime_s=uptime, CanTec=0, E2eErrorCount=0)])
    again = config_cmds(out)
    assert [c["Mode"] for c in again] == [2] and fsw.reconfigured == 1
    assert fsw.health.device_resets == 1 and fsw.health.last_reset_node == 4
    health = [Codec(dbc_path()).decode(m).signals for m in out if m.arbitration_id == 0x414]
    # FSW_Health goes out at each second's beacon, before that second's heartbeats
    assert [int(h["DeviceResets"]) for h in health] == [0, 0, 0, 0, 1]
    assert int(health[-1]["Flags"]) == 4 and int(health[-1]["LastResetNode"]) == 4


def test_a_flash_sixteen_records_after_the_last_one_is_not_a_repeat() -> None:
    # Records without flashes between: the next flash has the last one's (Counter,
    # FlashIndex) again, and is a new flash of a new record (its header says so).
    sail, codec = Sail(), Codec(dbc_path())
    statuses = []
    for record in range(17):
        header = sail.frame("SUN_FlashFrame", FlashCount=int(record in (0, 16)),
                            FrameTime_us=record * 50_000, Exposure_us=2000)
        statuses.append(codec.decode(header).status)
        if record in (0, 16):
            c = sail.counter["SUN_FlashFrame"]
            flash = sail.frame("SUN_Flash", counter=c, FlashIndex=0, Alpha_deg=1.0,
                               Beta_deg=0.0, Irradiance_dBWm2=-90.0)
            statuses.append(codec.decode(flash).status)
    assert set(statuses) == {RxStatus.OK} and codec.e2e_errors == 0
    again = codec.decode(flash)  # the very same flash once more is a repeat
    assert again.status is RxStatus.REPEAT


# -- the process: a bus that cannot be opened ------------------------------------------------

REPO = Path(__file__).resolve().parent.parent


def _fsw(*args: str) -> subprocess.CompletedProcess[str]:
    # subprocess.run kills and reaps the child if it outlives the timeout (a bus that opened)
    return subprocess.run([sys.executable, "-m", "flightsw", "--dbc", str(dbc_path()), *args],
                          capture_output=True, text=True, cwd=REPO, timeout=60, check=False)


def test_a_socketcan_bus_that_cannot_be_opened_is_one_line_and_status_1() -> None:
    # Without SocketCAN in the kernel (EAFNOSUPPORT), or with it and no such device (ENODEV):
    # a condition of the machine, status 1, as the launcher takes any failed process.
    done = _fsw("--interface", "socketcan", "--channel", "nosuchcan9")
    assert done.returncode == 1, done.stderr
    (line,) = done.stderr.splitlines()
    assert line.startswith("flightsw: cannot open the CAN bus (interface socketcan, channel "
                           "nosuchcan9): [Errno ")
    assert done.stdout == ""


def test_an_interface_python_can_does_not_have_is_a_usage_error() -> None:
    done = _fsw("--interface", "nosuchdriver", "--channel", "x")
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [
        "flightsw: cannot open the CAN bus (interface nosuchdriver, channel x): Unknown "
        "interface type \"nosuchdriver\"; expected an interface python-can has here, e.g. "
        "socketcan or virtual"]


def test_a_bench_bus_the_arbiter_does_not_serve_is_a_usage_error(
        arbiter_factory: Any, tmp_path: Path) -> None:
    arb = arbiter_factory(["sail0"])
    cfg = tmp_path / "fsw.json"
    cfg.write_text(json.dumps({"bus": {"interface": "hil", "channel": "sail9",
                                       "endpoint": arb.endpoint, "run": arb.run}}))
    done = _fsw("--config", str(cfg))
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.splitlines()
    assert line.startswith("flightsw: cannot open the CAN bus (interface hil, channel sail9): ")
    assert "sail9" in line.split("): ", 1)[1]
