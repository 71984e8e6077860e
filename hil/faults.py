"""The fault catalogue: every fault a scenario can declare or a test can inject.

One frozen dataclass per family, each with its kinds, its parameters and where it is
applied. A scenario's ``[[fault]]`` table (or ``bench.inject``'s table) becomes one of
them through :func:`from_table`, which checks the kind, the target and every parameter
and raises :class:`hil.scenario.ScenarioError` naming the field (``hil run`` exits 2).

=========  ======================================================  ======================
family     kinds                                                   applied by
=========  ======================================================  ======================
bus        drop, corrupt, delay, duplicate, babble,                the bus arbiter
           stuck_dominant, transceiver_off                         (FaultRule)
device     dead, stuck, bias, noise, intermittent, slow, reboot,   the device process
           wrong_calibration                                       (devices.fault_hooks)
image      dead_pixels, hot_pixels, stray_light, saturation,       the world's sun-sensor
           blur, dropped_frame                                     render (envsim.world)
actuator   no_turn, double_turn                                    the actuator process
led        led_out, pattern_corrupt                                the LED process
clock      clock_step, clock_drift                                 the clock process
process    kill, pause, restart                                    the launcher, by PID
=========  ======================================================  ======================

Times are simulated: a fault is active for ``start_ns ≤ t < end_ns`` (``end_ns`` None:
to the end of the run). Random choices (which frames an intermittent sensor loses, which
pixels are dead, the noise) come from ``seed`` (the run's seed when not given) and the
sim time, never from the wall clock, so a run with its faults repeats exactly. Device,
image, actuator, LED and clock faults travel as :meth:`Fault.wire` JSON on the control key
``ants/<run>/ctl/fault/<sail>/<device>`` (``image`` for the world); declared ones are also
in each process's config, so they are in place before the first frame.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar

from hil.scenario import ScenarioError, unknown_field

NS = 1_000_000_000
WIRE_SCHEMA = 1

BUS_KINDS = ("drop", "corrupt", "delay", "duplicate", "babble", "stuck_dominant",
             "transceiver_off")
DEVICE_KINDS = ("dead", "stuck", "bias", "noise", "intermittent", "slow", "reboot",
                "wrong_calibration")
# Kinds that edit what a sensor measures: the sun sensor's record only.
SIGNAL_KINDS = ("stuck", "bias", "noise", "wrong_calibration")
IMAGE_KINDS = ("dead_pixels", "hot_pixels", "stray_light", "saturation", "blur",
               "dropped_frame")
ACTUATOR_KINDS = ("no_turn", "double_turn")
LED_KINDS = ("led_out", "pattern_corrupt")
CLOCK_KINDS = ("clock_step", "clock_drift")
PROCESS_KINDS = ("kill", "pause", "restart")
FAULT_KINDS = (BUS_KINDS + DEVICE_KINDS + IMAGE_KINDS + ACTUATOR_KINDS + LED_KINDS
               + CLOCK_KINDS + PROCESS_KINDS)
PROCESS_TARGETS = ("fsw", "sunsensor", "actuator", "clock", "led", "stereo", "shutter")


@dataclass(frozen=True)
class Fault:
    """What every fault has: its kind, the sail it hits, when, and its seed."""

    FAMILY: ClassVar[str] = ""
    KINDS: ClassVar[tuple[str, ...]] = ()

    kind: str
    sail: str
    start_ns: int = 0
    end_ns: int | None = None
    seed: int = 0

    @property
    def target(self) -> str:
        """The thing hit, for events and tables: ``<sail>/<device or process>``."""
        return self.sail

    def params(self) -> dict[str, Any]:
        """The kind's own parameters (everything but kind, sail, times and seed)."""
        common = {f.name for f in fields(Fault)}
        return {k: v for k, v in asdict(self).items() if k not in common}

    def active(self, sim_ns: int) -> bool:
        """Whether the fault is on at sim time ``sim_ns``."""
        return self.start_ns <= sim_ns and (self.end_ns is None or sim_ns < self.end_ns)

    def describe(self) -> dict[str, Any]:
        """The fault for ``events.jsonl``: kind, family, target, times and parameters."""
        return {"kind": self.kind, "family": self.FAMILY, "target": self.target,
                "start_ns": self.start_ns, "end_ns": self.end_ns, "seed": self.seed,
                "params": self.params()}

    def wire(self, fault_id: int) -> bytes:
        """The control-key payload a device process or the world applies (JSON)."""
        return json.dumps({"schema": WIRE_SCHEMA, "id": fault_id, "kind": self.kind,
                           "start_ns": self.start_ns, "end_ns": self.end_ns,
                           "seed": self.seed, "params": self.params()},
                          sort_keys=True).encode()

    @property
    def device(self) -> str:
        """The device process that applies it ("" for the launcher or the arbiter)."""
        return ""


