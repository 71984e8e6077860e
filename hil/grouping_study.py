"""A fast in-process grouping study: do N sails form one group, and with which rule?

``python -m hil.grouping_study [--sails 10] [--rule closest,knn] [--hours 6] [--seeds 1,2,3]
[--json]``

N sails and an asteroid ball are stepped by envsim's own physics (:class:`envsim.sim.
Simulation`: sun gravity and each sail's light force from its attitude, the paper's
integrator at 1 s, turnings applied by :func:`envsim.attitude.turn` as the actuator applies
them, one per second per sail). Each sail's :class:`flightsw.agent.SailAgent` is fed, every
second, what its devices would give it, computed from truth with the devices' noise:

* the sun's direction in its sensor frame (α, β; σ ``sun_noise_deg``), only while the sun is
  inside the sensor's 60° field, and its distance from the sun;
* each other sail it detects: its id, bearing (sensor frame) and LED-intensity range, with
  the measured chain's figures (``python -m hil.optical_check range``): detection
  probability 1.0 to 5 km, 0.92 at 8 km, 0.47 at 10 km, 0.02 at 12 km; range noise 0.25 %
  at 1 km growing as (r / 1 km)^1.5 (0.6 % at 2 km, 2.6 % at 5 km, 8 % at 10 km); bearing
  noise 0.002° × the same growth. Sails are taken to see all round (by default; on the
  bench: a sun sensor with its back head, ``[sail.sunsensor] back_flash``), a range to
  every neighbour every second and true LED ranges: the bench's limits are switches;
* the ball, ranged by the stereo rig while within ``ball_track_m``: δZ = Z²/(f·B)·δd with
  f = 1663 px, B = 1 m, δd = 0.1 px.

It never sees velocity or position; it has its own clock (here: sim time).

The bench's limits can be switched on one by one, to see which one costs the grouping:
``--view front`` (sails seen only inside the sun sensor's ±60° field about +e3; ``both``:
a flash receiver on each face), ``--range-period 60 --hello 28`` (a range per hello,
each 28 s long), ``--lambert`` (LED ranges long by 1/√cos ψ, the emitter's LED seen ψ
off its axis), ``--attitude-in-hello`` (with ``--lambert``: the hello states the
emitter's axis, quantised to 0.8°, as at the hello's start; the agent corrects),
``--hold`` (with ``--hello``: no turning while the hello lasts), ``--disc`` (released in
the orbit plane, as the bench's schema places sails) and ``--explore scan``; a switch
that would do nothing without its partner is refused. Printed per
rule, over the seeds: the largest group's share at the end, the number of groups,
collisions (sail–sail and sail–ball events), time to aggregate (≥ 95 % in one group), the
largest group's RMS radius and the mean nearest-neighbour distance. Progress goes to
stderr. Same arguments and seed, same numbers.

The default scenario (:class:`StudyConfig`) and why its numbers:

* sails released within 3 km of the ball (uniform in a sphere, ≥ 300 m apart) with
  2 mm/s dispersion per axis: a carrier's spring release; 3 km keeps everyone inside the
  LED link's sure-detection range (5 km) of someone, and far beyond a group's size;
* link (group) distance 500 m = two desired spacings: a group is sails holding a few
  hundred metres apart, where LED ranging is good to 0.25 % and the stereo rig to ~15 m;
* close sphere 100 m (ten sail sizes); collision: centres within 15 m (two half-diagonals
  of a 10 m × 10 m sail), 37.5 m for the ball (30 m radius);
* attraction sphere 8 km: the LED link still detects 92 % of flashes there (range noise
  6 %, which the trackers average down);
* the sail's light acceleration is at most 9.12e-4 m/s², and a few 1e-4 m/s² in practice
  once the turning time is counted, so a relative speed of 0.3 m/s takes ~1000 s and
  ~150 m to cancel: the knn rule closes at ≤ 0.3 m/s and brakes at 5e-5 m/s²; closing
  3 km that way takes 2–3 hours, hence 4 simulated hours. Each simulated second costs N
  agent steps (~0.2 ms each), so one rule and seed with 10 sails × 4 h takes about 30 s of
  one idle core.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from envsim.attitude import DEFAULT_ATTITUDE
from envsim.physics import local_frame
from envsim.sim import NS_PER_S, Simulation
from flightsw import FlightSoftwareError
from flightsw.agent import AgentConfig, AgentLayer, Contact, ContactKind, SailAgent, Senses, SunFix
from flightsw.behaviours import Turn
from hil import ConfigError
from hil.groups import CollisionCounter, group_metrics, time_to_aggregate

FloatArray = NDArray[np.float64]
BALL_ID = 1000

# The LED link's detection probability against range (brief and hil.optical_check).
_P_DETECT_M = np.array([0.0, 5000.0, 8000.0, 10000.0, 12000.0, 13000.0])
_P_DETECT = np.array([1.0, 1.0, 0.92, 0.47, 0.02, 0.0])


@dataclass(frozen=True)
class StudyConfig:
    """One study scenario (distances m, speeds m/s, times s). See the module docstring."""

    sails: int = 10
    hours: float = 4.0
    spread_m: float = 3000.0
    min_separation_m: float = 300.0
    dispersion_m_s: float = 0.002
    link_m: float = 500.0
    collision_m: float = 15.0
    ball_radius_m: float = 30.0
    attract_radius_m: float = 8000.0
    close_radius_m: float = 100.0
    spacing_m: float = 250.0
    step_deg: float = 1.0
    k_neighbours: int = 4
    sun_noise_deg: float = 0.01
    range_sigma_1km: float = 0.0025
    bearing_sigma_1km_deg: float = 0.002
    ball_track_m: float = 10000.0
    stereo_f_px: float = 1663.0
    stereo_baseline_m: float = 1.0
    stereo_disparity_px: float = 0.1
    sun_fov_deg: float = 60.0
    metrics_every_s: int = 10
    # The bench's limits, off by default (the study's ideal sensing):
    view: str = "all"  # sails seen: "all" round, "front" (±sun_fov_deg of +e3), "both" faces
    range_period_s: int = 0  # a sail's range only every this many s (its hello), 0: each s
    lambert: bool = False  # ranges from an emitter seen ψ off its LEDs' axis: long by 1/√cosψ
    attitude_in_hello: bool = False  # with lambert: hellos state the LED axis (to ~0.7°)
    hello_s: int = 0  # with range_period_s: a hello lasts this long; its axis is its start's
    hold: bool = False  # a sail does not turn while its hello lasts
    disc: bool = False  # release in the orbit plane (the bench schema's), not a sphere
    agent: dict[str, Any] = field(default_factory=dict)  # other AgentConfig fields

    def __post_init__(self) -> None:
        # The messages name the command line's options (python -m hil.grouping_study).
        if self.sails < 2:
            raise ConfigError(f"--sails {self.sails}: expected at least 2")
        if not 0.0 < self.hours < math.inf:
            raise ConfigError(f"--hours {self.hours}: expected a positive duration")
        if not self.min_separation_m <= self.spread_m < math.inf:
            raise ConfigError(f"--spread {self.spread_m}: expected a radius of at least the "
                              f"sails' separation, {self.min_separation_m:g} m")
        if self.view not in ("all", "front", "both"):
            raise ConfigError(f"--view {self.view!r}: expected all, front or both")
        if self.range_period_s < 0:
            raise ConfigError(f"--range-period {self.range_period_s}: expected 0 (a range "
                              "every second) or a period of ≥ 1 s")
        if self.hello_s and not self.range_period_s:
            raise ConfigError(f"--hello {self.hello_s}: only with --range-period (a hello "
                              "shorter than the period between them)")
        if not 0 <= self.hello_s < max(1, self.range_period_s):
            raise ConfigError(f"--hello {self.hello_s}: expected 0 ≤ --hello < --range-period "
                              f"({self.range_period_s})")
        if self.hold and not self.hello_s:
            raise ConfigError("--hold: only with --range-period and --hello (sails hold "
                              "still while their hello lasts; without a hello it does nothing)")
        if self.attitude_in_hello and not self.lambert:
            raise ConfigError("--attitude-in-hello: only with --lambert (the stated axis "
                              "corrects the 1/√cos ψ that --lambert puts in the LED ranges; "
                              "without it there is nothing to correct)")

    def agent_config(self, rule: str) -> AgentConfig:
        """The agent's config for ``rule`` with this scenario's spheres.

        ``knn3``, ``knn1`` …: the knn rule with that many neighbours (``knn``: ``k_neighbours``).
        """
        k = self.k_neighbours
        if rule.startswith("knn") and rule[3:].isdigit():
            rule, k = "knn", int(rule[3:])
        return AgentConfig(rule=rule, k_neighbours=k,
                           attract_radius_m=self.attract_radius_m,
                           close_radius_m=self.close_radius_m, spacing_m=self.spacing_m,
                           step_deg=self.step_deg, led_range_sigma_1km=self.range_sigma_1km,
                           **self.agent)


@dataclass
class StudyResult:
    """One run: the final metrics, the events and the time series."""

    rule: str
    seed: int
    sails: int
    sim_s: int
    wall_s: float
    final_share: float
    final_groups: int
    final_radius_m: float
    final_speed_m_s: float
    final_nn_mean_m: float
    final_nn_min_m: float
    min_nn_m: float
    collisions: int
    ball_collisions: int
    aggregate_s: float | None
    layers: dict[str, int]
    times_s: list[float] = field(default_factory=list)
    share: list[float] = field(default_factory=list)
    groups: list[int] = field(default_factory=list)

    def row(self) -> dict[str, Any]:
        """The summary without the time series."""
        d = asdict(self)
        for k in ("times_s", "share", "groups"):
            d.pop(k)
        return d


def _initial_offsets(cfg: StudyConfig, rng: np.random.Generator) -> FloatArray:
    """Sail offsets from the ball: uniform in a sphere, each ≥ min_separation from all."""
    out: list[FloatArray] = []
    for _ in range(100000):
        p = rng.uniform(-cfg.spread_m, cfg.spread_m, 3)
        if cfg.disc:
            p[2] = 0.0
        if np.linalg.norm(p) > cfg.spread_m or np.linalg.norm(p) < cfg.min_separation_m:
            continue
        if all(np.linalg.norm(p - q) >= cfg.min_separation_m for q in out):
            out.append(p)
            if len(out) == cfg.sails:
                return np.array(out)
    raise ConfigError(f"cannot place {cfg.sails} sails ≥ {cfg.min_separation_m} m apart "
                      f"within {cfg.spread_m} m; raise spread_m")


def _growth(r: FloatArray) -> FloatArray:
    return np.asarray(np.maximum(1.0, r / 1000.0) ** 1.5, dtype=np.float64)


class GroupingWorld:
    """The sails, the ball and their agents, stepped together one second at a time."""

    def __init__(self, cfg: StudyConfig, rule: str, seed: int) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.sim = Simulation(constants="paper", integrator="symplectic-euler")
        self.ball = self.sim.add_ball(r_au=1.0)
        s = self.sim.state
        offsets = _initial_offsets(cfg, self.rng)
        for off in offsets:
            v = s.vel_m_s[self.ball] + self.rng.normal(0.0, cfg.dispersion_m_s, 3)
            self.sim.add_sail(pos_m=s.pos_m[self.ball] + off, vel_m_s=v,
                              attitude=DEFAULT_ATTITUDE)
        self.sail_idx = np.array([i for i in range(s.n_bodies) if i != self.ball])
        acfg = cfg.agent_config(rule)
        self.agents = [SailAgent(acfg, seed=seed * 1009 + i) for i in range(cfg.sails)]
        self.step_deg = acfg.step_deg
        self.cos_fov = math.cos(math.radians(cfg.sun_fov_deg))
        # Each sail's hello phase (range_period_s): when in the period its range comes.
        self.hello_phase = self.rng.integers(0, max(1, cfg.range_period_s), cfg.sails)
        self.axis_at_start = self.sim.state.attitude[self.sail_idx][:, :, 2].copy()

    def senses(self) -> list[Senses]:
        """What every sail's devices report this second, from truth with noise."""
        cfg, rng, st = self.cfg, self.rng, self.sim.state
        n = cfg.sails
        pos = st.pos_m[self.sail_idx]
        att = st.attitude[self.sail_idx]
        s_hat, t_hat, h_hat = local_frame(pos)
        inertial_from_body = np.stack([s_hat, t_hat, h_hat], axis=-1) @ att  # (n, 3, 3)
        # The sun's direction in the body frame: Rᵀ Mᵀ (−ŝ) = −(first row of R).
        sun_b = -att[:, 0, :]
        others = np.vstack([pos, st.pos_m[self.ball:self.ball + 1]])  # sails, then ball
        rel = others[None, :, :] - pos[:, None, :]  # (n, n + 1, 3)
        rng_true = np.linalg.norm(rel, axis=-1)
        rel[np.arange(n), np.arange(n)] = (1.0, 0.0, 0.0)  # itself: never seen, kept finite
        rng_true[np.arange(n), np.arange(n)] = np.inf
        unit = rel / np.where(np.isfinite(rng_true), rng_true, 1.0)[..., None]
        bearing = np.einsum("nki,nmk->nmi", inertial_from_body, unit)
        sig_b = np.radians(cfg.bearing_sigma_1km_deg) * _growth(rng_true)
        sig_b[:, n] = np.radians(0.01)
        sig_b[np.arange(n), np.arange(n)] = 0.0
        bearing = bearing + rng.normal(size=bearing.shape) * sig_b[..., None]
        bearing /= np.linalg.norm(bearing, axis=-1, keepdims=True)
        sig_r = cfg.range_sigma_1km * rng_true * _growth(rng_true)
        apparent = rng_true.copy()  # the range the irradiance gives (Lambertian emitters)
        if cfg.lambert:
            e3 = inertial_from_body[:, :, 2]  # (n, 3): each sail's LED axis (±e3 faces)
            cos_psi = np.abs(np.einsum("jk,ijk->ij", e3, unit[:, :n]))  # emitter j → i
            cos_psi[np.arange(n), np.arange(n)] = 1.0
            stretch = 1.0 / np.sqrt(np.maximum(cos_psi, 1e-6))
            apparent[:, :n] *= stretch
            sig_r = cfg.range_sigma_1km * apparent * _growth(apparent)
        z = rng_true[:, n]
        sig_r[:, n] = z * z / (cfg.stereo_f_px * cfg.stereo_baseline_m) \
            * cfg.stereo_disparity_px
        meas = rng_true + rng.normal(size=rng_true.shape) * np.where(
            np.isfinite(sig_r), sig_r, 0.0)
        if cfg.lambert:
            meas[:, :n] *= stretch
        seen = rng.random(rng_true.shape) < np.interp(apparent, _P_DETECT_M, _P_DETECT)
        if cfg.view != "all":
            bz = bearing[:, :n, 2]
            seen[:, :n] &= (np.abs(bz) if cfg.view == "both" else bz) >= self.cos_fov
        if cfg.range_period_s:
            t_s = self.sim.t_ns // NS_PER_S
            seen[:, :n] &= ((t_s + self.hello_phase) % cfg.range_period_s == 0)[None, :]
        seen[:, n] = rng_true[:, n] < cfg.ball_track_m
        axis_l: list[Any] = [None] * n
        hold = np.zeros(n, dtype=bool)
        if cfg.range_period_s:
            t_s = self.sim.t_ns // NS_PER_S
            phase = (t_s + self.hello_phase) % cfg.range_period_s
            begins = phase == (cfg.range_period_s - cfg.hello_s) % cfg.range_period_s
            self.axis_at_start[begins] = att[begins, :, 2]  # stated as the hello begins
            hold = phase >= cfg.range_period_s - cfg.hello_s if cfg.hold else hold
        else:
            self.axis_at_start = att[:, :, 2].copy()
        if cfg.lambert and cfg.attitude_in_hello:  # e3 in the local (= sun) frame, quantised
            axis = self.axis_at_start + rng.uniform(-0.0087, 0.0087, (n, 3))
            axis_l = (axis / np.linalg.norm(axis, axis=-1, keepdims=True)).tolist()
        r_sun = np.linalg.norm(pos, axis=-1) / self.sim.constants.au_m
        noise = rng.normal(0.0, np.radians(cfg.sun_noise_deg), (n, 2))
        out = []
        t_ns = self.sim.t_ns
        # Plain lists: the per-sail loop below reads single elements.
        sun_l, noise_l, r_sun_l = sun_b.tolist(), noise.tolist(), r_sun.tolist()
        bearing_l, meas_l, sig_l = bearing.tolist(), meas.tolist(), sig_r.tolist()
        seen_l = [np.flatnonzero(row).tolist() for row in seen]
        for i in range(n):
            dx, dy, dz = sun_l[i]
            sun = None
            if dz >= self.cos_fov:
                sun = SunFix(math.degrees(math.atan(dx / dz) + noise_l[i][0]),
                             math.degrees(math.atan(dy / dz) + noise_l[i][1]), r_sun_l[i])
            contacts = []
            for j in seen_l[i]:
                b = bearing_l[i][j]
                if j == n:
                    contacts.append(Contact(BALL_ID, ContactKind.BALL, meas_l[i][j],
                                            (b[0], b[1], b[2]), sig_l[i][j]))
                else:
                    ax = axis_l[j]
                    contacts.append(Contact(j, ContactKind.SAIL, meas_l[i][j],
                                            (b[0], b[1], b[2]), None,
                                            None if ax is None else (ax[0], ax[1], ax[2])))
            out.append(Senses(t_ns, sun, tuple(contacts), hold=bool(hold[i])))
        return out


