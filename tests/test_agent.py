"""The Sail Agent's layers on hand-made inputs, stepped by hand (no processes).

Where a test needs the sail to really turn, the truth is envsim's: the attitude is turned
by :func:`envsim.attitude.turn` and the sun fix is computed from it, so the agent's own
conventions (frames, dead reckoning) are checked against the physics' independent ones.
"""

from __future__ import annotations

import itertools
import math
import re

import numpy as np
import pytest

from envsim.attitude import attitude_from_theta, cone_angle_rad, facing_normal, turn
from flightsw import ConfigError
from flightsw.agent import (
    AgentConfig,
    AgentLayer,
    AgentState,
    Contact,
    ContactKind,
    SailAgent,
    Senses,
    SunFix,
    pack_axis,
    unpack_axis,
)
from flightsw.behaviours import Turn

NS = 1_000_000_000
FACE = SunFix(0.0, 0.0, 1.0)  # the sun on the boresight: the sail faces it
BEHIND = (0.0, 0.0, -1.0)  # body bearing straight behind a face-on sail: along +ŝ


def at(t_s: float, contacts: tuple[Contact, ...] = (), sun: SunFix | None = FACE,
       ok: bool = True) -> Senses:
    return Senses(round(t_s * NS), sun, contacts, ok, "" if ok else "sun sensor")


def sail(ident: int, r_m: float, bearing: tuple[float, float, float] = BEHIND) -> Contact:
    return Contact(ident, ContactKind.SAIL, r_m, bearing)


def ball(r_m: float) -> Contact:
    return Contact(1000, ContactKind.BALL, r_m, BEHIND, 5.0)


def fix_from(att: np.ndarray) -> SunFix | None:
    """The sun sensor's reading for a body attitude in the local frame (60° field)."""
    d = -att[0, :]  # the sun (−ŝ) in body axes
    if d[2] < math.cos(math.radians(60.0)):
        return None
    return SunFix(math.degrees(math.atan(d[0] / d[2])), math.degrees(math.atan(d[1] / d[2])),
                  1.0)


@pytest.mark.parametrize("rule", ["closest", "knn"])
def test_avoid_beats_attract(rule: str) -> None:
    agent = SailAgent(AgentConfig(rule=rule), seed=1)
    out = agent.step(at(0.0, (sail(1, 60.0), sail(2, 1500.0))))
    assert out.layer is AgentLayer.AVOID and out.state is AgentState.GROUP
    assert "#1 at 60 m" in out.reason


def test_attract_picks_the_closest_sail_or_the_ball() -> None:
    agent = SailAgent(AgentConfig(rule="closest"), seed=1)
    out = agent.step(at(0.0, (sail(5, 3000.0), sail(3, 1200.0), ball(2000.0))))
    assert out.layer is AgentLayer.ATTRACT and "closest #3 at 1200 m" in out.reason
    out = SailAgent(AgentConfig(rule="closest")).step(
        at(0.0, (sail(5, 3000.0), sail(3, 1200.0), ball(900.0))))
    assert "closest #1000 at 900 m" in out.reason
    # Outside the attraction sphere nothing attracts: explore.
    far = SailAgent(AgentConfig(rule="closest")).step(at(0.0, (sail(3, 9000.0),)))
    assert far.layer is AgentLayer.EXPLORE


def test_knn_attracts_to_the_k_nearest_sails_not_the_ball() -> None:
    agent = SailAgent(AgentConfig(rule="knn", k_neighbours=3), seed=1)
    contacts = (sail(4, 4000.0), sail(2, 900.0), sail(7, 3000.0), sail(9, 1500.0),
                ball(500.0))
    out = agent.step(at(0.0, contacts))
    assert out.layer is AgentLayer.ATTRACT
    assert "attract #2,#9,#7 " in out.reason


def _reward_run(rate_m_s: float) -> list[tuple[str, str]]:
    # Edge-on since boot (the sun out of view): coast is reached at once, so the trial
    # starts at the first step; the neighbour's range moves at rate_m_s.
    agent = SailAgent(AgentConfig(rule="closest", eval_s=30.0), seed=4)
    out = []
    for t in range(40):
        s = agent.step(at(float(t), (sail(1, 2000.0 + rate_m_s * t),), sun=None))
        out.append((s.config, s.reason))
    return out


