"""Scenario files: the declared instances, wiring and fault timeline of one bench run.

A scenario is a TOML file (see ``scenarios/``) validated against :data:`SCHEMA` before
anything starts. Every error names the file, the field, the bad value and what was expected;
``hil run`` prints it and exits with status 2, never a traceback. ``--set key=value``
overrides any field by its dotted path (``run.duration_s=60``, ``sail.0.fsw.theta_deg=-20``,
or as the error messages write it, ``sail[0].fsw.theta_deg=-20``; an item by its name,
``sail.sail0.r_au=1.2``; ``*`` for every item of a list: ``sail.*.fsw.agent.rule=closest``);
the value is read as a TOML value (``true``, ``1.5``, ``"text"``, ``[1, 2]``) or else kept as
a string.

Sections::

    [run]          name, duration_s, seed, time_mode (lockstep | realtime), realtime_factor,
                   frame_ms, deadline_ms, constants, integrator
    [bus]          bitrate, data_bitrate, lockstep_quantum_us, berr_reporting
    [[ball]]       name, r_au, phase_deg, radius_m, geometric_albedo
    [[sail]]       name, r_au, phase_deg, theta_deg, turn_step_deg, reflectivity,
                   clock_offset_s, clock_drift_ppm, devices = [...],
                   [sail.fsw] behaviour, theta_deg, start_s ..., [sail.fsw.agent]
                   rule, k_neighbours, radii (behaviour "agent"),
                   [sail.sunsensor], [sail.actuator], [sail.clock], [sail.led], [sail.stereo]
                   device parameters
    [swarm]        metrics (auto | on | off), link_m, collision_m, view_half_angle_deg,
                   view_range_m: the group
                   metrics (hil.groups) the recorder writes as group_* columns
    [outputs]      candump, telemetry, report, mcap, mcap_images
    [[fault]]      kind, bus | sail, start_s, end_s | duration_s, seed, parameters
                   (the catalogue and each kind's parameters: hil.faults)
"""

from __future__ import annotations

import copy
import difflib
import math
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from hil import HilError


class ScenarioError(HilError):
    """A scenario file or override is invalid; ``str()`` is the message for the user."""

    def __init__(self, source: str, path: str, message: str) -> None:
        self.source = source
        self.path = path
        self.message = message
        super().__init__(f"{source}: {path}: {message}" if path else f"{source}: {message}")


_NAME_RE = re.compile(r"[a-z][a-z0-9_\-]{0,31}")


@dataclass(frozen=True)
class Field:
    """One scalar or list field: its type, default, and the check it must pass."""

    kind: type | tuple[type, ...]
    default: Any = None
    required: bool = False
    check: Callable[[Any], bool] | None = None
    expected: str = ""
    item: Field | None = None  # for lists: the schema of each item


def _num(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
         unit: str = "") -> tuple[Callable[[Any], bool], str]:
    def ok(v: Any) -> bool:
        if not math.isfinite(v):
            return False
        if lo is not None and (v <= lo if lo_open else v < lo):
            return False
        return not (hi is not None and v > hi)

    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '≥'} {lo:g}")
    if hi is not None:
        parts.append(f"≤ {hi:g}")
    return ok, "a number " + " and ".join(parts) + (f" ({unit})" if unit else "")


def _f(kind: type | tuple[type, ...], default: Any = None, lo: float | None = None,
       hi: float | None = None, *, lo_open: bool = False, unit: str = "",
       required: bool = False) -> Field:
    check, expected = _num(lo, hi, lo_open=lo_open, unit=unit)
    if kind is int:
        expected = expected.replace("a number", "a whole number")
    return Field(kind, default, required, check, expected)


def _choice(*choices: str, default: str | None = None) -> Field:
    return Field(str, default if default is not None else choices[0], False,
                 lambda v: v in choices, "one of " + ", ".join(repr(c) for c in choices))