def run_study(cfg: StudyConfig, rule: str, seed: int,
              progress: Callable[[int, int], None] | None = None) -> StudyResult:
    """Run one rule on one seed; ``progress(done_s, total_s)`` is called now and then."""
    wall0 = time.perf_counter()
    world = GroupingWorld(cfg, rule, seed)
    sim = world.sim
    total = round(cfg.hours * 3600.0)
    sails_c = CollisionCounter(cfg.sails, cfg.collision_m)
    ball_c = CollisionCounter(2, cfg.ball_radius_m + 0.5 * cfg.collision_m)
    layers: Counter[str] = Counter()
    times: list[int] = []
    series = []
    min_nn = math.inf
    st = sim.state
    for k in range(total + 1):
        pos = st.pos_m[world.sail_idx]
        sails_c.update(pos)
        ball_pos = st.pos_m[world.ball]
        d_ball = np.linalg.norm(pos - ball_pos, axis=-1)
        nearest = int(np.argmin(d_ball))
        ball_c.update(np.array([ball_pos, pos[nearest]]))
        if k % cfg.metrics_every_s == 0 or k == total:
            m = group_metrics(pos, cfg.link_m, cfg.collision_m, st.vel_m_s[world.sail_idx])
            times.append(sim.t_ns)
            series.append(m)
            min_nn = min(min_nn, float(m.nn_min_m))
        if k == total:
            break
        for agent, body, senses in zip(world.agents, world.sail_idx, world.senses(),
                                       strict=True):
            step = agent.step(senses)
            layers[AgentLayer(step.layer).name.lower()] += 1
            if step.turn is not Turn.NONE:
                sim.turn(int(body), int(step.turn), world.step_deg)
        sim.step(1)
        if progress is not None and (k + 1) % 600 == 0:
            progress(k + 1, total)
    last = series[-1]
    share = np.array([float(m.largest_share) for m in series])
    t_agg = time_to_aggregate(np.array(times), share)
    return StudyResult(
        rule=rule, seed=seed, sails=cfg.sails, sim_s=total,
        wall_s=round(time.perf_counter() - wall0, 2),
        final_share=float(last.largest_share), final_groups=int(last.n_groups),
        final_radius_m=float(last.largest_radius_m),
        final_speed_m_s=float(last.largest_speed_m_s),
        final_nn_mean_m=float(last.nn_mean_m), final_nn_min_m=float(last.nn_min_m),
        min_nn_m=min_nn, collisions=sails_c.events, ball_collisions=ball_c.events,
        aggregate_s=None if t_agg is None else t_agg / NS_PER_S,
        layers=dict(layers),
        times_s=[t / NS_PER_S for t in times], share=share.tolist(),
        groups=[int(m.n_groups) for m in series],
    )


