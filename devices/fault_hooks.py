"""Faults a device process applies to itself: pure logic over the frames it sends.

The bench (``hil.faults``) describes each fault as JSON — kind, start and end in sim ns,
seed, parameters — in the device's config (declared faults) or on its control key
``ants/<run>/ctl/fault/<sail>/<device>`` (faults injected during a run). A
:class:`FaultSet` holds them; the process asks it, at each event's sim time, which faults
began or ended (:meth:`FaultSet.transitions`) and passes every frame it is about to send
through :meth:`FaultSet.filter`. Random choices come from the fault's seed and the frame's
sim time, so the same run loses the same frames.

Kinds handled here: ``dead``, ``stuck``, ``bias``, ``noise``, ``intermittent``, ``slow``,
``reboot``, ``wrong_calibration`` (frames), ``no_turn``, ``double_turn`` (the actuator's
turning), ``led_out``, ``pattern_corrupt`` (the LED array), ``clock_step``,
``clock_drift`` (the sail clock). The process wrapper does the state changes
(:mod:`devices.process`).
"""

from __future__ import annotations

import json
import math
import random
from dataclasses import dataclass, field
from typing import Any

import can
import cantools

from devices.icd import frame_crc
from devices.node import E2E_LIMIT_ID, Out

SCHEMA = 1
KINDS = ("dead", "stuck", "bias", "noise", "intermittent", "slow", "reboot",
         "wrong_calibration", "no_turn", "double_turn", "led_out", "pattern_corrupt",
         "clock_step", "clock_drift")
SILENT = ("dead", "reboot")
SUN_ANGLES_ID, SUN_IRRADIANCE_ID = 0x240, 0x241


@dataclass(frozen=True)
class FaultSpec:
    """One fault as the device sees it (times in sim ns; ``end_ns`` None: no end)."""

    fault_id: int
    kind: str
    start_ns: int
    end_ns: int | None
    seed: int
    params: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, d: Any) -> FaultSpec:
        """From the bench's JSON; raises ValueError for anything else."""
        if not isinstance(d, dict) or d.get("schema") != SCHEMA:
            raise ValueError("not a fault spec of schema 1")
        kind, start, end = d.get("kind"), d.get("start_ns"), d.get("end_ns")
        if kind not in KINDS:
            raise ValueError(f"fault kind {kind!r} is not a device fault")
        if not isinstance(start, int) or (end is not None and not isinstance(end, int)):
            raise ValueError("fault start_ns/end_ns must be whole nanoseconds")
        params = d.get("params", {})
        if not isinstance(params, dict):
            raise ValueError("fault params must be a table")
        return cls(int(d.get("id", 0)), kind, start, end, int(d.get("seed", 0)), params)

    def active(self, sim_ns: int) -> bool:
        """On at ``sim_ns``."""
        return self.start_ns <= sim_ns and (self.end_ns is None or sim_ns < self.end_ns)

    def draw(self, sim_ns: int, salt: str = "") -> random.Random:
        """The fault's random stream for one instant (same seed and time: same draws)."""
        return random.Random(f"{self.seed}:{self.fault_id}:{sim_ns}:{salt}")

    def param(self, name: str, default: float) -> float:
        """A numeric parameter."""
        v = self.params.get(name, default)
        return float(v) if isinstance(v, int | float) else default