def _name(default: str | None = None) -> Field:
    # default "": optional, left unset (None)
    return Field(str, default or None, default is None,
                 lambda v: bool(_NAME_RE.fullmatch(v)),
                 "a name of lowercase letters, digits, '-' or '_', starting with a letter")


FLOAT = (int, float)
DEVICE_KINDS = ("sunsensor", "actuator", "clock", "led", "stereo", "shutter")
DEFAULT_DEVICES = ("sunsensor", "actuator", "clock")
BEHAVIOURS = ("hold-theta", "sun-track", "edge-on", "agent")
# the flight software's flash-frame rates (flightsw.app.FLASH_RATES_HZ; a test keeps them one)
FLASH_RATES_HZ = tuple(r for r in range(1, 51) if 1_000_000 % r == 0)
# The Sail Agent's settings ([sail.fsw.agent]; flightsw.agent.AgentConfig), defaults from
# hil.grouping_study.StudyConfig: its spheres, spacing and neighbours.
AGENT_SCHEMA: dict[str, Any] = {
    "rule": _choice("knn", "closest"),
    "k_neighbours": _f(int, 4, 1, 32, unit="neighbours the knn rule attracts to"),
    "attract_radius_m": _f(FLOAT, 8000.0, 0.0, 1e6, lo_open=True, unit="m, attraction sphere"),
    "close_radius_m": _f(FLOAT, 100.0, 0.0, 1e6, lo_open=True, unit="m, close sphere (avoid)"),
    "spacing_m": _f(FLOAT, 250.0, 0.0, 1e6, lo_open=True, unit="m, the knn rule's spacing"),
    "eval_s": _f(FLOAT, 30.0, 1.0, 1e5, unit="s, the reward rule's judging time"),
    "explore_dwell_s": _f(FLOAT, 600.0, 1.0, 1e6, unit="s, a tack kept with nothing in view"),
    # with nothing in view: a random tack (the paper's), or coast and scan the field round
    "explore": _choice("tack", "scan"),
    # ≥ 3 hello periods; longer keeps stale predictions of sails gone out of view (the
    # study, ranges per 60 s hello, front field: mean share 0.93 with 200 s, 0.45 with 900)
    "track_timeout_s": _f(FLOAT, 200.0, 1.0, 1e6,
                          unit="s of sail time a contact is kept without a new range (a "
                               "neighbour is re-measured once per message heard from it)"),
    "replan_s": _f(FLOAT, 10.0, 1.0, 1e5, unit="s between the knn rule's choices"),
    "v_max_m_s": _f(FLOAT, 0.3, 0.0, 10.0, lo_open=True,
                    unit="m/s, the knn rule's fastest closing speed on a neighbour"),
    "led_range_sigma_1km": _f(FLOAT, 0.0025, 0.0, 10.0, lo_open=True,
                              unit="relative σ of an LED range at 1 km (grows as r^1.5)"),
    "led_beam_exponent": _f(FLOAT, 1.0, 0.0, 100.0,
                            unit="n of the emitters' cosⁿψ LED beam, for the off-axis "
                                 "correction of LED ranges (1: Lambertian)"),
    "led_axis_sigma_deg": _f(FLOAT, 1.0, 0.0, 90.0,
                             unit="deg, the error of the LED axis a hello states"),
    "led_min_cos": _f(FLOAT, 0.2, 0.0, 1.0,
                      unit="cos ψ below which an LED range (seen that far off the emitter's "
                           "axis) is not used"),
}
# Swarm metrics (hil.groups) the recorder computes from the truth every frame.
SWARM_SCHEMA: dict[str, Any] = {
    # auto: on when some sail's behaviour is "agent" (and there are ≥ 2 sails)
    "metrics": _choice("auto", "on", "off"),
    "link_m": _f(FLOAT, 500.0, 0.0, 1e9, lo_open=True,
                 unit="m: two sails closer than this are linked into one group"),
    "collision_m": _f(FLOAT, 15.0, 0.0, 1e6, lo_open=True,
                      unit="m between sail centres that counts as a collision"),
    "view_half_angle_deg": _f(FLOAT, 60.0, 0.0, 180.0, lo_open=True,
                              unit="deg, the flash receiver's field about the body's +e3 "
                                   "(and −e3 with a back head), for the in-view metric"),
    "view_range_m": _f(FLOAT, 8000.0, 0.0, 1e9, lo_open=True,
                       unit="m, farthest neighbour counted in view"),
}