def _fmt(v: float | None, spec: str) -> str:
    return "never" if v is None else format(v, spec)


def table(results: Sequence[StudyResult]) -> str:
    """The per-run rows and a per-rule line over the seeds."""
    head = (f"{'rule':>8} {'seed':>4} {'share':>6} {'groups':>6} {'coll':>4} {'ball':>4} "
            f"{'t_agg h':>7} {'radius m':>8} {'NN mean m':>9} {'NN min m':>8} "
            f"{'rel v mm/s':>10}")
    lines = [head]
    for r in results:
        lines.append(
            f"{r.rule:>8} {r.seed:>4} {r.final_share:6.2f} {r.final_groups:6d} "
            f"{r.collisions:4d} {r.ball_collisions:4d} "
            f"{_fmt(None if r.aggregate_s is None else r.aggregate_s / 3600, '7.2f'):>7} "
            f"{r.final_radius_m:8.0f} {r.final_nn_mean_m:9.0f} {r.min_nn_m:8.1f} "
            f"{1000 * r.final_speed_m_s:10.1f}")
    for rule in dict.fromkeys(r.rule for r in results):
        rs = [r for r in results if r.rule == rule]
        agg = [r.aggregate_s for r in rs if r.aggregate_s is not None]
        lines.append(
            f"{rule:>8} {'all':>4} {np.mean([r.final_share for r in rs]):6.2f} "
            f"{np.mean([r.final_groups for r in rs]):6.1f} "
            f"{sum(r.collisions for r in rs):4d} {sum(r.ball_collisions for r in rs):4d} "
            f"{len(agg)}/{len(rs)} agg "
            f"{_fmt(max(agg) / 3600 if agg else None, '.2f')} h max")
    return "\n".join(lines)


