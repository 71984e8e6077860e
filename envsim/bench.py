"""Benchmarks: ``python -m envsim.bench [physics|render] [--json]``.

``physics`` (the default):

Sail-steps per second on one core with gravity and light force, for 1 sail and for 1000
sails, beside REBOUND (leapfrog, test particles, same dt) run in the same process as the
reference, and the wall time of ``envsim table1`` with its start-up. REBOUND is a
benchmark-only extra (``pip install rebound``); without it the reference is reported absent.

``render [--loop-sails N] [--loop-duration S] [--no-loop]``:

Render (the world's) and on-board processing (the device's) time per frame of every
sensor at its default resolution, then the bench's loop benchmark re-run with every device
on (:func:`hil.bench.loop_figures`, ``devices="all"``): ``N`` sails (10), ``S`` simulated
seconds (30), every process real. Target: ≥ 100× real time for 10 sails.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

# Targets from the physics issue, on the 2-core reference machine.
TARGETS = {"one_sail_steps_per_s": 3e7, "thousand_sails_steps_per_s": 1.2e8, "table1_wall_s": 1.5}


def _best_rate(run: Callable[[], int], repeats: int = 3) -> float:
    """Best of ``repeats``: body-steps per second of one call of ``run``."""
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        steps = run()
        best = max(best, steps / (time.perf_counter() - t0))
    return best


def ours(n_sails: int, n_steps: int, backend: str = "compiled") -> float:
    """Our compiled kernel: sail-steps/s, every sail lit at θ = 35.26° (maximum lift)."""
    from envsim.sim import Simulation

    sim = Simulation(backend=backend)
    for i in range(n_sails):
        sim.add_sail(r_au=1.0 + 1e-4 * i, theta_deg=35.26)
    sim.step(1)  # compile or load from cache outside the timing

    def run() -> int:
        sim.step(n_steps)
        return n_sails * n_steps

    return _best_rate(run)


def rebound_reference(n_particles: int, n_steps: int) -> float | None:
    """REBOUND leapfrog, the sun plus test particles, dt = 1 s: particle-steps/s."""
    try:
        import rebound
    except ImportError:
        return None
    from envsim.constants import PAPER

    sim = rebound.Simulation()
    sim.G = 6.6742e-11
    sim.add(m=1.9891e30)
    for i in range(n_particles):
        r = PAPER.au_m * (1.0 + 1e-4 * i)
        sim.add(m=0.0, x=r, vy=(PAPER.gm_sun_m3_s2 / r) ** 0.5)
    sim.N_active = 1
    sim.integrator = "leapfrog"
    sim.dt = 1.0
    sim.steps(1)

    def run() -> int:
        sim.steps(n_steps)
        return n_particles * n_steps

    return _best_rate(run)


def table1_wall_s() -> float:
    """Wall time of ``envsim table1`` in a fresh process (warm numba cache), best of 3."""
    cmd = [sys.executable, "-m", "envsim.cli", "table1"]
    subprocess.run(cmd, check=True, capture_output=True)  # warms the on-disk cache
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        best = min(best, time.perf_counter() - t0)
    return best


def run_physics(quick: bool = False) -> dict[str, float | str | None]:
    """Every figure of the physics benchmark."""
    from envsim.integrators import resolve_backend

    scale = 10 if quick else 1
    one = ours(1, 10_000_000 // scale)
    many = ours(1000, 20_000 // scale)
    numba_one = ours(1, 10_000_000 // scale, "numba")
    numba_many = ours(1000, 20_000 // scale, "numba")
    ref_one = rebound_reference(1, 3_000_000 // scale)
    ref_many = rebound_reference(1000, 20_000 // scale)
    return {
        "kernel": resolve_backend("compiled"),
        "numba_one_sail_steps_per_s": numba_one,
        "numba_thousand_sails_steps_per_s": numba_many,
        "one_sail_steps_per_s": one,
        "one_sail_ns_per_step": 1e9 / one,
        "thousand_sails_steps_per_s": many,
        "rebound_one_particle_steps_per_s": ref_one,
        "rebound_thousand_particles_steps_per_s": ref_many,
        "ratio_one_vs_rebound": None if ref_one is None else one / ref_one,
        "ratio_thousand_vs_rebound": None if ref_many is None else many / ref_many,
        "table1_wall_s": table1_wall_s(),
    }


def _report(res: dict[str, float | str | None]) -> str:
    def f(key: str, spec: str = ".3g") -> str:
        v = res[key]
        return "absent (pip install rebound)" if v is None else format(v, spec)

    def verdict(key: str, higher_better: bool = True) -> str:
        v = res[key]
        if not isinstance(v, float):
            return ""
        ok = v >= TARGETS[key] if higher_better else v <= TARGETS[key]
        return f"  (target {'≥' if higher_better else '≤'} {TARGETS[key]:.3g}: " + (
            "met)" if ok else "NOT met)"
        )

    return "\n".join(
        [
            f"envsim physics benchmark (one core, gravity + light force, dt = 1 s; "
        f"kernel: {res['kernel']})",
            f"  1 sail:      {f('one_sail_steps_per_s')} sail-steps/s "
            f"({f('one_sail_ns_per_step', '.1f')} ns/step){verdict('one_sail_steps_per_s')}",
            f"  1000 sails:  {f('thousand_sails_steps_per_s')} sail-steps/s"
            f"{verdict('thousand_sails_steps_per_s')}",
            f"  REBOUND leapfrog, 1 test particle:     {f('rebound_one_particle_steps_per_s')} /s"
            f"  → ratio {f('ratio_one_vs_rebound', '.2f')}× (target ≥ 4×)",
            f"  REBOUND leapfrog, 1000 test particles: "
            f"{f('rebound_thousand_particles_steps_per_s')} /s"
            f"  → ratio {f('ratio_thousand_vs_rebound', '.2f')}×",
            f"  the numba kernel beside it: {f('numba_one_sail_steps_per_s')} (1 sail), "
        f"{f('numba_thousand_sails_steps_per_s')} (1000 sails) sail-steps/s",
        f"  envsim table1 wall incl. start-up: {f('table1_wall_s', '.2f')} s"
            f"{verdict('table1_wall_s', higher_better=False)}",
        ]
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m envsim.bench``."""
    p = argparse.ArgumentParser(prog="python -m envsim.bench", description=__doc__)
    p.add_argument("what", nargs="?", default="physics", choices=["physics", "render"])
    p.add_argument("--json", action="store_true")
    p.add_argument("--quick", action="store_true", help="a tenth of the steps (smoke test)")
    p.add_argument("--loop-sails", type=int, default=10,
                   help="render: sails in the loop benchmark with every device on (10)")
    p.add_argument("--loop-duration", type=float, default=30.0,
                   help="render: simulated seconds of that loop benchmark (30)")
    p.add_argument("--no-loop", action="store_true",
                   help="render: per-frame figures only, no loop benchmark")
    args = p.parse_args(argv)
    if args.loop_sails < 1 or args.loop_duration <= 0:
        p.error(f"--loop-sails must be ≥ 1 and --loop-duration > 0; got {args.loop_sails} "
                f"and {args.loop_duration}")
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    if args.what == "render":
        rres = run_render()
        if not args.json:
            print(_render_report(rres), flush=True)
        if not args.no_loop:
            rres["loop_all_devices"] = run_loop_all_devices(args.loop_sails, args.loop_duration,
                                                            progress=not args.json)
        if args.json:
            print(json.dumps(rres, indent=1))
        elif not args.no_loop:
            print(_loop_report(rres["loop_all_devices"]))  # type: ignore[arg-type]
        return 0
    res = run_physics(quick=args.quick)
    print(json.dumps(res, indent=1) if args.json else _report(res))
    return 0