SUNSENSOR_SCHEMA: dict[str, Any] = {
    "rate_hz": _f(FLOAT, 1.0, 0.0, 100.0, lo_open=True, unit="Hz"),
    "latency_ms": _f(FLOAT, 10.0, 0.0, 900.0, unit="ms, exposure to CAN frame"),
    "roi_px": _f(int, 32, 8, 256, unit="px"),
    "exposure_s": _f(FLOAT, None, 0.0, 1.0, lo_open=True, unit="s"),
    # a second, flash-only CCD head on the back face (−e3): the firefly link all round
    "back_flash": Field(bool, False),
}
ACTUATOR_SCHEMA: dict[str, Any] = {
    "max_step_deg": _f(FLOAT, 5.0, 0.0, 45.0, lo_open=True, unit="deg"),
}
LED_SCHEMA: dict[str, Any] = {
    "intensity_w_sr": Field(list, [1.0] * 8, False,
                            lambda v: len(v) == 8 and all(isinstance(x, int | float) and
                                                          0.0 <= x <= 1e4 for x in v),
                            "8 radiant intensities in W/sr at 100 %, each 0 … 1e4"),
    "failed_mask": _f(int, 0, 0, 255, unit="bit i set = LED i failed"),
}
STEREO_SCHEMA: dict[str, Any] = {
    "board_length_m": _f(FLOAT, 1.0, 0.1, 20.0, unit="m, the baseline between the cameras"),
    "latency_ms": _f(FLOAT, 20.0, 0.0, 900.0, unit="ms, exposure to CAN record"),
    "exposure_us": _f(FLOAT, 200.0, 1.0, 1e6, unit="µs"),
    "track_roi_px": Field(int, 0, False, lambda v: v == 0 or 16 <= v <= 480,
                          "0 (full frames) or a tracking window of 16 … 480 px"),
}
CLOCK_SCHEMA: dict[str, Any] = {
    "beacon_ms": _f(int, 1000, 10, 1000, unit="ms"),
}
FSW_SCHEMA: dict[str, Any] = {
    "behaviour": _choice(*BEHAVIOURS),
    "theta_deg": _f(FLOAT, -35.3, -90.0, 90.0, unit="deg"),
    "start_s": _f(FLOAT, 0.0, 0.0, unit="s of sail time after boot"),
    "tolerance_deg": _f(FLOAT, 0.5, 0.0, 10.0, lo_open=True, unit="deg"),
    "interface": Field(str, "hil", False, lambda v: v in ("hil", "socketcan", "virtual"),
                       "one of 'hil', 'socketcan', 'virtual'"),
    "channel": Field(str, None, False, lambda v: bool(v), "a CAN channel name"),
    "command": Field(list, None, False, lambda v: all(isinstance(x, str) for x in v),
                     "a command line as a list of strings (your flight software)"),
    "led_beacon": Field(bool, False),
    "read_flashes": Field(bool, False),
    "stereo_track": Field(bool, False),
    "stereo_board_deg": _f(FLOAT, 0.0, -180.0, 180.0, unit="deg, the rig's board about the "
                                                           "sail normal, set at boot"),
    "stereo_board_m": _f(FLOAT, 1.0, 0.1, 20.0, unit="m, the rig's baseline, set at boot"),
    "firefly": Field(bool, False),
    "firefly_hello_s": Field(FLOAT, 120.0, False, lambda v: v == 0 or 1.0 <= v <= 1e6,
                             "0 (no hellos) or 1 … 1e6 s of sail time between hellos"),
    "firefly_frame_rate_hz": Field(int, 10, False, lambda v: v in FLASH_RATES_HZ,
                                   "the sun sensor's flash frames per second, one of "
                                   + ", ".join(map(str, FLASH_RATES_HZ))
                                   + " (a firefly symbol is three frames)"),
    "firefly_request_to": _f(int, 0, 0, 254, unit="the firefly id (sail index + 1) to send "
                                                  "a service request with each hello; 0 none"),
    "firefly_led_w_sr": _f(FLOAT, 0.0, 0.0, 1e5, unit="W/sr, the senders' calibrated LED "
                                                      "intensity, for ranges; 0 unknown"),
    "plausibility": Field(bool, True),
    "bulk_send_at_s": _f(FLOAT, 0.0, 0.0, 1e9, unit="s of sail time after boot when a "
                                                    "worker sends its survey log through "
                                                    "its shutters; 0 never"),
    "bulk_receive": Field(bool, False),
    "agent": AGENT_SCHEMA,
}
SAIL_SCHEMA: dict[str, Any] = {
    "name": _name(),
    "r_au": _f(FLOAT, 1.0, 0.0, 100.0, lo_open=True, unit="AU"),
    "phase_deg": _f(FLOAT, 0.0, -360.0, 360.0, unit="deg along the orbit"),
    "theta_deg": _f(FLOAT, 90.0, -90.0, 90.0, unit="deg; 90 is edge-on"),
    "turn_step_deg": _f(FLOAT, 0.5, 0.0, 10.0, lo_open=True, unit="deg per turning"),
    "reflectivity": _f(FLOAT, 1.0, 0.0, 1.0),
    "clock_offset_s": _f(FLOAT, 0.0, 0.0, 1e9, unit="s: the sail clock's reading at sim "
                                                  "time 0, time since its epoch"),
    "clock_drift_ppm": _f(FLOAT, 0.0, -1000.0, 1000.0, unit="ppm"),
    # processes of this sail ("fsw" or a device kind) the supervisor starts again, from a
    # fresh boot, when they die during the run
    "restart": Field(list, [], False,
                     lambda v: all(x in ("fsw", *DEVICE_KINDS) for x in v),
                     "a list of 'fsw' or device kinds"),
    "devices": Field(list, list(DEFAULT_DEVICES), False,
                     lambda v: all(isinstance(x, str) and x in DEVICE_KINDS for x in v)
                     and len(set(v)) == len(v),
                     "a list of distinct device kinds from " + ", ".join(DEVICE_KINDS)),
    "fsw": FSW_SCHEMA,
    "sunsensor": SUNSENSOR_SCHEMA,
    "actuator": ACTUATOR_SCHEMA,
    "clock": CLOCK_SCHEMA,
    "led": LED_SCHEMA,
    "stereo": STEREO_SCHEMA,
}
BALL_SCHEMA: dict[str, Any] = {
    "name": _name(),
    "r_au": _f(FLOAT, 1.0, 0.0, 100.0, lo_open=True, unit="AU"),
    "phase_deg": _f(FLOAT, 0.0, -360.0, 360.0, unit="deg along the orbit"),
    "radius_m": _f(FLOAT, 20.0, 0.0, 1e6, lo_open=True, unit="m, as cameras see it"),
    "geometric_albedo": _f(FLOAT, 0.15, 0.0, 1.0),
}
# The [[fault]] table: every field of every fault family (hil.faults), all optional here;
# hil.faults.from_table checks which apply to the kind, what it needs, and the target.
_ANY_NUMBER = Field(FLOAT, None, False, lambda v: math.isfinite(v), "a number")
_WHOLE = Field(int, None, False, lambda v: True, "a whole number")
FAULT_SCHEMA: dict[str, Any] = {
    "kind": Field(str, None, True, lambda v: True, "a fault kind (see hil.faults)"),
    "bus": _name(""),
    "sail": _name(""),
    "node": Field(str, None, False, lambda v: bool(v), "a node name on that bus"),
    "ids": Field(list, None, False, lambda v: all(isinstance(x, int) and 0 <= x < 2**29
                                                  for x in v), "a list of CAN ids"),
    "device": Field(str, None, False, lambda v: True, "a device kind"),
    "process": Field(str, None, False, lambda v: True, "'fsw' or a device kind"),
    "restart": Field(bool, None),
    "seed": _WHOLE,
    "probability": _f(FLOAT, None, 0.0, 1.0),
    "start_s": _f(FLOAT, None, 0.0, unit="s of sim time"),
    "end_s": _f(FLOAT, None, 0.0, unit="s of sim time"),
    "duration_s": _f(FLOAT, None, 0.0, lo_open=True, unit="s of sim time"),
    "delay_ms": _f(FLOAT, None, 0.0, 1e5, unit="ms"),
    "babble_id": _f(int, None, 0, 2**29 - 1),
    "bias_deg": _ANY_NUMBER, "sigma_deg": _ANY_NUMBER, "scale": _ANY_NUMBER,
    "step_s": _ANY_NUMBER, "drift_ppm": _ANY_NUMBER,
    "pixels": _WHOLE, "level_dn": _WHOLE, "radius_px": _WHOLE, "mask": _WHOLE,
}
SCHEMA: dict[str, Any] = {
    "run": {
        "name": _name("run"),
        "duration_s": _f(FLOAT, 600.0, 0.0, 1e10, lo_open=True, unit="s of sim time"),
        "seed": _f(int, 0, 0, 2**63 - 1),
        "time_mode": _choice("lockstep", "realtime"),
        "realtime_factor": _f(FLOAT, 1.0, 0.0, 1e6, lo_open=True, unit="sim s per wall s"),
        "frame_ms": _f(int, 1000, 1, 60000, unit="ms of sim time per world frame"),
        "deadline_ms": _f(FLOAT, 5000.0, 1.0, 6e5, unit="ms of wall time per lockstep frame"),
        "constants": _choice("paper", "iau2015"),
        "integrator": _choice("symplectic-euler", "verlet", "rk4"),
    },
    "bus": {
        "bitrate": _f(int, 1_000_000, 10_000, 1_000_000, unit="bit/s"),
        "data_bitrate": _f(int, 4_000_000, 10_000, 8_000_000, unit="bit/s, CAN FD data phase"),
        "lockstep_quantum_us": _f(int, 1000, 1, 1_000_000,
                                  unit="µs of bus time per lockstep round: an answer enters "
                                       "the bus at most this late"),
        # an error frame to every node per bus error, as SocketCAN's berr-reporting: the
        # flight software counts them (FSW_Health BUS_ERRORS)
        "berr_reporting": Field(bool, True),
    },
    "swarm": SWARM_SCHEMA,
    "sail": [SAIL_SCHEMA],
    "ball": [BALL_SCHEMA],
    "outputs": {
        "candump": Field(bool, True),
        "telemetry": Field(bool, True),
        "report": Field(bool, True),
        # one MCAP file of every stream (hil.recording), with the sensor images if asked
        "mcap": Field(bool, False),
        "mcap_images": Field(bool, False),
    },
    "fault": [FAULT_SCHEMA],
}