@dataclass(frozen=True)
class BusFault(Fault):
    """A fault of the wire (see :class:`hil.vcan.wire_model.FaultRule`)."""

    FAMILY: ClassVar[str] = "bus"
    KINDS: ClassVar[tuple[str, ...]] = BUS_KINDS

    node: str | None = None
    ids: tuple[int, ...] | None = None
    probability: float = 1.0
    delay_ns: int = 0
    babble_id: int = 0

    @property
    def target(self) -> str:
        return f"{self.sail}/{self.node}" if self.node else self.sail

    def rule(self) -> Any:
        """The arbiter's :class:`~hil.vcan.wire_model.FaultRule`."""
        from hil.vcan.wire_model import FaultRule

        return FaultRule(kind=self.kind, ids=frozenset(self.ids) if self.ids else None,
                         node=self.node, probability=self.probability,
                         start_ns=self.start_ns, end_ns=self.end_ns, delay_ns=self.delay_ns,
                         babble_id=self.babble_id)

    def table(self) -> dict[str, Any]:
        """The scenario table the arbiter's ``--faults`` file holds."""
        return {"kind": self.kind, "bus": self.sail, "node": self.node,
                "ids": list(self.ids) if self.ids else None, "probability": self.probability,
                "start_s": self.start_ns / NS,
                "end_s": None if self.end_ns is None else self.end_ns / NS,
                "delay_ms": self.delay_ns / 1e6, "babble_id": self.babble_id}


@dataclass(frozen=True)
class DeviceFault(Fault):
    """A device misbehaving on its own bus.

    ``dead`` sends nothing; ``stuck`` repeats the measurement it had when the fault began;
    ``bias`` adds ``bias_deg`` to α; ``noise`` adds Gaussian noise of ``sigma_deg`` to α and
    β; ``intermittent`` loses each frame with ``probability``; ``slow`` sends every frame
    ``delay_ns`` late; ``reboot`` goes silent and comes back from a fresh boot (counters,
    configuration) at the end; ``wrong_calibration`` scales α, β and the irradiance by
    ``scale``.
    """

    FAMILY: ClassVar[str] = "device"
    KINDS: ClassVar[tuple[str, ...]] = DEVICE_KINDS

    target_device: str = "sunsensor"
    bias_deg: float = 0.0
    sigma_deg: float = 0.0
    probability: float = 1.0
    delay_ns: int = 0
    scale: float = 1.0

    @property
    def target(self) -> str:
        return f"{self.sail}/{self.target_device}"

    @property
    def device(self) -> str:
        return self.target_device


@dataclass(frozen=True)
class ImageFault(Fault):
    """A fault of the sun sensor's picture, made in the world's render.

    ``dead_pixels``/``hot_pixels``: ``pixels`` pixels of the ROI (fixed by the seed) read
    0 / ``level_dn``; ``stray_light``: ``level_dn`` added over the ROI, falling off across
    it (a glint); ``saturation``: the spot driven to ``level_dn``; ``blur``: a box blur of
    ``radius_px``; ``dropped_frame``: an exposure lost with ``probability``.
    """

    FAMILY: ClassVar[str] = "image"
    KINDS: ClassVar[tuple[str, ...]] = IMAGE_KINDS

    pixels: int = 0
    level_dn: int = 0
    radius_px: int = 0
    probability: float = 1.0

    @property
    def target(self) -> str:
        return f"{self.sail}/sunsensor-image"

    @property
    def device(self) -> str:
        return "image"


