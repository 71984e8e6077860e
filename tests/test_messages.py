"""The world's messages: what is packed comes back bit for bit, and bad bytes are refused."""

from __future__ import annotations

import math

import pytest

from envsim import WireFormatError
from envsim.messages import BodyTruth, Truth
from envsim.world import BallSpec, SailSpec, World, WorldConfig


def _world() -> World:
    w = World(WorldConfig(sails=(SailSpec("sail0", theta_deg=-35.3),
                                 SailSpec("sail1", phase_deg=1e-6)),
                          balls=(BallSpec("ball"),)))
    w.warm_up()
    return w


def test_truth_round_trip_keeps_every_float_bit() -> None:
    w = _world()
    sun = {i: w.sense_sunsensor(i)[1] for i in range(2)}
    w.actuate(0, 3, 0.5)
    truth = w.truth(sun, missed=2)
    back = Truth.unpack(truth.pack())
    assert back == truth
    assert [repr(b.pos_m[0]) for b in back.bodies] == [repr(b.pos_m[0]) for b in truth.bodies]
    assert back.bodies[0].turning == 3 and back.missed_deadlines == 2


def test_truth_of_a_snapshot_is_the_truth_of_that_moment() -> None:
    w = _world()
    sun = {0: w.sense_sunsensor(0)[1]}
    before = w.truth(sun)
    snap = w.snapshot(sun)
    w.step()
    assert w.truth_of(snap) == before
    assert w.truth(sun) != before


def test_truth_carries_odd_values_and_names() -> None:
    body = BodyTruth("sail-ü", (math.inf, -0.0, 1e-300), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0),
                     90.0, 0.0, 0.0, 0.0, 0, False, 0.0, 0.0, 1361.0)
    back = Truth.unpack(Truth(7, (body,)).pack())
    assert back.bodies[0].name == "sail-ü"
    assert back.bodies[0].pos_m == (math.inf, -0.0, 1e-300)
    assert math.copysign(1.0, back.bodies[0].pos_m[1]) == -1.0


@pytest.mark.parametrize("cut", [1, 5, 17, 40])
def test_truncated_truth_is_refused(cut: int) -> None:
    payload = _world().truth({}).pack()
    with pytest.raises(WireFormatError):
        Truth.unpack(payload[:cut])
    with pytest.raises(WireFormatError):
        Truth.unpack(payload + b"\x00")


def test_a_lost_exposure_is_a_0_by_0_image_and_half_empty_ones_are_refused() -> None:
    # The world sends a dropped frame as 0 × 0; unpack refused it, so the sun sensor counted
    # it malformed, never promised the frame's end, and the lockstep bus stood still until
    # the world's deadline (5 s of wall time per dropped frame).
    from envsim.messages import SunSensorImage

    lost = SunSensorImage(7_000_000_000, 1000, 0, 0, 0, 0, 0, b"")
    back = SunSensorImage.unpack(lost.pack())
    assert (back.width, back.height, back.sim_time_ns) == (0, 0, 7_000_000_000)
    with pytest.raises(WireFormatError):
        SunSensorImage.unpack(SunSensorImage(0, 1000, 0, 0, 0, 4, 0, b"").pack())
    with pytest.raises(WireFormatError):
        SunSensorImage.unpack(SunSensorImage(0, 1000, 0, 0, 2, 2, 0, b"\0" * 6).pack())