def _type_name(value: Any) -> str:
    return {bool: "true/false", int: "a whole number", float: "a number", str: "text",
            list: "a list", dict: "a table"}.get(type(value), type(value).__name__)


# Words a user may try for a field that has another name (checked before the spelling).
_ALIASES = {"speed": "realtime_factor", "factor": "realtime_factor", "rtf": "realtime_factor",
            "realtime": "time_mode", "mode": "time_mode", "duration": "duration_s",
            "dt": "frame_ms", "frame": "frame_ms", "step_ms": "frame_ms",
            "theta": "theta_deg", "distance_au": "r_au", "r": "r_au",
            "drift_ppm": "clock_drift_ppm", "offset_s": "clock_offset_s"}


def unknown_field(name: str, known: Iterable[str]) -> str:
    """The message for an unknown field: the nearest known name if one is close (a typo),
    then every known name."""
    names = sorted(known)
    alias = _ALIASES.get(name.lower())
    near = [alias] if alias in names else difflib.get_close_matches(name, names, n=1,
                                                                    cutoff=0.75)
    hint = f"did you mean {near[0]!r}? " if near else ""
    return f"unknown field; {hint}expected one of: {', '.join(names)}"


def _validate(source: str, path: str, schema: Any, value: Any) -> Any:
    if isinstance(schema, dict):
        if not isinstance(value, Mapping):
            raise ScenarioError(source, path, f"got {_type_name(value)}; expected a table")
        unknown = sorted(set(value) - set(schema))
        if unknown:
            raise ScenarioError(
                source, f"{path}.{unknown[0]}" if path else unknown[0],
                unknown_field(unknown[0], schema),
            )
        out = {}
        for key, sub in schema.items():
            sub_path = f"{path}.{key}" if path else key
            if key in value:
                out[key] = _validate(source, sub_path, sub, value[key])
            elif isinstance(sub, dict):
                out[key] = _validate(source, sub_path, sub, {})
            elif isinstance(sub, list):
                out[key] = []
            elif sub.required:
                raise ScenarioError(source, sub_path, f"missing; expected {sub.expected}")
            else:
                out[key] = copy.deepcopy(sub.default)
        return out
    if isinstance(schema, list):
        if not isinstance(value, list):
            raise ScenarioError(source, path, f"got {_type_name(value)}; expected a list of "
                                "tables ([[" + path + "]])")
        return [_validate(source, f"{path}[{i}]", schema[0], v) for i, v in enumerate(value)]
    f: Field = schema
    kinds = f.kind if isinstance(f.kind, tuple) else (f.kind,)
    if isinstance(value, bool) and bool not in kinds:  # TOML true is not a number
        raise ScenarioError(source, path, f"got {value!r}; expected {f.expected or kinds}")
    if not isinstance(value, kinds):
        raise ScenarioError(source, path, f"got {value!r} ({_type_name(value)}); "
                            f"expected {f.expected or _type_name(kinds[0]())}")
    if f.check is not None and not f.check(value):
        raise ScenarioError(source, path, f"got {value!r}; expected {f.expected}")
    return float(cast(float, value)) if float in kinds and int in kinds else value


