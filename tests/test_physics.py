"""envsim physics against independent truth: analytic values, Kepler, the paper's Table 1."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envsim.attitude import (
    DEFAULT_ATTITUDE,
    Turning,
    attitude_from_theta,
    cone_angle_rad,
    theta_rad,
    turn,
)
from envsim.constants import IAU2015, PAPER, get_constants
from envsim.integrators import c_kernels_available
from envsim.physics import (
    drag_lift_components,
    gravity_accel,
    light_accel,
    light_coefficients,
    light_force,
    local_frame,
    total_accel,
)
from envsim.reproductions import PAPER_TABLE1, race, table1
from envsim.sim import NS_PER_S, Simulation

AU = PAPER.au_m
GM = PAPER.gm_sun_m3_s2
YEAR_S = 31552960


def _energy(sim: Simulation) -> np.ndarray:
    s = sim.state
    return 0.5 * np.sum(s.vel_m_s**2, axis=1) - sim.constants.gm_sun_m3_s2 / np.linalg.norm(
        s.pos_m, axis=1
    )


# -- constants ------------------------------------------------------------------------------
def test_paper_constants_give_the_papers_acceleration_at_1_au() -> None:
    # Section 4.1: a = GM/r² = 5.9321e-3 m/s² at 1 AU; circular speed 2.9789e4 m/s.
    assert GM / AU**2 == pytest.approx(5.9321e-3, rel=1e-4)
    assert math.sqrt(GM / AU) == pytest.approx(2.978964e4, rel=1e-6)
    assert PAPER.sail_light_accel_1au_m_s2 == pytest.approx(9.12e-4, rel=1e-12)


def test_iau2015_set_and_unknown_names() -> None:
    assert IAU2015.gm_sun_m3_s2 == 1.3271244e20
    assert IAU2015.au_m == 149597870700.0
    with pytest.raises(KeyError, match="paper"):
        get_constants("newton")


# -- light force ----------------------------------------------------------------------------
def test_edge_on_gives_no_force() -> None:
    drag, lift = light_force(np.radians([90.0, -90.0]), AU)
    assert np.all(drag == 0.0) and np.all(lift == 0.0)
    coef = light_coefficients(DEFAULT_ATTITUDE[None, :, 2], np.array([9.12e-4]), np.ones(1))
    assert np.all(coef == 0.0)


def test_normal_incidence_at_1_and_3_3_au() -> None:
    drag, lift = light_force(0.0, AU)
    assert drag == pytest.approx(9.12e-4, rel=1e-12) and lift == 0.0
    drag33, _ = light_force(0.0, 3.3 * AU)
    assert drag33 == pytest.approx(8.37e-5, rel=1e-3)  # the paper's figure, 3 digits


def test_maximum_lift_angle_and_value() -> None:
    theta = np.radians(np.linspace(0.0, 90.0, 900_001))
    _, lift = light_force(theta, AU)
    best = np.degrees(theta[np.argmax(lift)])
    assert best == pytest.approx(math.degrees(math.atan(1 / math.sqrt(2))), abs=1e-4)
    assert best == pytest.approx(35.26, abs=0.005)
    assert lift.max() == pytest.approx(3.51e-4, rel=1e-3)
    # Analytic: 9.12e-4 · (2/3) · (1/√3).
    assert lift.max() == pytest.approx(9.12e-4 * 2 / 3 / math.sqrt(3), rel=1e-9)


def test_absorbing_sail_pushes_only_along_the_sunlight() -> None:
    drag, lift = light_force(np.radians(60.0), AU, reflectivity=0.0)
    assert lift == 0.0
    assert drag == pytest.approx(9.12e-4 * 0.5 * 0.5, rel=1e-12)


def test_sign_of_theta_sets_the_sign_of_lift() -> None:
    _, lift = light_force(np.radians([-35.3, 35.3]), AU)
    assert lift[0] < 0 < lift[1]
    assert lift[0] == -lift[1]


def test_vector_form_equals_equations_4_and_5_each_step() -> None:
    # As the paper checks each second: drag along ŝ, lift across it, magnitudes eqs. (4)–(5).
    sim = Simulation(backend="numpy")
    sail = sim.add_sail(theta_deg=-35.3)
    s = sim.state
    coef = light_coefficients(s.normal_local, s.light_k_m_s2, s.reflectivity)
    want_drag, want_lift = light_force(np.radians(-35.3), AU)
    for _ in range(200):
        sim.step(1)
        pos = sim.state.pos_m
        a = light_accel(pos, coef, AU)
        drag, lift = drag_lift_components(pos, a)
        scale = (AU / np.linalg.norm(pos[sail])) ** 2
        assert drag[sail] == pytest.approx(float(want_drag) * scale, rel=1e-12)
        assert lift[sail] == pytest.approx(float(want_lift) * scale, rel=1e-12)
        s_hat, _, _ = local_frame(pos)
        lift_vec = a[sail] - drag[sail] * s_hat[sail]
        assert abs(np.dot(lift_vec, s_hat[sail])) <= 1e-18


def test_total_accel_is_gravity_plus_light() -> None:
    rng = np.random.default_rng(1)
    pos = rng.normal(size=(50, 3)) * AU
    normal = rng.normal(size=(50, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    coef = light_coefficients(normal, np.full(50, 9.12e-4), rng.uniform(0, 1, 50))
    want = gravity_accel(pos, GM) + light_accel(pos, coef, AU)
    np.testing.assert_allclose(total_accel(pos, coef, GM, AU), want, rtol=1e-12, atol=1e-22)


# -- attitude and turnings ------------------------------------------------------------------
def test_default_attitude_is_edge_on_theta_90() -> None:
    assert math.degrees(theta_rad(DEFAULT_ATTITUDE[:, 2])) == 90.0
    assert np.allclose(DEFAULT_ATTITUDE.T @ DEFAULT_ATTITUDE, np.eye(3))
    assert np.linalg.det(DEFAULT_ATTITUDE) == pytest.approx(1.0)


def test_cc_from_edge_on_gives_negative_theta_cw_positive() -> None:
    a = DEFAULT_ATTITUDE
    for _ in range(55):
        a = turn(a, Turning.CC, math.radians(1.0))
    assert math.degrees(theta_rad(a[:, 2])) == pytest.approx(-35.0, abs=1e-9)
    b = DEFAULT_ATTITUDE
    for _ in range(55):
        b = turn(b, Turning.CW, math.radians(1.0))
    assert math.degrees(theta_rad(b[:, 2])) == pytest.approx(35.0, abs=1e-9)


def test_up_tilts_the_normal_north_and_turnings_undo_each_other() -> None:
    up = turn(attitude_from_theta(0.0), Turning.UP, math.radians(10.0))
    assert up[2, 2] == pytest.approx(math.sin(math.radians(10.0)))
    assert math.degrees(cone_angle_rad(up[:, 2])) == pytest.approx(10.0)
    a = attitude_from_theta(0.3)
    for t, inverse in ((Turning.CC, Turning.CW), (Turning.UP, Turning.DOWN)):
        np.testing.assert_allclose(turn(turn(a, t, 0.1), inverse, 0.1), a, atol=1e-15)
    assert np.array_equal(turn(a, Turning.NONE, 0.1), a)


def test_many_random_turnings_stay_a_rotation() -> None:
    rng = np.random.default_rng(7)
    a = DEFAULT_ATTITUDE
    for t in rng.integers(1, 5, size=5000):
        a = turn(a, int(t), math.radians(0.7))
    np.testing.assert_allclose(a.T @ a, np.eye(3), atol=1e-14)
    assert np.linalg.det(a) == pytest.approx(1.0, abs=1e-14)


# -- integrators ----------------------------------------------------------------------------
def test_table1_first_two_rows_to_four_digits() -> None:
    rows = table1(rows=2)
    for row, (n, dv, dr) in zip(rows, PAPER_TABLE1, strict=False):
        assert row.n == n
        assert f"{row.dv_m_s:.4e}" == f"{dv:.4e}"
        assert f"{row.dr_m:.4e}" == f"{dr:.4e}"


@pytest.mark.slow
def test_table1_every_row_above_one_metre_to_four_digits() -> None:
    for row in table1():
        assert row.paper_dr_m is not None and row.paper_dv_m_s is not None
        if abs(row.paper_dr_m) > 1.0:
            assert f"{row.dv_m_s:.4e}" == f"{row.paper_dv_m_s:.4e}"
            assert f"{row.dr_m:.4e}" == f"{row.paper_dr_m:.4e}"
        else:  # rounding noise at a few ulp of r (anchors.md)
            assert abs(row.dr_m) < 1.0


@pytest.mark.slow
def test_verlet_keeps_the_circle_within_a_metre_for_a_year() -> None:
    sim = Simulation(integrator="verlet")
    sim.add_ball()
    r0 = AU
    worst = 0.0
    for _ in range(100):
        sim.step(YEAR_S // 100)
        worst = max(worst, abs(float(np.linalg.norm(sim.state.pos_m[0])) - r0))
    assert worst < 1.0


@pytest.mark.parametrize("speed_factor", [1.0, 1.15])
def test_keplers_period(speed_factor: float) -> None:
    sim = Simulation(integrator="rk4", dt_ns=60 * NS_PER_S)
    v_c = math.sqrt(GM / AU)
    sim.add_ball(pos_m=np.array([AU, 0.0, 0.0]), vel_m_s=np.array([0.0, speed_factor * v_c, 0.0]))
    a = 1.0 / (2.0 / AU - (speed_factor * v_c) ** 2 / GM)  # vis-viva
    period_s = 2 * math.pi * math.sqrt(a**3 / GM)
    # Step to just before one period, then find the y = 0 crossing by linear interpolation.
    n_before = int(period_s // 60) - 2
    sim.step(n_before)
    y_prev, t_prev = sim.state.pos_m[0, 1], sim.t_ns / NS_PER_S
    while True:
        sim.step(1)
        y, t = sim.state.pos_m[0, 1], sim.t_ns / NS_PER_S
        if y_prev < 0.0 <= y:
            break
        y_prev, t_prev = y, t
    crossing = t_prev + (t - t_prev) * (-y_prev) / (y - y_prev)
    assert crossing == pytest.approx(period_s, rel=2e-7)


@pytest.mark.parametrize(
    ("integrator", "energy_bound", "momentum_bound"),
    [("symplectic-euler", 1e-4, 1e-13), ("verlet", 1e-8, 1e-13), ("rk4", 1e-12, 1e-12)],
)
def test_energy_and_angular_momentum_bounds(
    integrator: str, energy_bound: float, momentum_bound: float
) -> None:
    sim = Simulation(integrator=integrator, dt_ns=600 * NS_PER_S)
    v_c = math.sqrt(GM / AU)
    sim.add_ball(pos_m=np.array([AU, 0.0, 0.0]), vel_m_s=np.array([0.0, 1.2 * v_c, 0.0]))
    e0 = _energy(sim)[0]
    h0 = np.cross(sim.state.pos_m[0], sim.state.vel_m_s[0])
    worst_e = worst_h = 0.0
    for _ in range(200):  # ≈ 3.8 years at 10 minutes a step, through perihelion and aphelion
        sim.step(1000)
        worst_e = max(worst_e, abs(_energy(sim)[0] / e0 - 1.0))
        h = np.cross(sim.state.pos_m[0], sim.state.vel_m_s[0])
        worst_h = max(worst_h, float(np.linalg.norm(h - h0) / np.linalg.norm(h0)))
    assert worst_e < energy_bound
    assert worst_h < momentum_bound


def test_sail_at_minus_35_3_falls_behind_the_ball_and_plus_35_3_gets_ahead() -> None:
    slow = race(theta_deg=-35.3, days=5)
    fast = race(theta_deg=35.3, days=5)
    assert slow[0].along_track_m == 0.0 and fast[0].along_track_m == 0.0
    assert slow[-1].along_track_m < -1e6 and slow[-1].speed_diff_m_s < 0.0
    assert fast[-1].along_track_m > 1e6
    # Early on the separation grows as ½·lift·t² (lift 3.51e-4·cos… at θ = 35.3°).
    _, lift = light_force(np.radians(-35.3), AU)
    one_day = slow[1]
    assert one_day.along_track_m == pytest.approx(0.5 * float(lift) * 86400.0**2, rel=0.1)


@pytest.mark.parametrize("integrator", ["symplectic-euler", "verlet", "rk4"])
@pytest.mark.parametrize("n_bodies", [1, 6])
def test_save_restore_is_bit_identical(tmp_path, integrator: str, n_bodies: int) -> None:  # type: ignore[no-untyped-def]
    def build() -> Simulation:
        sim = Simulation(integrator=integrator)
        for i in range(n_bodies):
            if i % 2:
                sim.add_ball(r_au=1.0 + 0.01 * i)
            else:
                sim.add_sail(r_au=1.0 + 0.01 * i, theta_deg=-35.3 + 10 * i)
        return sim

    whole = build()
    whole.step(5000)
    whole.turn(0, Turning.UP, 2.0)
    whole.step(5000)

    first = build()
    first.step(5000)
    first.turn(0, Turning.UP, 2.0)
    first.save(tmp_path / "state.bin")
    again = Simulation.load(tmp_path / "state.bin")
    again.step(5000)
    assert again.t_ns == whole.t_ns
    assert np.array_equal(again.state.pos_m, whole.state.pos_m)
    assert np.array_equal(again.state.vel_m_s, whole.state.vel_m_s)
    assert np.array_equal(again.state.attitude, whole.state.attitude)


COMPILED = [pytest.param("numba"),
            pytest.param("c", marks=pytest.mark.skipif(
                not c_kernels_available(),
                reason="envsim._ckernels not built (no C compiler at install)"))]


@pytest.mark.parametrize("backend", COMPILED)
@pytest.mark.parametrize("integrator", ["symplectic-euler", "verlet", "rk4"])
@pytest.mark.parametrize("n_bodies", [1, 9])
def test_compiled_and_numpy_paths_agree(backend: str, integrator: str, n_bodies: int) -> None:
    sims = {}
    for b in (backend, "numpy"):
        sim = Simulation(integrator=integrator, backend=b)
        for i in range(n_bodies):
            sim.add_sail(r_au=1.0 + 0.3 * i, theta_deg=-80 + 20 * i)
            sim.turn(i, Turning.UP, 5.0 * i)
        sim.add_ball(r_au=1.1)
        sim.step(2000)
        sims[b] = sim
    a, b_ = sims[backend].state, sims["numpy"].state
    # FMA contraction in the compiled paths: they differ from numpy by rounding only.
    np.testing.assert_allclose(a.pos_m, b_.pos_m, rtol=1e-13, atol=0)
    np.testing.assert_allclose(a.vel_m_s, b_.vel_m_s, rtol=1e-11, atol=0)


@pytest.mark.skipif(not c_kernels_available(), reason="envsim._ckernels not built")
def test_c_and_numba_kernels_agree() -> None:
    out = []
    for b in ("c", "numba"):
        sim = Simulation(backend=b)
        for i in range(6):
            sim.add_sail(r_au=1.0 + 0.1 * i, theta_deg=30.0 - 10 * i)
        sim.add_ball()
        sim.step(50_000)
        out.append(sim.state.pos_m)
    np.testing.assert_allclose(out[0], out[1], rtol=1e-14, atol=0)


@pytest.mark.parametrize("backend", COMPILED)
def test_few_and_many_body_loops_give_the_same_bits(backend: str) -> None:
    for make in (lambda s: s.add_sail(theta_deg=30.0), lambda s: s.add_ball()):
        one = Simulation(backend=backend)
        make(one)
        one.step(3000)
        many = Simulation(backend=backend)
        for _ in range(8):
            make(many)
        many.step(3000)
        assert np.array_equal(one.state.pos_m[0], many.state.pos_m[0])


def test_bad_arguments_are_refused_with_the_choices() -> None:
    with pytest.raises(KeyError, match="verlet"):
        Simulation(integrator="leapfrog")
    with pytest.raises(ValueError, match="dt_ns"):
        Simulation(dt_ns=0)
    sim = Simulation()
    with pytest.raises(ValueError, match="r_au"):
        sim.add_sail(r_au=-1.0)
    with pytest.raises(ValueError, match="reflectivity"):
        sim.add_sail(reflectivity=1.5)


@pytest.mark.parametrize("theta_deg", [-75.0, -35.3, 0.0, 20.0, 60.0])
def test_a_sail_set_at_theta_faces_its_sun_sensor_to_the_sun(theta_deg: float) -> None:
    """Set directly or reached by turning from edge-on, the sensor face (e3) is the sun side,
    so the sun sensor sees the sun at α = −θ (tan α = d_x/d_z)."""
    from envsim.world import SailSpec, World, WorldConfig

    att = attitude_from_theta(math.radians(theta_deg))
    assert att[0, 2] < 0.0  # e3 has a component towards the sun (−ŝ)
    assert math.degrees(float(theta_rad(att[:, 2]))) == pytest.approx(theta_deg, abs=1e-12)
    w = World(WorldConfig(sails=(SailSpec("s", theta_deg=theta_deg),)))
    d = w.sun_direction_sensor(0)
    assert math.degrees(math.atan2(d[0], d[2])) == pytest.approx(-theta_deg, abs=1e-9)


@pytest.mark.parametrize(("args", "said"), [
    (["race", "--theta", "100"], "expected -90 … 90 degrees"),
    (["race", "--theta", "-35.3", "--t0", "-4"], "--t0: expected 0"),
    (["race", "--theta", "-35.3", "--t0", "1.5"], "expected an integer, got '1.5'"),
    (["table1", "--au", "-1"], "expected a value > 0"),
])
def test_the_cli_refuses_values_outside_the_papers_ranges(
        args: list[str], said: str, capsys: pytest.CaptureFixture[str]) -> None:
    from envsim.cli import main

    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 2
    assert said in capsys.readouterr().err
