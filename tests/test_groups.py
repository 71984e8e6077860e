"""Group metrics on hand-made configurations whose answers are known by construction."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from flightsw.agent import ContactKind
from hil import ConfigError
from hil.grouping_study import StudyConfig, run_study
from hil.groups import (
    CollisionCounter,
    group_labels,
    group_metrics,
    pair_distances_m,
    time_to_aggregate,
)

AU = 149597870000.0


def pairs(n_pairs: int, gap_m: float, apart_m: float) -> np.ndarray:
    """``n_pairs`` pairs, each ``gap_m`` wide, pairs ``apart_m`` from each other on x."""
    pts = []
    for k in range(n_pairs):
        pts += [(k * apart_m, 0.0, 0.0), (k * apart_m, gap_m, 0.0)]
    return np.array(pts)


def test_mutual_pairs_are_separate_groups() -> None:
    m = group_metrics(pairs(5, 100.0, 2000.0), link_m=500.0, collision_m=15.0)
    assert int(m.n_groups) == 5
    assert float(m.largest_share) == pytest.approx(0.2)
    assert float(m.largest_radius_m) == pytest.approx(50.0)  # each sail 50 m off the middle
    assert float(m.nn_min_m) == pytest.approx(100.0)
    assert float(m.nn_mean_m) == pytest.approx(100.0)
    assert int(m.in_contact) == 0


def test_a_chain_is_one_group_by_single_linkage() -> None:
    chain = np.array([(400.0 * i, 0.0, 0.0) for i in range(8)])  # 2.8 km end to end
    m = group_metrics(chain, link_m=500.0, collision_m=15.0)
    assert int(m.n_groups) == 1 and float(m.largest_share) == 1.0
    # RMS distance of 0, 400, …, 2800 m from their mean 1400 m: 400·sqrt((n²−1)/12).
    assert float(m.largest_radius_m) == pytest.approx(400.0 * math.sqrt(63 / 12))
    cut = group_metrics(chain, link_m=300.0, collision_m=15.0)
    assert int(cut.n_groups) == 8 and float(cut.largest_share) == pytest.approx(1 / 8)
    # Labels follow the chain from either end: the lowest index labels the whole chain.
    shuffled = chain[[5, 2, 7, 0, 3, 6, 1, 4]]
    assert set(group_labels(shuffled, 500.0).tolist()) == {0}


def test_one_cluster_cube_radius_and_a_far_sail() -> None:
    a = 200.0
    cube = np.array([(x, y, z) for x in (0, a) for y in (0, a) for z in (0, a)], float)
    sails = np.vstack([cube, [(10000.0, 0.0, 0.0)]])
    m = group_metrics(sails, link_m=250.0, collision_m=15.0)
    assert int(m.n_groups) == 2
    assert float(m.largest_share) == pytest.approx(8 / 9)
    assert float(m.largest_radius_m) == pytest.approx(a * math.sqrt(3) / 2)
    assert float(m.nn_min_m) == pytest.approx(a)
    # The far sail's nearest neighbour is the cube's nearest corner, 9800 m away.
    assert float(m.nn_mean_m) == pytest.approx((8 * a + (10000.0 - a)) / 9)


def test_heliocentric_offset_changes_nothing() -> None:
    local = pairs(3, 120.0, 900.0)
    near_sun = group_metrics(local, 500.0, 15.0)
    at_1au = group_metrics(local + np.array([AU, 3.0e9, -2.0e8]), 500.0, 15.0)
    for f in ("n_groups", "largest_share", "largest_radius_m", "nn_min_m", "nn_mean_m"):
        assert float(getattr(at_1au, f)) == pytest.approx(float(getattr(near_sun, f)),
                                                          abs=1e-4)


def test_relative_speed_of_the_largest_group() -> None:
    pos = np.array([(0.0, 0.0, 0.0), (100.0, 0.0, 0.0), (5000.0, 0.0, 0.0)])
    common = np.array([29780.0, 10.0, -3.0])
    dv = np.array([(0.1, 0.0, 0.0), (-0.1, 0.0, 0.0), (5.0, 0.0, 0.0)])
    vel = common + dv
    m = group_metrics(pos, 500.0, 15.0, vel)
    assert float(m.largest_speed_m_s) == pytest.approx(0.1)  # the lone sail is not in it


def test_many_instants_at_once_equal_one_by_one() -> None:
    rng = np.random.default_rng(3)
    run = rng.uniform(0.0, 2000.0, (6, 7, 3))
    batch = group_metrics(run, 500.0, 15.0)
    for t in range(6):
        one = group_metrics(run[t], 500.0, 15.0)
        assert int(batch.n_groups[t]) == int(one.n_groups)
        assert float(batch.largest_radius_m[t]) == pytest.approx(float(one.largest_radius_m))
        assert float(batch.nn_mean_m[t]) == pytest.approx(float(one.nn_mean_m))


def test_collision_counted_once_per_event() -> None:
    c = CollisionCounter(3, collision_m=15.0)
    far = (400.0, 0.0, 0.0)
    gaps = [100.0, 40.0, 14.0, 5.0, 10.0, 14.9, 30.0, 12.0, 80.0]  # two touches
    for g in gaps:
        c.update(np.array([(0.0, 0.0, 0.0), (g, 0.0, 0.0), far]))
    assert c.events == 2 and c.pairs == {(0, 1)}
    m = group_metrics(np.array([(0.0, 0.0, 0.0), (10.0, 0.0, 0.0), far]), 500.0, 15.0)
    assert int(m.in_contact) == 1


def test_time_to_aggregate() -> None:
    t = np.arange(6) * 10**10
    assert time_to_aggregate(t, np.array([0.1, 0.5, 0.9, 0.95, 1.0, 0.9])) == 3 * 10**10
    assert time_to_aggregate(t, np.full(6, 0.9)) is None


def test_bad_inputs_name_what_is_expected() -> None:
    with pytest.raises(ConfigError, match="link_m"):
        group_labels(pairs(1, 10.0, 0.0), 0.0)
    with pytest.raises(ConfigError, match=r"\(N, 3\)"):
        pair_distances_m(np.zeros((4, 2)))
    with pytest.raises(ConfigError, match="vel_m_s"):
        group_metrics(pairs(2, 10.0, 100.0), 50.0, 5.0, np.zeros((3, 3)))


def test_short_grouping_study_knn_does_no_worse_than_closest() -> None:
    # 4 sails within 1 km of the ball, 45 simulated minutes, seed 3: a clear case.
    cfg = replace(StudyConfig(), sails=4, spread_m=1000.0, min_separation_m=400.0, hours=0.75)
    closest = run_study(cfg, "closest", 3)
    knn = run_study(cfg, "knn", 3)
    assert knn.final_share >= closest.final_share
    assert knn.final_share == 1.0 and knn.final_groups == 1
    assert knn.collisions == 0 and knn.ball_collisions == 0
    assert knn.aggregate_s is not None and knn.aggregate_s < 2700.0
    assert closest.final_share == 0.25  # the paper's rule: nobody has joined up yet
    # The final metrics agree with group_metrics on the same run's time series.
    assert knn.share[-1] == knn.final_share and knn.groups[-1] == knn.final_groups


def test_grouping_study_is_deterministic_per_seed() -> None:
    cfg = replace(StudyConfig(), sails=3, spread_m=800.0, min_separation_m=300.0, hours=0.1)
    a, b = run_study(cfg, "knn", 9).row(), run_study(cfg, "knn", 9).row()
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b


def test_study_bench_limits_view_hello_period_and_lambertian_ranges() -> None:
    """The study's bench-like senses: front field only, one range per hello period, LED
    ranges long by 1/√cos ψ (ψ: off the emitter's e3, from the truth here), axes stated."""
    from hil.grouping_study import GroupingWorld

    cfg = StudyConfig(sails=6, disc=True, view="front", range_period_s=10, lambert=True,
                      attitude_in_hello=True, hello_s=4, hold=True)
    world = GroupingWorld(cfg, "knn", seed=2)
    st = world.sim.state
    pos = st.pos_m[world.sail_idx]
    assert np.allclose(pos[:, 2] - st.pos_m[world.ball, 2], 0.0)  # the orbit plane
    heard: dict[int, int] = {}
    for _ in range(10):
        for i, senses in enumerate(world.senses()):
            assert senses.hold == ((world.sim.t_ns // 10**9 + world.hello_phase[i]) % 10 >= 6)
            for c in senses.contacts:
                if c.kind is not ContactKind.SAIL:
                    continue
                assert c.bearing[2] >= 0.5  # inside the front sensor's 60°
                assert c.emitter_axis_s is not None
                e3 = st.attitude[world.sail_idx[c.ident]][:, 2]
                u = pos[i] - pos[c.ident]
                d = float(np.linalg.norm(u))
                cos_psi = abs(float(np.dot(e3, u / d)))
                r = d / math.sqrt(cos_psi)  # the noise: 0.25 % × (r / 1 km)^1.5, 1σ
                assert c.range_m == pytest.approx(r, rel=0.01 * max(1.0, r / 1000) ** 1.5)
                heard[c.ident] = heard.get(c.ident, 0) + 1
        world.sim.step(1)
    assert heard and max(heard.values()) <= 6  # once per 10 s per receiver at most


@pytest.mark.parametrize(("args", "message"), [
    (["--seeds", "1,a"], "--seeds '1,a': 'a' is not a seed; expected comma-separated "
                         "integers ≥ 0, e.g. 1,2,3"),
    (["--seeds", "-1"], "--seeds '-1': '-1' is not a seed; expected comma-separated"),
    (["--seeds", ","], "--seeds ',': expected comma-separated integers ≥ 0"),
    (["--rule", ","], "--rule ',': expected comma-separated rules: closest, knn, knnK"),
    (["--rule", "knn,nearest"], "--rule nearest: agent rule 'nearest'; expected one of"),
    (["--k", "0"], "--k 0: k_neighbours 0; expected 1 … 32"),
    (["--hours", "inf"], "--hours inf: expected a positive duration"),
    (["--spread", "nan"], "--spread nan: expected a radius of at least the sails' "
                          "separation, 300 m"),
    (["--range-period", "-1"], "--range-period -1: expected 0 (a range every second)"),
    (["--hello", "28"], "--hello 28: only with --range-period"),
    (["--range-period", "60", "--hello", "60"], "--hello 60: expected 0 ≤ --hello < "
                                                "--range-period (60)"),
    (["--range-period", "60", "--hold"], "--hold: only with --range-period and --hello"),
    (["--attitude-in-hello"], "--attitude-in-hello: only with --lambert"),
], ids=["seed word", "seed negative", "no seeds", "no rules", "rule", "k", "hours",
        "spread", "range period", "hello alone", "hello too long", "hold alone",
        "attitude without lambert"])
def test_grouping_study_refuses_a_bad_option_naming_it(
        capsys: pytest.CaptureFixture[str], args: list[str], message: str) -> None:
    from hil.grouping_study import main

    assert main(args) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith(f"grouping_study: {message}")
    assert len(err.splitlines()) == 1


def test_grouping_study_takes_attitude_in_hello_with_lambert(
        capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from hil.grouping_study import main

    assert main(["--sails", "2", "--hours", "0.01", "--seeds", "4", "--rule", "knn",
                 "--lambert", "--attitude-in-hello", "--range-period", "10", "--hello",
                 "4", "--hold", "--json"]) == 0
    cfg = json.loads(capsys.readouterr().out)["config"]
    assert (cfg["lambert"], cfg["attitude_in_hello"], cfg["hold"], cfg["hello_s"]) == (
        True, True, True, 4)