def _cross_checks(source: str, sc: dict[str, Any]) -> None:
    names: dict[str, str] = {}
    for section in ("sail", "ball"):
        for i, body in enumerate(sc[section]):
            if body["name"] in names:
                raise ScenarioError(source, f"{section}[{i}].name",
                                    f"{body['name']!r} is already the name of a "
                                    f"{names[body['name']]}; expected a unique name")
            names[body["name"]] = section
    if not sc["sail"]:
        raise ScenarioError(source, "sail", "missing; expected at least one [[sail]]")
    from hil.faults import from_table

    sails = {s["name"]: list(s["devices"]) for s in sc["sail"]}
    for i, fault in enumerate(sc["fault"]):
        from_table(fault, source=source, path=f"fault[{i}]", sails=sails,
                   run_seed=int(sc["run"]["seed"]))
    for i, sail in enumerate(sc["sail"]):
        fsw = sail["fsw"]
        if fsw["behaviour"] in ("hold-theta", "sun-track") and not {"sunsensor", "actuator",
                                                                      "clock"} <= set(
                                                                          sail["devices"]):
            raise ScenarioError(source, f"sail[{i}].devices",
                                f"got {sail['devices']}; behaviour {fsw['behaviour']!r} "
                                "needs 'sunsensor', 'actuator' and 'clock'")
        if fsw["led_beacon"] and "led" not in sail["devices"]:
            raise ScenarioError(source, f"sail[{i}].fsw.led_beacon",
                                f"true, but the sail's devices are {sail['devices']}; "
                                "expected 'led' among them")
        if fsw["stereo_track"] and "stereo" not in sail["devices"]:
            raise ScenarioError(source, f"sail[{i}].fsw.stereo_track",
                                f"true, but the sail's devices are {sail['devices']}; "
                                "expected 'stereo' among them")
        if fsw["firefly"] and not {"sunsensor", "led", "clock"} <= set(sail["devices"]):
            raise ScenarioError(source, f"sail[{i}].fsw.firefly",
                                f"true, but the sail's devices are {sail['devices']}; "
                                "expected 'sunsensor', 'led' and 'clock' among them")
        if fsw["firefly_request_to"] not in (0, *range(1, len(sc["sail"]) + 1)) or \
                fsw["firefly_request_to"] == i + 1:
            raise ScenarioError(source, f"sail[{i}].fsw.firefly_request_to",
                                f"got {fsw['firefly_request_to']}; expected 0 (none) or "
                                f"another sail's index + 1 (1 … {len(sc['sail'])}, not {i + 1})")
        if fsw["behaviour"] == "agent":
            need = {"sunsensor", "actuator", "clock", "led"}
            if not need <= set(sail["devices"]) or not fsw["firefly"]:
                raise ScenarioError(source, f"sail[{i}].fsw.behaviour",
                                    f"'agent' with devices {sail['devices']} and firefly "
                                    f"{str(fsw['firefly']).lower()}; expected firefly = true "
                                    "and 'sunsensor', 'actuator', 'clock', 'led' among the "
                                    "devices (the agent's neighbours come from the firefly "
                                    "link)")
            a = fsw["agent"]
            if not a["close_radius_m"] <= a["spacing_m"] < a["attract_radius_m"]:
                raise ScenarioError(source, f"sail[{i}].fsw.agent.spacing_m",
                                    f"got {a['spacing_m']!r}; expected close_radius_m "
                                    f"({a['close_radius_m']:g}) ≤ spacing_m < "
                                    f"attract_radius_m ({a['attract_radius_m']:g})")
        if fsw["read_flashes"] and "sunsensor" not in sail["devices"]:
            raise ScenarioError(source, f"sail[{i}].fsw.read_flashes",
                                f"true, but the sail's devices are {sail['devices']}; "
                                "expected 'sunsensor' among them")


