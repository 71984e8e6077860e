"""The firefly link's kernel (flightsw.firefly): framing, checksum, symbol-clock recovery
against drifting clocks, misses and false alarms, several transmitters, and the paper's
medium-access rules, on hand-made flash records (no processes)."""

from __future__ import annotations

import heapq
import math
import random
from collections.abc import Sequence

import pytest

from flightsw.firefly import (
    PREAMBLE,
    SYNC,
    Firefly,
    FireflyConfig,
    Flash,
    FlashDecoder,
    LedMode,
    MacState,
    Message,
    MsgType,
    crc16,
    destuff,
    encode_symbols,
    frame_bits,
    on_intervals,
    stuff,
)

NS = 1_000_000_000
P = 100_000_000  # 10 Hz frames
E = 65_000_000  # exposure at 10 Hz (P − 1 ms, capped at 65.535 ms; 65 ms here)
T = 3 * P
DBW = -54.0  # 4 W/sr at 1 km


def frames(emitters: Sequence[tuple[Sequence[tuple[float, float]], float, float]],
           offset_ns: int, drift_ppm: float, t_end: float, *, p_detect: float = 1.0,
           false_per_frame: float = 0.0, rng: random.Random | None = None
           ) -> list[tuple[int, int, list[Flash]]]:
    """A receiver's flash records: frames on its own clock (starts on multiples of P,
    exposures E), each emitter (lit intervals in sim ns, bearing α, β) detected with
    ``p_detect`` when it overlaps the exposure, its irradiance scaled by the lit share."""
    rng = rng if rng is not None else random.Random(0)
    rate = 1.0 + drift_ppm * 1e-6
    out: list[tuple[int, int, list[Flash]]] = []
    k = -(-offset_ns // P)
    while True:
        s = (k * P - offset_ns) / rate
        e = s + E / rate
        if s > t_end:
            return out
        flashes = []
        for intervals, a, b in emitters:
            ov = sum(max(0.0, min(e, t + d) - max(s, t)) for t, d in intervals)
            if ov > 0 and rng.random() < p_detect:
                flashes.append(Flash(a, b, DBW + 10 * math.log10(ov / (e - s))))
        if rng.random() < false_per_frame:
            flashes.append(Flash(rng.uniform(-50, 50), rng.uniform(-50, 50), DBW - 10))
        out.append((k * P + E // 2, E, flashes))
        k += 1


def sent_at(msg: Message, t0_sim: float, drift_ppm: float) -> list[tuple[float, float]]:
    """The LED's lit intervals in sim ns for ``msg`` sent from sim ``t0_sim`` by a sender
    whose clock runs at (1 + drift)."""
    rate = 1.0 + drift_ppm * 1e-6
    return [(t0_sim + t / rate, d / rate) for t, d in on_intervals(encode_symbols(msg), 0, T)]


def decode_all(records: Sequence[tuple[int, int, list[Flash]]], dec: FlashDecoder
               ) -> list[Message]:
    return [r.msg for ft, ex, fl in records for r in dec.on_frame(ft, ex, fl)]


MSG = Message(3, 7, MsgType.DATA, b"\x00\xffant")


# -- framing and checksum ----------------------------------------------------------------


def test_crc16_check_value() -> None:
    assert crc16(b"123456789") == 0x29B1  # CRC-16/IBM-3740 (CCITT-FALSE) catalogue value
    assert crc16(b"") == 0xFFFF


def test_symbol_stream_layout_by_hand() -> None:
    msg = Message(0x01, 0xFF, MsgType.REQUEST, b"\x0f", seq=2)
    sym = encode_symbols(msg)
    assert sym[:12] == (1, 0) * 6 and sym[12:25] == SYNC and sym[-1] == 1
    # header: 0x01, 0xFF, type 1 | seq 2 | len 1 = 0b01_10_0001; payload 0x0f; CRC-16
    body = bytes([0x01, 0xFF, 0b0110_0001, 0x0F])
    want = [int(c) for b in body + crc16(body).to_bytes(2, "big") for c in f"{b:08b}"]
    assert frame_bits(msg) == want
    assert destuff(sym[25:-1]) == want
    # 0x01 = 0000 0001: four 0s, then a stuffed 1
    assert list(sym[25:31]) == [0, 0, 0, 0, 1, 0]


@pytest.mark.parametrize("seed", range(20))
def test_stuffing_round_trip_and_run_limit(seed: int) -> None:
    rng = random.Random(seed)
    bits = [rng.choice((0, 0, 0, 1)) if seed % 2 else rng.randrange(2) for _ in range(200)]
    s = stuff(bits)
    assert destuff(s) == bits
    runs = "".join(map(str, s))
    assert "00000" not in runs and "11111" not in runs  # so SYNC never occurs in data
    assert destuff([1, 1, 1, 1, 1]) is None


def test_checksum_catches_every_single_and_burst_error() -> None:
    body = Message(9, 4, MsgType.DATA, b"firefly!").pack()
    bits = [int(c) for b in body for c in f"{b:08b}"]
    good = crc16(body)

    def crc_of(bs: list[int]) -> int:
        return crc16(bytes(int("".join(map(str, bs[i:i + 8])), 2) for i in range(0, len(bs), 8)))

    n = len(bits)
    for i in range(n):  # every single-bit error
        bad = bits.copy()
        bad[i] ^= 1
        assert crc_of(bad) != good
    rng = random.Random(1)
    for length in range(2, 17):  # every burst of ≤ 16 bits (ends flipped, inside random)
        for start in range(n - length + 1):
            bad = bits.copy()
            for k in range(length):
                if k in (0, length - 1) or rng.random() < 0.5:
                    bad[start + k] ^= 1
            assert crc_of(bad) != good, (length, start)


def test_decoder_counts_checksum_failures_and_framing_errors() -> None:
    # a flipped bit (restuffed so that framing holds): the CRC fails
    fb = frame_bits(MSG)
    fb[30] ^= 1
    corrupt = PREAMBLE + SYNC + tuple(stuff(fb)) + (1,)
    dec = FlashDecoder(T)
    iv = [(1e9 + t, d) for t, d in on_intervals(corrupt, 0, T)]
    assert decode_all(frames([(iv, 1.0, 2.0)], 0, 0.0, 1e9 + len(corrupt) * T + 3e9), dec) == []
    assert (dec.counters.checksum_failures, dec.counters.framing_errors) == (1, 0)
    # the light stops half way through the frame: a framing error, not a message
    dec = FlashDecoder(T)
    half = encode_symbols(MSG)[:60]
    iv = [(1e9 + t, d) for t, d in on_intervals(half, 0, T)]
    assert decode_all(frames([(iv, 1.0, 2.0)], 0, 0.0, 1e9 + 90 * T), dec) == []
    assert (dec.counters.checksum_failures, dec.counters.framing_errors) == (0, 1)


# -- symbol clock recovery ---------------------------------------------------------------


@pytest.mark.parametrize(("tx_ppm", "rx_ppm"), [(0, 0), (100, -100), (-100, 100),
                                                (1000, -1000), (-1000, 1000)])
def test_decodes_against_drifting_clocks_at_random_phase(tx_ppm: float, rx_ppm: float) -> None:
    rng = random.Random(int(tx_ppm) * 7 + 3)
    errors = []
    for _ in range(12):
        t0 = 1e9 + rng.random() * 2e9
        dec = FlashDecoder(T)
        recs = frames([(sent_at(MSG, t0, tx_ppm), 10.0, -5.0)], rng.randrange(10**12), rx_ppm,
                      t0 + 120 * T * 1.01 + 3e9)
        got = [r for ft, ex, fl in recs for r in dec.on_frame(ft, ex, fl)]
        assert [r.msg for r in got] == [MSG]
        true_ppm = ((1 + rx_ppm * 1e-6) / (1 + tx_ppm * 1e-6) - 1) * 1e6
        errors.append(abs((got[0].symbol_ns / T - 1) * 1e6 - true_ppm))
        assert (got[0].alpha_deg, got[0].beta_deg) == pytest.approx((10.0, -5.0))
    # The fitted symbol period, in the receiver's clock, gives the relative drift, to the
    # timing the frames allow: an edge in the 35 ms dead time between exposures is known
    # only to that gap, so over a message's span the rate is known to gap / span at worst.
    span_ns = len(encode_symbols(MSG)) * T
    assert max(errors) < 1e6 * (P - E) / span_ns


def test_missed_and_false_detections() -> None:
    rng = random.Random(5)
    n_ones = sum(encode_symbols(MSG))
    p = 0.97
    # a 1 is lost only when both whole exposures inside it are missed
    analytic = (1.0 - (1.0 - p) ** 2) ** n_ones
    ok = spurious = 0
    trials = 40
    for _ in range(trials):
        t0 = 1e9 + rng.random() * 1e9
        dec = FlashDecoder(T)
        recs = frames([(sent_at(MSG, t0, 50.0), 0.0, 0.0)], rng.randrange(10**12), -50.0,
                      t0 + 120 * T + 3e9, p_detect=p, false_per_frame=0.05, rng=rng)
        got = decode_all(recs, dec)
        assert got in ([], [MSG])  # never a wrong message
        ok += got == [MSG]
        spurious += dec.counters.spurious
    assert ok / trials >= analytic - 3 * math.sqrt(analytic * (1 - analytic) / trials) - 0.05
    assert spurious > 0  # the false alarms were seen, and set aside


def test_two_transmitters_at_different_bearings_are_decoded_separately() -> None:
    a = Message(1, 0xFF, MsgType.DATA, b"AAAA")
    b = Message(2, 0xFF, MsgType.REQUEST, b"bb", seq=1)
    dec = FlashDecoder(T)
    recs = frames([(sent_at(a, 1.0e9, 80.0), -20.0, 3.0), (sent_at(b, 1.7e9, -90.0), 1.0, 1.0)],
                  123_456_789, 20.0, 1e9 + 130 * T + 3e9)
    got = [r for ft, ex, fl in recs for r in dec.on_frame(ft, ex, fl)]
    by_src = {r.msg.src: r for r in got}
    assert {r.msg for r in got} == {a, b}
    assert by_src[1].alpha_deg == pytest.approx(-20.0) and by_src[2].alpha_deg == pytest.approx(1.0)


# -- the protocol ------------------------------------------------------------------------

LAT = 30_000_000  # records reach the kernel 10 ms after the exposure (≤ 30 ms)


class Net:
    """Kernels on an ideal shared channel: each sees every other's LED from its own
    bearing whenever the LED overlaps its exposure; records come 10 ms after exposure;
    each kernel is polled at every record and at the wake-up times it asks for."""

    def __init__(self, n: int, seed: int, cw_min: int = 8, latency_ns: int = LAT) -> None:
        rng = random.Random(seed)
        self.offsets = [rng.randrange(100 * NS) for _ in range(n)]
        self.ff = [Firefly(FireflyConfig(node_id=i + 1, report_latency_ns=latency_ns,
                                         cw_min=cw_min, seed=seed * 100 + i,
                                         led_intensity_w_sr=4.0))
                   for i in range(n)]
        self.lit: list[list[list[float]]] = [[] for _ in range(n)]
        self.bearing = [(rng.uniform(-40, 40), rng.uniform(-40, 40)) for _ in range(n)]
        self.starts: list[tuple[float, int, Message]] = []
        self.t = 0.0
        self._q: list[tuple[float, int, int]] = []  # (sim ns, sail, 0 frame / 1 wake-up)
        self._wake: list[float | None] = [None] * n
        self._k = [-(-o // P) for o in self.offsets]
        for i in range(n):
            heapq.heappush(self._q, (self._sim(i, self._k[i] * P + E) + 10e6, i, 0))

    def _sim(self, i: int, sail_ns: float) -> float:
        return sail_ns - self.offsets[i]

    def sail(self, i: int, sim: float) -> int:
        return round(sim) + self.offsets[i]

    def _settle(self, i: int) -> None:
        f = self.ff[i]
        while (c := f.next_led_command(2**62)) is not None:
            on = self._sim(i, c.t_ns)
            if c.mode is LedMode.PULSE:
                self.lit[i].append([on, on + c.duration_us * 1000])
            elif c.mode is LedMode.OFF:
                for iv in self.lit[i]:
                    iv[1] = min(iv[1], max(iv[0], on))
        if f.log and (not self.starts or all(s[1] != i or s[2] is not f.log[-1].msg
                                             or s[0] != self._sim(i, f.log[-1].start_ns)
                                             for s in self.starts)):
            self.starts.append((self._sim(i, f.log[-1].start_ns), i, f.log[-1].msg))

    def run_until(self, sim_end: float) -> None:
        while self._q and self._q[0][0] <= sim_end:
            t, i, kind = heapq.heappop(self._q)
            self.t = t
            if kind == 1:  # a wake-up the kernel asked for
                if self._wake[i] == t:
                    self.ff[i].poll(self.sail(i, t))
                    self._settle(i)
                    self._schedule_wake(i)
                continue
            k = self._k[i]
            s, e = self._sim(i, k * P), self._sim(i, k * P + E)
            fl = []
            for j, ivs in enumerate(self.lit):
                ov = sum(max(0.0, min(e, b) - max(s, a)) for a, b in ivs)
                if j != i and ov > 0:
                    fl.append(Flash(*self.bearing[j], DBW + 10 * math.log10(ov / E)))
            self.ff[i].on_flash_frame(k * P + E // 2, fl, exposure_ns=E)
            self.ff[i].poll(self.sail(i, t))
            self._settle(i)
            self._schedule_wake(i)
            self._k[i] += 1
            heapq.heappush(self._q, (self._sim(i, self._k[i] * P + E) + 10e6, i, 0))

    def _schedule_wake(self, i: int) -> None:
        w = self.ff[i].next_wakeup_ns()
        if w is not None:
            t = max(self._sim(i, w), self.t)
            if t != self._wake[i]:
                self._wake[i] = t
                heapq.heappush(self._q, (t, i, 1))


def start(net: Net, i: int, msg: Message) -> float:
    """Sail i queues ``msg`` on a quiet channel and sends it at its first frame; returns the
    sim time its light ends."""
    net.ff[i].send(msg, net.sail(i, net.t))
    net.run_until(net.t + 2 * P)
    assert net.ff[i].log and net.ff[i].log[-1].msg == msg
    return net._sim(i, net.ff[i].log[-1].end_ns)


def test_backoff_spreads_contenders_as_the_analytic_law_says() -> None:
    """n fresh contenders draw slots uniformly in [0, W−1]: the first round collides iff
    the least draw is not unique, 1 − Σ_k n/W·((W−1−k)/W)^(n−1)."""
    w = 8
    for n, trials in ((2, 60), (4, 40)):
        collided = 0
        for trial in range(trials):
            net = Net(n + 1, seed=1000 * n + trial, cw_min=w)
            end = 3.5 * NS  # sail 1's light (its LED held on): the others observe it
            net.lit[0].append([0.5 * NS, end])
            net.run_until(2 * NS)
            for i in range(1, n + 1):  # they queue while the channel is busy
                net.ff[i].send(Message(i + 1, 0xFF, MsgType.DATA, b"x"), net.sail(i, net.t))
            slot = net.ff[1].config.slot_ns
            net.run_until(end + net.ff[1].config.contention_offset_ns + (w + 1) * slot)
            rest = sorted(s for s in net.starts if s[1] != 0)
            same_slot = [s for s in rest if s[0] - rest[0][0] < 0.5 * slot]
            collided += len(same_slot) > 1
        p = 1 - sum(n / w * ((w - 1 - k) / w) ** (n - 1) for k in range(w))
        sd = math.sqrt(p * (1 - p) / trials)
        assert abs(collided / trials - p) < 3 * sd + 0.02, (n, collided / trials, p)


def test_others_stop_and_observe() -> None:
    net = Net(2, seed=7)
    a, b = net.ff
    a_end = start(net, 0, Message(1, 0xFF, MsgType.DATA, b"hello"))
    net.run_until(5 * NS)
    b.send(Message(2, 0xFF, MsgType.DATA, b"me too"), net.sail(1, net.t))
    states = set()
    while net.t < a_end:
        net.run_until(net.t + P)
        states.add(b.poll(net.sail(1, net.t)))
    assert states == {MacState.DEFER} and not b.log  # silent while A's light is on
    net.run_until(a_end + 60 * NS)
    assert len(b.log) == 1 and not b.log[0].aborted
    b_start = net._sim(1, b.log[0].start_ns)
    assert b_start >= a_end + b.config.quiet_offset_ns - 2 * P  # A's asked no answer
    assert [r.msg.payload for r in a.received()] == [b"me too"]


@pytest.mark.parametrize(("kind", "dst"), [(MsgType.DATA, 0xFF), (MsgType.DATA, 3),
                                           (MsgType.REQUEST, 9)])
def test_contention_waits_for_an_answer_only_after_a_service_request(
        kind: MsgType, dst: int) -> None:
    """With a window of one slot B starts at the first contention slot: the quiet alone
    (6 dark symbols, reported) after a message that asks no answer, the answer's slot too
    after a service request (to sail 9, who is not there to answer). With the bench's 2 s
    latency the answer's slot is the longer (records only come at world frames)."""
    net = Net(2, seed=3, cw_min=1, latency_ns=2 * NS)
    b = net.ff[1]
    cfg = b.config
    assert cfg.contention_offset_ns - cfg.quiet_offset_ns > 5 * P  # the answer's slot
    a_end = start(net, 0, Message(1, dst, kind, b"x"))
    net.run_until(5 * NS)
    b.send(Message(2, 0xFF, MsgType.DATA, b"me"), net.sail(1, net.t))
    net.run_until(a_end + 60 * NS)
    assert len(b.log) == 1 and not b.log[0].aborted
    wait = net._sim(1, b.log[0].start_ns) - a_end
    offset = cfg.contention_offset_ns if kind is MsgType.REQUEST else cfg.quiet_offset_ns
    assert offset - 2 * P <= wait <= offset + 2 * P, (wait / NS, offset / NS)


def test_concerned_sail_gives_up_its_turn_but_answers_a_service_request() -> None:
    net = Net(3, seed=11)
    a, b, _c = net.ff
    req_end = start(net, 0, Message(1, 2, MsgType.REQUEST, b"pos?", seq=3))
    net.run_until(3 * NS)
    b.send(Message(2, 3, MsgType.DATA, b"mine"), net.sail(1, net.t))  # before the answer
    net.run_until(req_end + 60 * NS)
    kinds = [(g.msg.type, g.msg.dst) for g in b.log]
    assert kinds[0] == (MsgType.ANSWER, 1)  # the answer first, before its own message
    answer_start = net._sim(1, b.log[0].start_ns)
    assert answer_start < req_end + b.config.contention_offset_ns  # in the answer slot
    got = [r.msg for r in a.received()]
    assert Message(2, 1, MsgType.ANSWER, b"pos?", seq=3) in got
    assert kinds[1:] == [(MsgType.DATA, 3)]


def test_concerned_sail_yields_the_contention_to_others() -> None:
    net = Net(3, seed=5)
    _a, b, c = net.ff
    a_end = start(net, 0, Message(1, 2, MsgType.DATA, b"for B"))
    net.run_until(3 * NS)
    b.send(Message(2, 1, MsgType.DATA, b"B"), net.sail(1, net.t))
    c.send(Message(3, 1, MsgType.DATA, b"C"), net.sail(2, net.t))
    seen = set()
    while net.t < a_end + 40 * NS and not c.log:
        net.run_until(net.t + P)
        seen.add(b.poll(net.sail(1, net.t)))
    assert MacState.YIELD in seen and not b.log and c.log  # C took the round B gave up
    net.run_until(a_end + 150 * NS)
    assert [g.msg.payload for g in b.log] == [b"B"]  # B sends in a later round
    assert b.counters.yields == 1


def test_neighbour_table_gives_range_by_inverse_square() -> None:
    net = Net(2, seed=3)
    _a, b = net.ff
    end = start(net, 0, Message(1, 0xFF, MsgType.DATA, b"hi"))
    net.run_until(end + 3 * NS)
    nb = b.neighbours()[1]
    e = 10 ** (DBW / 10)  # a whole exposure's irradiance
    assert nb.irradiance_w_m2 == pytest.approx(e, rel=1e-6)
    assert nb.range_m == pytest.approx(math.sqrt(4.0 / e), rel=1e-6)  # 1000 m
    assert (nb.alpha_deg, nb.beta_deg) == pytest.approx(net.bearing[0])


def test_stamp_brings_a_message_up_to_date_as_it_starts() -> None:
    """A queued message is sent as the stamp makes it at its start (a hello's attitude
    must describe the emitter while it flashes); answers are not stamped; the kernel says
    when its LEDs are sending."""
    net = Net(2, seed=5)
    a, b = net.ff
    stamped: list[int] = []

    def stamp(m: Message) -> Message:
        stamped.append(a._now)
        return Message(m.src, m.dst, m.type, b"new", m.seq)

    a.stamp = stamp
    net.run_until(3 * NS)
    a.send(Message(1, 0xFF, MsgType.DATA, b"old"), net.sail(0, net.t))
    assert not a.transmitting and not stamped
    net.run_until(net.t + 2 * P)
    assert a.transmitting and len(stamped) == 1
    end = net._sim(0, a.log[-1].end_ns)
    net.run_until(end + 3 * NS)
    a.poll(net.sail(0, net.t))
    assert not a.transmitting
    assert [r.msg.payload for r in b.received()] == [b"new"]
    assert a.sent[-1].msg.payload == b"new" and a.log[-1].msg.payload == b"new"


def test_a_receiver_turning_1_degree_a_second_keeps_its_track_with_a_wide_enough_gate(
        ) -> None:
    """The receiver turns one 1° step every second while the message comes (random
    phases): each turning moves the sender's bearing by 1°, two across a message's longest
    dark run. The old gate of 0.6° splits the track and loses the message; the gate the
    flight software uses, 0.6° + 2 × its step, keeps every one."""
    rng = random.Random(4)
    kept = {0.6: 0, 2.6: 0}
    for _ in range(20):
        t0 = 1e9 + rng.random() * 2e9
        recs = frames([(sent_at(MSG, t0, 20.0), 10.0, -5.0)], rng.randrange(10**12), -30.0,
                      t0 + 120 * T * 1.01 + 3e9)
        assert decode_all(recs, FlashDecoder(T)) == [MSG]  # standing still: decoded
        ph = rng.random()
        turned = [(ft, ex, [Flash(f.alpha_deg + float(int(ft / NS + ph)), f.beta_deg,
                                  f.irradiance_dbw_m2) for f in fl]) for ft, ex, fl in recs]
        for gate in kept:
            kept[gate] += decode_all(turned, FlashDecoder(T, gate_deg=gate)) == [MSG]
    assert kept == {0.6: 0, 2.6: 20}