@dataclass(frozen=True)
class ActuatorFault(Fault):
    """``no_turn``: a commanded turning is not executed (with ``probability``);
    ``double_turn``: it is executed twice."""

    FAMILY: ClassVar[str] = "actuator"
    KINDS: ClassVar[tuple[str, ...]] = ACTUATOR_KINDS

    probability: float = 1.0

    @property
    def target(self) -> str:
        return f"{self.sail}/actuator"

    @property
    def device(self) -> str:
        return "actuator"


@dataclass(frozen=True)
class LedFault(Fault):
    """``led_out``: the LEDs of ``mask`` fail at the start (and stay dark, as hardware);
    ``pattern_corrupt``: each emitted pattern has the bits of ``mask`` flipped with
    ``probability`` while it lasts."""

    FAMILY: ClassVar[str] = "led"
    KINDS: ClassVar[tuple[str, ...]] = LED_KINDS

    mask: int = 1
    probability: float = 1.0

    @property
    def target(self) -> str:
        return f"{self.sail}/led"

    @property
    def device(self) -> str:
        return "led"


@dataclass(frozen=True)
class ClockFault(Fault):
    """``clock_step``: the sail clock jumps by ``step_ns`` at the start; ``clock_drift``:
    its drift becomes ``drift_ppm`` until the end (time stays continuous)."""

    FAMILY: ClassVar[str] = "clock"
    KINDS: ClassVar[tuple[str, ...]] = CLOCK_KINDS

    step_ns: int = 0
    drift_ppm: float = 0.0

    @property
    def target(self) -> str:
        return f"{self.sail}/clock"

    @property
    def device(self) -> str:
        return "clock"


@dataclass(frozen=True)
class ProcessFault(Fault):
    """Done by the launcher to one process, by PID.

    ``kill``: SIGKILL at the start; with ``restart`` the process is started again (a
    fresh boot) at the end, or at once without an end; ``restart`` unsaid, the sail's
    ``restart`` list decides (a process in it is started again the same way), and
    ``restart = false`` keeps it down whatever the list says. ``pause``: SIGSTOP at the start,
    SIGCONT at the end. ``restart``: SIGTERM and a fresh start at the start.
    """

    FAMILY: ClassVar[str] = "process"
    KINDS: ClassVar[tuple[str, ...]] = PROCESS_KINDS

    process: str = "sunsensor"
    restart: bool | None = None  # kill: None (unsaid) leaves it to the sail's restart list

    @property
    def target(self) -> str:
        return self.proc_name

    @property
    def proc_name(self) -> str:
        """The launcher's name of the process (``sail0-fsw``, ``sail0-sunsensor``…)."""
        return f"{self.sail}-{self.process}"


FAMILIES: tuple[type[Fault], ...] = (BusFault, DeviceFault, ImageFault, ActuatorFault,
                                     LedFault, ClockFault, ProcessFault)

# Scenario field → (dataclass field, conversion), and which families accept it.
_PARAM_FIELDS: dict[str, tuple[str, float, tuple[type[Fault], ...]]] = {
    "node": ("node", 0, (BusFault,)),
    "ids": ("ids", 0, (BusFault,)),
    "babble_id": ("babble_id", 0, (BusFault,)),
    "probability": ("probability", 0, (BusFault, DeviceFault, ImageFault, ActuatorFault,
                                        LedFault)),
    "delay_ms": ("delay_ns", 1e6, (BusFault, DeviceFault)),
    "device": ("target_device", 0, (DeviceFault,)),
    "bias_deg": ("bias_deg", 0, (DeviceFault,)),
    "sigma_deg": ("sigma_deg", 0, (DeviceFault,)),
    "scale": ("scale", 0, (DeviceFault,)),
    "pixels": ("pixels", 0, (ImageFault,)),
    "level_dn": ("level_dn", 0, (ImageFault,)),
    "radius_px": ("radius_px", 0, (ImageFault,)),
    "mask": ("mask", 0, (LedFault,)),
    "step_s": ("step_ns", 1e9, (ClockFault,)),
    "drift_ppm": ("drift_ppm", 0, (ClockFault,)),
    "process": ("process", 0, (ProcessFault,)),
    "restart": ("restart", 0, (ProcessFault,)),
}
_TIME_FIELDS = ("kind", "bus", "sail", "start_s", "end_s", "duration_s", "seed")
# What a kind needs beyond its defaults, and the devices it needs on the sail.
_REQUIRED: dict[str, tuple[str, ...]] = {
    "babble": ("node",), "transceiver_off": ("node",), "delay": ("delay_ms",),
    "bias": ("bias_deg",), "noise": ("sigma_deg",), "slow": ("delay_ms",),
    "wrong_calibration": ("scale",), "dead_pixels": ("pixels",), "hot_pixels": ("pixels",),
    "stray_light": ("level_dn",), "blur": ("radius_px",), "clock_step": ("step_s",),
    "clock_drift": ("drift_ppm",),
}