RENDER_TARGET_MS = {"sunsensor": 0.2, "stereo": 2.0}  # render + on-board processing, per frame


def run_render() -> dict[str, object]:
    """Every sensor's frame at its default resolution: render (the world's) and on-board
    processing (the device's), ms, and the bulk link's rates.

    The benchmark measures both sides in one process, as the sensor issue asks, so it is
    the one envsim module that reaches into ``devices`` and the bench's sensor checks
    (lazily, here only).
    """
    import functools

    from devices.stereo_optics import StereoDatasheet, process_camera_frame
    from devices.sunsensor_optics import SunSensorDatasheet, process_sensor_frame
    from envsim.render.stereo import bench_stereo
    from envsim.render.sunsensor import bench_sunsensor
    from hil.optical_check import bench_flashes
    from hil.shutter_check import bench_shutter

    sun = bench_sunsensor(functools.partial(process_sensor_frame,
                                            datasheet=SunSensorDatasheet()))
    stereo = bench_stereo(functools.partial(process_camera_frame, datasheet=StereoDatasheet()))
    shutter = bench_shutter(n_frames=1000)
    shutter.pop("link", None)
    return {"sunsensor_us": sun, "stereo_ms": stereo, "flash_ms": bench_flashes(n_frames=200),
            "shutter": shutter}