_INDEX_RE = re.compile(r"\[([^\[\]]*)\]")


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b.0.c=value`` or ``a.b[0].c=value`` → (['a', 'b', '0', 'c'], value read as TOML,
    else a string)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ScenarioError("--set", text, "expected KEY=VALUE, e.g. run.duration_s=60")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    parts = _INDEX_RE.sub(lambda m: "." + m.group(1).strip(), key.strip()).split(".")
    if any(not p.strip() for p in parts):
        raise ScenarioError("--set", text, f"{key.strip()}: an empty part in the path; expected "
                            "e.g. run.duration_s or sail[0].fsw.theta_deg")
    return [p.strip() for p in parts], value


def _list_item(node: list[Any], part: str, where: str, text: str) -> int:
    """The index of ``part`` in a list of tables: a number, or an item's ``name``."""
    if part.isdigit():
        if int(part) < len(node):
            return int(part)
    else:
        for k, item in enumerate(node):
            if isinstance(item, dict) and item.get("name") == part:
                return k
    if not node:
        raise ScenarioError("--set", text, f"{where}: no item {part!r}; the list is empty")
    names = [str(item["name"]) for item in node if isinstance(item, dict) and "name" in item]
    index = "index 0" if len(node) == 1 else f"indices 0 … {len(node) - 1}"
    named = f", or by name: {', '.join(names)}" if names else ""
    raise ScenarioError("--set", text, f"{where}: no item {part!r}; the list has "
                        f"{len(node)} ({index}{named})")


