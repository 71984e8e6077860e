"""The Sail Agent's control architecture (the paper's section 7): pure, no I/O, no clock.

An internal state sits above every behaviour layer; the layers form a subsumption stack in
which the highest layer with an opinion inhibits the ones below it::

    state            layers in force, highest first
    ─────────────    ───────────────────────────────────────────────────────────
    SAFE             safe: go edge-on (a needed device is lost); nothing else runs
    SELF_DESTRUCT    attract only: the closest object, no close sphere (to collide)
    GROUP            avoid ▸ attract ▸ explore
    MESSENGER        avoid ▸ attract (its partner sail only) ▸ explore
    EXPLORE          avoid ▸ explore

* **avoid** — the closest neighbour (or the ball) inside the close sphere;
* **attract** — the closest neighbour or the ball inside the attraction sphere (rule
  ``closest``, the paper's), or the k nearest sails (rule ``knn``, see below);
* **explore** — a random configuration, kept while it brings the nearest thing in view
  closer, re-chosen otherwise; with nothing in view, re-chosen every ``explore_dwell_s``
  (``explore = "tack"``, the paper's), or (``"scan"``) edge-on, no force, the sensor's
  field stepped round the sun line 60° at a time, ``explore_dwell_s`` at each step.

A *configuration* is a sail orientation and tack: a direction of the sail's facing normal
in the sun frame (below), i.e. a direction of its light force, or ``coast`` (edge-on, no
force). The layer that wins picks a configuration; a servo then turns the sail towards it,
one turning (CC, CW, UP, DOWN) per second at most. :meth:`SailAgent.step` returns the
turning, the layer that won, the state, the configuration and a short reason — "which
layer won each second and why", for telemetry.

The reward rule (paper §6.1): a configuration is kept while it has the desired effect and
re-chosen at random otherwise. The sail knows no velocity, so the effect is measured from
successive range measurements: each contact is tracked by a two-state (range, range rate)
Kalman filter fed with its range measurements and their known noise, and a configuration
is judged by the change of the filtered range over ``eval_s`` once the sail has turned to
it (attract: the range must fall; avoid: it must rise). The explore layer uses it in both
rules; rule ``closest`` uses it for avoid and attract too.

Rule ``closest`` is the paper's exactly: one target (the closest object), a configuration
drawn uniformly at random among the others whenever the current one fails.

Rule ``knn`` is the improvement. Links to the closest neighbour only split a swarm into
mutual pairs; links to the 3–5 nearest make the neighbour graph connected (the k-nearest-
neighbour graph of a random point set is connected with high probability once k grows like
log N), and Olfati-Saber (2006) shows that a gradient on a pair potential over neighbours
*plus a velocity-matching term* is what keeps a flock from fragmenting and colliding. So
``knn`` attracts to the k nearest sails (the ball only enters avoidance: a gravity-only
ball cannot be braked against from the sunward side, see below), each towards a spacing
``spacing_m``. The sail knows no velocity, but it measures each neighbour's range and
bearing every second; its trackers turn these into a relative velocity in the sun frame.
The reference velocity for a neighbour closes along the line of sight at most at
``v_max_m_s`` and slow enough to stop at ``brake_accel_m_s2`` (no overshoot), and is zero
across it (velocity matching). The configuration is the one whose light force, over the
response time, best drives all k relative velocities to their references, with a charge
for the turning it needs so that the sail does not chase a new choice every few seconds;
ties are drawn at random. Its avoid layer is triggered by the close sphere *or* by a
predicted entry into it within ``avoid_lookahead_s``, and asks for an opening velocity.

Frames. The *sensor frame* is the body frame (e1, e2, e3; the sun sensor looks along +e3;
conventions of the actuator's datasheet: CC turns the body by +step about e2, CW by −step,
UP by −step about e1, DOWN by +step). The *sun frame* is built from the sun direction and
the sail's own north reference: x = ŝ (sun → sail), z = north made normal to ŝ, y = z × x
(≈ the orbital transverse t̂). The sail keeps an estimate of the sun direction and of north
in body axes; the sun sensor replaces the former whenever it sees the sun, and both are
carried through each commanded turning (dead reckoning), which is how the sail knows where
it is pointing when edge-on, with the sun out of the sensor's view.

The light force of a flat sail with f_r = 1 is k (AU/r)² cos²c along the facing normal
(c: its angle to ŝ), so it always has a component away from the sun: relative to a
neighbour, a sail can speed away from the sun by thrusting, and towards it only by coasting
while the neighbour thrusts. Both rules use the same force model and the same trackers.
"""