def test_reward_rule_keeps_a_configuration_that_reduces_the_range() -> None:
    steps = _reward_run(-1.0)
    assert all(cfg == "coast" for cfg, _ in steps)
    kept = [re.search(r"kept coast: range (-?[\d.]+) m", why) for _, why in steps]
    change = [float(m.group(1)) for m in kept if m]
    # Judged over 30 s of a 1 m/s approach: about −30 m (the filter starts at rate 0).
    assert len(change) == 1 and -31.0 < change[0] < -24.0, steps[-10:]


def test_reward_rule_rechooses_one_that_does_not() -> None:
    steps = _reward_run(+1.0)
    changed = [i for i, (cfg, _) in enumerate(steps) if cfg != "coast"]
    assert changed, "the configuration was never re-chosen"
    assert "re-chose" in steps[changed[0]][1] and "with coast" in steps[changed[0]][1]
    assert changed[0] >= 30  # only after a whole evaluation window


def test_safe_goes_edge_on_by_dead_reckoning() -> None:
    att = attitude_from_theta(math.radians(35.0))
    agent = SailAgent(AgentConfig(step_deg=1.0), seed=1)
    turns = []
    for t in range(120):
        s = agent.step(at(float(t), (sail(1, 500.0),), sun=fix_from(att), ok=False))
        assert (s.layer, s.state, s.config) == (AgentLayer.SAFE, AgentState.SAFE, "coast")
        assert "sun sensor lost" in s.reason
        att = turn(att, int(s.turn), math.radians(1.0))
        turns.append(s.turn)
    # 55 one-degree turnings from θ = 35° to edge-on, the last 25 blind, then none.
    assert math.degrees(float(cone_angle_rad(att[:, 2]))) == pytest.approx(90.0, abs=0.5)
    assert sum(t is not Turn.NONE for t in turns) == 55
    assert all(t is Turn.NONE for t in turns[60:])
    # Health back: the mission state returns.
    assert agent.step(at(121.0, (sail(1, 500.0),), sun=None)).state is AgentState.GROUP


def test_servo_reaches_the_chosen_configuration_in_the_physics_frame() -> None:
    att = attitude_from_theta(0.0)  # face-on: e2 along the ecliptic north
    cfg = AgentConfig(explore_dwell_s=1.0, step_deg=1.0)
    agent = SailAgent(cfg, seed=11, state=AgentState.EXPLORE)
    chosen = None
    for t in range(200):
        s = agent.step(at(float(t), sun=fix_from(att)))
        assert s.layer is AgentLayer.EXPLORE
        if chosen is None and s.config not in ("coast", "face"):
            chosen = s.config
            agent.config = AgentConfig(explore_dwell_s=1e9, step_deg=1.0)  # hold it now
        att = turn(att, int(s.turn), math.radians(1.0))
    assert chosen is not None
    target = next(c for c in cfg.configurations if c.name == chosen)
    n_true = facing_normal(att[:, 2])  # (ŝ, t̂, ĥ) of the physics
    miss = math.degrees(math.acos(min(1.0, float(np.dot(n_true, target.normal_s)))))
    assert miss < 1.0, (chosen, n_true, target.normal_s)


def test_self_destruct_only_attracts() -> None:
    agent = SailAgent(AgentConfig(rule="knn"), seed=1, state=AgentState.SELF_DESTRUCT)
    out = agent.step(at(0.0, (sail(1, 20.0), ball(300.0))))
    assert out.layer is AgentLayer.ATTRACT and out.state is AgentState.SELF_DESTRUCT
    assert "#1" in out.reason
    lone = SailAgent(AgentConfig(), state=AgentState.SELF_DESTRUCT).step(at(0.0))
    assert lone.layer is AgentLayer.ATTRACT and "nothing in view" in lone.reason
    with pytest.raises(ConfigError, match="SAFE"):
        agent.command(AgentState.SAFE)


