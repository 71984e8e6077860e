"""The firefly link of N sails in one process: ``python -m hil.firefly_check``.

``python -m hil.firefly_check [--sails 2,3,5,8,12] [--seconds 600] [--seed 1]
[--range-km 5] [--period-s 120] [--request-share 0.25] [--drift-ppm 100]
[--frame-rate 10] [--latency bench|frame] [--false-alarms F] [--json]``

N copies of :class:`flightsw.firefly.Firefly`, each on its own sail clock (an offset drawn
over 1000 s and a drift drawn in ± ``--drift-ppm``; "drift off" rows set every drift to 0),
over a channel model in which every sail is in range of every other, at ``--range-km``:

- **Frames.** Each sail's sun sensor exposes flash frames on its own clock, as
  :func:`devices.flash_optics.flash_timing` does: starts on whole multiples of the period
  in sail time, min(P − 1 ms, 65.535 ms) long (both in sail time, so a drifting clock
  stretches them in sim time). A record carries the frame time (mid-exposure, sail µs),
  the exposure (µs) and each flash's bearing (0.002°) and irradiance (0.01 dB), at the
  DBC's resolutions.
- **Light.** A sender's LED commands are applied at their sail time; a receiver's frame
  collects from each sender the fluence of the overlap of its lit intervals with the
  exposure (light time, 3.3 µs per km, is neglected: 1e-4 of a frame).
- **Detection.** Whether a flash is detected depends on the charge it leaves, i.e. on the
  lit share f of the exposure: the probability is the measured detection probability of
  the whole flash chain (``python -m hil.optical_check range``: an LED of 1 W/sr at 10 Hz
  over bearings across the field, the sun 35° off the boresight) at the distance that
  gives the same charge, d·sqrt(65.5 ms · 1 W/sr / (f · t_exp · I)). The reported
  irradiance is f · I/d² with the chain's noise (shot noise of the charge and the read
  noise of the 25 pixels the device sums); the bearing is the pair's, with the centroid's
  noise. Two spots nearer than the device's merge radius (2.5 px, 0.39°) come as one.
- **False alarms**: Poisson, ``--false-alarms`` per frame at random bearings (default the
  chain's rate at the power-on 10 dB threshold, 5e-15 per frame: none in practice).
- **Latency.** ``bench``: a frame's record reaches the flight software at the start of the
  world's next 1 s frame plus the sensor's 10 ms, records 2.5 ms apart (README: "the
  optical devices"); ``frame``: 10 ms after its exposure ends (a flight sensor).

Traffic: each sail queues a 4-byte message every ``--period-s`` (first at a random phase,
then with ±10 % jitter) to a random other sail; ``--request-share`` of them are service
requests, which the destination answers (the answer is traffic too). Printed per number of
sails, drift on and off: offered load (messages/s and the share of channel time they would
take alone), throughput (messages delivered to their destination per second, payload
bit/s), collision rate (transmissions that overlapped another in time / all
transmissions; from the channel's truth), collisions the senders detected, checksum
failures and framing errors summed over receivers, requests answered, and the mean access
delay (queued → start of the transmission that got through, sender's clock).
Deterministic per seed.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import math
import random
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

from flightsw.firefly import (
    DEAD_TIME_NS,
    MAX_EXPOSURE_NS,
    MAX_PAYLOAD,
    Firefly,
    FireflyConfig,
    Flash,
    LedMode,
    Message,
    MsgType,
    encode_symbols,
)

NS = 1_000_000_000
# Measured by ``python -m hil.optical_check range`` (1 W/sr, 10 Hz, 10 dB; issue 6 brief):
# distance (m) → probability that a flash lit through a whole 65.5 ms exposure is detected.
MEASURED_PD = ((0.0, 1.0), (5000.0, 1.0), (8000.0, 0.92), (10000.0, 0.47), (12000.0, 0.04),
               (15000.0, 0.0))
MEASURED_EXPOSURE_S = 0.065535
MERGE_DEG = 2.5 * 5.5e-6 / 2.0e-3 * 180.0 / math.pi  # the device's merge radius
PX_DEG = 5.5e-6 / 2.0e-3 * 180.0 / math.pi
READ_NOISE_E = 10.2  # per pixel, read noise and dark charge (envsim.render.flashes)
ELECTRONS_1W_SR_1KM = 5.7e4  # 1 W/sr at 1 km over 65.5 ms, on axis (envsim.render.flashes)
CHAIN_FALSE_ALARMS = 5.1e-15  # noise events per frame at 10 dB, sun 35° off (flash_background)


def measured_pd(distance_m: float) -> float:
    """Detection probability of a whole-exposure flash of 1 W/sr at 10 Hz (interpolated)."""
    pts = MEASURED_PD
    if distance_m >= pts[-1][0]:
        return 0.0
    for (d0, p0), (d1, p1) in itertools.pairwise(pts):
        if d0 <= distance_m <= d1:
            return p0 + (p1 - p0) * (distance_m - d0) / (d1 - d0)
    return 1.0


@dataclass(frozen=True)
class Setup:
    """One run of the check."""

    sails: int
    seconds: float = 600.0
    seed: int = 1
    range_km: float = 5.0
    intensity_w_sr: float = 1.0
    period_s: float = 120.0
    request_share: float = 0.25
    drift_ppm: float = 100.0
    frame_rate_hz: int = 10
    latency: str = "bench"
    false_alarms: float = CHAIN_FALSE_ALARMS
    payload_bytes: int = 4

    def __post_init__(self) -> None:
        # Each message is told apart by its payload: sender index and a 16-bit counter.
        if not 3 <= self.payload_bytes <= MAX_PAYLOAD:
            raise ValueError(f"payload_bytes {self.payload_bytes}: expected 3 … {MAX_PAYLOAD} "
                             "(the sender and a 16-bit counter tell each message apart)")


@dataclass
class Row:
    """What one run measured."""

    sails: int
    drift_ppm: float
    range_km: float
    p_detect_full: float
    offered_msg_s: float
    offered_load: float
    transmissions: int
    delivered: int
    throughput_msg_s: float
    throughput_bit_s: float
    collision_rate: float
    collisions_detected: int
    checksum_failures: int
    framing_errors: int
    requests: int
    answered: int
    access_delay_s: float
    message_s: float
    stats: dict[str, float] = field(default_factory=dict)


@dataclass
class _Sail:
    index: int
    ff: Firefly
    offset_ns: int
    drift_ppm: float
    intervals: list[list[float]] = field(default_factory=list)  # lit [on, off] in sim ns
    frame_k: int = 0
    wake_sim: float | None = None
    report_slot: tuple[int, int] = (-1, 0)
    pending: dict[int, tuple[int, int, list[Flash]]] = field(default_factory=dict)
    n_reports: int = 0

    def sail_ns(self, sim_ns: float) -> int:
        return self.offset_ns + round(sim_ns * (1.0 + self.drift_ppm * 1e-6))

    def sim_ns(self, sail_ns: float) -> float:
        return (sail_ns - self.offset_ns) / (1.0 + self.drift_ppm * 1e-6)


class Channel:
    """Every sail sees every other at the same range, each from its own bearing."""

    def __init__(self, setup: Setup, rng: random.Random) -> None:
        self.setup = setup
        self.rng = rng
        n = setup.sails
        d = setup.range_km * 1000.0
        self.exposure_s = min(1.0 / setup.frame_rate_hz - DEAD_TIME_NS / NS,
                              MAX_EXPOSURE_NS / NS)
        self.irradiance_w_m2 = setup.intensity_w_sr / d**2
        self.electrons_full = (ELECTRONS_1W_SR_1KM * setup.intensity_w_sr * (1000.0 / d) ** 2
                               * self.exposure_s / MEASURED_EXPOSURE_S)
        # charge-equivalent distance of a whole-exposure flash, for the measured P_d
        self.d_equiv_full = d * math.sqrt(MEASURED_EXPOSURE_S / (self.exposure_s
                                                                  * setup.intensity_w_sr))
        self.bearing: dict[tuple[int, int], tuple[float, float]] = {}
        for i in range(n):
            for j in range(n):
                if i != j:  # uniform over the sensor's field to 50° off the boresight
                    c = 1.0 - rng.random() * (1.0 - math.cos(math.radians(50.0)))
                    phi = rng.random() * 2.0 * math.pi
                    s = math.sqrt(1.0 - c * c)
                    self.bearing[(i, j)] = (math.degrees(math.atan(s * math.cos(phi) / c)),
                                            math.degrees(math.atan(s * math.sin(phi) / c)))

    def p_detect(self, share: float) -> float:
        """Detection probability of a flash lit for ``share`` of the exposure."""
        if share <= 0.0:
            return 0.0
        return measured_pd(self.d_equiv_full / math.sqrt(share))

    def flashes(self, rx: int, lit: Sequence[tuple[int, float]]) -> list[Flash]:
        """Detections of one frame of receiver ``rx``; ``lit`` (sender, lit share)."""
        rng = self.rng
        spots: list[list[float]] = []
        for j, share in lit:
            if rng.random() >= self.p_detect(share):
                continue
            n_e = share * self.electrons_full
            sd = math.sqrt(n_e + 25.0 * READ_NOISE_E**2) / n_e
            irr = self.irradiance_w_m2 * share * max(0.01, 1.0 + sd * rng.gauss(0.0, 1.0))
            sb = 0.7 * PX_DEG * math.sqrt(1.0 + 13.0 * READ_NOISE_E**2 / n_e) / math.sqrt(n_e)
            a, b = self.bearing[(rx, j)]
            spots.append([a + sb * rng.gauss(0.0, 1.0), b + sb * rng.gauss(0.0, 1.0), irr])
        n_false = _poisson(rng, self.setup.false_alarms)
        for _ in range(n_false):
            spots.append([rng.uniform(-50.0, 50.0), rng.uniform(-50.0, 50.0),
                          self.irradiance_w_m2 * rng.uniform(0.01, 0.2)])
        spots.sort(key=lambda s: -s[2])
        kept: list[list[float]] = []
        for s in spots:
            for k in kept:
                if math.hypot(s[0] - k[0], s[1] - k[1]) < MERGE_DEG:
                    k[2] += s[2]
                    break
            else:
                kept.append(s)
        return [Flash(round(a / 0.002) * 0.002, round(b / 0.002) * 0.002,
                      round(100.0 * 10.0 * math.log10(e)) / 100.0) for a, b, e in kept[:15]]


def _poisson(rng: random.Random, lam: float) -> int:
    if lam <= 0.0:
        return 0
    if lam < 1e-6:
        return int(rng.random() < lam)
    k, p, limit = 0, 1.0, math.exp(-lam)
    while True:
        p *= rng.random()
        if p <= limit:
            return k
        k += 1


def _overlap(intervals: list[list[float]], s: float, e: float) -> float:
    return sum(max(0.0, min(e, off) - max(s, on)) for on, off in intervals if off > s and on < e)


def run(setup: Setup) -> Row:
    """Simulate one setup; deterministic per its seed."""
    rng = random.Random(setup.seed * 1_000_003 + setup.sails * 7919
                        + round(setup.drift_ppm * 1000))
    chan = Channel(setup, rng)
    period_sail = round(NS / setup.frame_rate_hz)
    exposure_sail = min(period_sail - DEAD_TIME_NS, MAX_EXPOSURE_NS)
    if setup.latency == "bench":
        latency = NS + 10_000_000 + 2_500_000 * setup.frame_rate_hz + 50_000_000
    elif setup.latency == "frame":
        latency = 10_000_000 + 20_000_000
    else:
        raise ValueError(f"latency {setup.latency!r}: expected 'bench' or 'frame'")
    sails: list[_Sail] = []
    for i in range(setup.sails):
        cfg = FireflyConfig(node_id=i + 1, frame_period_ns=period_sail,
                            report_latency_ns=latency, seed=setup.seed * 1000 + i,
                            led_intensity_w_sr=setup.intensity_w_sr)
        drift = rng.uniform(-setup.drift_ppm, setup.drift_ppm)
        sails.append(_Sail(i, Firefly(cfg), rng.randrange(1000 * NS), drift))
    end_sim = setup.seconds * NS
    events: list[tuple[float, int, int, int, float]] = []  # (sim, order, kind, sail, x)
    order = 0

    def push(t: float, kind: int, i: int, x: float = 0.0) -> None:
        nonlocal order
        order += 1
        heapq.heappush(events, (t, order, kind, i, x))

    frame, wake, traffic = 0, 1, 2
    for s in sails:
        now = s.sail_ns(0.0)
        s.frame_k = -(-now // period_sail)
        push(s.sim_ns(s.frame_k * period_sail + exposure_sail), frame, s.index)
        push(rng.uniform(0.0, setup.period_s * NS), traffic, s.index)
    counter = [0] * setup.sails
    queued: dict[tuple[int, bytes, int], float] = {}
    delivered: dict[tuple[int, bytes, int], float] = {}
    requests = answered = 0
    offered = 0

    def settle(s: _Sail, t_sim: float) -> None:
        """After a kernel call: its LED commands into the light, its next wake-up."""
        ff = s.ff
        while (c := ff.next_led_command(2**62)) is not None:
            on = s.sim_ns(c.t_ns)
            if c.mode is LedMode.PULSE:
                s.intervals.append([on, s.sim_ns(c.t_ns + c.duration_us * 1000)])
            elif c.mode is LedMode.OFF:
                for iv in s.intervals:
                    iv[1] = min(iv[1], max(iv[0], on))
        s.intervals = [iv for iv in s.intervals if iv[1] > t_sim - 10 * NS]
        w = ff.next_wakeup_ns()
        if w is not None:
            ws = max(s.sim_ns(w), t_sim)
            if s.wake_sim is None or ws < s.wake_sim or s.wake_sim <= t_sim:
                s.wake_sim = ws
                push(ws, wake, s.index, ws)

    while events:
        t, _, kind, i, x = heapq.heappop(events)
        if t > end_sim:
            break
        s = sails[i]
        if kind == traffic:
            others = [j for j in range(setup.sails) if j != i]
            dst = rng.choice(others)
            counter[i] += 1
            req = rng.random() < setup.request_share
            payload = bytes([i, (counter[i] >> 8) & 0xFF, counter[i] & 0xFF,
                             rng.randrange(256)])[: setup.payload_bytes]
            msg = Message(i + 1, dst + 1, MsgType.REQUEST if req else MsgType.DATA, payload,
                          counter[i] & 3)
            s.ff.send(msg, s.sail_ns(t))
            queued[(msg.src, msg.payload, int(msg.type))] = t
            offered += 1
            requests += int(req)
            push(t + setup.period_s * NS * rng.uniform(0.9, 1.1), traffic, i)
            s.ff.poll(s.sail_ns(t))
            settle(s, t)
        elif kind == wake:
            if s.wake_sim != x:
                continue
            s.wake_sim = None
            s.ff.poll(s.sail_ns(t))
            settle(s, t)
        elif kind == frame:
            # exposure of frame k ended at t: compute what it saw, deliver it later
            k = s.frame_k
            fs_sail = k * period_sail
            fs, fe = s.sim_ns(fs_sail), t
            lit = []
            for o in sails:
                if o.index != i:
                    ov = _overlap(o.intervals, fs, fe)
                    if ov > 0.0:
                        lit.append((o.index, ov / (fe - fs)))
            flashes = chan.flashes(i, lit) if lit else []
            mid_us = (fs_sail + exposure_sail // 2) // 1000
            if setup.latency == "bench":
                second = math.ceil(fe / NS) * NS
                last, n = s.report_slot
                n = n + 1 if last == second else 0
                s.report_slot = (second, n)
                at = float(second + 10_000_000 + 2_500_000 * n)
            else:
                at = fe + 10_000_000
            s.pending[s.n_reports] = (mid_us, exposure_sail // 1000, flashes)
            push(at, 3, i, float(s.n_reports))
            s.n_reports += 1
            s.frame_k += 1
            push(s.sim_ns(s.frame_k * period_sail + exposure_sail), frame, i)
        else:  # a record reaches the kernel
            mid_us, exp_us, flashes = s.pending.pop(int(x))
            got = s.ff.on_flash_frame(mid_us * 1000, flashes, exposure_ns=exp_us * 1000)
            for r in got:
                m = r.msg
                if m.dst == i + 1:
                    key = (m.src, m.payload, int(m.type))
                    if key not in delivered:
                        delivered[key] = t
                        if m.type is MsgType.ANSWER:
                            answered += 1
            s.ff.poll(s.sail_ns(t))
            settle(s, t)
    # -- tally ---------------------------------------------------------------------------
    attempts = sorted((s.sim_ns(g.start_ns), s.sim_ns(g.end_ns), s.index)
                      for s in sails for g in s.ff.log)
    collided = 0
    for n, (a0, a1, who) in enumerate(attempts):
        near = attempts[max(0, n - 2 * setup.sails): n + 2 * setup.sails]
        if any(b0 < a1 and a0 < b1 and w2 != who for b0, b1, w2 in near):
            collided += 1
    delays = []
    for s in sails:
        for rec in s.ff.sent:
            key = (rec.msg.src, rec.msg.payload, int(rec.msg.type))
            if key in delivered and rec.attempts:
                delays.append((rec.attempts[-1] - rec.queued_ns) / NS)
    ok = [k for k in delivered if k[2] != int(MsgType.ANSWER)]
    bits = sum(8 * len(k[1]) for k in delivered)
    msg_symbols = len(_symbols(setup.payload_bytes))
    message_s = msg_symbols * 3 * period_sail / NS
    dec = [s.ff.decoder.counters for s in sails]
    return Row(
        sails=setup.sails, drift_ppm=setup.drift_ppm, range_km=setup.range_km,
        p_detect_full=chan.p_detect(1.0),
        offered_msg_s=offered / setup.seconds,
        offered_load=offered * (1.0 + setup.request_share) * message_s / setup.seconds,
        transmissions=len(attempts), delivered=len(delivered),
        throughput_msg_s=len(delivered) / setup.seconds, throughput_bit_s=bits / setup.seconds,
        collision_rate=collided / len(attempts) if attempts else 0.0,
        collisions_detected=sum(s.ff.counters.aborted for s in sails),
        checksum_failures=sum(c.checksum_failures for c in dec),
        framing_errors=sum(c.framing_errors for c in dec),
        requests=requests, answered=answered,
        access_delay_s=sum(delays) / len(delays) if delays else math.nan,
        message_s=message_s,
        stats={"data_delivered": float(len(ok)), "offered": float(offered),
               "spurious": float(sum(c.spurious for c in dec)),
               "yields": float(sum(s.ff.counters.yields for s in sails)),
               "deferrals": float(sum(s.ff.counters.deferrals for s in sails))})


def _symbols(payload_bytes: int) -> tuple[int, ...]:
    return encode_symbols(Message(1, 2, MsgType.DATA, bytes(payload_bytes)))


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: print the table (or JSON)."""
    p = argparse.ArgumentParser(prog="python -m hil.firefly_check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sails", default="2,3,5,8,12")
    p.add_argument("--seconds", type=float, default=600.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--range-km", type=float, default=5.0)
    p.add_argument("--intensity", type=float, default=1.0, help="W/sr towards each receiver")
    p.add_argument("--period-s", type=float, default=120.0)
    p.add_argument("--request-share", type=float, default=0.25)
    p.add_argument("--drift-ppm", type=float, default=100.0)
    p.add_argument("--frame-rate", type=int, default=10)
    p.add_argument("--latency", choices=("bench", "frame"), default="bench")
    p.add_argument("--false-alarms", type=float, default=CHAIN_FALSE_ALARMS)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    try:
        counts = [int(x) for x in a.sails.split(",") if x.strip()]
    except ValueError:
        print(f"--sails {a.sails!r}: expected numbers separated by commas, e.g. 2,3,5",
              file=sys.stderr)
        return 2
    if not counts or min(counts) < 2 or max(counts) > 254:
        print(f"--sails {a.sails!r}: expected 2 … 254 sails per run", file=sys.stderr)
        return 2
    if not 1 <= a.frame_rate <= 500:
        print(f"--frame-rate {a.frame_rate}: expected 1 … 500 Hz", file=sys.stderr)
        return 2
    rows = []
    for n in counts:
        for drift in (a.drift_ppm, 0.0):
            rows.append(run(Setup(sails=n, seconds=a.seconds, seed=a.seed,
                                  range_km=a.range_km, intensity_w_sr=a.intensity,
                                  period_s=a.period_s, request_share=a.request_share,
                                  drift_ppm=drift, frame_rate_hz=a.frame_rate,
                                  latency=a.latency, false_alarms=a.false_alarms)))
    if a.json:
        print(json.dumps([asdict(r) for r in rows], indent=1))
        return 0
    r0 = rows[0]
    print(f"firefly link: {a.range_km:g} km, {a.intensity:g} W/sr, {a.frame_rate} Hz frames, "
          f"P_d(whole exposure) {r0.p_detect_full:.2f}, latency {a.latency}, "
          f"{a.seconds:g} s, seed {a.seed}; a 4-byte message is {r0.message_s:.1f} s of light")
    head = (f"{'sails':>5} {'drift':>6} {'offered':>8} {'load':>5} {'tx':>5} {'deliv':>5} "
            f"{'msg/s':>7} {'bit/s':>6} {'coll':>6} {'det':>4} {'crc':>4} {'frm':>4} "
            f"{'req':>4} {'ans':>4} {'delay_s':>8}")
    print(head)
    for r in rows:
        print(f"{r.sails:>5} {r.drift_ppm:>5.0f}p {r.offered_msg_s:>8.4f} {r.offered_load:>5.2f} "
              f"{r.transmissions:>5} {r.delivered:>5} {r.throughput_msg_s:>7.4f} "
              f"{r.throughput_bit_s:>6.3f} {r.collision_rate:>6.1%} {r.collisions_detected:>4} "
              f"{r.checksum_failures:>4} {r.framing_errors:>4} {r.requests:>4} {r.answered:>4} "
              f"{r.access_delay_s:>8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