from __future__ import annotations

import enum
import functools
import math
import random
from dataclasses import dataclass, field
from typing import NamedTuple

from flightsw import ConfigError
from flightsw.behaviours import Turn

NS = 1_000_000_000
Vec = tuple[float, float, float]

RULES = ("closest", "knn")
EXPLORES = ("tack", "scan")
SCAN_STEP_DEG = 60.0  # the scan moves −e3 on by this round the sun line (field: ±60°)


class AgentState(enum.IntEnum):
    """The internal state above all layers (telemetry: the agent's mode)."""

    GROUP = 1
    EXPLORE = 2
    SAFE = 3
    MESSENGER = 4
    SELF_DESTRUCT = 5


class AgentLayer(enum.IntEnum):
    """The layer that won a step (FSW_Estimates.Behaviour: 5, then 7 and up, beside the
    values of :class:`flightsw.behaviours.Layer`)."""

    NONE = 0
    SAFE = 5
    AVOID = 7
    ATTRACT = 8
    EXPLORE = 9


class ContactKind(enum.IntEnum):
    """What a contact is."""

    SAIL = 1
    BALL = 2


class SunFix(NamedTuple):
    """The sun as the sun sensor reports it: tan α = x/z, tan β = y/z in the sensor frame."""

    alpha_deg: float
    beta_deg: float
    distance_au: float | None = None


class Contact(NamedTuple):
    """One object in view this step (a named tuple: dozens are built every second).

    ``ident``: a sail's id from its firefly messages (the ball's any fixed id);
    ``bearing``: unit vector towards it in the sensor frame; ``range_m``: its measured
    range (LED intensity for a sail, the stereo rig for the ball); ``range_sigma_m``: that
    measurement's standard deviation, or None for the LED-ranging model of the config.
    ``emitter_axis_s``: for an LED range, the emitter's LED axis (its body e3; LEDs on both
    faces) in the sun frame, as its hello says. An LED seen ψ off its axis sends I₀ cosⁿψ,
    so √(I₀/E) is long by cos^(−n/2)ψ; with the axis the agent takes that out (and widens
    σ for the axis's error), without it it takes the range as given.
    """

    ident: int
    kind: ContactKind
    range_m: float
    bearing: Vec
    range_sigma_m: float | None = None
    emitter_axis_s: Vec | None = None


@dataclass(frozen=True)
class Senses:
    """Everything one step sees. ``time_ns``: the sail's own clock; ``sun``: None when the
    sun is out of view or the record is stale; ``devices_ok``: False when a device the
    agent needs is lost (``lost`` names it); ``hold``: the sail's LEDs are sending (its
    hello): no turning now, so that the receivers range on a steady emitter whose axis
    the hello states."""

    time_ns: int
    sun: SunFix | None
    contacts: tuple[Contact, ...] = ()
    devices_ok: bool = True
    lost: str = ""
    hold: bool = False


@dataclass(frozen=True)
class Configuration:
    """A sail orientation and tack: the facing normal's cone angle from ŝ and its clock
    angle about ŝ (0: towards +y ≈ t̂, 90°: towards +z ≈ north), or edge-on (coast)."""

    name: str
    cone_deg: float
    clock_deg: float = 0.0
    coast: bool = False
    stare: bool = False  # the scan's: −e3 itself at this cone and clock (the sensor opposite)

    @functools.cached_property
    def normal_s(self) -> Vec:
        """The facing normal in the sun frame (for coast: any normal across ŝ)."""
        c, k = math.radians(self.cone_deg), math.radians(self.clock_deg)
        return (math.cos(c), math.sin(c) * math.cos(k), math.sin(c) * math.sin(k))

    @functools.cached_property
    def force_share(self) -> float:
        """cos² of the cone angle: the share of the normal-incidence light force (0 coast)."""
        return 0.0 if self.coast else math.cos(math.radians(self.cone_deg)) ** 2


def default_configurations() -> tuple[Configuration, ...]:
    """Coast, face-on, and lift at 35.26° (the maximum) and 55° towards ±t̂ and ±north.

    55° keeps the sun inside the sensor's 60° field with margin and gives more sideways
    than outward force (tan 55° = 1.43); 35.26° gives the most sideways force.
    """
    out = [Configuration("coast", 90.0, coast=True), Configuration("face", 0.0)]
    for cone in (35.26, 55.0):
        for clock, tack in ((0.0, "+t"), (90.0, "+n"), (180.0, "-t"), (270.0, "-n")):
            out.append(Configuration(f"{tack}{cone:.0f}", cone, clock))
    return tuple(out)


