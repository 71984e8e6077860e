"""From a validated scenario to the declared topology: which processes, and each one's config.

One place reads the scenario's shape (F Prime's topology file idea): the launcher and the
in-process bench both build their world, devices, buses and flight software from here, so
the two cannot disagree about wiring.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from devices.icd import dbc_path
from hil.faults import Fault, from_scenario
from hil.scenario import Scenario

NS = 1_000_000_000
# What each device listens to (NMT, its own commands, the clock its own sync's echo): a
# device never wakes for the rest of its bus's traffic.
DEVICE_RX_IDS = {"sunsensor": (0x000, 0x0C0), "actuator": (0x000, 0x0B0),
                 "clock": (0x000, 0x010), "led": (0x000, 0x0D0, 0x550, 0x701),
                 "shutter": (0x000, 0x0F0, 0x570, 0x571, 0x701),
                 "stereo": (0x000, 0x0E0, 0x0E1, 0x701)}


# Real time: how long the bench takes, in wall time, to answer a frame (a clock's follow-up
# to its own sync: 1.0 ms at the median, 1.6 ms at most here on a quiet machine).
REALTIME_ANSWER_MS = 2.0


def realtime_warnings(sc: Scenario) -> list[str]:
    """Real time: the sails whose ICD timing the bench cannot keep at the run's factor.

    A sun record is due ``latency_ms`` of sim time after its tick, after the clock's
    beacon and its follow-up; the follow-up takes the bench ``REALTIME_ANSWER_MS`` of wall
    time. Where the record's latency divided by the factor is shorter, the follow-up may
    come after it, and the flight software sees the second out of the ICD's order."""
    r = sc.data["run"]
    if r["time_mode"] != "realtime":
        return []
    factor = float(r["realtime_factor"])
    out = []
    for sail in sc.sails:
        if "sunsensor" not in sail["devices"] or "clock" not in sail["devices"]:
            continue
        latency_ms = float(sail["sunsensor"]["latency_ms"])
        if latency_ms / factor < REALTIME_ANSWER_MS:
            out.append(
                f"real time at {factor:g}x: {sail['name']}'s sun record comes "
                f"{latency_ms:g} ms of sim time after its tick, {latency_ms / factor:.2f} ms "
                f"of wall time, but the bench may take up to {REALTIME_ANSWER_MS:g} ms to "
                "send the clock's follow-up: the record may come first and the flight software "
                f"see its second out of the ICD's order (at most "
                f"{latency_ms / REALTIME_ANSWER_MS:g}x keeps it)")
    return out


def flash_link(sc: Scenario) -> bool:
    """Whether any sail carries LEDs: then every sun sensor also reads flashes."""
    return any("led" in s["devices"] for s in sc.sails)


@dataclass(frozen=True)
class Proc:
    """One process of a run: its name, role, module and config."""

    name: str  # unique in the run, e.g. "sail0-clock"
    role: str  # world | device | fsw
    module: str  # python -m <module> <args…>
    args: tuple[str, ...]
    config: dict[str, Any]
    sail: str | None = None


def world_config(sc: Scenario, run: str, endpoint: str) -> dict[str, Any]:
    """The envsim world's config."""
    r = sc.data["run"]
    return {
        "sails": [
            {"name": s["name"], "r_au": s["r_au"], "phase_deg": s["phase_deg"],
             "theta_deg": s["theta_deg"], "reflectivity": s["reflectivity"],
             "devices": list(s["devices"]), "sunsensor": {},
             "back_flash": bool(s["sunsensor"]["back_flash"])}
            for s in sc.sails
        ],
        "balls": [{"name": b["name"], "r_au": b["r_au"], "phase_deg": b["phase_deg"],
                   "radius_m": b["radius_m"], "geometric_albedo": b["geometric_albedo"]}
                  for b in sc.data["ball"]],
        "duration_ns": round(r["duration_s"] * NS),
        "frame_ns": int(r["frame_ms"]) * 1_000_000,
        "seed": int(r["seed"]),
        "constants": r["constants"],
        "integrator": r["integrator"],
        "time_mode": r["time_mode"],
        "realtime_factor": float(r["realtime_factor"]),
        "deadline_ms": float(r["deadline_ms"]),
        "run": run,
        "endpoint": endpoint,
        "flash_link": flash_link(sc),
        # the declared faults of the sun sensors' pictures, applied in the render
        "image_faults": [{**json.loads(f.wire(i)), "sail": f.sail}
                         for i, f in enumerate(from_scenario(sc)) if f.device == "image"],
    }


