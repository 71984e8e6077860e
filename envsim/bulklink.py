"""The shutter bank's light link in the world: senders' patterns in, receivers' samples out.

Each sail with a shutter node publishes its optical frames as ShutterPattern messages ahead
of time (``act/<sail>/shutter``); the world keeps them, per sender, until their slots have
passed. Once a frame's effects are all in, the world gives every other sail with a shutter
node what its high-speed receive camera saw of each sending box during the frame that just
ended, as ShutterSamples (the sample-level channel model of :mod:`envsim.render.shutter`:
per-shutter photometry with the noise of that geometry's SNR) on ``sense/<sail>/shutter``.

The geometry is the world's: distance between the sails, the angle between the sending box's
face (the sail's front, body +e3) and the line of sight, the sun's incidence on the box and
the sunlight at the sender. A box seen more than 85° off its face, or in its own shadow
(the sun behind its face), shows nothing: the receiver gets no samples and its transfer
fails as OPTICAL_LOSS. The receive camera is taken as pointed at the sender (pointing it is
the messenger's job, not modelled), at its nominal 25 000 frame/s; its frames are on the
world's time grid (the receiver recovers the slot clock from the data). A camera looks at
one box: with two senders in the same frame, each gives its own samples.

Pure: :class:`ShutterLink` holds the patterns and renders; :mod:`envsim.world` feeds it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from envsim.messages_shutter import ShutterPattern, ShutterSamples
from envsim.render.shutter import (
    PatternSegment,
    ShutterBankParams,
    ShutterView,
    channel_samples,
    default_receive_camera,
    open_fractions,
    shutter_channel,
    window_px_for,
)

MAX_VIEW_ANGLE_DEG = 85.0
RECEIVE_FOCAL_PX = 36_000.0  # default_receive_camera's
MARGIN_FRAMES = 8  # camera frames before a pattern's first slot and after its last


@dataclass(frozen=True)
class _Segment:
    seg: PatternSegment
    shutters: int
    end_ns: int


class ShutterLink:
    """Every sender's patterns, and what each receiver's camera sees of them."""

    def __init__(self, n_sails: int, seed: int, bank: ShutterBankParams | None = None) -> None:
        self.bank = bank or ShutterBankParams()
        self.segments: list[list[_Segment]] = [[] for _ in range(n_sails)]
        self.rngs = [np.random.default_rng([seed, i, 3]) for i in range(n_sails)]
        self.samples_sent = 0  # camera frames delivered, all receivers
        self.unseen = 0  # (sender, receiver, frame) triples with the box out of sight

    def add(self, i: int, msg: ShutterPattern) -> None:
        """A pattern of sender ``i``; one without slots closes every shutter from its time
        on (what was queued after that is dropped, what runs through it is cut)."""
        segs = self.segments[i]
        t = msg.sim_time_ns
        if msg.n_slots == 0:
            kept = []
            for s in segs:
                if s.seg.slot0_ns >= t:
                    continue
                if s.end_ns > t:
                    m = (t - s.seg.slot0_ns) * 1000 // s.seg.slot_period_ps
                    cut = PatternSegment(s.seg.slot0_ns, s.seg.slot_period_ps, s.seg.slots[:m])
                    s = _Segment(cut, s.shutters, t)
                kept.append(s)
            self.segments[i] = kept
            return
        segs.append(_Segment(PatternSegment(t, msg.slot_period_ps, msg.slots()), msg.shutters,
                             msg.end_ns))

    def prune(self, before_ns: int) -> None:
        """Forget patterns whose last slot ended before ``before_ns``."""
        for i, segs in enumerate(self.segments):
            self.segments[i] = [s for s in segs if s.end_ns >= before_ns]

    def active(self, t0_ns: int, t1_ns: int) -> list[int]:
        """Senders with a slot in [t0, t1)."""
        return [i for i, segs in enumerate(self.segments)
                if any(s.seg.slot0_ns < t1_ns and s.end_ns > t0_ns for s in segs)]

    def sense(self, j: int, i: int, t0_ns: int, t1_ns: int, view: ShutterView | None
              ) -> ShutterSamples | None:
        """What receiver ``j``'s camera saw of sender ``i``'s box in [t0, t1), from the
        frame before its first slot to the frame after its last; None if nothing was sent
        then or the box was out of sight (``view`` None)."""
        segs = [s for s in self.segments[i] if s.seg.slot0_ns < t1_ns and s.end_ns > t0_ns]
        if not segs:
            return None
        if view is None:
            self.unseen += 1
            return None
        cam = default_receive_camera(window_px_for(view, self.bank, RECEIVE_FOCAL_PX))
        period_ps = cam.frame_period_ps
        first = max(t0_ns, min(s.seg.slot0_ns for s in segs) - MARGIN_FRAMES * period_ps // 1000)
        last = min(t1_ns, max(s.end_ns for s in segs) + MARGIN_FRAMES * period_ps // 1000)
        k0 = -(-first * 1000 // period_ps)  # frames on the world's grid k · period
        k1 = -(-last * 1000 // period_ps)
        if k1 <= k0:
            return None
        f0_ns = k0 * period_ps // 1000
        shutters = max(s.shutters for s in segs)
        frac = open_fractions([s.seg for s in segs], f0_ns, k1 - k0, period_ps, cam.exposure_ns,
                              shutters)
        ch = shutter_channel(view, self.bank, cam, shutters)
        y = channel_samples(frac, ch, self.rngs[j])
        self.samples_sent += k1 - k0
        return ShutterSamples.from_samples(f0_ns, period_ps, cam.exposure_ns, y)


def box_view(sender_pos_m: np.ndarray, face_normal: np.ndarray, receiver_pos_m: np.ndarray,
             irradiance_w_m2: float) -> ShutterView | None:
    """The sending box as the receiver's camera sees it (inertial vectors; the sun at the
    origin), or None when its face is turned away or unlit."""
    los = np.asarray(receiver_pos_m, float) - np.asarray(sender_pos_m, float)
    d = float(np.linalg.norm(los))
    if d <= 0.0:
        return None
    n = np.asarray(face_normal, float) / float(np.linalg.norm(face_normal))
    sun = -np.asarray(sender_pos_m, float) / float(np.linalg.norm(sender_pos_m))
    view = math.degrees(math.acos(max(-1.0, min(1.0, float(n @ los) / d))))
    incidence = math.degrees(math.acos(max(-1.0, min(1.0, float(n @ sun)))))
    if view > MAX_VIEW_ANGLE_DEG or incidence >= 90.0:
        return None
    return ShutterView(distance_m=d, view_angle_deg=view, sun_irradiance_w_m2=irradiance_w_m2,
                       sun_incidence_deg=incidence)
