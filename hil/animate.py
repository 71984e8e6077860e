"""An animation of a run: the sails, the ball and the sun, drawn frame by frame with OpenCV.

:func:`animate` writes an MP4 (``cv2.VideoWriter``, fourcc ``mp4v``). Where no encoder
opens it writes an animated GIF (Pillow) instead, and where that fails too a folder of PNG
frames; it says on the progress stream which it wrote.

What a frame shows, in the paper's spirit (its Java 3D views of a sail beside the ball):

- left, the local view: every body relative to the reference (the first ball, else the
  bodies' centroid) in the reference's local frame, along-track t̂ to the right and the
  radial ŝ up, so the Sun is below and its light comes up the picture; each sail as a
  plate (not to scale) with its normal turned away from the sun drawn as an arrow, and a
  trail of where it has been; one scale for the whole video, with a scale bar;
- LEDs: a glow around a sail while its LED array is lit (its LED_Cmd frames: ON with a
  pattern until the next command, PULSE for Duration_us), and a ring around a sail whose
  sun sensor reported a flash (SUN_Flash) since the previous frame, with a dashed line to
  the nearest lit sail;
- right, the heliocentric view (x–y, AU) and per sail θ, place against the ball and speed
  difference; the sim time on top.

Long runs are sampled: at most ``max_frames`` telemetry ticks, evenly spread, so a run of
any length gives a video of at most ``max_frames / fps`` seconds.
"""

from __future__ import annotations

import math
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from hil.report import (
    ID_LED_CMD,
    ID_SUN_FLASH,
    NS_PER_S,
    ReportError,
    RunData,
    _decoder,
    load_run,
)

__all__ = ["HEIGHT", "WIDTH", "animate", "frame_indices", "render_frames"]

WIDTH, HEIGHT = 1280, 720
MAIN_W = 880
BG = (28, 18, 10)  # BGR: deep blue-black space
SUN = (40, 200, 255)
TEXT = (235, 235, 235)
DIM = (150, 150, 150)
PALETTE = [(255, 170, 60), (60, 120, 255), (90, 220, 90), (220, 90, 220), (60, 220, 230),
           (230, 230, 90), (120, 120, 255), (200, 160, 255), (140, 230, 180), (90, 170, 255)]


def frame_indices(n_ticks: int, max_frames: int) -> np.ndarray:
    """Which ticks become video frames: all of them, or ``max_frames`` evenly spread, the
    first and the last always included."""
    if max_frames < 1:
        raise ValueError(f"max_frames must be at least 1, got {max_frames}")
    if n_ticks <= max_frames:
        return np.arange(n_ticks)
    if max_frames == 1:
        return np.asarray([n_ticks - 1])
    return np.round(np.linspace(0, n_ticks - 1, max_frames)).astype(np.int64)


@dataclass
class _Leds:
    """Lit intervals (sim ns) of each sail's LED array, and its sun sensor's flash reports."""

    lit: dict[str, list[tuple[int, int]]]
    seen: dict[str, np.ndarray]

    def lit_between(self, sail: str, t0: int, t1: int) -> bool:
        return any(a <= t1 and b > t0 for a, b in self.lit.get(sail, ()))

    def seen_between(self, sail: str, t0: int, t1: int) -> int:
        s = self.seen.get(sail)
        if s is None or not len(s):
            return 0
        return int(np.searchsorted(s, t1, side="right") - np.searchsorted(s, t0, side="right"))


def _led_activity(rd: RunData) -> _Leds:
    decode = _decoder()
    end = int(rd.ticks_ns[-1]) + rd.frame_ns if len(rd.ticks_ns) else 0
    lit: dict[str, list[tuple[int, int]]] = {}
    seen: dict[str, np.ndarray] = {}
    for sail, frames in rd.frames.items():
        on_since: int | None = None
        spans: list[tuple[int, int]] = []
        flashes = []
        for f in frames:
            if f.is_error:
                continue
            if f.arbitration_id == ID_SUN_FLASH:
                flashes.append(f.t_ns)
            elif f.arbitration_id == ID_LED_CMD:
                d = decode(f.arbitration_id, f.data)
                if d is None:
                    continue
                if on_since is not None:  # any command ends what was lit before it
                    spans.append((on_since, f.t_ns))
                    on_since = None
                mode, pattern = int(d.get("Mode", 0)), int(d.get("Pattern", 0))
                pct = float(d.get("Intensity_pct", 0.0))
                if mode == 1 and pattern and pct > 0:
                    on_since = f.t_ns
                elif mode == 2 and pattern and pct > 0:
                    spans.append((f.t_ns, f.t_ns + int(d.get("Duration_us", 0)) * 1000 + 1))
        if on_since is not None:
            spans.append((on_since, end))
        lit[sail] = spans
        seen[sail] = np.asarray(sorted(flashes), dtype=np.int64)
    return _Leds(lit, seen)


