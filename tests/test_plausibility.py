"""flightsw.plausibility: the checks a timeout cannot make, on synthetic sun records.

Truth is built independently: the sun's unit vector in the sensor frame, turned by rotation
matrices about the body axes (envsim.attitude's sketch: CC/CW about e2, UP/DOWN about e1),
read out as α = atan(s₁/s₃), β = atan(s₂/s₃) plus Gaussian noise of the sensor's size
(0.005°), at the DBC's resolution; each fault as the device's fault hook makes it
(devices/fault_hooks.py).
"""

from __future__ import annotations

import math
import random

import numpy as np

from flightsw.drivers import SunRecord
from flightsw.plausibility import STUCK_RECORDS, Plausibility

STEP = 0.5
CC, CW, UP, DOWN = 1, 2, 3, 4


def rotation(turn: int, step_deg: float) -> np.ndarray:
    """The sun vector's rotation in the body frame for one turning of the body."""
    a = math.radians(step_deg) * (1.0 if turn in (CW, DOWN) else -1.0)
    c, s = math.cos(a), math.sin(a)
    if turn in (CC, CW):  # about e2: α moves
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])  # about e1: β moves


def record(alpha: float, beta: float, irr: float = 1361.0, valid: bool = True) -> SunRecord:
    q = 0.0002  # the DBC's resolution
    return SunRecord(valid, round(alpha / q) * q, round(beta / q) * q, round(irr / 0.05) * 0.05,
                     40.0, False, 0)


class Sail:
    """A sail and its sensor; the keywords of ``exposure`` are the faults."""

    def __init__(self, seed: int = 1, sigma: float = 0.005, alpha: float = 35.3,
                 beta: float = 0.0) -> None:
        self.rng = random.Random(seed)
        self.sigma = sigma
        v = np.array([math.tan(math.radians(alpha)), math.tan(math.radians(beta)), 1.0])
        self.sun = v / np.linalg.norm(v)
        self.p = Plausibility()
        self.pending: list[int] = []

    def command(self, turn: int) -> None:
        self.p.on_turn(turn, STEP)
        self.pending.append(turn)

    def angles(self) -> tuple[float, float]:
        x, y, z = self.sun
        return math.degrees(math.atan2(x, z)), math.degrees(math.atan2(y, z))

    def exposure(self, *, executed: list[int] | None = None, bias: float = 0.0,
                 noise: float = 0.0, scale: float = 1.0, frozen: SunRecord | None = None
                 ) -> SunRecord:
        for t in self.pending if executed is None else executed:
            self.sun = rotation(t, STEP) @ self.sun
        self.pending = []
        g = self.rng.gauss
        a, b = self.angles()
        rec = frozen or record(scale * (a + bias + g(0, self.sigma) + g(0, noise)),
                               scale * (b + g(0, self.sigma) + g(0, noise)),
                               scale * 1361.0 * (1 + g(0, 1e-4)))
        self.p.on_record(rec)
        return rec


def test_a_healthy_sensor_and_actuator_never_alarm_even_with_late_turnings() -> None:
    s = Sail(alpha=50.0, beta=8.0)  # far off the axis: the other angle follows each turning
    for k in range(5000):
        turn = [CC, CW, UP, DOWN, CC, CC, UP, CW, CW, DOWN, 0][k % 11]
        if turn:
            s.command(turn)
        if k % 97 == 5 and s.pending:  # a turning one frame late
            late = s.pending
            s.exposure(executed=[])
            s.pending = late
        s.exposure()
    assert s.p.alarms == {} and s.p.sensor_ok and s.p.actuator_ok
    a, b = s.angles()
    assert 30.0 < a < 70.0 and abs(b) < 30.0  # it stayed far off the axis all along


def test_the_prediction_follows_the_geometry_far_off_the_axis() -> None:
    from flightsw.plausibility import predict

    s = Sail(alpha=55.0, beta=6.0)
    for turn in (CW, CW, UP, CC, DOWN, DOWN):
        a0, b0 = s.angles()
        s.sun = rotation(turn, STEP) @ s.sun
        pa, pb = predict(a0, b0, [(turn, STEP)])
        a1, b1 = s.angles()
        assert abs(pa - a1) < 1e-9 and abs(pb - b1) < 1e-9, turn


def test_a_stuck_sensor_is_seen_in_STUCK_RECORDS_records() -> None:
    s = Sail()
    for _ in range(10):
        s.exposure()
    frozen = s.exposure()
    for k in range(1, STUCK_RECORDS):
        assert s.p.sensor_ok, k
        s.exposure(frozen=frozen)
    assert not s.p.sensor_ok and "stuck" in s.p.sensor_reason


def test_a_turning_that_does_not_happen_blames_the_actuator() -> None:
    s = Sail()
    for _ in range(5):
        s.exposure()
    s.command(CC)
    s.exposure(executed=[])
    s.exposure()  # nothing made up for it
    assert not s.p.actuator_ok and s.p.sensor_ok
    assert s.p.actuator_reason == "actuator: commanded turning not seen"


def test_a_turning_done_twice_blames_the_actuator() -> None:
    s = Sail()
    for _ in range(5):
        s.exposure()
    s.command(DOWN)
    s.exposure(executed=[DOWN, DOWN])
    s.exposure()
    assert s.p.actuator_reason == "actuator: turned twice" and not s.p.actuator_ok


def test_noise_a_bias_and_a_scale_error_appearing_blame_the_sensor() -> None:
    for kw in ({"noise": 2.0}, {"bias": 5.0}, {"scale": 1.2}):
        s = Sail()
        for _ in range(5):
            s.exposure()
        for _ in range(3):
            s.exposure(**kw)  # type: ignore[arg-type]
        assert not s.p.sensor_ok, kw


def test_trust_comes_back_after_hold_records_without_evidence() -> None:
    s = Sail()
    for _ in range(5):
        s.exposure()
    for _ in range(3):
        s.exposure(bias=5.0)  # the onset is seen; the bias itself cannot be
    assert not s.p.sensor_ok
    for _ in range(s.p.hold_records):
        s.exposure(bias=5.0)
    assert s.p.sensor_ok


def test_an_irradiance_jump_is_implausible_and_invalid_records_reset_the_history() -> None:
    p = Plausibility()
    p.on_record(record(10.0, 0.0, 1361.0))
    p.on_record(record(10.0, 0.0, 1361.0 * 1.2))
    assert "irradiance" in p.sensor_reason and not p.sensor_ok
    q = Plausibility()
    q.on_record(record(10.0, 0.0))
    q.on_record(record(0.0, 0.0, 0.0, valid=False))  # sun out of view: nothing to compare
    q.on_record(record(40.0, 5.0, 1300.0))
    q.on_record(record(40.0, 5.0005, 1300.0))
    assert q.alarms == {}