def family_of(kind: str) -> type[Fault]:
    """The dataclass of a fault kind."""
    for fam in FAMILIES:
        if kind in fam.KINDS:
            return fam
    raise KeyError(kind)


def from_table(table: Mapping[str, Any], *, source: str = "<fault>", path: str = "fault",
               sails: Mapping[str, list[str]] | None = None, run_seed: int = 0) -> Fault:
    """One validated fault from a ``[[fault]]`` table (scenario schema already applied, or
    a plain dict from a test). ``sails`` maps each sail to its devices, for the target
    checks. Raises :class:`ScenarioError` naming ``path.<field>``."""

    def err(fld: str, msg: str) -> ScenarioError:
        return ScenarioError(source, f"{path}.{fld}" if fld else path, msg)

    t = {k: v for k, v in table.items() if v is not None}
    kind = t.get("kind")
    if kind not in FAULT_KINDS:
        raise err("kind", f"got {kind!r}; expected one of {', '.join(FAULT_KINDS)}")
    fam = family_of(kind)
    known = set(_TIME_FIELDS) | set(_PARAM_FIELDS)
    unknown = sorted(set(t) - known)
    if unknown:
        raise err(unknown[0], unknown_field(unknown[0], known))
    # The target: a bus fault names its bus, the others their sail.
    name_field = "bus" if fam is BusFault else "sail"
    other = "sail" if fam is BusFault else "bus"
    if other in t and name_field not in t:
        raise err(other, f"a {kind!r} fault names its target with {name_field!r}, not "
                  f"{other!r}")
    sail = t.get(name_field)
    if not isinstance(sail, str):
        raise err(name_field, f"missing; expected the name of a sail for a {kind!r} fault")
    if sails is not None and sail not in sails:
        raise err(name_field, f"got {sail!r}; expected the name of a sail "
                  f"({', '.join(sorted(sails))})")
    for fld in t:
        if fld in _PARAM_FIELDS and fam not in _PARAM_FIELDS[fld][2]:
            raise err(fld, f"does not apply to a {kind!r} fault ({fam.FAMILY}); its "
                      f"parameters are: {', '.join(_params_of(fam)) or 'none'}")
    for fld in _REQUIRED.get(kind, ()):
        if fld not in t:
            raise err(fld, f"missing; a {kind!r} fault needs it")
    if fam is ProcessFault and "process" not in t:
        # no default: a kill of a process the author did not name is no convenience
        raise err("process", f"missing; a {kind!r} fault names its process: one of "
                  f"{', '.join(PROCESS_TARGETS)}")
    start_s = _number(t.get("start_s", 0.0), err, "start_s", lo=0.0)
    end_s = None if "end_s" not in t else _number(t["end_s"], err, "end_s", lo=0.0)
    if "duration_s" in t:
        if end_s is not None:
            raise err("duration_s", "give end_s or duration_s, not both")
        end_s = start_s + _number(t["duration_s"], err, "duration_s", lo=0.0, lo_open=True)
    if end_s is not None and end_s <= start_s:
        raise err("end_s", f"got {end_s}; expected a time after start_s = {start_s}")
    seed = t.get("seed", run_seed)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise err("seed", f"got {seed!r}; expected a whole number ≥ 0")
    kw: dict[str, Any] = {"kind": kind, "sail": sail, "start_ns": round(start_s * NS),
                          "end_ns": None if end_s is None else round(end_s * NS),
                          "seed": seed}
    for fld, value in t.items():
        if fld not in _PARAM_FIELDS:
            continue
        attr, unit, _ = _PARAM_FIELDS[fld]
        kw[attr] = _param(fld, value, unit, err)
    fault = fam(**kw)
    _check_target(fault, err, sails)
    return fault