class FaultSet:
    """The faults of one device process, and what they do to its frames."""

    def __init__(self, db: cantools.database.can.Database,
                 specs: list[FaultSpec] | None = None) -> None:
        self.db = db
        self.specs: list[FaultSpec] = list(specs or [])
        self._began: set[int] = set()
        self._ended: set[int] = set()
        self._stuck: dict[tuple[int, int], dict[str, Any]] = {}  # (fault, frame id) → signals
        self.dropped = 0
        self.edited = 0

    def add_json(self, payload: bytes) -> FaultSpec:
        """Add a fault from its control-key payload; raises ValueError if malformed."""
        try:
            d = json.loads(payload)
        except (ValueError, UnicodeDecodeError) as exc:
            raise ValueError(f"fault payload is not JSON: {exc}") from None
        spec = FaultSpec.from_json(d)
        self.specs.append(spec)
        return spec

    def transitions(self, sim_ns: int) -> list[tuple[FaultSpec, bool]]:
        """Faults that began (True) or ended (False) at or before ``sim_ns`` since the last
        call, in time order."""
        out: list[tuple[int, FaultSpec, bool]] = []
        for s in self.specs:
            if s.fault_id not in self._began and s.start_ns <= sim_ns:
                self._began.add(s.fault_id)
                out.append((s.start_ns, s, True))
            if (s.end_ns is not None and s.fault_id not in self._ended and s.end_ns <= sim_ns
                    and s.fault_id in self._began):
                self._ended.add(s.fault_id)
                out.append((s.end_ns, s, False))
        out.sort(key=lambda x: (x[0], not x[2]))
        return [(s, began) for _, s, began in out]

    def active(self, sim_ns: int, *kinds: str) -> list[FaultSpec]:
        """The faults of ``kinds`` on at ``sim_ns``."""
        return [s for s in self.specs if s.kind in kinds and s.active(sim_ns)]

    # -- frames --------------------------------------------------------------------------
    def filter(self, outs: list[Out], now_ns: int) -> list[Out]:
        """The frames that really leave, and when, under the faults on at their send time
        (a frame without a bus time goes at ``now_ns``)."""
        if not self.specs:
            return outs
        kept: list[Out] = []
        for o in outs:
            at = o.at_ns if o.at_ns is not None else now_ns
            if self.active(at, *SILENT):
                self.dropped += 1
                continue
            lost = False
            for s in self.active(at, "intermittent"):
                # one draw per send instant: a two-frame record is lost whole
                if s.draw(at).random() < s.param("probability", 1.0):
                    lost = True
            if lost:
                self.dropped += 1
                continue
            msg = self._edit(o.msg, at)
            new_at = o.at_ns
            for s in self.active(at, "slow"):
                new_at = at + int(s.param("delay_ns", 0))
            kept.append(Out(msg, new_at))
        return kept

    def _edit(self, msg: can.Message, at: int) -> can.Message:
        ident = msg.arbitration_id
        if ident not in (SUN_ANGLES_ID, SUN_IRRADIANCE_ID):
            return msg
        faults = self.active(at, "stuck", "bias", "noise", "wrong_calibration")
        if not faults:
            return msg
        m = self.db.get_message_by_frame_id(ident)
        decoded: Any = m.decode(bytes(msg.data), decode_choices=False, scaling=True)
        sig: dict[str, Any] = dict(decoded)
        for s in faults:
            if s.kind == "stuck":
                keep = ("Counter", "Crc", "ExposureTime_us")
                frozen = self._stuck.setdefault((s.fault_id, ident), dict(sig))
                sig.update({k: v for k, v in frozen.items() if k not in keep})
            elif ident == SUN_ANGLES_ID and s.kind == "bias":
                sig["Alpha_deg"] = _clamp(sig["Alpha_deg"] + s.param("bias_deg", 0.0), 60.0)
            elif ident == SUN_ANGLES_ID and s.kind == "noise":
                rng, sd = s.draw(at, "noise"), s.param("sigma_deg", 0.0)
                sig["Alpha_deg"] = _clamp(sig["Alpha_deg"] + rng.gauss(0.0, sd), 60.0)
                sig["Beta_deg"] = _clamp(sig["Beta_deg"] + rng.gauss(0.0, sd), 60.0)
            elif s.kind == "wrong_calibration":
                k = s.param("scale", 1.0)
                if ident == SUN_ANGLES_ID:
                    sig["Alpha_deg"] = _clamp(sig["Alpha_deg"] * k, 60.0)
                    sig["Beta_deg"] = _clamp(sig["Beta_deg"] * k, 60.0)
                else:
                    sig["Irradiance_Wm2"] = min(3000.0, max(0.0, sig["Irradiance_Wm2"] * k))
        data = bytearray(m.encode(sig, scaling=True, strict=False, padding=False))
        if ident < E2E_LIMIT_ID:
            data[0] = frame_crc(ident, data)
        self.edited += 1
        return can.Message(arbitration_id=ident, data=bytes(data), is_extended_id=False,
                           is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
                           timestamp=msg.timestamp)

    # -- the actuator and the LEDs ---------------------------------------------------------
    def actuation(self, act: tuple[int, int, float]) -> tuple[int, int, float]:
        """The turning the actuator really executes for a frame."""
        frame_ns, turn, step = act
        if not turn:
            return act
        for s in self.active(frame_ns, "no_turn"):
            if s.draw(frame_ns).random() < s.param("probability", 1.0):
                return frame_ns, 0, 0.0
        for s in self.active(frame_ns, "double_turn"):
            if s.draw(frame_ns).random() < s.param("probability", 1.0):
                return frame_ns, turn, 2.0 * step
        return act

    def emission(self, effect: Any) -> Any:
        """An LED emission as it really leaves: pattern bits flipped while corrupted."""
        t = getattr(effect, "sim_time_ns", None)
        if not isinstance(t, int) or not hasattr(effect, "_replace"):
            return effect
        for s in self.active(t, "pattern_corrupt"):
            if s.draw(t).random() < s.param("probability", 1.0):
                effect = effect._replace(mask=(effect.mask ^ int(s.param("mask", 1))) & 0xFF)
        return effect


def _clamp(x: float, limit: float) -> float:
    return max(-limit, min(limit, x)) if math.isfinite(x) else 0.0
