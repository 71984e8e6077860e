"""``hil campaign``: each fault in turn, a table of detection, recovery and data lost."""

from __future__ import annotations

import contextlib
import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cantools
import pytest

from devices.icd import dbc_path
from hil.cli import main as hil_main

pytestmark = pytest.mark.system


def test_campaign_of_two_faults_writes_its_tables(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "camp"
    status = hil_main(["campaign", "scenarios/single-sail.toml", "--faults", "dead,no_turn,drop",
                       "--out", str(out), "--set", "sail.0.theta_deg=-35.3",
                       "--set", "run.deadline_ms=1500", "--start-s", "10", "--fault-s", "6",
                       "--duration-s", "22"])
    assert status == 0
    err = capsys.readouterr().err
    assert "[ 1/3] dead" in err and "[ 2/3] no_turn" in err
    rows = {r["fault"]: r for r in csv.DictReader((out / "campaign.csv").open())}
    dead = rows["dead"]
    # silent sun sensor: SEARCH once its record is stale (1.5 cycles), then SAFE
    assert dead["detected"] == "True" and dead["mode_before"] == "HOLD"
    assert 0.9 < float(dead["detection_s"]) <= 4.0 and dead["recovered"] == "True"
    assert int(dead["ticks_lost"]) == 0
    # A dead sensor sends none of its messages for the 6 s: per the DBC's cycle times,
    # each that it sends in the run without faults.
    db = cantools.database.load_file(dbc_path())
    sent = {line.split()[2].split("#")[0]
            for line in (out / "reference" / "can" / "sail0.log").read_text().splitlines()}
    sensor = {m.frame_id: 6000 // m.cycle_time for m in db.messages
              if m.senders == ["SUNSENSOR"] and m.cycle_time and f"{m.frame_id:03X}" in sent}
    assert len(sensor) >= 3, "the sun sensor's record, status and heartbeat"
    lost = dict(item.split(":") for item in dead["lost_by_id"].split())
    for ident, n in sensor.items():
        assert int(lost[f"{ident:03X}"]) == n, (hex(ident), dead["lost_by_id"])
    # A drop hides the sun record (2 frames a second) from every receiver: on the wire,
    # so not missing from the log, but lost all the same.
    assert int(rows["drop"]["frames_lost"]) >= 12, rows["drop"]
    # Each run's summary counts its fault once, and the frames a bus fault acted on apart.
    drop = json.loads((out / "drop" / "summary.json").read_text())
    assert drop["faults_fired"] == 1
    assert drop["bus_fault_actions"] == drop["buses"]["sail0"]["frames_dropped"] >= 12
    dead_s = json.loads((out / "dead" / "summary.json").read_text())
    assert (dead_s["faults_fired"], dead_s["bus_fault_actions"]) == (1, 0)
    # on target, no turning is commanded: a turning that does not happen goes unseen
    assert rows["no_turn"]["detected"] == "False" and rows["no_turn"]["ticks_lost"] == "0"
    md = (out / "campaign.md").read_text()
    assert md.startswith("| fault | detected |") and "| dead | yes |" in md


def test_ctrl_c_stops_the_whole_campaign_and_keeps_the_faults_done(spawn, tmp_path: Path
                                                                    ) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "camp"
    child = spawn(sys.executable, "-m", "hil", "campaign", "scenarios/single-sail.toml",
                  "--faults", "drop,corrupt,delay", "--out", str(out),
                  "--set", "sail.0.theta_deg=-20", "--duration-s", "300", stderr_lines=True)
    assert child.err is not None
    child.err.wait_for("[ 1/3] drop", 120)
    # The table so far is on disk before the next fault's run ends.
    assert [r["fault"] for r in csv.DictReader((out / "campaign.csv").open())] == ["drop"]
    events = out / "corrupt" / "events.jsonl"  # the next run says when it has started
    deadline = time.monotonic() + 120
    while not (events.exists() and '"run_start"' in events.read_text()):
        assert time.monotonic() < deadline and child.proc.poll() is None
        with contextlib.suppress(subprocess.TimeoutExpired):
            child.proc.wait(timeout=0.05)  # the run's own record of its start, or an exit
    child.proc.send_signal(signal.SIGINT)  # during corrupt's 300-s run
    assert child.wait_exit(60) == 130
    assert "interrupted during 'corrupt'" in child.err.wait_for("hil campaign: interrupted", 5)
    rows = [r["fault"] for r in csv.DictReader((out / "campaign.csv").open())]
    assert rows == ["drop"] and not (out / "delay").exists()  # no further fault was run
    corrupt = json.loads((out / "corrupt" / "summary.json").read_text())
    assert corrupt["outcome"] == "interrupted"


def test_campaign_refuses_an_unknown_fault(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert hil_main(["campaign", "scenarios/single-sail.toml", "--faults", "melt",
                     "--out", str(tmp_path / "c")]) == 2
    assert "unknown fault 'melt'" in capsys.readouterr().err


def test_tolerated_faults_are_told_in_fsw_health_without_a_mode_change(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Each of these leaves the sun record flowing and right, so the mode stays HOLD; the
    # flight software tells each by its own evidence in FSW_Health (flightsw.health), and
    # clears it once the fault has cleared (TIME_SKEW last: its window of ten beacons, then
    # the 3-s hold, so by 33 s).
    out = tmp_path / "camp"
    faults = {"corrupt": "BUS_ERRORS", "duplicate": "E2E_ERRORS", "blur": "SPOT_DEGRADED",
              "clock_drift": "TIME_SKEW", "restart-sunsensor": "DEVICE_RESET"}
    status = hil_main(["campaign", "scenarios/single-sail.toml", "--faults", ",".join(faults),
                       "--out", str(out), "--set", "sail.0.theta_deg=-20",
                       "--start-s", "12", "--fault-s", "8", "--duration-s", "36"])
    assert status == 0, capsys.readouterr().err
    rows = {r["fault"]: r for r in csv.DictReader((out / "campaign.csv").open())}
    for fault, flag in faults.items():
        r = rows[fault]
        assert r["detected"] == "True" and r["health"] == flag, r
        assert r["mode_before"] == r["mode_during"] == "HOLD", r
        # FSW_Health each second: the first one after the evidence (a restart shows at the
        # sensor's next heartbeat, one more second)
        assert 0.0 < float(r["detection_s"]) <= 3.0, r
        assert r["recovered"] == "True" and r["ticks_lost"] == "0", r


@pytest.mark.parametrize(("args", "message"), [
    (["--start-s", "50"], "--start-s 50 + --fault-s 10 = 60 s: the fault must end before the "
                          "run does (--duration-s 40)"),
    (["--start-s", "15", "--fault-s", "25"], "--start-s 15 + --fault-s 25 = 40 s: the fault "
                                             "must end before the run does"),
    (["--fault-s", "-1"], "--fault-s -1: expected the fault's length, > 0 s"),
    (["--fault-s", "0"], "--fault-s 0: expected the fault's length, > 0 s"),
    (["--start-s", "-1"], "--start-s -1: expected the fault's start, ≥ 0 s of sim time"),
    (["--duration-s", "0"], "--duration-s 0: expected the length of each run, > 0 s"),
    (["--duration-s", "nan"], "--duration-s nan: expected a number of seconds of sim time"),
], ids=["starts after the end", "ends at the end", "negative length", "no length",
        "negative start", "no duration", "nan"])
def test_campaign_refuses_impossible_timings_before_any_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str],
        message: str) -> None:
    out = tmp_path / "camp"
    assert hil_main(["campaign", "scenarios/single-sail.toml", "--faults", "dead",
                     "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"hil campaign: error: {message}") and len(err.splitlines()) == 1
    assert not out.exists()  # not even the reference run was started


def test_a_fault_not_recovered_for_want_of_time_says_so(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # TIME_SKEW clears 12 s after the drift stops (ten beacons, then the 3-s hold): a run
    # that ends 2 s after the fault cannot see it, and the line says so.
    out = tmp_path / "camp"
    assert hil_main(["campaign", "scenarios/single-sail.toml", "--faults", "clock_drift",
                     "--out", str(out), "--set", "sail.0.theta_deg=-20", "--start-s", "12",
                     "--fault-s", "6", "--duration-s", "20"]) == 0
    err = capsys.readouterr().err
    assert ("NOT recovered by the run's end, 2 s after the fault (some faults take 13 s to "
            "clear: a longer --duration-s may see it)") in err
    (row,) = csv.DictReader((out / "campaign.csv").open())
    assert (row["detected"], row["recovered"]) == ("True", "False")