def device_faults(faults: list[Fault], sail: str, kind: str) -> list[dict[str, Any]]:
    """The declared faults one device process applies itself (hil.faults' wire JSON)."""
    return [json.loads(f.wire(i)) for i, f in enumerate(faults)
            if f.sail == sail and f.device == kind]


def bus_kwargs(sc: Scenario, sail: dict[str, Any], node: str, run: str, endpoint: str,
               **extra: Any) -> dict[str, Any]:
    """python-can arguments for one node on a sail's bench bus."""
    return {"interface": "hil", "channel": sail["name"], "endpoint": endpoint, "run": run,
            "node": node, **extra}


def device_config(sc: Scenario, sail: dict[str, Any], kind: str, run: str,
                  endpoint: str) -> dict[str, Any]:
    """One device process's config."""
    return {
        "name": f"{sail['name']}-{kind}",
        "kind": kind,
        "sail": sail["name"],
        "run": run,
        "endpoint": endpoint,
        "frame_ns": int(sc.data["run"]["frame_ms"]) * 1_000_000,
        # real time: frames go out at the wall-clock instant of their sim time
        "realtime_factor": (float(sc.data["run"]["realtime_factor"])
                            if sc.data["run"]["time_mode"] == "realtime" else None),
        "clock_offset_ns": round(sail["clock_offset_s"] * NS),
        "clock_drift_ppm": sail["clock_drift_ppm"],
        "params": dict(sail.get(kind, {})),
        "flash_receiver": kind == "sunsensor" and flash_link(sc),
        "faults": device_faults(from_scenario(sc), sail["name"], kind),
        "bus": bus_kwargs(sc, sail, kind, run, endpoint,
                          receive_own_messages=(kind == "clock"), lockstep_ticked=True,
                          can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                       for i in DEVICE_RX_IDS[kind]]),
    }


def fsw_config(sc: Scenario, sail: dict[str, Any], run: str, endpoint: str) -> dict[str, Any]:
    """The flight software's config (flightsw.app.Config keys)."""
    f = sail["fsw"]
    if f["interface"] == "hil":
        bus = bus_kwargs(sc, sail, "fsw", run, endpoint)
    else:
        bus = {"interface": f["interface"], "channel": f["channel"] or sail["name"]}
    return {
        "dbc": str(dbc_path()),
        "bus": bus,
        "behaviour": f["behaviour"],
        "theta_deg": f["theta_deg"],
        "start_s": f["start_s"],
        "tolerance_deg": f["tolerance_deg"],
        "step_deg": sail["turn_step_deg"],
        "led_beacon": f["led_beacon"],
        "read_flashes": f["read_flashes"],
        "stereo_track": f["stereo_track"],
        "stereo_board_deg": f["stereo_board_deg"],
        "stereo_board_m": f["stereo_board_m"],
        "firefly": f["firefly"],
        "firefly_node_id": sc.sails.index(sail) + 1,
        "firefly_hello_s": f["firefly_hello_s"],
        "firefly_frame_rate_hz": f["firefly_frame_rate_hz"],
        "firefly_request_to": f["firefly_request_to"] or None,
        "firefly_led_w_sr": f["firefly_led_w_sr"] or None,
        "firefly_seed": int(sc.data["run"]["seed"]),
        "plausibility": f["plausibility"],
        "bulk_send_at_s": f["bulk_send_at_s"],
        "bulk_receive": f["bulk_receive"],
        # the Sail Agent's table (AgentConfig fields); its step is the sail's turning step
        "agent": {**f["agent"], "step_deg": sail["turn_step_deg"]}
        if f["behaviour"] == "agent" else {},
    }


def processes(sc: Scenario, run: str, endpoint: str) -> list[Proc]:
    """Every process of the run, in start order (world first, flight software last)."""
    procs = [Proc("world", "world", "envsim.world", (), world_config(sc, run, endpoint))]
    for sail in sc.sails:
        for kind in sail["devices"]:
            cfg = device_config(sc, sail, kind, run, endpoint)
            procs.append(Proc(cfg["name"], "device", "devices", (kind,), cfg, sail["name"]))
    for sail in sc.sails:
        cfg = fsw_config(sc, sail, run, endpoint)
        procs.append(Proc(f"{sail['name']}-fsw", "fsw", "flightsw", (), cfg, sail["name"]))
    return procs