@dataclass(frozen=True)
class AgentConfig:
    """The agent's settings (distances in m, times in s, accelerations in m/s²)."""

    rule: str = "knn"
    k_neighbours: int = 4
    attract_radius_m: float = 8000.0
    close_radius_m: float = 100.0
    spacing_m: float = 250.0
    step_deg: float = 1.0
    light_accel_1au_m_s2: float = 9.12e-4  # this sail's: 100 m², 1 kg (its datasheet)
    eval_s: float = 30.0
    max_turn_s: float = 200.0
    explore_dwell_s: float = 600.0
    explore: str = "tack"
    track_timeout_s: float = 200.0  # ≥ 3 hello periods (60 s): ranges come per hello
    led_range_sigma_1km: float = 0.0025  # relative, at 1 km; grows as (r / 1 km)^1.5
    led_beam_exponent: float = 1.0  # the emitters' cosⁿψ beam (1: Lambertian)
    led_axis_sigma_deg: float = 1.0  # error of a hello's LED axis (quantised, dead-reckoned)
    led_min_cos: float = 0.2  # an LED range seen further off axis than this is not used
    v_max_m_s: float = 0.3
    brake_accel_m_s2: float = 5e-5
    response_s: float = 150.0
    avoid_lookahead_s: float = 300.0
    avoid_open_m_s: float = 0.1
    replan_s: float = 10.0
    near_best: float = 0.1
    partner: int | None = None  # the messenger's partner sail
    boot_sun_body: Vec = (1.0, 0.0, 0.0)  # deployed edge-on: the sun along +e1
    configurations: tuple[Configuration, ...] = field(default_factory=default_configurations)

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ConfigError(f"agent rule {self.rule!r}; expected one of {RULES}")
        if self.explore not in EXPLORES:
            raise ConfigError(f"agent explore {self.explore!r}; expected one of {EXPLORES}")
        if not 1 <= self.k_neighbours <= 32:
            raise ConfigError(f"k_neighbours {self.k_neighbours}; expected 1 … 32")
        if not 0.0 < self.close_radius_m < self.attract_radius_m:
            raise ConfigError(
                f"close_radius_m {self.close_radius_m} and attract_radius_m "
                f"{self.attract_radius_m}: expected 0 < close < attract")
        if not self.close_radius_m <= self.spacing_m < self.attract_radius_m:
            raise ConfigError(f"spacing_m {self.spacing_m}: expected close ≤ spacing < attract")
        if not 0.0 < self.step_deg <= 10.0:
            raise ConfigError(f"step_deg {self.step_deg}; expected 0 < step_deg ≤ 10")
        if not any(c.coast for c in self.configurations) or len(self.configurations) < 3:
            raise ConfigError("configurations need coast and at least two force directions")


@dataclass(frozen=True)
class AgentStep:
    """One step's outcome."""

    turn: Turn
    layer: AgentLayer
    state: AgentState
    config: str
    reason: str


# -- small vector helpers (pure Python: a handful of 3-vectors per step) ------------------
def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit(a: Vec) -> Vec:
    n = math.sqrt(_dot(a, a))
    return (a[0] / n, a[1] / n, a[2] / n)


def _cross(a: Vec, b: Vec) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _rotate_into_body(v: Vec, turn: Turn, step_rad: float) -> Vec:
    """Body coordinates, after ``turn``, of a direction fixed in space (Bᵀ v)."""
    c, s = math.cos(step_rad), math.sin(step_rad)
    x, y, z = v
    if turn is Turn.CC:  # B = rot_y(+step)
        return (c * x - s * z, y, s * x + c * z)
    if turn is Turn.CW:  # B = rot_y(−step)
        return (c * x + s * z, y, -s * x + c * z)
    if turn is Turn.UP:  # B = rot_x(−step)
        return (x, c * y - s * z, s * y + c * z)
    if turn is Turn.DOWN:  # B = rot_x(+step)
        return (x, c * y + s * z, -s * y + c * z)
    return v


def sun_body_from_fix(fix: SunFix) -> Vec:
    """The unit vector towards the sun in the sensor frame from α and β."""
    return _unit((math.tan(math.radians(fix.alpha_deg)),
                  math.tan(math.radians(fix.beta_deg)), 1.0))