def test_at_most_one_turning_per_second() -> None:
    agent = SailAgent(AgentConfig(), seed=1)
    first = agent.step(at(0.0, ok=False))  # face-on, safe: it must turn to edge-on
    second = agent.step(at(0.5, ok=False))
    third = agent.step(at(1.0, ok=False))
    assert first.turn is not Turn.NONE
    assert second.turn is Turn.NONE and "rate limit" in second.reason
    assert third.turn is not Turn.NONE


def test_tracker_learns_range_rate_and_relative_velocity() -> None:
    agent = SailAgent(AgentConfig(rule="knn"), seed=1)
    rng = np.random.default_rng(5)
    for t in range(300):
        p = np.array([100.0 + 0.2 * t, 0.0, -1000.0 + 0.1 * t])  # body axes, face-on
        r = float(np.linalg.norm(p))
        b = tuple(float(v) for v in p / r)
        agent.step(at(float(t), (Contact(3, ContactKind.SAIL, r * (1 + 0.0025 * rng.normal()),
                                         (b[0], b[1], b[2])),)))
    tr = agent.tracks[3]
    true_rate = float(np.dot([0.2, 0.0, 0.1], p / r))
    assert tr.rate_m_s == pytest.approx(true_rate, abs=0.02)
    # Body (0.2, 0, 0.1) m/s in the sun frame of a face-on sail: x = −e3, y = −e1, z = e2.
    assert tr.vel_s == pytest.approx((-0.1, -0.2, 0.0), abs=0.02)


def test_knn_avoids_a_fast_approach_before_the_close_sphere() -> None:
    agent = SailAgent(AgentConfig(rule="knn"), seed=1)
    layers = []
    for t in range(60):
        layers.append(agent.step(at(float(t), (sail(1, 240.0 - 1.0 * t),))).layer)
    first_avoid = layers.index(AgentLayer.AVOID)
    assert 240.0 - first_avoid > 100.0  # it acted while still outside the close sphere


def test_same_seed_same_decisions_and_bad_config_refused() -> None:
    def run(seed: int) -> list[str]:
        a = SailAgent(AgentConfig(rule="closest", eval_s=5.0), seed=seed)
        return [a.step(at(float(t), (sail(1, 2000.0 + t),), sun=None)).config
                for t in range(120)]

    assert run(7) == run(7)
    with pytest.raises(ConfigError, match="rule"):
        AgentConfig(rule="nearest")
    with pytest.raises(ConfigError, match="close_radius_m"):
        AgentConfig(close_radius_m=9000.0)