def _path(parts: Sequence[str]) -> str:
    """``['sail', '3', 'r_au']`` → ``sail[3].r_au``, as the error messages write fields."""
    out = ""
    for part in parts:
        out += f"[{part}]" if part.isdigit() or part == "*" else (f".{part}" if out else part)
    return out


def apply_override(doc: dict[str, Any], parts: list[str], value: Any, text: str) -> list[str]:
    """Set ``doc[parts...] = value`` in the raw (unvalidated) document, creating tables;
    the fields it set, as the error messages write them (``sail[0].fsw.theta_deg``)."""
    node: Any = doc
    parts = list(parts)
    for i, part in enumerate(parts[:-1]):
        nxt = parts[i + 1]
        if isinstance(node, list) and part == "*":  # every item: sail.*.fsw.theta_deg=-20
            done: list[str] = []
            for k in range(len(node)):
                done += apply_override(doc, [*parts[:i], str(k), *parts[i + 1:]], value, text)
            return done
        if isinstance(node, list):
            k = _list_item(node, part, _path(parts[: i + 1]), text)
            parts[i] = str(k)  # an item by its name: the index its errors give
            node = node[k]
            continue
        if not isinstance(node, dict):
            raise ScenarioError("--set", text, f"{_path(parts[:i])} is not a table")
        if part not in node:
            node[part] = [] if nxt.isdigit() else {}
        node = node[part]
    last = parts[-1]
    if isinstance(node, list):
        k = _list_item(node, last, _path(parts), text)
        node[k] = value
        parts[-1] = str(k)
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ScenarioError("--set", text, f"{_path(parts[:-1])} is not a table")
    return [_path(parts)]