def _seeds(text: str) -> list[int]:
    """``--seeds``: comma-separated integers ≥ 0 (numpy's seeds), at least one."""
    seeds = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        try:
            seed = int(item)
        except ValueError:
            seed = -1
        if seed < 0:
            raise ConfigError(f"--seeds {text!r}: {item!r} is not a seed; expected "
                              "comma-separated integers ≥ 0, e.g. 1,2,3")
        seeds.append(seed)
    if not seeds:
        raise ConfigError(f"--seeds {text!r}: expected comma-separated integers ≥ 0, "
                          "e.g. 1,2,3")
    return seeds


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.grouping_study``: both rules, several seeds, one table."""
    p = argparse.ArgumentParser(prog="python -m hil.grouping_study",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--sails", type=int, default=StudyConfig.sails)
    p.add_argument("--rule", default="closest,knn",
                   help="comma-separated: closest, knn, knnK (knn with K neighbours)")
    p.add_argument("--hours", type=float, default=StudyConfig.hours)
    p.add_argument("--seeds", default="1,2,3", help="comma-separated integers ≥ 0")
    p.add_argument("--k", type=int, default=StudyConfig.k_neighbours, dest="k_neighbours",
                   help="neighbours for the knn rule")
    p.add_argument("--spread", type=float, default=StudyConfig.spread_m, dest="spread_m",
                   help="initial spread radius, m")
    p.add_argument("--view", default=StudyConfig.view, choices=("all", "front", "both"),
                   help="sails seen all round (the study's), in the front sensor's field "
                        "(the bench's), or by sensors on both faces")
    p.add_argument("--range-period", type=int, default=0, dest="range_period_s",
                   help="a sail's range only every this many s (the bench: its hello)")
    p.add_argument("--lambert", action="store_true",
                   help="LED ranges long by 1/√cos ψ off the emitter's axis (the bench's)")
    p.add_argument("--attitude-in-hello", action="store_true",
                   help="with --lambert (refused without): receivers correct cos ψ from "
                        "the sender's attitude")
    p.add_argument("--hello", type=int, default=0, dest="hello_s",
                   help="with --range-period: a hello lasts this many s (the bench: 28); "
                        "its axis is the one at its start")
    p.add_argument("--hold", action="store_true",
                   help="with --hello: sails do not turn while their hello lasts (the "
                        "bench's agents)")
    p.add_argument("--disc", action="store_true",
                   help="release in the orbit plane (the bench scenario's), not a sphere")
    p.add_argument("--explore", choices=("tack", "scan"), default=None,
                   help="the agent's explore (default: the agent's own, tack)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    args = p.parse_args(argv)
    try:
        rules = [r.strip() for r in args.rule.split(",") if r.strip()]
        if not rules:
            raise ConfigError(f"--rule {args.rule!r}: expected comma-separated rules: "
                              "closest, knn, knnK")
        seeds = _seeds(args.seeds)
        cfg = replace(StudyConfig(), sails=args.sails, hours=args.hours,
                      k_neighbours=args.k_neighbours, spread_m=args.spread_m,
                      view=args.view, range_period_s=args.range_period_s,
                      lambert=args.lambert, attitude_in_hello=args.attitude_in_hello,
                      hello_s=args.hello_s, hold=args.hold, disc=args.disc,
                      agent={} if args.explore is None else {"explore": args.explore})
        try:
            AgentConfig(k_neighbours=cfg.k_neighbours)
        except FlightSoftwareError as exc:
            raise ConfigError(f"--k {cfg.k_neighbours}: {exc}") from None
        for r in rules:
            try:
                cfg.agent_config(r)
            except FlightSoftwareError as exc:
                raise ConfigError(f"--rule {r}: {exc}") from None
    except (ValueError, ConfigError, FlightSoftwareError) as exc:
        print(f"grouping_study: {exc}", file=sys.stderr)
        return 2
    results = []
    for rule in rules:
        for seed in seeds:
            def show(done: int, total: int, rule: str = rule, seed: int = seed) -> None:
                print(f"\r{rule} seed {seed}: {done / 3600:5.2f} / {total / 3600:.2f} h",
                      end="", file=sys.stderr, flush=True)
            res = run_study(cfg, rule, seed, show)
            print(f"\r{rule} seed {seed}: share {res.final_share:.2f}, "
                  f"{res.collisions} collisions, {res.wall_s:.1f} s wall", file=sys.stderr)
            results.append(res)
    if args.json:
        print(json.dumps({"config": asdict(cfg), "results": [r.row() for r in results]},
                         indent=2))
    else:
        print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