def test_scan_explore_coasts_and_sweeps_the_field_round_the_sun_line() -> None:
    att = attitude_from_theta(math.radians(90.0))  # deployed edge-on, the sun out of view
    agent = SailAgent(AgentConfig(explore="scan", step_deg=1.0, explore_dwell_s=60.0),
                      seed=3, state=AgentState.EXPLORE)
    cones, sectors, turning = [], set(), []
    for t in range(900):
        s = agent.step(at(float(t), sun=fix_from(att)))
        assert s.layer is AgentLayer.EXPLORE and "scan" in s.reason, s.reason
        att = turn(att, int(s.turn), math.radians(1.0))
        turning.append(s.turn is not Turn.NONE)
        boresight = att[:, 2]  # the sensor's +e3 in (ŝ, t̂, ĥ)
        cones.append(math.degrees(float(cone_angle_rad(boresight))))
        # (% 12: an angle a hair below 0 is 360.0 after % 360.0 in floating point)
        sectors.add(int(math.degrees(math.atan2(boresight[2], boresight[1])) % 360.0 // 30.0)
                    % 12)
    # Edge-on throughout (no light force: the swarm does not disperse while it looks) ...
    assert max(abs(c - 90.0) for c in cones) <= 1.5
    # ... the ±60° field taken round: the boresight visited every 30° sector ...
    assert sectors == set(range(12))
    # ... in six 60° steps, each held still for the dwell (60 s) before the next, the
    # first where it was deployed (ahead along the orbit: no turning to begin with).
    assert not any(turning[:60])
    still = [len(list(g)) for moving, g in itertools.groupby(turning) if not moving]
    assert sum(n >= 60 for n in still) >= 5, still
    with pytest.raises(ConfigError, match="explore"):
        AgentConfig(explore="spin")


def _led_range_case(theta_deg: float, elev_deg: float) -> tuple[float, float, tuple, tuple]:
    """envsim's optical channel: a face-on receiver at 1 AU and an emitter 1 km away, 40°
    off the sun line, all 8 LEDs lit. Returns the true distance, √(I₀/E) from the face
    that reaches the receiver, the bearing in the receiver's sensor frame and the
    emitter's LED axis (e3) in the local frame (the agents' common sun frame)."""
    from envsim.messages_optical import LedEmission
    from envsim.optical import Emitter, OpticalBody, flashes_seen

    au = 149_597_870_700.0
    rx_pos = np.array([au, 0.0, 0.0])
    d_true = 1000.0
    u = np.array([-math.cos(math.radians(40.0)), math.sin(math.radians(40.0)), 0.0])
    em_att = attitude_from_theta(math.radians(theta_deg), math.radians(elev_deg))
    em = Emitter(OpticalBody.from_arrays(rx_pos + d_true * u, em_att),
                 [LedEmission(0, -1, 0xFF, 100.0, (1.0,) * 8)])
    rx = OpticalBody.from_arrays(rx_pos, attitude_from_theta(0.0))
    seen = flashes_seen([em], rx, 0, 10_000_000)
    assert seen and len({f.led // 4 for f in seen}) == 1  # one face lights the receiver
    e = sum(f.irradiance_w_m2 for f in seen)
    raw = math.sqrt(len(seen) * 1.0 / e)
    b = seen[0].direction_sensor
    return d_true, raw, b, tuple(float(c) for c in em_att[:, 2])


@pytest.mark.parametrize("theta_deg, elev_deg", [(0.0, 0.0), (30.0, 0.0), (60.0, 20.0),
                                                 (-50.0, -30.0), (75.0, 0.0)])
def test_led_range_is_corrected_for_the_emitters_axis(theta_deg: float,
                                                      elev_deg: float) -> None:
    d_true, raw, b, axis = _led_range_case(theta_deg, elev_deg)
    # Without the hello's axis the range is taken as measured: long by 1/√cos ψ.
    plain = SailAgent(AgentConfig())
    plain.step(at(0.0, (Contact(2, ContactKind.SAIL, raw, b),)))
    assert plain.tracks[2].range_m == pytest.approx(raw)
    # With the axis, packed into the hello's two bytes and unpacked, it is the distance.
    agent = SailAgent(AgentConfig())
    agent.step(at(0.0, (Contact(2, ContactKind.SAIL, raw, b, None,
                                unpack_axis(pack_axis(axis))),)))
    cos_psi = d_true ** 2 / raw ** 2
    if cos_psi < agent.config.led_min_cos:
        assert 2 not in agent.tracks  # too far off axis: not used
        return
    err = agent.tracks[2].range_m / d_true - 1.0
    tan_psi = math.sqrt(1.0 - cos_psi ** 2) / cos_psi
    assert abs(err) <= 1e-4 + 0.5 * tan_psi * math.radians(0.8)
    if cos_psi < 0.98:
        assert abs(raw / d_true - 1.0) > 5 * abs(err)


def test_led_axis_packs_to_two_bytes_within_a_degree() -> None:
    rng = np.random.default_rng(3)
    for v in rng.normal(size=(2000, 3)):
        v = tuple(v / np.linalg.norm(v))
        w = unpack_axis(pack_axis(v))
        assert math.degrees(math.acos(min(1.0, float(np.dot(v, w))))) <= 0.79
    with pytest.raises(ValueError, match="2 bytes"):
        unpack_axis(b"\x01")


def test_no_turning_while_the_leds_send() -> None:
    agent = SailAgent(AgentConfig(rule="knn"), seed=1)
    held = agent.step(Senses(0, FACE, (sail(2, 60.0),), hold=True))
    assert held.layer is AgentLayer.AVOID and held.turn is Turn.NONE
    assert "holding still" in held.reason
    free = agent.step(Senses(NS, FACE, (sail(2, 59.0),)))
    assert free.turn is not Turn.NONE