@dataclass
class Scenario:
    """A validated scenario: ``data`` has every field, defaults filled in."""

    source: str
    data: dict[str, Any]
    overrides: list[str] = field(default_factory=list)

    @property
    def sails(self) -> list[dict[str, Any]]:
        """The ``[[sail]]`` tables."""
        return list(self.data["sail"])

    def to_toml(self) -> str:
        """The scenario as run (overrides applied, defaults explicit), as TOML text."""
        return dumps_toml(self.data)


def validate(doc: Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a parsed document; raise :class:`ScenarioError` on the first problem."""
    data = _validate(source, "", SCHEMA, doc)
    _cross_checks(source, data)
    return Scenario(source, data)


def load(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Read, override and validate a scenario file."""
    p = Path(path)
    source = str(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ScenarioError(source, "", f"cannot read it ({exc.strerror}); expected a TOML "
                            "scenario file, e.g. scenarios/demo.toml") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, "", f"not valid TOML: {exc}") from None
    set_by: dict[str, str] = {}  # field → the override that set it (the last one wins)
    for text_ in overrides:
        parts, value = parse_override(text_)
        for fld in apply_override(doc, parts, value, text_):
            set_by[fld] = text_
    try:
        sc = validate(doc, source)
    except ScenarioError as exc:
        setter = set_by.get(exc.path)
        if setter is None:
            raise
        # the bad value came from the command line, not from the file
        raise ScenarioError("--set", setter, f"{exc.path}: {exc.message}") from None
    sc.overrides = list(overrides)
    return sc


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(data: Mapping[str, Any]) -> str:
    """Write a validated scenario back as TOML (None values are left out)."""
    lines: list[str] = []

    def table(prefix: str, t: Mapping[str, Any], header: str) -> None:
        scalars = [(k, v) for k, v in t.items() if not isinstance(v, dict) and v is not None
                   and not (isinstance(v, list) and v and isinstance(v[0], dict))]
        lines.append(header)
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars)
        lines.append("")
        for k, v in t.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}", v, f"[{prefix}.{k}]")

    for key, value in data.items():
        if isinstance(value, list):
            for item in value:
                table(key, item, f"[[{key}]]")
        else:
            table(key, value, f"[{key}]")
    return "\n".join(lines)
