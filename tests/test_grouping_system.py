"""A short grouping run with every process real: the Sail Agent flies three sails.

``hil run`` of ``scenarios/grouping.toml`` cut to its first three sails, placed in a line
behind the ball (along-track, radial: rear −2200 m, 0; mid −1200 m, +300 m; front −400 m,
−300 m: off one line, since two lights on one bearing merge in the receiver), 300 simulated
seconds, with front's sun sensor dead from 240 s. Each sail boots edge-on, its flash
receiver looking ahead along the orbit: rear sees mid and front, mid sees front, front sees
nobody. Checked from the run folder, each side against an independent one:

- the agent ran: one FSW_Agent per control step on every bus (summary.json's "agent" tally
  the same), FSW_Estimates.Behaviour the same layer, ACT_TurnCmd's turning the one
  FSW_Agent reports, at most one turning per second, and every turning commanded
  executed by the world (telemetry's ``turning``);
- it saw its neighbours by their light: rear tracks mid or front, and the range it
  reports for its nearest contact is within 10 % of the true distance (telemetry) to that
  sail; rear's attract layer wins once it has them;
- SAFE only on device loss: never on rear and mid, on front only after its sun sensor died;
- the group metrics in telemetry and in summary.json equal hil.groups computed here from
  telemetry's positions, and the in-view counts equal a cone test written here from the
  normals; no collision.

Marked ``system``: a run starts an arbiter, a world, 12 devices and 3 flight programs.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import subprocess
import sys
import tomllib
from collections import defaultdict
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from hil.groups import CollisionCounter, group_metrics, time_to_aggregate

pytestmark = pytest.mark.system
ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "grouping.toml"
AU_M = 149597870000.0
SAILS = ("sail0", "sail1", "sail2")  # rear, mid, front
ALONG_M = (-2200.0, -1200.0, -400.0)
RADIAL_M = (0.0, 300.0, -300.0)  # off one line: two lights on one bearing would merge
DURATION_S = 300
DEAD_AT_S = 240.0
LINK_M, COLLISION_M = 500.0, 15.0


def _load_dbc() -> cantools.database.can.Database:
    db = cantools.database.load_file(str(ROOT / "devices" / "ants_sail.dbc"))
    assert isinstance(db, cantools.database.can.Database)
    return db


DB = _load_dbc()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("grouping")
    # The scenario's first three sails (the schema has no sail generator: a copy, cut).
    text = SCENARIO.read_text()
    head, *sails = text.split("\n[[sail]]\n")
    scenario = tmp / "grouping3.toml"
    scenario.write_text("\n[[sail]]\n".join([head, *sails[:3]]) + f"""
