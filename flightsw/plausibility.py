"""Plausibility of the sun sensor and the actuator: faults a timeout cannot see.

A sensor that still talks can still lie. Between two sun records the sail's attitude is
held in the sun-line frame, so the sun's direction in the sensor frame moves only by the
turnings commanded in between, and the calibrated irradiance (normal incidence) only by the
orbit — a few parts in 10⁷ a second. The checks, on consecutive valid records:

* **stuck**: ``STUCK_RECORDS`` records in a row with the very same α, β and irradiance. The
  centroid's noise is tens of the DBC's 0.0002° steps: a real sensor never repeats itself.
* **turnings**: the residual ``r`` = measured (α, β) − (α, β) predicted from the record
  before and the turnings commanded since, each a rotation of one step about its body axis
  (CC, CW about e2: α −step, +step; UP, DOWN about e1: β −step, +step; the other angle
  follows the geometry; envsim.attitude's sketch and θ = −α). An interval with ``|r|`` above
  ``residual_deg`` that the next one does not make up for is implausible: a turning that
  landed one frame late gives +step then −step and passes. Named by its shape: nothing
  moved although a turning was commanded (the actuator did not turn), it moved twice as far
  (it turned twice), or anything else (the sensor is inconsistent: noise, a bias or a scale
  error appearing).
* **irradiance**: a jump of more than ``irradiance_jump`` (relative) between two records.

A check that fires makes the sensor (or the actuator) *implausible* for ``hold_records``
records after its last evidence; the flight software treats that like a lost device (SAFE)
and trusts it again afterwards. What stays unseen, and why: a constant bias or a wrong
scale once it has appeared (one sensor has nothing to compare against: only its onset and
its end are seen), a turning fault while nothing turns, a drift of the sail's own clock,
and image faults that leave the centroid where it was (flightsw.health tells the last two:
the beacon against the sensor's stamps, the spot's size).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from flightsw.drivers import SunRecord

STUCK_RECORDS = 3

# Turn code (ACT_TurnCmd.Turn) → (axis, sign): the sun's direction in the sensor frame turns
# about the body's e2 (CC, CW; α = atan2(s₁, s₃) moves by ∓step, β follows) or e1 (UP,
# DOWN; β = atan2(s₂, s₃) moves by ∓step, α follows).
_AXIS = {1: (2, -1.0), 2: (2, 1.0), 3: (1, -1.0), 4: (1, 1.0)}


def predict(alpha_deg: float, beta_deg: float, turns: list[tuple[int, float]]
            ) -> tuple[float, float]:
    """The sun's (α, β) in degrees after ``turns`` (ACT_TurnCmd code, step in degrees)."""
    x, y, z = math.tan(math.radians(alpha_deg)), math.tan(math.radians(beta_deg)), 1.0
    for turn, step in turns:
        axis, sign = _AXIS[turn]
        c, s = math.cos(math.radians(sign * step)), math.sin(math.radians(sign * step))
        if axis == 2:
            x, z = x * c + z * s, -x * s + z * c
        else:
            y, z = y * c + z * s, -y * s + z * c
    return math.degrees(math.atan2(x, z)), math.degrees(math.atan2(y, z))


@dataclass
class Plausibility:
    """Checks consecutive sun records against each other and the turnings between them."""

    residual_deg: float = 0.15
    irradiance_jump: float = 0.05
    hold_records: int = 5

    def __post_init__(self) -> None:
        self._last: SunRecord | None = None
        self._turns: list[tuple[int, float]] = []  # commanded since the last record
        self._same = 1  # consecutive identical records, this one included
        # The last interval: its residual, measured change and the change had every turning
        # happened twice (Δα, Δβ), and whether it turned.
        self._prev: tuple[tuple[float, float], tuple[float, float], tuple[float, float],
                          bool] | None = None
        self._sensor_left = 0  # records the sensor stays implausible
        self._actuator_left = 0
        self.sensor_reason = ""
        self.actuator_reason = ""
        self.alarms: dict[str, int] = {}  # reason → times it fired

    def on_turn(self, turn: int, step_deg: float) -> None:
        """A turning was commanded (ACT_TurnCmd sent)."""
        if int(turn) in _AXIS:
            self._turns.append((int(turn), step_deg))

    def on_record(self, rec: SunRecord) -> None:
        """A complete sun record arrived."""
        self._sensor_left = max(0, self._sensor_left - 1)
        self._actuator_left = max(0, self._actuator_left - 1)
        last, turns, self._turns = self._last, self._turns, []
        turned = bool(turns)
        if not rec.valid:
            self._last, self._same, self._prev = None, 1, None
            return
        self._last = rec
        if last is None:
            self._same, self._prev = 1, None
            return
        same = (rec.alpha_deg, rec.beta_deg, rec.irradiance_w_m2) == (
            last.alpha_deg, last.beta_deg, last.irradiance_w_m2)
        self._same = self._same + 1 if same else 1
        if self._same >= STUCK_RECORDS:
            self._fire("sensor", "sun sensor stuck (identical records)")
        if last.irradiance_w_m2 > 0.0 and abs(
                rec.irradiance_w_m2 / last.irradiance_w_m2 - 1.0) > self.irradiance_jump:
            self._fire("sensor", "sun sensor irradiance jumped")
        a0, b0 = last.alpha_deg, last.beta_deg
        measured = (rec.alpha_deg - a0, rec.beta_deg - b0)
        pa, pb = predict(a0, b0, turns)
        twice = predict(a0, b0, [t for t in turns for _ in range(2)])
        r = (rec.alpha_deg - pa, rec.beta_deg - pb)
        prev, self._prev = self._prev, (r, measured, (twice[0] - a0, twice[1] - b0), turned)
        if prev is None:
            return
        pr, pm, p2, pturned = prev
        if _norm(pr) <= self.residual_deg:
            return
        self._prev = None  # this interval answered the one before: it is settled either way
        if _norm((r[0] + pr[0], r[1] + pr[1])) <= self.residual_deg:
            return  # made up for (a turning one frame late)
        # The interval before was off and this one did not make up for it: judge that one.
        if pturned and _norm(pm) <= self.residual_deg:
            self._fire("actuator", "actuator: commanded turning not seen")
        elif pturned and _norm((pm[0] - p2[0], pm[1] - p2[1])) <= self.residual_deg:
            self._fire("actuator", "actuator: turned twice")
        else:
            self._fire("sensor", "sun sensor inconsistent with the turnings")

    def _fire(self, who: str, reason: str) -> None:
        self.alarms[reason] = self.alarms.get(reason, 0) + 1
        if who == "sensor":
            self._sensor_left, self.sensor_reason = self.hold_records, reason
        else:
            self._actuator_left, self.actuator_reason = self.hold_records, reason

    @property
    def sensor_ok(self) -> bool:
        """The sun sensor is believed."""
        return self._sensor_left == 0

    @property
    def actuator_ok(self) -> bool:
        """The actuator is believed."""
        return self._actuator_left == 0

    def lost(self) -> list[str]:
        """What is implausible now, in words."""
        out = []
        if not self.sensor_ok:
            out.append(self.sensor_reason)
        if not self.actuator_ok:
            out.append(self.actuator_reason)
        return out


def _norm(v: tuple[float, float]) -> float:
    return math.hypot(v[0], v[1])
