"""The shutter bank and the bulk optical link: framing, renderer, channel model, device.

Truth here is independent of the code under test: layouts counted by hand from the
documented framing, image positions from plain trigonometry, photometry from L·a·cos φ/d²,
bit errors placed by hand, clock offsets and phases chosen by the test, and the FSW side of
the bus built with the flight software's own ICD codec.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import zlib

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.icd import dbc_path, load_database
from devices.node import NS, AckResult, NodeState, SailClockModel
from devices.shutter import (
    PatternOut,
    ShutterDevice,
    ShutterState,
    TransferResult,
    rx_segments,
)
from devices.shutter_link import (
    BARKER13,
    Coding,
    LinkConfig,
    OpticalReceiver,
    ReceiverConfig,
    ShutterLinkError,
    body_line_bits,
    decode_slot_bits,
    encode_frame,
    encode_transfer,
    frame_count,
    frame_payload_bytes,
    net_efficiency,
    secded_decode,
    secded_encode,
)
from envsim import WireFormatError
from envsim.messages_shutter import ShutterBits, ShutterFrames, ShutterPattern, ShutterSamples
from envsim.render.shutter import (
    PatternSegment,
    ShutterBankParams,
    ShutterView,
    channel_samples,
    channel_slot_bits,
    default_receive_camera,
    open_fractions,
    render_shutter_frames,
    shutter_channel,
    shutter_footprints,
    window_px_for,
)
from flightsw.icd import Codec

F_PX = 36_000.0
HEAD_SLOTS_64 = 24 + 13 + 128  # preamble, Barker, training of order 128 (> 64 shutters)


def codec() -> Codec:
    return Codec(dbc_path())


@functools.lru_cache(maxsize=1)
def _db() -> cantools.database.can.Database:
    return load_database()


def node(clock: SailClockModel | None = None) -> ShutterDevice:
    """A SHUTTER node sharing one parsed DBC (parsing it takes a quarter second)."""
    return ShutterDevice(clock if clock is not None else SailClockModel(), db=_db())


def rand_bytes(rng: np.random.Generator, n: int) -> bytes:
    return rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()


# ------------------------------------------------------------------------------------------
# Framing
# ------------------------------------------------------------------------------------------

def test_line_rate_and_a_full_frame_counted_by_hand() -> None:
    assert LinkConfig(10_000, 64, Coding.NRZ).raw_bit_rate == 640_000  # the paper's figure
    assert LinkConfig(10_000, 64, Coding.MANCHESTER).raw_bit_rate == 320_000
    cfg = LinkConfig(10_000, 64)
    payload = frame_payload_bytes(64)
    # 16-byte header + payload + CRC-32 in 8-byte SECDED words of 72 bits, 64 per
    # 72-row interleaver block: a full frame is exactly 16 blocks.
    assert (16 + payload + 4) // 8 == 16 * 64
    slots = encode_frame(bytes(payload), 0, 0, cfg)
    assert slots.shape == (HEAD_SLOTS_64 + 16 * 72, 64)
    assert net_efficiency(cfg) == pytest.approx(8 * payload / ((HEAD_SLOTS_64 + 1152) * 64))
    man = encode_frame(bytes(payload), 0, 0, LinkConfig(10_000, 64, Coding.MANCHESTER))
    assert man.shape == (HEAD_SLOTS_64 + 2 * 16 * 72, 64)
    body = man[HEAD_SLOTS_64:]
    assert np.all(body[0::2] ^ body[1::2] == 1)  # each row, then its complement


def test_preamble_sync_and_training_are_what_the_receiver_relies_on() -> None:
    n = 64
    slots = encode_frame(b"x" * 100, 5, 0, LinkConfig(10_000, n)).astype(int)
    assert np.all(slots[:24] == (np.arange(24) % 2 == 0)[:, None])  # open, closed, …
    assert np.all(slots[24:37] == np.array(BARKER13)[:, None])
    codes = 2 * slots[37:37 + 128] - 1
    assert np.all(codes.sum(axis=0) == 0)  # balanced: open half the time
    assert np.array_equal(codes.T @ codes, 128 * np.eye(n, dtype=int))  # orthogonal
    body = slots[HEAD_SLOTS_64:]
    # Whitening: zero data still toggles about half the shutters every slot.
    zeros = encode_frame(bytes(4000), 0, 0, LinkConfig(10_000, n))[HEAD_SLOTS_64:]
    toggles = np.abs(np.diff(zeros.astype(int), axis=0)).sum(axis=1)
    assert 0.4 * n < toggles.mean() < 0.6 * n and body.mean() == pytest.approx(0.5, abs=0.02)


@settings(max_examples=60, deadline=None)
@given(st.binary(min_size=8, max_size=8), st.integers(0, 71), st.integers(0, 71))
def test_secded_corrects_one_error_and_detects_two(word: bytes, i: int, j: int) -> None:
    data = np.unpackbits(np.frombuffer(word, np.uint8))[None, :]
    cw = secded_encode(data)
    one = cw.copy()
    one[0, i] ^= 1
    got, fixed, bad = secded_decode(one)
    assert np.array_equal(got, data) and (fixed, bad) == (1, 0)
    if i != j:
        two = one.copy()
        two[0, j] ^= 1
        _, fixed, bad = secded_decode(two)
        assert (fixed, bad) == (0, 1)


@pytest.mark.parametrize("n", [64, 13, 1])
@pytest.mark.parametrize("coding", [Coding.NRZ, Coding.MANCHESTER])
def test_transfers_round_trip_through_slots_starting_anywhere(n: int, coding: Coding) -> None:
    rng = np.random.default_rng(n + 100 * coding)
    cfg = LinkConfig(10_000, n, coding)
    data = rand_bytes(rng, 2 * frame_payload_bytes(n) + 17)  # three frames, the last short
    frames = encode_transfer(data, 42, cfg)
    assert len(frames) == 3 == frame_count(len(data), n)
    junk = rng.integers(0, 2, size=(int(rng.integers(1, 60)), n), dtype=np.uint8)
    results = decode_slot_bits(np.concatenate([junk, *frames, junk]), cfg)
    assert [r.header.seq for r in results if r.header] == [0, 1, 2]
    assert all(r.crc_ok and r.bits_corrected == 0 for r in results)
    payload = b"".join(r.payload for r in results if r.payload is not None)
    head = results[0].header
    assert payload == data and head is not None and zlib.crc32(payload) == head.transfer_crc32


def test_errors_are_corrected_counted_and_the_rest_caught_by_the_crc() -> None:
    cfg = LinkConfig(10_000, 64)
    data = rand_bytes(np.random.default_rng(7), 3000)
    clean = encode_frame(data, 1, 0, cfg)

    def flip(cells: list[tuple[int, int]]) -> list:
        s = clean.copy()
        for r, c in cells:
            s[HEAD_SLOTS_64 + r, c] ^= 1
        return decode_slot_bits(s, cfg)

    # One error in each of five codewords: corrected. Two in one slot on neighbouring
    # shutters (the receiver's typical pair) fall in different codewords: corrected too.
    (res,) = flip([(100, 3), (150, 20), (200, 40), (250, 63), (300, 7), (400, 9), (400, 10)])
    assert res.crc_ok and res.bits_corrected == 7 and res.payload == data
    # Documented interleaving: row j, shutter (c + j) mod n is bit j of codeword c, so
    # (j, k) and (j + 1, k + 1) in one 72-row block belong to one codeword: detected.
    (res,) = flip([(80, 5), (81, 6)])
    assert res.codewords_uncorrectable == 1 and not res.crc_ok and res.payload is None
    # Three in one codeword may be "corrected" into a wrong word; the CRC-32 catches it.
    (res,) = flip([(80, 5), (81, 6), (82, 7)])
    assert not res.crc_ok and res.payload is None


# ------------------------------------------------------------------------------------------
# Receiver timing: no shared clock
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("tx_ppm", "rx_ppm", "rate_hz", "phase_ns"), [
    (100.0, -100.0, 10_000, 37_311), (-100.0, 100.0, 10_000, 0), (0.0, 0.0, 10_000, 40_000),
    (55.0, -20.0, 9_000, 12_345), (-80.0, 30.0, 2_000, 333_333),
])
def test_slot_clock_is_recovered_from_the_data(tx_ppm: float, rx_ppm: float, rate_hz: int,
                                               phase_ns: int) -> None:
    rng = np.random.default_rng(rate_hz + phase_ns)
    cfg = LinkConfig(rate_hz, 64)
    data = rand_bytes(rng, 2 * frame_payload_bytes(64))
    frames = encode_transfer(data, 3, cfg)
    lead = 11
    slots = np.concatenate([np.zeros((lead, 64), np.uint8), *frames])
    slot_ps = round(1e12 / rate_hz / (1 + tx_ppm * 1e-6))  # the sender's oscillator
    frame_ps = round(40e6 / (1 + rx_ppm * 1e-6))  # 25 kHz camera on the receiver's
    t0 = 1_000_000
    n_frames = int((slots.shape[0] * slot_ps + phase_ns * 1000) // frame_ps) + 5
    frac = open_fractions([PatternSegment(t0 + phase_ns, slot_ps, slots)], t0, n_frames,
                          frame_ps, 30_000)
    samples = frac + 0.03 * rng.standard_normal(frac.shape)
    rx = OpticalReceiver(ReceiverConfig(cfg, 25_000.0, 30e-6))
    results = rx.push_samples(samples[:4000]) + rx.push_samples(samples[4000:]) + rx.finish()
    assert [r.crc_ok for r in results] == [True, True]
    assert rx.assembler.done[0].data == data
    r_true = slot_ps / frame_ps
    for r, start_slot in zip(results, [lead, lead + frames[0].shape[0]], strict=True):
        assert r.frames_per_slot == pytest.approx(r_true, rel=30e-6)
        true_start = (phase_ns * 1000 + start_slot * slot_ps) / frame_ps
        assert abs(r.start - true_start) < 0.1 * r_true


def test_receiver_needs_more_than_two_frames_per_slot() -> None:
    with pytest.raises(ShutterLinkError, match="≥ 2 frames per slot"):
        ReceiverConfig(LinkConfig(10_000, 64), frame_rate_hz=15_000.0, exposure_s=30e-6)
    with pytest.raises(ShutterLinkError, match="unobservable"):
        ReceiverConfig(LinkConfig(10_000, 64), frame_rate_hz=20_000.0, exposure_s=30e-6)
    with pytest.raises(ShutterLinkError, match="toggle_rate_hz"):
        LinkConfig(20_000, 64)


# ------------------------------------------------------------------------------------------
# Renderer
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("angle", "azimuth", "roll"), [(40.0, 0.0, 0.0), (25.0, 90.0, 0.0),
                                                        (0.0, 0.0, 90.0)])
def test_shutter_centres_where_trigonometry_puts_them(angle: float, azimuth: float,
                                                      roll: float) -> None:
    d, pitch = 800.0, 0.10
    bank = ShutterBankParams()
    view = ShutterView(distance_m=d, view_angle_deg=angle, view_azimuth_deg=azimuth,
                       roll_deg=roll)
    cam = default_receive_camera(64)
    fp = shutter_footprints(view, bank, cam)
    cx = cy = 31.5
    phi = math.radians(angle)
    for i in range(64):
        r, c = divmod(i, 8)
        x, y = (c - 3.5) * pitch, (r - 3.5) * pitch
        if roll == 90.0:  # columns along +y, rows along −x
            x, y = -y, x
        if azimuth == 0.0:  # turned about the image's y axis: +x edge away
            u = cx + F_PX * x * math.cos(phi) / (d + x * math.sin(phi))
            v = cy + F_PX * y / (d + x * math.sin(phi))
        else:  # turned about the x axis: +y edge away
            u = cx + F_PX * x / (d + y * math.sin(phi))
            v = cy + F_PX * y * math.cos(phi) / (d + y * math.sin(phi))
        assert fp.centres_px[i] == pytest.approx((u, v), abs=1e-6)


def test_open_shutter_photometry_by_hand_and_in_rendered_frames() -> None:
    d, angle = 800.0, 30.0
    bank = ShutterBankParams()
    view = ShutterView(distance_m=d, view_angle_deg=angle)
    cam = default_receive_camera(128)
    fp = shutter_footprints(view, bank, cam)
    l_open = 0.9 * 1361.0 / math.pi
    intensity = (l_open - l_open / 200.0) * 0.08**2 * math.cos(math.radians(angle))
    electrons = (intensity / d**2 * math.pi * 0.025**2 * 30e-6 * 0.6 / 3.6e-19 * 0.4)
    # Each aperture's patches are at slightly different ranges (perspective): 1e-3.
    assert fp.electrons_open == pytest.approx(np.full(64, electrons), rel=1e-3)
    assert fp.open_minus_closed.reshape(64, -1).sum(axis=1) == pytest.approx(
        fp.electrons_open, rel=1e-6)  # the whole PSF falls inside the window
    rng = np.random.default_rng(3)
    k = 150
    lit = render_shutter_frames(fp, np.ones((k, 64)), cam, rng).images.astype(float)
    dark = render_shutter_frames(fp, np.zeros((k, 64)), cam, rng).images.astype(float)
    step_e = (lit.mean(axis=0) - dark.mean(axis=0)).sum() * cam.params.gain_e_per_dn
    assert step_e == pytest.approx(64 * electrons, rel=0.01)


def test_a_shutter_that_toggles_mid_exposure_gives_the_mix() -> None:
    # Slots of 100 µs from t = 1 µs, states 0, 1, 1, 0. A 30 µs exposure from 91 µs sees
    # 10 µs of slot 0 (closed) and 20 µs of slot 1 (open): 2/3; from 151 µs it lies in
    # slot 1: 1; from 286 µs, 15 µs open then 15 µs closed: 1/2; from 391 µs, slot 3 and
    # then nothing: 0.
    slots = np.array([[0], [1], [1], [0]], np.uint8)
    seg = PatternSegment(1_000, 100_000_000, slots)
    f = np.array([open_fractions([seg], t, 1, 40_000_000, 30_000, shutters=1)[0, 0]
                  for t in (91_000, 151_000, 286_000, 391_000)])
    assert f == pytest.approx([2 / 3, 1.0, 0.5, 0.0])
    f = np.concatenate([f, [0.25, 0.75]])
    fp = shutter_footprints(ShutterView(distance_m=900.0), ShutterBankParams(),
                            default_receive_camera(48))
    frames = render_shutter_frames(fp, np.column_stack([f, np.zeros((6, 63))]),
                                   default_receive_camera(48), np.random.default_rng(1))
    assert frames.truth.open_fraction[:, 0] == pytest.approx(f)
    assert frames.images.shape == (6, 48, 48)


# ------------------------------------------------------------------------------------------
# Channel model against rendered and decoded frames
# ------------------------------------------------------------------------------------------

def _render_and_decode(distance_m: float, data_frames: list[np.ndarray], cfg: LinkConfig,
                       rng: np.random.Generator) -> tuple[int, int, float]:
    bank = ShutterBankParams()
    view = ShutterView(distance_m=distance_m, view_angle_deg=20.0)
    cam = default_receive_camera(window_px_for(view, bank, F_PX))
    fp = shutter_footprints(view, bank, cam)
    ch = shutter_channel(view, bank, cam, cfg.shutters, footprints=fp)
    lead = 9
    slots = np.concatenate([np.zeros((lead, 64), np.uint8), *data_frames,
                            np.zeros((4, 64), np.uint8)])
    slot_ps, frame_ps = round(1e8 / (1 + 50e-6)), round(4e7 / (1 - 30e-6))
    n_frames = slots.shape[0] * slot_ps // frame_ps
    frac = open_fractions([PatternSegment(1_017_000, slot_ps, slots)], 1_000_000, n_frames,
                          frame_ps, cam.exposure_ns)
    rx = OpticalReceiver(ReceiverConfig(cfg, cam.frame_rate_hz, cam.params.exposure_s,
                                        diagnostic_payload_len=4000))
    results = rx.push_frames(render_shutter_frames(fp, frac, cam, rng).images) + rx.finish()
    assert len(results) == len(data_frames)
    errors = counted = 0
    for r, sent in zip(results, data_frames, strict=True):
        line = body_line_bits(sent, cfg)
        errors += int((line != r.decisions).sum())
        counted += line.size
    return errors, counted, ch.ber()


def _check_agreement(distance_m: float, n_frames: int) -> float:
    cfg = LinkConfig(10_000, 64)
    rng = np.random.default_rng(int(distance_m) + n_frames)
    frames = [encode_frame(rand_bytes(rng, 4000), i, 0, cfg) for i in range(n_frames)]
    errors, counted, p = _render_and_decode(distance_m, frames, cfg, rng)
    mu = p * counted
    if p < 1e-12:
        assert errors == 0
    else:
        assert abs(errors - mu) <= 4 * math.sqrt(mu) + 0.45 * mu, (errors, mu)
    return mu


@pytest.mark.parametrize("distance_m", [3000.0, 4250.0, 4400.0])
def test_channel_model_agrees_with_rendered_and_decoded_frames(distance_m: float) -> None:
    """Same frames, two paths: the analytic channel model's line-bit error rate against
    the errors counted in the on-board decoder's decisions (37 000 line bits a distance;
    at 4.25 km about 1e-3, at 4.4 km about 1.5e-2). The bound is 4 σ of counting plus 45 %
    for what the model leaves out (second-order footprint-estimation error: each frame
    has its own estimate, so counts scatter beyond binomial)."""
    mu = _check_agreement(distance_m, 1)
    assert mu > 30.0 if distance_m > 4000.0 else mu < 1e-6  # where errors are frequent


@pytest.mark.slow
@pytest.mark.parametrize("distance_m", [4100.0, 4150.0, 4200.0, 4300.0, 4350.0, 4500.0])
def test_channel_model_agrees_over_the_whole_cliff(distance_m: float) -> None:
    """As above, three frames a distance, from 1e-5 to 5e-2 line-bit error rate."""
    _check_agreement(distance_m, 3)


def test_sample_and_bit_level_channels_reproduce_the_model() -> None:
    cfg = LinkConfig(10_000, 64)
    bank = ShutterBankParams()
    view = ShutterView(distance_m=4400.0, view_angle_deg=20.0)
    cam = default_receive_camera(window_px_for(view, bank, F_PX))
    ch = shutter_channel(view, bank, cam, 64)
    rng = np.random.default_rng(11)
    frames = [encode_frame(rand_bytes(rng, 4000), i, 0, cfg) for i in range(3)]
    slots = np.concatenate([np.zeros((5, 64), np.uint8), *frames])
    frac = open_fractions([PatternSegment(0, 100_000_000, slots)], 13_000,
                          int(slots.shape[0] * 2.5), 40_000_000, 30_000)
    rx = OpticalReceiver(ReceiverConfig(cfg, diagnostic_payload_len=4000))
    res = rx.push_samples(channel_samples(frac, ch, rng)) + rx.finish()
    errors = sum(int((body_line_bits(s, cfg) != r.decisions).sum())
                 for r, s in zip(res, frames, strict=True))
    counted = 3 * body_line_bits(frames[0], cfg).size
    mu = ch.ber() * counted
    assert abs(errors - mu) <= 4 * math.sqrt(mu) + 0.2 * mu  # samples: no footprints to guess
    flipped = channel_slot_bits(slots, ch.p_slot, rng)
    per_shutter = (flipped != slots).sum(axis=0)
    expect = ch.p_slot * slots.shape[0]
    assert np.all(np.abs(per_shutter - expect) <= 5 * np.sqrt(expect) + 2)


# ------------------------------------------------------------------------------------------
# Messages
# ------------------------------------------------------------------------------------------

def test_messages_round_trip_and_reject_what_is_malformed() -> None:
    rng = np.random.default_rng(5)
    slots = rng.integers(0, 2, size=(37, 13), dtype=np.uint8)
    p = ShutterPattern.unpack(ShutterPattern.from_slots(123, 99_990_001, slots, 1, 7, 3).pack())
    assert (p.sim_time_ns, p.slot_period_ps, p.shutters, p.coding, p.transfer_id, p.seq) == (
        123, 99_990_001, 13, 1, 7, 3)
    assert np.array_equal(p.slots(), slots) and len(p.bits) == math.ceil(37 * 13 / 8)
    assert ShutterPattern.unpack(ShutterPattern.stop(5).pack()).n_slots == 0
    images = rng.integers(0, 4096, size=(3, 5, 7), dtype=np.uint16)
    f = ShutterFrames.unpack(ShutterFrames.from_images(9, 40_000_000, 30_000, images, 2).pack())
    assert np.array_equal(f.images(), images) and f.saturated_px == 2
    y = rng.standard_normal((4, 64)).astype(np.float32)
    s = ShutterSamples.unpack(ShutterSamples.from_samples(1, 2, 3, y).pack())
    assert np.array_equal(s.samples(), y)
    b = ShutterBits.unpack(ShutterBits.from_slots(4, 100_000_000, slots).pack())
    assert np.array_equal(b.slots(), slots)
    good = ShutterPattern.from_slots(123, 1000, slots).pack()
    for bad in (good[:-1], good[:5], bytes([0x51]) + good[1:], good[:1] + b"\x09" + good[2:]):
        with pytest.raises(WireFormatError):
            ShutterPattern.unpack(bad)
    nan = y.copy()
    nan[1, 2] = np.nan
    with pytest.raises(WireFormatError, match="finite"):
        ShutterSamples.unpack(ShutterSamples.from_samples(1, 2, 3, nan).pack())
    with pytest.raises(WireFormatError):
        ShutterFrames.unpack(ShutterFrames.from_images(9, 4, 3, images).pack()[:-2])


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=80))
def test_unpack_of_any_bytes_is_a_message_or_a_wire_format_error(blob: bytes) -> None:
    for cls in (ShutterPattern, ShutterFrames, ShutterSamples, ShutterBits):
        for payload in (blob, bytes([cls.KIND, 1]) + blob):
            with contextlib.suppress(WireFormatError):
                cls.unpack(payload)


# ------------------------------------------------------------------------------------------
# The SHUTTER node
# ------------------------------------------------------------------------------------------

def segments(fsw: Codec, data: bytes, tid: int, length: int | None = None) -> list[can.Message]:
    """SHU_TxSegment frames as the FSW builds them from the DBC (Data words little-endian)."""
    out = []
    for i in range(-(-len(data) // 56)):
        chunk = data[56 * i:56 * i + 56].ljust(56, b"\0")
        words = {f"Data{k}": int.from_bytes(chunk[8 * k:8 * k + 8], "little") for k in range(7)}
        out.append(fsw.encode("SHU_TxSegment", TransferId=tid, SegmentIndex=i,
                              TotalLength_B=len(data) if length is None else length, **words))
    return out


def status(fsw: Codec, outs: list) -> dict:
    msgs = [o.msg for o in outs if o.msg.arbitration_id == 0x470]
    assert msgs, "no SHU_Status"
    rx = fsw.decode(msgs[-1])
    assert rx.ok
    return rx.signals


def load(dev: ShutterDevice, fsw: Codec, data: bytes, tid: int, t_ns: int = 0,
         crc: int | None = None, length: int | None = None) -> dict:
    for m in segments(fsw, data, tid):
        dev.on_frame(m, t_ns)
    end = fsw.encode("SHU_TxEnd", TransferId=tid,
                     TotalLength_B=len(data) if length is None else length,
                     Crc32=zlib.crc32(data) if crc is None else crc)
    outs, _ = dev.on_frame(end, t_ns)
    return status(fsw, outs)


def control(dev: ShutterDevice, fsw: Codec, t_ns: int, **signals: int
            ) -> tuple[dict, list[PatternOut]]:
    values = {"Action": 0, "TransferId": 0, "ToggleRate_Hz": 10_000, "Shutters": 64,
              "Coding": 0, "Repeat": 0}
    values.update(signals)
    outs, patterns = dev.on_frame(fsw.encode("SHU_ControlCmd", **values), t_ns)
    return status(fsw, outs), patterns


def test_load_checks_completeness_length_and_crc() -> None:
    rng = np.random.default_rng(1)
    data = rand_bytes(rng, 1000)  # 18 segments, the last one 48 bytes
    dev, fsw = node(), codec()
    s = load(dev, fsw, data, 4)
    assert (s["State"], s["TransferResult"], s["TransferId"], s["Progress_B"]) == (
        ShutterState.LOADED, TransferResult.OK, 4, 1000)
    segs = segments(fsw, data, 5)
    for m in segs[:10] + segs[11:]:
        dev.on_frame(m, 0)
    outs, _ = dev.on_frame(fsw.encode("SHU_TxEnd", TransferId=5, TotalLength_B=1000,
                                      Crc32=zlib.crc32(data)), 0)
    s = status(fsw, outs)
    assert (s["TransferResult"], s["State"]) == (TransferResult.SEGMENT_MISSING,
                                                 ShutterState.IDLE)
    assert load(dev, fsw, data, 6, length=999)["TransferResult"] == TransferResult.LENGTH_MISMATCH
    assert load(dev, fsw, data, 7, crc=zlib.crc32(data) ^ 1)["TransferResult"] == \
        TransferResult.CRC_MISMATCH
    # A segment with a new TransferId discards the partial load …
    for m in segments(fsw, data, 8)[:5]:
        dev.on_frame(m, 0)
    other = rand_bytes(rng, 100)
    assert load(dev, fsw, other, 9)["TransferResult"] == TransferResult.OK
    outs, _ = dev.on_frame(fsw.encode("SHU_TxEnd", TransferId=8, TotalLength_B=1000,
                                      Crc32=zlib.crc32(data)), 0)
    assert status(fsw, outs)["TransferResult"] == TransferResult.SEGMENT_MISSING
    # … and a repeated SegmentIndex overwrites.
    segs = segments(fsw, data, 10)
    wrong = segments(fsw, bytes(56), 10, length=1000)[0]
    for m in [wrong, *segs]:
        dev.on_frame(m, 0)
    outs, _ = dev.on_frame(fsw.encode("SHU_TxEnd", TransferId=10, TotalLength_B=1000,
                                      Crc32=zlib.crc32(data)), 0)
    assert status(fsw, outs)["TransferResult"] == TransferResult.OK


def test_control_commands_are_range_and_state_checked_and_acked() -> None:
    dev, fsw = node(), codec()
    s, _ = control(dev, fsw, 0, Action=1, TransferId=3)
    assert s["AckResult"] == AckResult.REJECTED_STATE  # nothing loaded
    load(dev, fsw, b"hello shutters", 3)
    for bad in ({"ToggleRate_Hz": 0}, {"Shutters": 0}, {"Shutters": 65}, {"Coding": 2},
                {"Action": 7}):
        s, p = control(dev, fsw, 0, **{"Action": 1, "TransferId": 3, **bad})
        assert s["AckResult"] == AckResult.REJECTED_RANGE and not p, bad
    s, _ = control(dev, fsw, 0, Action=1, TransferId=4)
    assert s["AckResult"] == AckResult.REJECTED_STATE  # another transfer id
    frame = fsw.encode("SHU_ControlCmd", Action=1, TransferId=3, ToggleRate_Hz=10_000,
                       Shutters=64)
    corrupted = can.Message(arbitration_id=frame.arbitration_id, is_extended_id=False,
                            data=bytes([frame.data[0] ^ 0xFF]) + bytes(frame.data[1:]))
    errors = dev.e2e_errors
    outs, _ = dev.on_frame(corrupted, 0)
    assert status(fsw, outs)["AckResult"] == AckResult.REJECTED_CRC
    assert dev.e2e_errors == errors + 1
    dev.on_frame(frame, 0)
    outs, _ = dev.on_frame(frame, 0)  # the same Counter again: a stale repeat
    s = status(fsw, outs)
    assert s["AckResult"] == AckResult.REJECTED_COUNTER and s["AckCounter"] == frame.data[1] & 15
    s, _ = control(dev, fsw, 0, Action=2)  # STOP_TX while transmitting: accepted
    assert s["AckResult"] == AckResult.ACCEPTED and s["TransferResult"] == TransferResult.ABORTED
    s, _ = control(dev, fsw, 0, Action=3, ToggleRate_Hz=10_000)
    assert s["State"] == ShutterState.RECEIVING and s["AckResult"] == AckResult.ACCEPTED
    s, _ = control(dev, fsw, 0, Action=4)
    assert s["State"] == ShutterState.LOADED
    s, _ = control(dev, fsw, 0, Action=4)
    assert s["AckResult"] == AckResult.REJECTED_STATE  # not receiving
    s, _ = control(dev, fsw, 0, Action=5)
    assert s["State"] == ShutterState.IDLE and s["AckResult"] == AckResult.ACCEPTED


@settings(max_examples=150, deadline=None)
@given(st.sampled_from([0x000, 0x0F0, 0x570, 0x571, 0x701]), st.binary(max_size=64),
       st.booleans())
def test_malformed_frames_are_counted_never_raised(fid: int, payload: bytes, fd: bool) -> None:
    dev = node()
    before = dev.e2e_errors + dev.rejected
    dev.on_frame(can.Message(arbitration_id=fid, data=payload, is_fd=fd), 0)
    dev.on_tick(NS, NS)
    dev.on_rx_frames(0, np.zeros((4, 4), np.uint16), 40_000_000)  # wrong shape: ignored
    expected_len = {0x000: 6, 0x0F0: 7, 0x570: 64, 0x571: 8, 0x701: 8}[fid]
    if len(payload) != expected_len:
        assert dev.e2e_errors + dev.rejected > before


def test_heartbeat_status_nmt_reset_and_safe() -> None:
    dev, fsw = node(), codec()
    outs, _ = dev.on_tick(0, NS)
    beat = next(o for o in outs if o.msg.arbitration_id == 0x707)
    hb = fsw.decode(beat.msg)
    assert hb.ok and hb.signals["NodeId"] == 7 and hb.signals["State"] == NodeState.OPERATIONAL
    assert beat.at_ns == NS // 2 and status(fsw, outs)["State"] == ShutterState.IDLE
    load(dev, fsw, b"x" * 500, 2)
    _, patterns = control(dev, fsw, 0, Action=1, TransferId=2, Repeat=15)
    assert patterns
    nmt = fsw.encode("NMT_NodeCmd", TargetNodeId=7, Command=3, Magic=0xA55A)  # ENTER_SAFE
    _, stop = dev.on_frame(nmt, 10_000_000)
    assert len(stop) == 1 and stop[0].slots.shape[0] == 0 and stop[0].sim_time_ns == 10_000_000
    s, _ = control(dev, fsw, 20_000_000, Action=1, TransferId=2)
    assert s["AckResult"] == AckResult.REJECTED_STATE and s["State"] == ShutterState.LOADED
    dev.on_frame(fsw.encode("NMT_NodeCmd", TargetNodeId=0, Command=4, Magic=0xA55A), 0)
    s, _ = control(dev, fsw, 0, Action=0)
    assert s["AckResult"] == AckResult.ACCEPTED
    dev.on_frame(fsw.encode("NMT_NodeCmd", TargetNodeId=7, Command=1, Magic=0xA55A), 0)
    s, _ = control(dev, fsw, 0, Action=1, TransferId=2)  # RESET_NODE dropped the load
    assert s["AckResult"] == AckResult.REJECTED_STATE and s["State"] == ShutterState.IDLE
    # The FSW's heartbeat, once seen, must keep coming: 3 s without it is SAFE.
    dev.on_frame(fsw.encode("FSW_Heartbeat", NodeId=1, State=1), 2 * NS)
    outs, _ = dev.on_tick(5 * NS, NS)
    assert fsw.decode(next(o.msg for o in outs if o.msg.arbitration_id == 0x707)).signals[
        "State"] == NodeState.OPERATIONAL  # 3 s exactly: not yet
    outs, _ = dev.on_tick(6 * NS, NS)
    assert fsw.decode(next(o.msg for o in outs if o.msg.arbitration_id == 0x707)).signals[
        "State"] == NodeState.SAFE


def test_sending_emits_the_frames_on_the_sails_clock_and_finishes() -> None:
    drift = 60.0
    dev, fsw = node(SailClockModel(drift_ppm=drift)), codec()
    dev.on_tick(0, NS)
    data = rand_bytes(np.random.default_rng(2), 20_000)  # 3 frames at 64 shutters
    load(dev, fsw, data, 7)
    t = 300_000_000
    _, first = control(dev, fsw, t, Action=1, TransferId=7, Repeat=1)
    patterns = list(first)
    for k in range(1, 3):
        _, p = dev.on_tick(k * NS, NS)
        patterns += p
    assert len(patterns) == 2 * 3  # the transfer and one repetition
    assert patterns[0].sim_time_ns == t + 1_000_000  # 1 ms after START_TX
    assert all(p.slot_period_ps == round(1e8 / (1 + drift * 1e-6)) for p in patterns)
    for a, b in itertools.pairwise(patterns):  # back to back on one slot clock
        assert abs(b.sim_time_ns - (a.sim_time_ns + a.slots.shape[0] * a.slot_period_ps / 1000)
                   ) < 1.0
    res = decode_slot_bits(np.concatenate([p.slots for p in patterns]), LinkConfig())
    assert b"".join(r.payload for r in res[:3] if r.payload) == data
    outs, _ = dev.on_tick(3 * NS, NS)  # the last slot has passed
    s = status(fsw, outs)
    assert (s["State"], s["TransferResult"], s["Progress_B"]) == (
        ShutterState.LOADED, TransferResult.OK, 20_000)


def _world(patterns: list[PatternOut], distance_m: float, rx_ppm: float,
           rng: np.random.Generator) -> list[ShutterFrames]:
    """What the world would do: patterns (through their wire form) → rendered bursts."""
    segs = []
    for p in patterns:
        msg = ShutterPattern.unpack(ShutterPattern.from_slots(
            p.sim_time_ns, p.slot_period_ps, p.slots, p.coding, p.transfer_id, p.seq).pack())
        segs.append(PatternSegment(msg.sim_time_ns, msg.slot_period_ps, msg.slots()))
    bank = ShutterBankParams()
    view = ShutterView(distance_m=distance_m, view_angle_deg=30.0, roll_deg=10.0)
    cam = default_receive_camera(window_px_for(view, bank, F_PX))
    fp = shutter_footprints(view, bank, cam)
    frame_ps = round(cam.frame_period_ps / (1 + rx_ppm * 1e-6))
    t0 = segs[0].slot0_ns - 50_000
    end = max(s.slot0_ns + s.slots.shape[0] * s.slot_period_ps // 1000 for s in segs) + 1_000_000
    total = (end - t0) * 1000 // frame_ps
    bursts = []
    for s in range(0, total, 2000):
        k = min(2000, total - s)
        f0 = t0 + s * frame_ps // 1000
        frac = open_fractions(segs, f0, k, frame_ps, cam.exposure_ns)
        images = render_shutter_frames(fp, frac, cam, rng).images
        bursts.append(ShutterFrames.unpack(ShutterFrames.from_images(
            f0, frame_ps, cam.exposure_ns, images).pack()))
    return bursts


@pytest.mark.parametrize(("distance_m", "works"), [(1500.0, True), (5000.0, False)])
def test_a_whole_transfer_over_the_light_link(distance_m: float, works: bool) -> None:
    """bytes → CAN segments → sender node → patterns → renderer → receiver node → CAN
    segments → bytes, CRC-32 checked: where the link works, and where it fails detectably."""
    rng = np.random.default_rng(int(distance_m))
    data = rand_bytes(rng, 3000)
    sender = node(SailClockModel(offset_ns=3 * NS, drift_ppm=60.0))
    messenger = node(SailClockModel(offset_ns=9 * NS, drift_ppm=-70.0))
    fsw_a, fsw_b = codec(), codec()
    sender.on_tick(0, NS)
    messenger.on_tick(0, NS)
    assert load(sender, fsw_a, data, 21, t_ns=5_000_000)["State"] == ShutterState.LOADED
    s, _ = control(messenger, fsw_b, 6_000_000, Action=3)
    assert s["State"] == ShutterState.RECEIVING
    _, patterns = control(sender, fsw_a, 7_000_000, Action=1, TransferId=21)
    delivered = []
    for burst in _world(patterns, distance_m, -70.0, rng):
        delivered += messenger.on_rx_frames(burst.sim_time_ns, burst.images(),
                                            burst.frame_period_ps)
    outs, _ = messenger.on_tick(NS, NS)
    after = status(fsw_b, outs)
    if works:
        got = rx_segments([o.msg for o in delivered])
        assert got is not None and got[2] == data
        ends = [fsw_b.decode(o.msg) for o in delivered if o.msg.arbitration_id == 0x579]
        assert len(ends) == 1 and ends[0].signals["Crc32"] == zlib.crc32(got[2])
        times = [o.at_ns for o in delivered if o.at_ns is not None]
        assert len(times) == len(delivered)
        assert all(b - a >= 500_000 for a, b in itertools.pairwise(times))
        assert all(o.msg.is_fd and len(o.msg.data) == 64 for o in delivered[:-1])
        assert after["TransferResult"] == TransferResult.OK and after["Progress_B"] == 3000
    else:
        assert delivered == []
        assert after["TransferResult"] == TransferResult.OPTICAL_LOSS
        stats = messenger.rx_stats
        assert stats is not None and stats.frames_lost >= 1 and stats.frames_ok == 0


def test_bit_level_channel_through_the_receiver_node() -> None:
    rng = np.random.default_rng(8)
    data = rand_bytes(rng, 9000)
    cfg = LinkConfig(10_000, 64)
    slots = np.concatenate([np.zeros((3, 64), np.uint8), *encode_transfer(data, 1, cfg)])
    # One error in each interleaver block of the first (full) frame's body: 16 different
    # codewords, all correctable.
    noisy = slots.copy()
    for b in range(16):
        noisy[3 + HEAD_SLOTS_64 + 72 * b + 5, (7 * b) % 64] ^= 1
    dev, fsw = node(), codec()
    control(dev, fsw, 0, Action=3)
    msg = ShutterBits.unpack(ShutterBits.from_slots(10_000_000, 100_000_000, noisy).pack())
    outs = dev.on_rx_bits(msg.sim_time_ns, msg.slots()[:1000], msg.slot_period_ps)
    outs += dev.on_rx_bits(msg.sim_time_ns + 100_000_000, msg.slots()[1000:],
                           msg.slot_period_ps)
    got = rx_segments([o.msg for o in outs])
    assert got is not None and got[1:] == (9000, data)
    assert dev.rx_stats is not None and dev.rx_stats.bits_corrected == int((noisy != slots).sum())