[[fault]]
kind = "dead"
sail = "sail2"
device = "sunsensor"
start_s = {DEAD_AT_S}
""")
    sets = [f"run.duration_s={DURATION_S}"]
    for i, along in enumerate(ALONG_M):
        sets += [f"sail.{i}.r_au={1.0 + RADIAL_M[i] / AU_M!r}",
                 f"sail.{i}.phase_deg={math.degrees(along / AU_M)!r}"]
    out = tmp / "run"
    subprocess.run([sys.executable, "-m", "hil", "run", str(scenario), "--no-report",
                    "--out", str(out), *[a for s in sets for a in ("--set", s)]],
                   check=True, timeout=300, stdin=subprocess.DEVNULL, capture_output=True)
    return out


def _frames(run: Path, sail: str, ids: set[int]) -> list[tuple[float, int, dict[str, Any]]]:
    out = []
    for m in can.LogReader(str(run / "can" / f"{sail}.log")):
        if m.arbitration_id in ids:
            sig = DB.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
            assert isinstance(sig, dict)
            out.append((m.timestamp, m.arbitration_id, sig))
    return out


def _telemetry(run: Path) -> tuple[list[str], dict[int, dict[str, dict[str, str]]]]:
    by_t: dict[int, dict[str, dict[str, str]]] = defaultdict(dict)
    with (run / "telemetry.csv").open(newline="") as f:
        rows = csv.DictReader(f)
        header = list(rows.fieldnames or [])
        for r in rows:
            by_t[int(r["sim_time_ns"])][r["body"]] = r
    return header, dict(sorted(by_t.items()))


def _vec(r: dict[str, str], *keys: str) -> list[float]:
    return [float(r[k]) for k in keys]


def test_the_agent_steps_each_second_and_reports_its_layer(run_dir: Path) -> None:
    for sail in SAILS:
        fr = _frames(run_dir, sail, {0x0B0, 0x410, 0x412})
        agent = [(t, s) for t, i, s in fr if i == 0x412]
        est = [(t, s) for t, i, s in fr if i == 0x410]
        cmd = [(t, s) for t, i, s in fr if i == 0x0B0]
        # one report per control step, every second of the run from the first on
        assert len(agent) >= DURATION_S - 3, sail
        secs = [math.floor(t) for t, _ in agent]
        assert len(set(secs)) == len(secs), f"{sail}: two agent steps in one second"
        # before the first beacon the sail has no clock: that step (BOOT) runs no agent
        boot = sum(1 for _, e in est if e["Mode"] == 0)
        assert boot <= 1 and all(e["Mode"] == 0 for _, e in est[:boot]), sail
        est, cmd = est[boot:], cmd[boot:]
        assert len(est) == len(cmd) == len(agent), sail
        for (_, a), (_, e), (_, c) in zip(agent, est, cmd, strict=True):
            assert a["Layer"] in (5, 7, 8, 9) and a["Layer"] == e["Behaviour"], sail
            assert a["Turn"] == c["Turn"] and c["Step_deg"] == 1.0, sail
        # the recorder's tally of the same reports (summary.json "agent")
        tally = json.loads((run_dir / "summary.json").read_text())["agent"][sail]
        names = {7: "AVOID", 8: "ATTRACT", 9: "EXPLORE", 5: "SAFE"}
        want: dict[str, int] = defaultdict(int)
        for _, a in agent:
            want[names[a["Layer"]]] += 1
        assert (tally["steps"], tally["layers"]) == (len(agent), dict(want)), sail
        assert tally["turnings"] == sum(1 for _, a in agent if a["Turn"] != 0), sail
        turn_t = [t for t, c in cmd if c["Turn"] != 0]
        assert all(b - a >= 0.9 for a, b in itertools.pairwise(turn_t)), sail
        assert turn_t, f"{sail} never turned"
    # every turning commanded reached the world: the truth's executed turnings
    _, tele = _telemetry(run_dir)
    for sail in SAILS:
        executed = sum(1 for bodies in tele.values() if int(bodies[sail]["turning"]) != 0)
        commanded = sum(1 for _, i, s in _frames(run_dir, sail, {0x0B0}) if s["Turn"] != 0)
        assert abs(executed - commanded) <= 1, (sail, executed, commanded)


def test_rear_ranges_its_neighbours_by_their_light(run_dir: Path) -> None:
    _, tele = _telemetry(run_dir)
    times = np.array(list(tele))
    agent = [(t, s) for t, i, s in _frames(run_dir, "sail0", {0x412})]
    tracked = [(t, s) for t, s in agent if s["Tracks"] >= 1]
    assert tracked, "rear never tracked a neighbour"
    # Both are in its field (the in-view test below), but a message lasts ~25 s and the
    # senders' and rear's own turnings (1°/s) break some of them up (FSW_Link's framing
    # errors): at least one neighbour is ranged.
    t, s = tracked[0]
    near = SAILS[int(s["NearestId"]) - 1]
    assert near in ("sail1", "sail2")
    frame = tele[int(times[np.searchsorted(times, round(t * 1e9)) - 1])]
    true_m = float(np.linalg.norm(np.subtract(_vec(frame[near], "x_m", "y_m", "z_m"),
                                              _vec(frame["sail0"], "x_m", "y_m", "z_m"))))
    # √(I/E) takes the sender's on-axis intensity, the agent divides out the cos ψ its
    # hello's LED axis gives (ψ off that axis); the filtered range after one measurement.
    assert s["NearestRange_m"] == pytest.approx(true_m, rel=0.10)
    assert any(s["Layer"] == 8 for _, s in tracked)  # attract won with sails in view
    # front sees nobody ahead of it: it tracks someone only with a back head (behind it)
    run_sails = tomllib.loads((run_dir / "scenario.toml").read_text())["sail"]
    back = bool(run_sails[2].get("sunsensor", {}).get("back_flash", False))
    front = [s["Tracks"] for _, _, s in _frames(run_dir, "sail2", {0x412})]
    assert (max(front) >= 1) if back else (max(front) == 0)


def test_safe_only_after_a_device_is_lost(run_dir: Path) -> None:
    for sail in ("sail0", "sail1"):
        assert all(s["State"] != 3 for _, _, s in _frames(run_dir, sail, {0x412})), sail
    front = _frames(run_dir, "sail2", {0x412, 0x410})
    safe_t = [t for t, i, s in front if i == 0x412 and s["State"] == 3]
    assert safe_t and min(safe_t) > DEAD_AT_S
    last = [s for _, i, s in front if i == 0x412][-1]
    assert (last["State"], last["Layer"]) == (3, 5)


def test_group_metrics_equal_hil_groups_from_telemetry(run_dir: Path) -> None:
    header, tele = _telemetry(run_dir)
    cols = ["group_groups_n", "group_share", "group_radius_m", "group_speed_m_s",
            "group_nn_min_m", "group_nn_mean_m", "group_contacts_n", "group_collisions_n",
            "group_in_view_n"]
    assert [c for c in header if c.startswith("group_")] == cols
    counter = CollisionCounter(len(SAILS), COLLISION_M)
    shares, times = [], []
    min_nn = math.inf
    cos_fov = math.cos(math.radians(60.0))
    run_sails = tomllib.loads((run_dir / "scenario.toml").read_text())["sail"]
    back = [bool(s.get("sunsensor", {}).get("back_flash", False)) for s in run_sails]
    for t, bodies in tele.items():
        assert all(bodies["ball"][c] == "" for c in cols)  # swarm figures: sails only
        pos = np.array([_vec(bodies[s], "x_m", "y_m", "z_m") for s in SAILS])
        vel = np.array([_vec(bodies[s], "vx_m_s", "vy_m_s", "vz_m_s") for s in SAILS])
        m = group_metrics(pos, LINK_M, COLLISION_M, vel)
        counter.update(pos)
        row = bodies["sail0"]
        got = {c: float(row[c]) for c in cols[:-1]}
        want = {"group_groups_n": int(m.n_groups), "group_share": float(m.largest_share),
                "group_radius_m": float(m.largest_radius_m),
                "group_speed_m_s": float(m.largest_speed_m_s),
                "group_nn_min_m": float(m.nn_min_m), "group_nn_mean_m": float(m.nn_mean_m),
                "group_contacts_n": int(m.in_contact),
                "group_collisions_n": counter.events}
        assert got == pytest.approx(want, rel=1e-12, abs=1e-9), t
        for s in SAILS[1:]:
            assert {c: bodies[s][c] for c in cols[:-1]} == {c: row[c] for c in cols[:-1]}
        # in view: other sails within 60° of the body's +e3 (or −e3 too, with a back head),
        # written here from the normal
        for i, s in enumerate(SAILS):
            p = pos[i]
            r_hat = p / np.linalg.norm(p)
            h_hat = np.array([0.0, 0.0, 1.0])
            t_hat = np.cross(h_hat, r_hat)
            n_s, n_t, n_h = _vec(bodies[s], "n_s", "n_t", "n_h")
            e3 = n_s * r_hat + n_t * t_hat + n_h * h_hat
            seen = 0
            for j in range(len(SAILS)):
                d = pos[j] - p
                along = abs(d @ e3) if back[i] else d @ e3
                if j != i and np.linalg.norm(d) < 8000.0 \
                        and along >= cos_fov * np.linalg.norm(d):
                    seen += 1
            assert int(bodies[s]["group_in_view_n"]) == seen, (t, s)
        shares.append(float(m.largest_share))
        times.append(t)
        min_nn = min(min_nn, float(m.nn_min_m))
    assert counter.events == 0  # no collision
    g = json.loads((run_dir / "summary.json").read_text())["group"]
    last = tele[times[-1]]["sail0"]
    t_agg = time_to_aggregate(np.array(times), np.array(shares))
    assert g["sails"] == 3 and g["frames"] == len(times)
    assert (g["final_share"], g["final_groups"]) == (float(last["group_share"]),
                                                     int(last["group_groups_n"]))
    assert g["min_nn_m"] == pytest.approx(min_nn, rel=1e-12)
    assert g["collisions"] == counter.events == 0 and g["ball_collisions"] == 0
    assert g["aggregate_s"] == (None if t_agg is None else (t_agg - times[0]) / 1e9)
    # at boot: rear sees two, mid one, front none of the other two (the ±60° field ahead);
    # with back heads each sees both others (the field behind as well)
    first = tele[times[0]]
    assert [int(first[s]["group_in_view_n"]) for s in SAILS] == (
        [2, 2, 2] if all(back) else [2, 1, 0])