@dataclass(frozen=True)
class SunFrame:
    """The sun frame's axes in body coordinates."""

    x: Vec
    y: Vec
    z: Vec

    @classmethod
    def build(cls, sun_body: Vec, north_body: Vec) -> SunFrame:
        """x = ŝ = −sun, z = north normal to x, y = z × x."""
        x = (-sun_body[0], -sun_body[1], -sun_body[2])
        p = _dot(north_body, x)
        z = _unit((north_body[0] - p * x[0], north_body[1] - p * x[1],
                   north_body[2] - p * x[2]))
        return cls(x, _cross(z, x), z)

    def to_s(self, v_body: Vec) -> Vec:
        """A body vector in sun-frame components."""
        return (_dot(v_body, self.x), _dot(v_body, self.y), _dot(v_body, self.z))

    def back_normal(self) -> Vec:
        """−e3 (the face opposite the sensor) in the sun frame, never flipped: the facing
        normal whenever the sensor looks sunward, and the same face when edge-on."""
        return (-self.x[2], -self.y[2], -self.z[2])

    def facing_normal(self) -> Vec:
        """The sail normal turned away from the sun, in the sun frame."""
        n = (self.x[2], self.y[2], self.z[2])  # body e3 in the sun frame
        return n if n[0] >= 0.0 else (-n[0], -n[1], -n[2])


def pack_axis(axis_s: Vec) -> bytes:
    """A unit vector in the sun frame as two bytes: its cone angle from ŝ (0 … 180° in 255
    steps, 0.71°) and its clock angle about ŝ from +y towards +z (256 steps, 1.41°); the
    worst error is √(0.35² + 0.70²) = 0.79° of arc. For a hello's LED axis."""
    x, y, z = _unit(axis_s)
    cone = math.degrees(math.acos(max(-1.0, min(1.0, x))))
    clock = math.degrees(math.atan2(z, y)) % 360.0
    return bytes((round(cone / 180.0 * 255.0), round(clock / 360.0 * 256.0) % 256))


def unpack_axis(data: bytes) -> Vec:
    """The unit vector :func:`pack_axis` packed (two bytes)."""
    if len(data) != 2:
        raise ValueError(f"an axis is 2 bytes, got {len(data)}")
    c, k = math.radians(data[0] * 180.0 / 255.0), math.radians(data[1] * 360.0 / 256.0)
    return (math.cos(c), math.sin(c) * math.cos(k), math.sin(c) * math.sin(k))


# -- range tracking -----------------------------------------------------------------------
class Track:
    """One contact, tracked by constant-velocity Kalman filters fed with its measurements.

    Two filters share one covariance (same model, same measurement variance, so the same
    gains): range and range rate from the ranges alone (what the reward rule judges), and
    the relative position r·b and velocity in the sun frame from range and bearing (what
    the knn rule's velocity term needs; the bearing is precise, so this variance is a
    conservative bound across the line of sight).
    """

    __slots__ = ("bearing_s", "kind", "p_rr", "p_rv", "p_vv", "pos_s", "range_m",
                 "rate_m_s", "t_ns", "updates", "vel_s")

    Q_M2_S3 = 2.5e-5  # white-acceleration density: ~0.05 m/s of rate change per 100 s

    def __init__(self, kind: ContactKind, t_ns: int, z_m: float, sigma_m: float,
                 bearing_s: Vec) -> None:
        self.kind = kind
        self.range_m, self.rate_m_s = z_m, 0.0
        self.p_rr, self.p_rv, self.p_vv = sigma_m * sigma_m, 0.0, 0.25  # rate 0 ± 0.5 m/s
        self.t_ns = t_ns
        self.bearing_s = bearing_s
        self.pos_s: Vec = (z_m * bearing_s[0], z_m * bearing_s[1], z_m * bearing_s[2])
        self.vel_s: Vec = (0.0, 0.0, 0.0)
        self.updates = 1

    def update(self, t_ns: int, z_m: float, sigma_m: float, bearing_s: Vec) -> None:
        """Predict to ``t_ns`` and fold in one measurement (range, bearing in the sun
        frame of this step)."""
        dt = (t_ns - self.t_ns) / NS
        p, v = self.pos_s, self.vel_s
        if dt > 0.0:
            q = self.Q_M2_S3
            self.range_m += self.rate_m_s * dt
            p = (p[0] + dt * v[0], p[1] + dt * v[1], p[2] + dt * v[2])
            self.p_rr += dt * (2.0 * self.p_rv + dt * self.p_vv) + q * dt ** 3 / 3.0
            self.p_rv += dt * self.p_vv + q * dt * dt / 2.0
            self.p_vv += q * dt
        s = self.p_rr + sigma_m * sigma_m
        k_r, k_v = self.p_rr / s, self.p_rv / s
        innov = z_m - self.range_m
        self.range_m += k_r * innov
        self.rate_m_s += k_v * innov
        d0, d1, d2 = (z_m * bearing_s[0] - p[0], z_m * bearing_s[1] - p[1],
                      z_m * bearing_s[2] - p[2])
        self.pos_s = (p[0] + k_r * d0, p[1] + k_r * d1, p[2] + k_r * d2)
        self.vel_s = (v[0] + k_v * d0, v[1] + k_v * d1, v[2] + k_v * d2)
        self.p_vv -= k_v * self.p_rv
        self.p_rv -= k_v * self.p_rr
        self.p_rr -= k_r * self.p_rr
        self.t_ns = t_ns
        self.bearing_s = bearing_s
        self.updates += 1


