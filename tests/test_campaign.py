"""``hil campaign``: each fault in turn, a table of detection, recovery and data lost."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from hil.cli import main as hil_main

pytestmark = pytest.mark.system


def test_campaign_of_two_faults_writes_its_tables(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "camp"
    status = hil_main(["campaign", "scenarios/single-sail.toml", "--faults", "dead,no_turn",
                       "--out", str(out), "--set", "sail.0.theta_deg=-35.3",
                       "--set", "run.deadline_ms=1500", "--start-s", "10", "--fault-s", "6",
                       "--duration-s", "22"])
    assert status == 0
    err = capsys.readouterr().err
    assert "[ 1/2] dead" in err and "[ 2/2] no_turn" in err
    rows = {r["fault"]: r for r in csv.DictReader((out / "campaign.csv").open())}
    dead = rows["dead"]
    # silent sun sensor: SEARCH once its record is stale (1.5 cycles), then SAFE
    assert dead["detected"] == "True" and dead["mode_before"] == "HOLD"
    assert 0.9 < float(dead["detection_s"]) <= 4.0 and dead["recovered"] == "True"
    assert int(dead["ticks_lost"]) == 0 and int(dead["frames_lost"]) > 0
    # on target, no turning is commanded: a turning that does not happen goes unseen
    assert rows["no_turn"]["detected"] == "False" and rows["no_turn"]["ticks_lost"] == "0"
    md = (out / "campaign.md").read_text()
    assert md.startswith("| fault | detected |") and "| dead | yes |" in md


def test_campaign_refuses_an_unknown_fault(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert hil_main(["campaign", "scenarios/single-sail.toml", "--faults", "melt",
                     "--out", str(tmp_path / "c")]) == 1
    assert "unknown fault 'melt'" in capsys.readouterr().err
