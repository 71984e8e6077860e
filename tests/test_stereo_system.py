"""The stereo rig in a real run: the flight software sets it tracking, the rig turns both
cameras onto the ball until a = b, and its angles range the ball as the paper's isosceles
triangle says, against the run's own truth.

Marked ``system``: each run starts an arbiter, a world, devices and flight software.
"""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

pytestmark = pytest.mark.system
ROOT = Path(__file__).resolve().parent.parent
SCENARIO = str(ROOT / "scenarios" / "stereo-ranging.toml")
DB = cantools.database.load_file(str(ROOT / "devices" / "ants_sail.dbc"))
BASELINE_M, FOCAL_PX = 1.0, 1663.0


def _run(out: Path) -> None:
    subprocess.run([sys.executable, "-m", "hil", "run", SCENARIO, "--out", str(out)],
                   check=True, timeout=400, stdin=subprocess.DEVNULL, capture_output=True)


def test_the_rig_converges_and_ranges_the_ball_and_runs_repeat(tmp_path: Path) -> None:
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        _run(out)
    for name in ("telemetry.csv", "can/sail0.log"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name
    out = outs[0]
    pos: dict[str, tuple[float, float, float]] = {}
    with (out / "telemetry.csv").open() as f:
        for row in csv.DictReader(f):
            pos[row["body"]] = (float(row["x_m"]), float(row["y_m"]), float(row["z_m"]))
    truth_m = math.dist(pos["sail0"], pos["ball"])  # at the end of the run
    ranges, pairs = [], 0
    for m in can.LogReader(str(out / "can" / "sail0.log")):
        if m.arbitration_id != 0x262:
            continue
        pairs += 1
        d = DB.decode_message(m.arbitration_id, m.data, decode_choices=False)
        if d["Valid"] and d["Converged"]:
            a, b = math.radians(d["AngleA_deg"]), math.radians(d["AngleB_deg"])
            ranges.append(BASELINE_M / (math.tan(a) + math.tan(b)))  # h = B / (tan a + tan b)
    assert pairs >= 38  # one stereo record a second
    # The board takes 18 s to turn 90° at 5°/s; from then on the rig stays converged.
    assert len(ranges) >= 12
    # δZ = Z²/(f·B)·δd: with δd = 0.25 px (centroids and the 0.0001° angle steps), 15 m.
    bound = truth_m**2 / (FOCAL_PX * BASELINE_M) * 0.25
    assert all(abs(r - truth_m) < bound for r in ranges), (truth_m, ranges)
    assert abs(sum(ranges) / len(ranges) - truth_m) < bound / 2
