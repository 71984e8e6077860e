"""The optical channel with every process real: one sail's LEDs seen by another's sun
sensor, flash records on its bus, checked against the geometry of the run's own truth.

Marked ``system``: each run starts an arbiter, a world, devices and flight software.
"""

from __future__ import annotations

import csv
import itertools
import math
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

pytestmark = pytest.mark.system
ROOT = Path(__file__).resolve().parent.parent
SCENARIO = str(ROOT / "scenarios" / "optical-link.toml")
DB = cantools.database.load_file(str(ROOT / "devices" / "ants_sail.dbc"))
LEADER_BACK_FACE_W_SR = 4 * 1.0  # four LEDs face the follower, 1 W/sr each at 100 %


def _run(out: Path, duration_s: int) -> None:
    subprocess.run([sys.executable, "-m", "hil", "run", SCENARIO, "--set",
                    f"run.duration_s={duration_s}", "--out", str(out)], check=True, timeout=240,
                   stdin=subprocess.DEVNULL, capture_output=True)


def test_flashes_are_seen_where_geometry_puts_them_and_runs_repeat(tmp_path: Path) -> None:
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        _run(out, 8)
    for name in ("telemetry.csv", "can/follower.log", "can/leader.log"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name
    out = outs[0]
    # Truth: the distance between the two sails (the run's own telemetry).
    pos: dict[str, tuple[float, float, float]] = {}
    with (out / "telemetry.csv").open() as f:
        for row in csv.DictReader(f):
            if row["sim_time_ns"] == "0":
                pos[row["body"]] = (float(row["x_m"]), float(row["y_m"]), float(row["z_m"]))
    d_m = math.dist(pos["follower"], pos["leader"])
    assert d_m == pytest.approx(1000.0, rel=2e-3)
    headers, flashes = [], []
    for m in can.LogReader(str(out / "can" / "follower.log")):
        if m.arbitration_id == 0x242:
            headers.append(DB.decode_message(m.arbitration_id, m.data))
        elif m.arbitration_id == 0x243:
            flashes.append(DB.decode_message(m.arbitration_id, m.data))
    # 10 Hz flash frames from the first second on (the beacon is lit at boot).
    assert len(headers) >= 60 and all(h["FlashCount"] == 1 for h in headers)
    assert len(flashes) == len(headers)
    frame_us = sorted({h["FrameTime_us"] for h in headers})
    steps = {b - a for a, b in itertools.pairwise(frame_us)}
    assert steps == {100_000}  # 100 ms of the follower's own clock between frames
    expected_db = 10.0 * math.log10(LEADER_BACK_FACE_W_SR / d_m**2)
    for fl in flashes:
        assert fl["Alpha_deg"] == pytest.approx(0.0, abs=0.01)
        assert fl["Beta_deg"] == pytest.approx(0.0, abs=0.01)
        assert fl["Irradiance_dBWm2"] == pytest.approx(expected_db, abs=0.1)
        # Range from calibrated intensity: sqrt(I / E), within 2 %.
        e = 10.0 ** (fl["Irradiance_dBWm2"] / 10.0)
        assert math.sqrt(LEADER_BACK_FACE_W_SR / e) == pytest.approx(d_m, rel=0.02)
    # The leader reads no flashes (its sensor looks away, and it never asked to).
    assert not any(m.arbitration_id == 0x242
                   for m in can.LogReader(str(out / "can" / "leader.log")))