def _params_of(fam: type[Fault]) -> list[str]:
    return [k for k, (_, _, fams) in _PARAM_FIELDS.items() if fam in fams]


def _number(v: Any, err: Any, fld: str, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False) -> float:
    import math

    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise err(fld, f"got {v!r}; expected a number")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise err(fld, f"got {v!r}; expected a number {'>' if lo_open else '≥'} {lo:g}")
    if hi is not None and v > hi:
        raise err(fld, f"got {v!r}; expected a number ≤ {hi:g}")
    return float(v)


def _param(fld: str, value: Any, unit: float, err: Any) -> Any:
    if fld == "node":
        if not isinstance(value, str) or not value:
            raise err(fld, f"got {value!r}; expected a node name on that bus")
        return value
    if fld == "ids":
        if not isinstance(value, list) or not all(
                isinstance(x, int) and not isinstance(x, bool) and 0 <= x < 2**29
                for x in value):
            raise err(fld, f"got {value!r}; expected a list of CAN ids")
        return tuple(value)
    if fld in ("device", "process"):
        choices = PROCESS_TARGETS if fld == "process" else ("sunsensor", "actuator", "clock",
                                                            "led", "stereo", "shutter")
        if value not in choices:
            raise err(fld, f"got {value!r}; expected one of {', '.join(choices)}")
        return value
    if fld == "restart":
        if not isinstance(value, bool):
            raise err(fld, f"got {value!r}; expected true or false")
        return value
    limits: dict[str, tuple[float, float, bool]] = {
        "probability": (0.0, 1.0, False), "delay_ms": (0.0, 1e5, False),
        "bias_deg": (-90.0, 90.0, False), "sigma_deg": (0.0, 90.0, True),
        "scale": (0.0, 100.0, True), "step_s": (-1e6, 1e6, False),
        "drift_ppm": (-1e4, 1e4, False),
    }
    ints: dict[str, tuple[int, int]] = {"babble_id": (0, 2**29 - 1), "pixels": (1, 4096),
                                        "level_dn": (1, 65535), "radius_px": (1, 15),
                                        "mask": (1, 255)}
    if fld in ints:
        lo_i, hi_i = ints[fld]
        if isinstance(value, bool) or not isinstance(value, int) or not lo_i <= value <= hi_i:
            raise err(fld, f"got {value!r}; expected a whole number {lo_i} … {hi_i}")
        return value
    lo, hi, lo_open = limits[fld]
    x = _number(value, err, fld, lo=lo, hi=hi, lo_open=lo_open)
    return round(x * unit) if unit else x


def _check_target(f: Fault, err: Any, sails: Mapping[str, list[str]] | None) -> None:
    devices = None if sails is None else sails.get(f.sail, [])
    if isinstance(f, DeviceFault):
        if f.kind in SIGNAL_KINDS and f.target_device != "sunsensor":
            raise err("device", f"got {f.target_device!r}; a {f.kind!r} fault edits the sun "
                      "sensor's record: expected 'sunsensor'")
        need = f.target_device
    elif isinstance(f, ProcessFault):
        if f.restart and f.kind != "kill":
            raise err("restart", f"only a 'kill' fault takes restart; a {f.kind!r} fault "
                      "brings its process back by itself")
        need = f.process if f.process != "fsw" else ""
    elif isinstance(f, ImageFault):
        need = "sunsensor"
    else:
        need = f.device
    if need and devices is not None and need not in devices:
        raise err("sail", f"{f.sail!r} has no {need} (its devices are {devices}); expected "
                  f"a sail with one")


def from_scenario(sc: Any) -> list[Fault]:
    """Every ``[[fault]]`` of a validated scenario, as catalogue objects."""
    sails = {s["name"]: list(s["devices"]) for s in sc.sails}
    seed = int(sc.data["run"]["seed"])
    return [from_table(t, source=sc.source, path=f"fault[{i}]", sails=sails, run_seed=seed)
            for i, t in enumerate(sc.data["fault"])]