def run_loop_all_devices(n_sails: int, duration_s: float,
                         progress: bool = False) -> dict[str, Any]:
    """The bench's loop benchmark with every device on every sail (the sensor issue asks
    it of this benchmark): speed and CPU per frame by process kind."""
    import tempfile
    from pathlib import Path

    from hil.bench import loop_figures

    if progress:
        print(f"  loop benchmark, every device on: {n_sails} sails for {duration_s:g} "
              "simulated s, every process real (starting them takes a while)…", flush=True)
    with tempfile.TemporaryDirectory(prefix="envsim-loop-") as tmp:
        return loop_figures(n_sails, duration_s, Path(tmp), devices="all")


def _loop_report(r: dict[str, Any]) -> str:
    target = r["target"]  # the sensor issue's, for 10 sails (hil.bench.LOOP_TARGETS_ALL)
    verdict = "" if target is None else (
        f" (target ≥ {target:g}×: "
        f"{'met' if r['realtime_factor'] >= target else 'NOT met'})")
    lines = [f"  loop, {r['sails']} sails with {', '.join(r['devices'])}: "
             f"{r['realtime_factor']:.1f}× real time, {r['wall_ms_per_frame']:.1f} ms per "
             f"1-s frame, {r['missed_deadlines']} missed deadlines{verdict}",
             f"    CPU per frame ({r['cpu_cores_used']:.2f} of {os.cpu_count()} cores; others "
             f"on the machine used {r['others_busy']:.0%} of it):"]
    for stage, ms in sorted(r["cpu_ms_per_frame"].items(), key=lambda kv: -kv[1]):
        lines.append(f"      {ms:8.2f} ms  {stage}")
    return "\n".join(lines)


def _render_report(res: dict[str, object]) -> str:
    sun: dict[str, float | None] = res["sunsensor_us"]  # type: ignore[assignment]
    st: dict[str, float | None] = res["stereo_ms"]  # type: ignore[assignment]
    fl: dict[str, float] = res["flash_ms"]  # type: ignore[assignment]
    sh: dict[str, float] = res["shutter"]  # type: ignore[assignment]

    def v(d: dict[str, float | None], key: str, unit: str, scale: float = 1.0) -> str:
        x = d.get(key)
        return "—" if x is None else f"{x * scale:.3g} {unit}"

    total = [st.get(k) for k in ("render_cpu_ms", "process_cpu_ms")]
    roi = [st.get(k) for k in ("render_roi_cpu_ms", "process_roi_cpu_ms")]
    tot = f"{sum(total):.2f} ms" if None not in total else "—"  # type: ignore[arg-type]
    tot_roi = f"{sum(roi):.2f} ms" if None not in roi else "—"  # type: ignore[arg-type]
    return "\n".join([
        "envsim render benchmark (one core; render = the world's, processing = the device's)",
        f"  sun sensor, 32×32 window at 1 AU: render {v(sun, 'render_us', 'µs')} (59° off "
        f"axis: {v(sun, 'render_edge_us', 'µs')}), processing {v(sun, 'process_us', 'µs')};"
        f" target ≤ {RENDER_TARGET_MS['sunsensor'] * 1e3:.0f} µs each",
        f"  stereo camera, 640×480 full frame: render {v(st, 'render_cpu_ms', 'ms')} + "
        f"processing {v(st, 'process_cpu_ms', 'ms')} = {tot} CPU (wall "
        f"{v(st, 'render_ms', 'ms')} + {v(st, 'process_ms', 'ms')}); target ≤ "
        f"{RENDER_TARGET_MS['stereo']:.0f} ms",
        f"  stereo camera, 128×128 tracking window: {tot_roi} CPU",
        f"  sun sensor flash frame ({fl['leds']:.0f} LEDs in view): render "
        f"{fl['render_ms']:.3f} ms, detection {fl['detect_ms']:.3f} ms; glare statistics "
        f"{fl['background_ms']:.1f} ms once per attitude",
        f"  shutter bank, {sh['window_px']:.0f}-px window at {sh['camera_fps']:.0f} frame/s: "
        f"render {sh['render_ms_per_frame']:.3f} ms, decode {sh['decode_ms_per_frame']:.3f} "
        f"ms per frame ({sh['realtime_factor_render_decode']:.2f}× real time); bit-level "
        f"channel {sh['realtime_factor_bit_level']:.0f}× real time",
    ])


if __name__ == "__main__":
    from envsim.cli import pipe_safe

    sys.exit(pipe_safe(main))