@dataclass
class _Trial:
    """The configuration under trial and what the reward rule measures about it."""

    config: Configuration
    target: int | None = None
    start_ns: int = 0
    reached_ns: int | None = None
    ref_ns: int | None = None
    ref_value: float = 0.0


class SailAgent:
    """One sail's agent: ``step(senses)`` once per sensing cycle gives the turning."""

    def __init__(self, config: AgentConfig | None = None, seed: int = 0,
                 state: AgentState = AgentState.GROUP) -> None:
        self.config = config if config is not None else AgentConfig()
        self.rng = random.Random(seed)
        self.mission_state = state
        self.state = state
        self.tracks: dict[int, Track] = {}
        self.sun_body: Vec = _unit(self.config.boot_sun_body)
        self.north_body: Vec = (0.0, 1.0, 0.0)  # e2 is deployed along the ecliptic north
        self.sun_seen = False
        self.sun_distance_au = 1.0
        self.last_turn_ns: int | None = None
        self.now_ns = 0
        self.layer = AgentLayer.NONE
        self._step_rad = math.radians(self.config.step_deg)
        self._coast = next(c for c in self.config.configurations if c.coast)
        self.trial = _Trial(self._coast)
        self._last_plan_ns: int | None = None
        self._near: list[tuple[float, int, Track]] = []
        self._scan_clock_deg = 0.0  # explore "scan": where −e3 goes next (sun-frame clock)
        self._frame = SunFrame.build(self.sun_body, self.north_body)

    # -- the state above the layers -------------------------------------------------------
    def command(self, state: AgentState) -> None:
        """Set the mission state (from the mission or a firefly message). SAFE is entered
        and left by device health alone."""
        if state is AgentState.SAFE:
            raise ConfigError("SAFE follows device health; command another state")
        self.mission_state = state

    def led_axis_s(self) -> Vec:
        """This sail's LED axis (body e3) in the sun frame, as the agent knows it now (its
        last sun fix and every turning since): what its hello tells receivers."""
        f = SunFrame.build(self.sun_body, self.north_body)
        return (f.x[2], f.y[2], f.z[2])

    def nearest(self) -> tuple[int, float] | None:
        """The nearest tracked contact after the last step: (id, predicted range m)."""
        if not self._near:
            return None
        r, ident, _ = self._near[0]
        return ident, r

    # -- the step -------------------------------------------------------------------------
    def step(self, x: Senses) -> AgentStep:
        """Sense, arbitrate, servo: the turning for this step and why."""
        self.now_ns = x.time_ns
        if x.sun is not None:
            self.sun_body = sun_body_from_fix(x.sun)
            self.sun_seen = True
            if x.sun.distance_au is not None and x.sun.distance_au > 0.0:
                self.sun_distance_au = x.sun.distance_au
        frame = SunFrame.build(self.sun_body, self.north_body)
        self._frame = frame
        self._sense(x, frame)
        self._near = sorted((self._range_now(t), i, t) for i, t in self.tracks.items())
        self.state = AgentState.SAFE if not x.devices_ok else self.mission_state
        layer, config, why = self._arbitrate(x)
        self.layer = layer
        if config is not self.trial.config:
            self.trial = _Trial(config, self.trial.target, x.time_ns)
        turn, servo_why = self._servo(frame, config)
        if turn is Turn.NONE and self.trial.reached_ns is None:
            self.trial.reached_ns = x.time_ns
        if turn is not Turn.NONE and self.last_turn_ns is not None \
                and x.time_ns - self.last_turn_ns < NS:
            turn, servo_why = Turn.NONE, "rate limit: one turning per second"
        if turn is not Turn.NONE and x.hold:
            turn, servo_why = Turn.NONE, "holding still: the LEDs are sending"
        if turn is not Turn.NONE:
            self.last_turn_ns = x.time_ns
            self.sun_body = _rotate_into_body(self.sun_body, turn, self._step_rad)
            self.north_body = _rotate_into_body(self.north_body, turn, self._step_rad)
        return AgentStep(turn, layer, self.state, config.name, f"{why}; {servo_why}")

    # -- sensing --------------------------------------------------------------------------
    def _led_sigma(self, r: float) -> float:
        g = r / 1000.0
        return self.config.led_range_sigma_1km * r * (g * math.sqrt(g) if g > 1.0 else 1.0)

    def _sense(self, x: Senses, frame: SunFrame) -> None:
        cfg = self.config
        for c in x.contacts:
            b = frame.to_s(c.bearing)
            z = c.range_m
            sigma = c.range_sigma_m if c.range_sigma_m is not None else self._led_sigma(z)
            if c.emitter_axis_s is not None:
                # The emitter's LEDs face ±axis; this sail is at −b from it.
                cos_psi = min(1.0, abs(_dot(c.emitter_axis_s, b)))
                if cos_psi < cfg.led_min_cos:
                    continue  # too far off axis: the range's error is unbounded
                n = cfg.led_beam_exponent
                z *= cos_psi ** (0.5 * n)
                tan_psi = math.sqrt(max(0.0, 1.0 - cos_psi * cos_psi)) / cos_psi
                axis = 0.5 * n * tan_psi * math.radians(cfg.led_axis_sigma_deg)
                sigma = math.hypot(self._led_sigma(c.range_m) / c.range_m, axis) * z
            tr = self.tracks.get(c.ident)
            if tr is None:
                self.tracks[c.ident] = Track(c.kind, x.time_ns, z, sigma, b)
            else:
                tr.update(x.time_ns, z, sigma, b)
        timeout = self.config.track_timeout_s * NS
        for ident in [i for i, t in self.tracks.items() if x.time_ns - t.t_ns > timeout]:
            del self.tracks[ident]

    def _range_now(self, tr: Track) -> float:
        return tr.range_m + tr.rate_m_s * (self.now_ns - tr.t_ns) / NS

    def _by_range(self, kinds: tuple[ContactKind, ...]) -> list[tuple[float, int, Track]]:
        return [n for n in self._near if n[2].kind in kinds]

    # -- arbitration ----------------------------------------------------------------------
    def _arbitrate(self, x: Senses) -> tuple[AgentLayer, Configuration, str]:
        s = self.state
        if s is AgentState.SAFE:
            return AgentLayer.SAFE, self._coast, f"safe: {x.lost or 'a device'} lost, edge-on"
        if s is AgentState.SELF_DESTRUCT:
            return self._attract(suicide=True) or (
                AgentLayer.ATTRACT, self.trial.config, "self-destruct: nothing in view")
        out = self._avoid()
        if out is not None:
            return out
        if s in (AgentState.GROUP, AgentState.MESSENGER):
            out = self._attract()
            if out is not None:
                return out
        return self._explore()

    # -- the reward rule ------------------------------------------------------------------
    def _draw(self, exclude: Configuration | None) -> Configuration:
        pool = [c for c in self.config.configurations if c is not exclude]
        return self.rng.choice(pool)

    def _reward(self, target: int, value: float, want_fall: bool, what: str
                ) -> tuple[Configuration, str]:
        """Keep the configuration while ``value`` moves the desired way over ``eval_s``
        after the sail reached it; otherwise draw another at random."""
        t = self.trial
        if t.target != target:  # a new target: judge the present configuration afresh
            t.target, t.ref_ns = target, None
        started = t.reached_ns if t.reached_ns is not None else (
            t.start_ns + int(self.config.max_turn_s * NS)
            if self.now_ns - t.start_ns >= self.config.max_turn_s * NS else None)
        if started is None:
            return t.config, f"turning to {t.config.name}"
        if t.ref_ns is None:
            t.ref_ns, t.ref_value = self.now_ns, value
            return t.config, f"judging {t.config.name}"
        if self.now_ns - t.ref_ns < self.config.eval_s * NS:
            return t.config, f"judging {t.config.name}"
        change = value - t.ref_value
        good = change < 0.0 if want_fall else change > 0.0
        if good:
            t.ref_ns, t.ref_value = self.now_ns, value
            return t.config, f"kept {t.config.name}: {what} {change:+.1f} m"
        new = self._draw(t.config)
        return new, f"re-chose {new.name}: {what} {change:+.1f} m with {t.config.name}"

    # -- layers ---------------------------------------------------------------------------
    def _avoid(self) -> tuple[AgentLayer, Configuration, str] | None:
        near = self._by_range((ContactKind.SAIL, ContactKind.BALL))
        if not near:
            return None
        r, ident, _ = near[0]
        cfg = self.config
        if cfg.rule == "closest":
            if r >= cfg.close_radius_m:
                return None
            c, why = self._reward(ident, r, want_fall=False, what="range")
            return AgentLayer.AVOID, c, f"avoid #{ident} at {r:.0f} m: {why}"
        # knn: the close sphere, or a predicted entry into it, on any contact.
        hits = [(r_i, i, t) for r_i, i, t in near
                if r_i < cfg.close_radius_m or (t.rate_m_s < 0.0 and (
                    r_i - cfg.close_radius_m) / -t.rate_m_s < cfg.avoid_lookahead_s
                    and r_i < cfg.spacing_m)]
        if not hits:
            return None
        wants = []
        for r_i, _, t in hits:
            opening = cfg.avoid_open_m_s if r_i < cfg.close_radius_m else 0.0
            b = t.bearing_s
            wants.append((t.vel_s, (opening * b[0], opening * b[1], opening * b[2])))
        c, why = self._plan(wants, "avoid")
        r, ident, _ = hits[0]
        return AgentLayer.AVOID, c, f"avoid #{ident} at {r:.0f} m: {why}"

    def _attract(self, suicide: bool = False
                 ) -> tuple[AgentLayer, Configuration, str] | None:
        cfg = self.config
        if self.state is AgentState.MESSENGER:
            near = [(r, i, t) for r, i, t in self._by_range((ContactKind.SAIL,))
                    if i == cfg.partner]
        elif cfg.rule == "closest" or suicide:
            near = self._by_range((ContactKind.SAIL, ContactKind.BALL))
        else:
            near = self._by_range((ContactKind.SAIL,))
        near = [n for n in near if n[0] < cfg.attract_radius_m]
        if not near:
            return None
        r, ident, _ = near[0]
        if cfg.rule == "closest":
            c, why = self._reward(ident, r, want_fall=True, what="range")
            return AgentLayer.ATTRACT, c, f"attract closest #{ident} at {r:.0f} m: {why}"
        spacing = 0.0 if suicide else cfg.spacing_m
        vmax = 10.0 * cfg.v_max_m_s if suicide else cfg.v_max_m_s
        k = 1 if suicide else cfg.k_neighbours
        wants = []
        for r_i, _, t in near[:k]:
            gap = r_i - spacing
            ref = -math.copysign(min(vmax, math.sqrt(2.0 * cfg.brake_accel_m_s2 * abs(gap))),
                                 gap)
            b = t.bearing_s
            wants.append((t.vel_s, (ref * b[0], ref * b[1], ref * b[2])))
        c, why = self._plan(wants, "attract")
        ids = ",".join(f"#{i}" for _, i, _ in near[:k])
        return AgentLayer.ATTRACT, c, f"attract {ids} (nearest {r:.0f} m): {why}"

    def _explore(self) -> tuple[AgentLayer, Configuration, str]:
        near = self._by_range((ContactKind.SAIL, ContactKind.BALL))
        if near:
            r, ident, _ = near[0]
            c, why = self._reward(ident, r, want_fall=True, what="range")
            return AgentLayer.EXPLORE, c, f"explore towards #{ident} at {r:.0f} m: {why}"
        t = self.trial
        t.target = None
        if self.config.explore == "scan":
            return self._scan()
        if self.now_ns - t.start_ns >= self.config.explore_dwell_s * NS:
            new = self._draw(t.config)
            return AgentLayer.EXPLORE, new, f"explore: nothing in view, tack to {new.name}"
        return AgentLayer.EXPLORE, t.config, f"explore: nothing in view, holding {t.config.name}"

    def _scan(self) -> tuple[AgentLayer, Configuration, str]:
        """Explore "scan", with nothing in view: no force (edge-on, so the swarm does not
        disperse on random tacks), −e3 walked round the sun line in ``SCAN_STEP_DEG``
        steps, each held ``explore_dwell_s`` once reached, so that the sensor's ±60° field
        (about +e3) stares at every direction across the sun line in turn. It stares rather
        than sweeps: a message's flashes come over seconds, and the link decodes none while
        the receiver turns."""
        cur, t = self.trial.config, self.trial
        if not cur.stare:  # a new scan starts where the sensor looks (edge-on from there)
            n = self._frame.back_normal()
            self._scan_clock_deg = round(math.degrees(math.atan2(n[2], n[1]))) % 360.0
        elif t.reached_ns is not None and (
                self.now_ns - t.reached_ns >= self.config.explore_dwell_s * NS):
            self._scan_clock_deg = (self._scan_clock_deg + SCAN_STEP_DEG) % 360.0
        clock = self._scan_clock_deg
        if cur.stare and cur.clock_deg == clock:
            return AgentLayer.EXPLORE, cur, f"explore: nothing in view, scanning ({cur.name})"
        new = Configuration(f"scan{clock:.0f}", 90.0, clock, stare=True)
        return AgentLayer.EXPLORE, new, f"explore: nothing in view, scan to {new.name}"

    # -- the knn rule's choice ------------------------------------------------------------
    def _plan(self, wants: list[tuple[Vec, Vec]], what: str) -> tuple[Configuration, str]:
        """Choose the configuration whose force best drives each listed contact's relative
        velocity to its reference; ``wants``: (relative velocity, reference velocity),
        both in the sun frame, m/s.

        The reference closes (or opens) along the line of sight and is zero across it:
        the velocity-matching term of Olfati-Saber's flocking rule. My acceleration a
        changes every relative velocity by −a per second; over the response time τ the
        velocities should meet their references: cost(c) = Σ |v − v* − τ a_c|². Another
        configuration than the present one must beat it by ``near_best`` × (τ k)² (k: the
        light acceleration) and more for a longer turn, so that the sail does not chase a
        new choice every few seconds; exact ties are drawn at random. Attraction re-plans
        every ``replan_s``, avoidance every step.
        """
        cfg = self.config
        current = self.trial.config
        if self._last_plan_ns is not None and what == "attract" \
                and self.now_ns - self._last_plan_ns < cfg.replan_s * NS:
            return current, f"holding {current.name}"
        self._last_plan_ns = self.now_ns
        k_tau = cfg.response_s * cfg.light_accel_1au_m_s2 / (self.sun_distance_au ** 2)
        m = len(wants)
        # Σ |e − τa|² = Σ|e|² − 2 τa·Σe + m |τa|², with e = v − v*.
        e_sum = (sum(v[0] - r[0] for v, r in wants), sum(v[1] - r[1] for v, r in wants),
                 sum(v[2] - r[2] for v, r in wants))
        e2 = sum((v[0] - r[0]) ** 2 + (v[1] - r[1]) ** 2 + (v[2] - r[2]) ** 2
                 for v, r in wants)
        margin = cfg.near_best * k_tau * k_tau * m
        now_n = current.normal_s
        scored = []
        for c in cfg.configurations:
            a = k_tau * c.force_share
            n = c.normal_s
            v = e2 - 2.0 * a * _dot(n, e_sum) + m * a * a
            if c is not current:
                turn = math.acos(max(-1.0, min(1.0, _dot(n, now_n)))) / math.pi
                v += margin * (1.0 + turn)
            scored.append((v, c))
        best = min(v for v, _ in scored)
        pool = [c for v, c in scored if v <= best + 1e-12]
        new = pool[0] if len(pool) == 1 else self.rng.choice(pool)
        err = math.sqrt(e2 / m)
        if new is current:
            return current, f"kept {current.name} (velocity error {err:.3f} m/s)"
        return new, f"chose {new.name} (velocity error {err:.3f} m/s)"

    # -- servo ----------------------------------------------------------------------------
    def _miss(self, frame: SunFrame, config: Configuration) -> float:
        if config.stare:  # edge-on the facing normal's sign is moot; the sensor's is not
            return 1.0 - _dot(frame.back_normal(), config.normal_s)
        n = frame.facing_normal()
        if config.coast:
            return abs(n[0])  # cos of the cone angle: 0 edge-on
        return 1.0 - _dot(n, config.normal_s)

    def _servo(self, frame: SunFrame, config: Configuration) -> tuple[Turn, str]:
        """One turning towards ``config``: the one that brings the normal nearest it."""
        half = 0.5 * self._step_rad
        now = self._miss(frame, config)
        done = math.sin(half) if config.coast else 1.0 - math.cos(half)
        if now <= done:
            return Turn.NONE, f"at {config.name}"
        best, best_miss = Turn.NONE, now
        for turn in (Turn.CC, Turn.CW, Turn.UP, Turn.DOWN):
            f = SunFrame.build(_rotate_into_body(self.sun_body, turn, self._step_rad),
                               _rotate_into_body(self.north_body, turn, self._step_rad))
            m = self._miss(f, config)
            if m < best_miss - 1e-12:
                best, best_miss = turn, m
        if best is Turn.NONE:
            return Turn.NONE, f"near {config.name}"
        return best, f"turning {best.name} to {config.name}"