@dataclass(frozen=True)
class CatalogueEntry:
    """One fault of the campaign: a name and its table (times filled in by the caller)."""

    name: str
    table: dict[str, Any] = field(default_factory=dict)


def catalogue(sail: str, devices: list[str]) -> list[CatalogueEntry]:
    """One representative instance of every kind that applies to a sail with ``devices``
    (the campaign's list): bus faults on the sun sensor's record, device faults on the sun
    sensor, and so on."""
    sun = [0x240, 0x241]  # SUN_SunAngles, SUN_SunIrradiance
    rows: list[tuple[str, dict[str, Any]]] = [
        ("drop", {"kind": "drop", "bus": sail, "ids": sun}),
        ("corrupt", {"kind": "corrupt", "bus": sail, "ids": sun, "probability": 0.5}),
        ("delay", {"kind": "delay", "bus": sail, "ids": sun, "delay_ms": 2500.0}),
        ("duplicate", {"kind": "duplicate", "bus": sail, "ids": sun}),
        ("babble", {"kind": "babble", "bus": sail, "node": "babbler", "babble_id": 0x001}),
        ("stuck_dominant", {"kind": "stuck_dominant", "bus": sail}),
        ("transceiver_off", {"kind": "transceiver_off", "bus": sail, "node": "sunsensor"}),
        ("dead", {"kind": "dead", "sail": sail}),
        ("stuck", {"kind": "stuck", "sail": sail}),
        ("bias", {"kind": "bias", "sail": sail, "bias_deg": 5.0}),
        ("noise", {"kind": "noise", "sail": sail, "sigma_deg": 2.0}),
        ("intermittent", {"kind": "intermittent", "sail": sail, "probability": 0.7}),
        ("slow", {"kind": "slow", "sail": sail, "delay_ms": 2500.0}),
        ("reboot", {"kind": "reboot", "sail": sail}),
        ("wrong_calibration", {"kind": "wrong_calibration", "sail": sail, "scale": 1.2}),
        ("dead_pixels", {"kind": "dead_pixels", "sail": sail, "pixels": 200}),
        ("hot_pixels", {"kind": "hot_pixels", "sail": sail, "pixels": 40}),
        ("stray_light", {"kind": "stray_light", "sail": sail, "level_dn": 2000}),
        ("saturation", {"kind": "saturation", "sail": sail}),
        ("blur", {"kind": "blur", "sail": sail, "radius_px": 4}),
        ("dropped_frame", {"kind": "dropped_frame", "sail": sail, "probability": 0.5}),
        ("no_turn", {"kind": "no_turn", "sail": sail}),
        ("double_turn", {"kind": "double_turn", "sail": sail}),
        ("led_out", {"kind": "led_out", "sail": sail, "mask": 0xFF}),
        ("pattern_corrupt", {"kind": "pattern_corrupt", "sail": sail, "mask": 0x0F}),
        ("clock_step", {"kind": "clock_step", "sail": sail, "step_s": 5.0}),
        ("clock_drift", {"kind": "clock_drift", "sail": sail, "drift_ppm": 5000.0}),
        ("kill-sunsensor", {"kind": "kill", "sail": sail, "process": "sunsensor",
                            "restart": True}),
        ("kill-fsw", {"kind": "kill", "sail": sail, "process": "fsw", "restart": True}),
        ("pause-sunsensor", {"kind": "pause", "sail": sail, "process": "sunsensor"}),
        ("restart-sunsensor", {"kind": "restart", "sail": sail, "process": "sunsensor"}),
    ]
    out = []
    for name, table in rows:
        fam = family_of(table["kind"])
        if fam is LedFault and "led" not in devices:
            continue
        if fam is ActuatorFault and "actuator" not in devices:
            continue
        if fam is ClockFault and "clock" not in devices:
            continue
        if fam in (DeviceFault, ImageFault) and "sunsensor" not in devices:
            continue
        out.append(CatalogueEntry(name, table))
    return out
