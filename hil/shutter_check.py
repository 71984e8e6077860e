"""The shutter link's budget and benchmark: renderer and on-board decoder side by side.

``python -m hil.shutter_check link [--json]`` prints, per distance, the shutter pitch on
the receive camera, the channel model's SNR and line-bit error rate, the error rate of the
same frames rendered and decoded on board (raw line bits before FEC, counted against what
was sent), and the net throughput (payload bytes in frames that passed their CRC-32, per
second of light-link time), modelled and measured.

``python -m hil.shutter_check bench [--json]`` times the renderer and the decoder per
camera frame (:func:`bench_shutter`), with a short link table.

Each distance renders a transfer of ``--frames`` full optical frames (8192 bytes each at
64 shutters) with the sender's clock 60 ppm fast and the receiver's 40 ppm slow, from a
random slot phase, so the decoder recovers the slot clock from the data as on a sail.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from devices.shutter_link import (
    Coding,
    LinkConfig,
    OpticalReceiver,
    ReceiverConfig,
    body_line_bits,
    decode_slot_bits,
    encode_transfer,
    frame_payload_bytes,
    net_efficiency,
)
from envsim.render.shutter import (
    PatternSegment,
    ReceiveCamera,
    ShutterBankParams,
    ShutterView,
    default_receive_camera,
    open_fractions,
    render_shutter_frames,
    shutter_channel,
    shutter_footprints,
    window_px_for,
)

__all__ = ["LinkRow", "bench_shutter", "link_budget", "main", "modelled_frame_success"]

DEFAULT_DISTANCES_M = (500.0, 1000.0, 2000.0, 3000.0, 3500.0, 4000.0, 4200.0, 4350.0, 4500.0,
                       5000.0)
SENDER_PPM = 60.0
RECEIVER_PPM = -40.0
BURST_FRAMES = 2500


@dataclass(frozen=True)
class LinkRow:
    """One distance of the link budget (rates in bit/s, error rates per line bit)."""

    distance_m: float
    pitch_px: float
    window_px: int
    snr_db: float
    ber_model: float
    ber_measured: float
    bit_errors: int
    bits_counted: int
    frames_ok: int
    frames_sent: int
    net_bit_s_model: float
    net_bit_s_measured: float
    saturated: bool


def modelled_frame_success(p_bit: float, payload_len: int) -> float:
    """Probability that a frame passes: every SECDED codeword of its body (header, payload,
    CRC-32) has at most one error, errors independent with probability ``p_bit``."""
    codewords = -(-(16 + payload_len + 4) // 8)
    q = 1.0 - p_bit
    p_cw = q**72 + 72 * p_bit * q**71
    return float(p_cw**codewords)


def _measure(view: ShutterView, bank: ShutterBankParams, cam: ReceiveCamera, cfg: LinkConfig,
             frames_sent: int, rng: np.random.Generator) -> tuple[int, int, int, float]:
    """Render and decode ``frames_sent`` full frames: (bit errors, bits counted, frames
    that passed, air time in s)."""
    payload = frame_payload_bytes(cfg.shutters)
    data = rng.integers(0, 256, size=payload * frames_sent, dtype=np.uint8).tobytes()
    frames = encode_transfer(data, 1, cfg)
    n = cfg.shutters
    lead = int(rng.integers(5, 40))
    slots = np.concatenate([np.zeros((lead, n), np.uint8), *frames, np.zeros((8, n), np.uint8)])
    slot_ps = round(1e12 / cfg.toggle_rate_hz / (1 + SENDER_PPM * 1e-6))
    frame_ps = round(cam.frame_period_ps / (1 + RECEIVER_PPM * 1e-6))
    slot0_ns = 1_000_000 + int(rng.integers(0, slot_ps // 1000))
    seg = PatternSegment(slot0_ns, slot_ps, slots)
    starts = np.cumsum([lead] + [f.shape[0] for f in frames])[:-1]
    fp = shutter_footprints(view, bank, cam)
    rx = OpticalReceiver(ReceiverConfig(cfg, cam.frame_rate_hz, cam.params.exposure_s,
                                        diagnostic_payload_len=payload))
    total = int((slots.shape[0] * slot_ps + (slot0_ns - 1_000_000) * 1000) // frame_ps)
    results = []
    for s in range(0, total, BURST_FRAMES):
        k = min(BURST_FRAMES, total - s)
        frac = open_fractions([seg], 1_000_000 + s * frame_ps // 1000, k, frame_ps,
                              cam.exposure_ns, n)
        results += rx.push_frames(render_shutter_frames(fp, frac, cam, rng).images)
    results += rx.finish()
    errors = counted = 0
    # Match each decoded frame to the sent frame that starts nearest (camera-frame units).
    frame_of_slot = slot_ps / frame_ps
    sent_at = (slot0_ns - 1_000_000) * 1000 / frame_ps + starts * frame_of_slot
    for r in results:
        i = int(np.argmin(np.abs(sent_at - r.start)))
        if abs(sent_at[i] - r.start) > 2 * frame_of_slot:
            continue
        sent = body_line_bits(frames[i], cfg)
        m = min(sent.shape[0], r.decisions.shape[0])
        errors += int((sent[:m] != r.decisions[:m]).sum())
        counted += sent[:m].size
    air_s = sum(f.shape[0] for f in frames) / cfg.toggle_rate_hz
    return errors, counted, rx.stats.frames_ok, air_s


def link_budget(distances_m: Sequence[float] = DEFAULT_DISTANCES_M, frames: int = 2,
                view_angle_deg: float = 20.0, coding: Coding = Coding.NRZ,
                shutters: int = 64, toggle_rate_hz: int = 10_000, seed: int = 1
                ) -> list[LinkRow]:
    """The link table: model and rendered-and-decoded frames at each distance."""
    cfg = LinkConfig(toggle_rate_hz, shutters, coding)
    bank = ShutterBankParams()
    rng = np.random.default_rng(seed)
    payload = frame_payload_bytes(shutters)
    rows = []
    for d in distances_m:
        view = ShutterView(distance_m=float(d), view_angle_deg=view_angle_deg)
        cam = default_receive_camera(window_px_for(view, bank, 36_000.0))
        ch = shutter_channel(view, bank, cam, shutters)
        p = ch.ber(manchester=coding is Coding.MANCHESTER)
        errors, counted, ok, air_s = _measure(view, bank, cam, cfg, frames, rng)
        rate = cfg.raw_bit_rate * net_efficiency(cfg)
        rows.append(LinkRow(
            distance_m=float(d), pitch_px=round(ch.pitch_px[0], 3),
            window_px=cam.params.width_px, snr_db=round(ch.snr_db, 2), ber_model=p,
            ber_measured=errors / counted if counted else math.nan, bit_errors=errors,
            bits_counted=counted, frames_ok=ok, frames_sent=frames,
            net_bit_s_model=rate * modelled_frame_success(p, payload),
            net_bit_s_measured=8 * payload * ok / air_s, saturated=ch.saturated,
        ))
    return rows


def bench_shutter(n_frames: int = 3000, distances_m: Sequence[float] = (1000.0, 4300.0),
                  seed: int = 2) -> dict[str, object]:
    """ms per rendered frame and per decoded frame (1 km, 64 shutters, NRZ at 10 kHz, 25 kHz
    camera), the bit-level path's ms per slot, the real-time factors, and a short link
    table."""
    cfg = LinkConfig(10_000, 64, Coding.NRZ)
    bank = ShutterBankParams()
    view = ShutterView(distance_m=1000.0, view_angle_deg=20.0)
    cam = default_receive_camera(window_px_for(view, bank, 36_000.0))
    rng = np.random.default_rng(seed)
    data = rng.integers(0, 256, size=frame_payload_bytes(64), dtype=np.uint8).tobytes()
    slots = np.concatenate([np.zeros((10, 64), np.uint8), *encode_transfer(data, 1, cfg)])
    seg = PatternSegment(1_000_000, round(1e12 / cfg.toggle_rate_hz), slots)
    shutter_footprints(view, bank, cam)  # warm the compiled kernels
    t0 = time.perf_counter()
    fp = shutter_footprints(view, bank, cam)
    t1 = time.perf_counter()
    frac = open_fractions([seg], 1_000_000, n_frames, cam.frame_period_ps, cam.exposure_ns)
    render_shutter_frames(fp, frac[:16], cam, rng)  # warm the compiled kernels
    t2 = time.perf_counter()
    images = render_shutter_frames(fp, frac, cam, rng).images
    t3 = time.perf_counter()
    rx = OpticalReceiver(ReceiverConfig(cfg, cam.frame_rate_hz, cam.params.exposure_s))
    rx.push_frames(images[:16])
    rx = OpticalReceiver(ReceiverConfig(cfg, cam.frame_rate_hz, cam.params.exposure_s))
    t4 = time.perf_counter()
    rx.push_frames(images)
    rx.finish()
    t5 = time.perf_counter()
    # The bit-level channel (full-rate runs): slot decisions straight into the deframer.
    bits = np.concatenate([slots] * 4)
    t6 = time.perf_counter()
    decode_slot_bits(bits, cfg)
    t7 = time.perf_counter()
    return {
        "window_px": cam.params.width_px,
        "camera_fps": cam.frame_rate_hz,
        "footprints_ms": 1e3 * (t1 - t0),
        "render_ms_per_frame": 1e3 * (t3 - t2) / n_frames,
        "decode_ms_per_frame": 1e3 * (t5 - t4) / n_frames,
        "realtime_factor_render_decode": (1.0 / cam.frame_rate_hz) / ((t5 - t4 + t3 - t2)
                                                                       / n_frames),
        "bit_level_decode_ms_per_slot": 1e3 * (t7 - t6) / bits.shape[0],
        "realtime_factor_bit_level": (bits.shape[0] / cfg.toggle_rate_hz) / (t7 - t6),
        "link": [asdict(r) for r in link_budget(distances_m, frames=1, seed=seed)],
    }


def _table(rows: list[LinkRow]) -> str:
    head = (f"{'distance_m':>10} {'pitch_px':>8} {'snr_dB':>7} {'BER_model':>10} "
            f"{'BER_meas':>10} {'errors/bits':>15} {'frames':>7} {'net_kb/s_mod':>12} "
            f"{'net_kb/s_meas':>13}")
    lines = [head]
    for r in rows:
        lines.append(
            f"{r.distance_m:>10.0f} {r.pitch_px:>8.2f} {r.snr_db:>7.1f} {r.ber_model:>10.2e} "
            f"{r.ber_measured:>10.2e} {f'{r.bit_errors}/{r.bits_counted}':>15} "
            f"{f'{r.frames_ok}/{r.frames_sent}':>7} {r.net_bit_s_model / 1e3:>12.1f} "
            f"{r.net_bit_s_measured / 1e3:>13.1f}" + ("  saturated" if r.saturated else ""))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.shutter_check {link,bench} [--json] ...``."""
    ap = argparse.ArgumentParser(prog="python -m hil.shutter_check", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    link = sub.add_parser("link", help="throughput and bit error rate against distance")
    link.add_argument("--json", action="store_true", help="print JSON instead of a table")
    link.add_argument("--distances", default=",".join(f"{d:g}" for d in DEFAULT_DISTANCES_M),
                      help="comma-separated distances in metres")
    link.add_argument("--frames", type=int, default=2, help="full optical frames per distance")
    link.add_argument("--view-angle", type=float, default=20.0, help="degrees off the normal")
    link.add_argument("--coding", choices=("nrz", "manchester"), default="nrz")
    link.add_argument("--seed", type=int, default=1)
    bench = sub.add_parser("bench", help="render and decode time per camera frame")
    bench.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.cmd == "link":
        try:
            distances = [float(x) for x in args.distances.split(",") if x.strip()]
        except ValueError:
            ap.error(f"--distances {args.distances!r}: expected numbers like 500,1000,2000")
        if not distances or min(distances) <= 0 or args.frames < 1:
            ap.error("--distances must be > 0 and --frames ≥ 1")
        rows = link_budget(distances, frames=args.frames, view_angle_deg=args.view_angle,
                           coding=Coding.MANCHESTER if args.coding == "manchester" else
                           Coding.NRZ, seed=args.seed)
        if args.json:
            print(json.dumps([asdict(r) for r in rows], indent=1))
        else:
            print(_table(rows))
        return 0
    result = bench_shutter()
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        for k, v in result.items():
            if k != "link":
                print(f"{k:>32}: {v:.4g}" if isinstance(v, float) else f"{k:>32}: {v}")
        link_rows = result["link"]
        assert isinstance(link_rows, list)
        print(_table([LinkRow(**r) for r in link_rows]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