def _local_axes(p: np.ndarray) -> np.ndarray:
    """Rows ŝ, t̂, ĥ of the local frame at heliocentric position ``p`` (m)."""
    s = p / np.linalg.norm(p)
    t = np.array([-p[1], p[0], 0.0])
    nt = np.linalg.norm(t)
    t = t / nt if nt > 0 else np.array([0.0, 1.0, 0.0])
    return np.vstack([s, t, np.cross(s, t)])


class _Scene:
    def __init__(self, rd: RunData, idx: np.ndarray) -> None:
        self.rd = rd
        self.idx = idx
        self.ticks = rd.ticks_ns[idx]
        self.names = list(rd.bodies)
        self.sails = [s for s in rd.sail_names if s in rd.bodies]
        self.balls = [b for b in rd.ball_names if b in rd.bodies]
        self.others = [n for n in self.names if n not in self.sails and n not in self.balls]
        colour_order = self.sails + self.others
        self.colour = {n: PALETTE[i % len(PALETTE)] for i, n in enumerate(colour_order)}
        # every body's row at every video frame (its last row at or before that tick)
        self.rows: dict[str, np.ndarray] = {}
        for n, c in rd.bodies.items():
            r = np.searchsorted(c["sim_time_ns"], self.ticks, side="right") - 1
            self.rows[n] = np.clip(r, 0, len(c["sim_time_ns"]) - 1)
        self.pos = {n: np.column_stack([c["x_m"], c["y_m"], c["z_m"]])[self.rows[n]]
                    for n, c in rd.bodies.items()}
        self.ref = self.balls[0] if self.balls else None
        ref_pos = self.pos[self.ref] if self.ref else np.mean(
            np.stack(list(self.pos.values())), axis=0)
        self.ref_pos = ref_pos
        # positions in the reference's local frame (along t̂, along ŝ), per body, per frame
        axes = np.stack([_local_axes(p) for p in ref_pos])
        self.local = {n: np.einsum("kij,kj->ki", axes, self.pos[n] - ref_pos)
                      for n in self.names}
        ext = max((float(np.max(np.abs(v[:, :2]))) for v in self.local.values()), default=0.0)
        self.extent_m = max(ext * 1.15, 50.0)
        self.scale = (min(MAIN_W, HEIGHT) / 2 - 70) / self.extent_m  # px per m
        self.centre = (MAIN_W // 2, HEIGHT // 2 - 10)
        self.leds = _led_activity(rd)
        self.r_au = _au(rd)

    def px(self, name: str, k: int) -> tuple[int, int]:
        s, t = self.local[name][k, 0], self.local[name][k, 1]
        return (round(self.centre[0] + t * self.scale), round(self.centre[1] - s * self.scale))

    def value(self, name: str, col: str, k: int) -> float:
        return float(self.rd.bodies[name][col][self.rows[name][k]])


def _au(rd: RunData) -> float:
    from envsim.constants import get_constants

    return float(get_constants(str(rd.scenario.get("run", {}).get("constants", "paper"))).au_m)


def _scale_bar(img: Any, cv2: Any, scale_px_m: float) -> None:
    target = 160 / scale_px_m
    mag = 10 ** math.floor(math.log10(target))
    length = next(m * mag for m in (5, 2, 1) if m * mag <= target)
    px = round(length * scale_px_m)
    x0, y0 = 30, HEIGHT - 30
    cv2.line(img, (x0, y0), (x0 + px, y0), TEXT, 2)
    for x in (x0, x0 + px):
        cv2.line(img, (x, y0 - 6), (x, y0 + 6), TEXT, 2)
    label = f"{length / 1000:g} km" if length >= 1000 else f"{length:g} m"
    cv2.putText(img, label, (x0, y0 - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, TEXT, 1, cv2.LINE_AA)


def _dashed(img: Any, cv2: Any, a: tuple[int, int], b: tuple[int, int], colour: Any) -> None:
    d = math.dist(a, b)
    n = max(int(d // 12), 1)
    for i in range(0, n, 2):
        p = (int(a[0] + (b[0] - a[0]) * i / n), int(a[1] + (b[1] - a[1]) * i / n))
        q = (int(a[0] + (b[0] - a[0]) * min(i + 1, n) / n),
             int(a[1] + (b[1] - a[1]) * min(i + 1, n) / n))
        cv2.line(img, p, q, colour, 1, cv2.LINE_AA)


def _draw(sc: _Scene, k: int, cv2: Any) -> np.ndarray:
    img = np.empty((HEIGHT, WIDTH, 3), np.uint8)
    img[:] = BG
    font = cv2.FONT_HERSHEY_SIMPLEX
    aa = cv2.LINE_AA
    # The Sun, far below the local view: its limb and the light coming up.
    cv2.circle(img, (MAIN_W // 2, HEIGHT + 330), 400, SUN, -1, aa)
    for x in range(80, MAIN_W - 40, 110):
        cv2.arrowedLine(img, (x, HEIGHT - 60), (x, HEIGHT - 110), (60, 150, 200), 1, aa,
                        tipLength=0.3)
    cv2.putText(img, "sunlight", (MAIN_W - 120, HEIGHT - 45), font, 0.5, (20, 60, 90), 1, aa)
    cv2.line(img, (MAIN_W, 0), (MAIN_W, HEIGHT), (80, 80, 80), 1)
    # axes of the local view
    cx, cy = sc.centre
    cv2.line(img, (30, cy), (MAIN_W - 30, cy), (70, 60, 50), 1)
    cv2.line(img, (cx, 40), (cx, HEIGHT - 130), (70, 60, 50), 1)
    cv2.putText(img, "along-track ->", (MAIN_W - 150, cy - 8), font, 0.45, DIM, 1, aa)
    cv2.putText(img, "away from Sun", (cx + 6, 52), font, 0.45, DIM, 1, aa)
    _scale_bar(img, cv2, sc.scale)
    # trails
    for n in sc.names:
        if k > 0:
            pts = np.asarray([sc.px(n, j) for j in range(0, k + 1)], np.int32)
            col = sc.colour.get(n, (120, 120, 120))
            cv2.polylines(img, [pts], False, tuple(int(c * 0.55) for c in col), 1, aa)
    t1 = int(sc.ticks[k])
    t0 = int(sc.ticks[k - 1]) if k > 0 else t1 - sc.rd.frame_ns
    overlay = img.copy()
    lit_now = [s for s in sc.sails if sc.leds.lit_between(s, t0, t1)]
    for s in lit_now:
        cv2.circle(overlay, sc.px(s, k), 30, (120, 255, 255), -1, aa)
    img = cv2.addWeighted(overlay, 0.45, img, 0.55, 0)
    # balls: lit on the Sun's side (below)
    for b in sc.balls:
        p = sc.px(b, k)
        cv2.circle(img, p, 14, (70, 70, 70), -1, aa)
        cv2.ellipse(img, p, (14, 14), 0, 0, 180, (200, 200, 200), -1, aa)
        cv2.putText(img, b, (p[0] + 18, p[1] + 5), font, 0.5, (200, 200, 200), 1, aa)
    # sails: plate and normal
    for s in sc.sails:
        p, col = sc.px(s, k), sc.colour[s]
        ns, nt = sc.value(s, "n_s", k), sc.value(s, "n_t", k)
        if ns < 0:  # the normal turned away from the sun
            ns, nt = -ns, -nt
        norm = math.hypot(ns, nt) or 1.0
        ux, uy = nt / norm, -ns / norm  # screen: x along t̂, y down = −ŝ
        half = 22
        end_a = (int(p[0] - uy * half), int(p[1] + ux * half))
        end_b = (int(p[0] + uy * half), int(p[1] - ux * half))
        cv2.line(img, end_a, end_b, col, 4, aa)
        cv2.arrowedLine(img, p, (int(p[0] + ux * 42), int(p[1] + uy * 42)), TEXT, 1, aa,
                        tipLength=0.25)
        cv2.putText(img, s, (p[0] + 26, p[1] - 14), font, 0.5, col, 1, aa)
        if s in lit_now:
            cv2.putText(img, "LED", (p[0] - 14, p[1] + 44), font, 0.45, (120, 255, 255), 1, aa)
        n_seen = sc.leds.seen_between(s, t0, t1)
        if n_seen:
            cv2.circle(img, p, 36, (255, 255, 120), 2, aa)
            cv2.putText(img, f"{n_seen} flash{'es' if n_seen > 1 else ''} seen",
                        (p[0] - 50, p[1] - 44), font, 0.45, (255, 255, 120), 1, aa)
            emitters = [o for o in lit_now if o != s]
            if emitters:
                o = min(emitters, key=lambda o: math.dist(sc.px(o, k), p))
                _dashed(img, cv2, p, sc.px(o, k), (255, 255, 120))
    for n in sc.others:
        cv2.circle(img, sc.px(n, k), 6, sc.colour[n], -1, aa)
    # text: time and the figures of each sail
    secs = t1 / NS_PER_S
    hms = f"{int(secs // 3600):02d}:{int(secs % 3600 // 60):02d}:{secs % 60:06.3f}"
    cv2.putText(img, f"sim time {secs:,.3f} s  ({hms})", (20, 32), font, 0.75, TEXT, 2, aa)
    cv2.putText(img, f"frame {k + 1}/{len(sc.ticks)}  tick {int(sc.idx[k]) + 1}", (20, 58),
                font, 0.45, DIM, 1, aa)
    ref = sc.ref or "centroid"
    cv2.putText(img, f"relative to {ref}; sails not to scale", (20, 80), font, 0.45, DIM, 1, aa)
    # heliocentric inset
    ix, iy, ir = MAIN_W + (WIDTH - MAIN_W) // 2, 170, 120
    cv2.putText(img, "heliocentric x-y", (MAIN_W + 20, 30), font, 0.55, TEXT, 1, aa)
    cv2.circle(img, (ix, iy), 12, SUN, -1, aa)
    r_ref = float(np.linalg.norm(sc.ref_pos[k])) or 1.0
    cv2.circle(img, (ix, iy), ir, (90, 90, 90), 1, aa)
    cv2.putText(img, f"r = {r_ref / sc.r_au:.4f} AU", (ix - 60, iy + ir + 22), font, 0.45, DIM,
                1, aa)
    ang = [math.atan2(p[1], p[0]) for p in sc.ref_pos[: k + 1]]
    arc = np.asarray([(ix + ir * math.cos(a), iy - ir * math.sin(a)) for a in ang], np.int32)
    cv2.polylines(img, [arc], False, (200, 200, 200), 2, aa)
    cv2.circle(img, tuple(int(v) for v in arc[-1]), 6, (200, 200, 200), -1, aa)
    y = 350
    for s in sc.sails:
        col = sc.colour[s]
        theta = sc.value(s, "theta_deg", k)
        cv2.putText(img, f"{s}", (MAIN_W + 20, y), font, 0.55, col, 1, aa)
        cv2.putText(img, f"theta {theta:+8.3f} deg", (MAIN_W + 20, y + 22), font, 0.5, TEXT,
                    1, aa)
        if sc.ref:
            rel = sc.local[s][k]
            cv2.putText(img, f"along {rel[1]:+11.2f} m  radial {rel[0]:+9.2f} m",
                        (MAIN_W + 20, y + 44), font, 0.45, TEXT, 1, aa)
            vs = _speed(sc, s, k) - _speed(sc, sc.ref, k)
            cv2.putText(img, f"speed - {sc.ref}: {vs:+.5f} m/s", (MAIN_W + 20, y + 64), font,
                        0.45, TEXT, 1, aa)
        y += 90
        if y > HEIGHT - 40:
            break
    return img


def _speed(sc: _Scene, name: str, k: int) -> float:
    c, r = sc.rd.bodies[name], sc.rows[name][k]
    return float(math.sqrt(c["vx_m_s"][r] ** 2 + c["vy_m_s"][r] ** 2 + c["vz_m_s"][r] ** 2))


def render_frames(rd: RunData, max_frames: int = 600) -> tuple[int, Callable[[int], np.ndarray]]:
    """How many frames a run's video has and a function drawing frame k (BGR, HxWx3)."""
    import cv2

    if not len(rd.ticks_ns):
        raise ReportError(f"{rd.run_dir / 'telemetry.csv'}: no rows, nothing to animate")
    idx = frame_indices(len(rd.ticks_ns), max_frames)
    sc = _Scene(rd, idx)
    return len(idx), lambda k: _draw(sc, k, cv2)


def _progress(stream: IO[str], k: int, n: int) -> None:
    step = max(n // 10, 1)
    if k % step == 0 or k == n:
        print(f"hil animate: frame {k}/{n}", file=stream, flush=True)


def animate(run_dir: Path, out: Path | None = None, *, max_frames: int = 600, fps: int = 30,
            progress: IO[str] | None = None, data: RunData | None = None,
            writer: Callable[..., Any] | None = None) -> Path:
    """Write the run's animation and return its path (MP4, else GIF, else a PNG folder).

    ``out`` defaults to ``RUN_DIR/report/animation.mp4``; one ending in ``.gif`` asks for
    an animated GIF; a fallback keeps its stem with ``.gif`` or ``_frames/``. One frame per
    telemetry tick, at most ``max_frames`` (evenly sampled), ``fps`` frames per second;
    the last frame is also written as ``<stem>_poster.png``. ``writer`` replaces
    ``cv2.VideoWriter`` (tests).

    :raises ReportError: the run folder is missing or corrupt (the file is named).
    """
    import cv2

    stream = sys.stderr if progress is None else progress
    run_dir = Path(run_dir)
    rd = data if data is not None else load_run(run_dir)
    out = Path(out) if out is not None else run_dir / "report" / "animation.mp4"
    out.parent.mkdir(parents=True, exist_ok=True)
    n, draw = render_frames(rd, max_frames)
    poster = out.with_name(out.stem + "_poster.png")
    make = writer if writer is not None else cv2.VideoWriter
    mp4 = out.with_suffix(".mp4")
    last = None
    if out.suffix.lower() == ".gif":  # asked for by name: no video encoder tried
        result, _, last = _fallback(out, n, draw, fps, stream)
        what = "animated GIF"
    elif (vw := make(str(mp4), cv2.VideoWriter.fourcc(*"mp4v"), float(fps),
                     (WIDTH, HEIGHT))).isOpened():
        try:
            for k in range(n):
                last = draw(k)
                vw.write(last)
                _progress(stream, k + 1, n)
        finally:
            vw.release()
        result, what = mp4, "MP4 (mp4v)"
    else:
        vw.release()
        mp4.unlink(missing_ok=True)
        result, what, last = _fallback(out, n, draw, fps, stream)
    if last is not None:
        cv2.imwrite(str(poster), last)
    print(f"hil animate: wrote {what}, {n} frames at {fps} fps: {result}", file=stream,
          flush=True)
    return result


def _fallback(out: Path, n: int, draw: Callable[[int], np.ndarray], fps: int,
              stream: IO[str]) -> tuple[Path, str, np.ndarray | None]:
    import cv2

    last = None
    try:
        from PIL import Image

        have_pil = True
    except ImportError:
        have_pil = False
    if have_pil:
        gif = out.with_suffix(".gif")
        frames = []
        for k in range(n):
            last = draw(k)
            small = cv2.resize(last, (WIDTH // 2, HEIGHT // 2), interpolation=cv2.INTER_AREA)
            frames.append(Image.fromarray(small[:, :, ::-1]).quantize(colors=128))
            _progress(stream, k + 1, n)
        frames[0].save(gif, save_all=True, append_images=frames[1:],
                       duration=max(1, round(1000 / fps)), loop=0, optimize=False,
                       disposal=1)
        return gif, "animated GIF (no video encoder opened)", last
    folder = out.with_name(out.stem + "_frames")
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir()
    for k in range(n):
        last = draw(k)
        cv2.imwrite(str(folder / f"frame_{k:05d}.png"), last)
        _progress(stream, k + 1, n)
    return folder, "PNG frames (no video encoder or Pillow)", last
