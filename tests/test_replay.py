"""``hil replay``: a sail's recorded device frames fed to a fresh flight software, its
answers compared with the recorded ones (hil.replay).

One real short run of ``scenarios/single-sail.toml`` (module fixture, ``hil run`` as a user
types it); the truth the replays are checked against is that run's candump log, read here
as text.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from devices.icd import load_database
from hil.replay import (
    RecordedFrame,
    ReplayError,
    ReplayResult,
    _feed,
    _sail_entry,
    replay,
    replay_main,
)

ROOT = Path(__file__).resolve().parent.parent
SINGLE = ROOT / "scenarios" / "single-sail.toml"
DURATION_S = 12
FSW_IDS = ("0B0", "410", "414", "701")  # what this flight software sends (sender FSW)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hil", "run", str(SINGLE), "--set",
                             f"run.duration_s={DURATION_S}", "--out", str(out), "--no-report"],
                            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)
    try:
        output, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:  # SIGTERM: the launcher stops every process it started
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=60)
    assert proc.returncode == 0, output.decode(errors="replace")
    return out


def _log(run_dir: Path) -> list[tuple[float, str, str]]:
    """(time s, id, data hex) of every line of the sail's candump log."""
    out = []
    for line in (run_dir / "can" / "sail0.log").read_text().splitlines():
        stamp, _, frame = line.split()
        ident, _, data = frame.partition("#")
        out.append((float(stamp.strip("()")), ident, data))
    return out


def _step_deg(db: Any, data: Any) -> float:
    decoded = db.decode_message(0x0B0, bytes(data))
    assert isinstance(decoded, dict)
    return float(decoded["Step_deg"])


@pytest.mark.system
def test_an_unchanged_flight_software_answers_exactly_as_recorded(
        run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = _log(run_dir)
    fsw_lines = sum(ident in FSW_IDS for _, ident, _ in log)
    # a heartbeat, a turn command, the estimates and the health each second
    assert fsw_lines == DURATION_S * 4
    report = tmp_path / "result.json"
    status = replay_main([str(run_dir), "--sail", "0", "--out", str(tmp_path / "r"),
                          "--json", str(report)])
    text = capsys.readouterr().out
    assert status == 0, text
    assert "no difference" in text
    result = json.loads(report.read_text())
    assert result["identical"] and result["first_difference"] is None
    assert result["fsw_frames_expected"] == result["fsw_frames_matched"] == fsw_lines
    # every device frame up to the recording's last flight-software frame went out
    last_fsw = max(i for i, (_, ident, _) in enumerate(log) if ident in FSW_IDS)
    devices = sum(ident not in FSW_IDS for _, ident, _ in log[:last_fsw + 1])
    assert result["device_frames_sent"] == devices


@pytest.mark.system
def test_a_config_change_is_reported_at_the_first_frame_it_changes(
        run_dir: Path, tmp_path: Path) -> None:
    log = _log(run_dir)
    first_turn = next(i for i, (_, ident, _) in enumerate(log) if ident == "0B0")
    t_s, _, recorded_hex = log[first_turn]
    result = replay(run_dir, "sail0", sets=["step_deg=1.0"], out_dir=tmp_path)
    d = result.first_difference
    assert d is not None and d.kind == "mismatch"
    assert d.t_ns == round(t_s * 1e9) and d.line == first_turn + 1
    assert d.recorded is not None
    assert bytes(d.recorded.data).hex().upper() == recorded_hex
    assert d.index == result.fsw_frames_matched == sum(
        ident in FSW_IDS for _, ident, _ in log[:first_turn])
    db = load_database()
    assert d.recorded is not None and d.replayed is not None
    assert _step_deg(db, d.recorded.data) == 0.5  # the scenario's
    assert _step_deg(db, d.replayed.data) == 1.0  # the change
    text = result.report(db)
    assert f"t = {t_s:.6f} s" in text and "ACT_TurnCmd" in text
    assert "Step_deg 0.5 → 1.0" in text


@pytest.mark.system
def test_a_changed_flight_software_command_is_caught(
        run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The same program with another behaviour: edge-on turns nothing while the sun is out
    # of view, where hold-theta searches (CC) — so the very first turn command differs.
    t_s = next(t for t, ident, _ in _log(run_dir) if ident == "0B0")
    status = replay_main([str(run_dir), "--sail", "sail0", "--out", str(tmp_path),
                          "--fsw-cmd", f"{sys.executable} -m flightsw --behaviour edge-on "
                                       "--config"])
    text = capsys.readouterr().out
    assert status == 1, text
    assert f"first difference at t = {t_s:.6f} s" in text
    assert "Turn: CC" in text.splitlines()[2] and "Turn: NONE" in text.splitlines()[3]
    assert "differs in:" in text and "Turn CC → NONE" in text


_SILENT_FSW = """
import json, signal, sys
import can
cfg = json.load(open(sys.argv[1]))
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
with can.Bus(**cfg["bus"]) as bus:
    while not stop:
        bus.recv(timeout=0.2)  # listens, never answers
"""


@pytest.mark.system
def test_a_flight_software_that_stays_silent_is_reported_missing(
        run_dir: Path, tmp_path: Path) -> None:
    script = tmp_path / "silent_fsw.py"
    script.write_text(_SILENT_FSW)
    first = next((t, ident) for t, ident, _ in _log(run_dir) if ident in FSW_IDS)
    result = replay(run_dir, "0", fsw_cmd=[sys.executable, str(script)], timeout_s=1.0,
                    out_dir=tmp_path / "r")
    d = result.first_difference
    assert d is not None and d.kind == "missing" and d.index == 0
    assert d.recorded is not None
    assert d.t_ns == round(first[0] * 1e9) and f"{d.recorded.arbitration_id:03X}" == first[1]
    assert d.replayed is None
    assert "no frame" in result.report(load_database())


@pytest.mark.system
def test_a_bad_sail_is_refused_before_anything_starts(
        run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert replay_main([str(run_dir), "--sail", "7"]) == 2
    assert "the run has 1 sail(s): ['sail0']" in capsys.readouterr().err


def test_without_sail_the_only_sail_is_replayed_and_of_several_none_is_guessed() -> None:
    one = {"sail": [{"name": "sail0"}]}
    assert _sail_entry(one, None, Path("run"))["name"] == "sail0"
    two = {"sail": [{"name": "slow"}, {"name": "fast"}]}
    assert _sail_entry(two, "fast", Path("run"))["name"] == "fast"
    assert _sail_entry(two, "1", Path("run"))["name"] == "fast"
    with pytest.raises(ReplayError, match=r"the run has 2 sails \(slow, fast\); give one"):
        _sail_entry(two, None, Path("run"))


# -- component: the ordered feed against a scripted flight software --------------------------


class _ScriptedBus:
    """A bus whose flight software answers from a script, one frame per recv()."""

    def __init__(self, answers: list[Any]) -> None:
        self.sent: list[Any] = []
        self.answers = list(answers)
        self.sent_before_answer: list[int] = []

    def send(self, msg: Any) -> None:
        self.sent.append(msg)

    def recv(self, timeout: float | None = None) -> Any:
        if not self.answers:
            return None
        self.sent_before_answer.append(len(self.sent))
        return self.answers.pop(0)


class _Alive:
    returncode = None

    def poll(self) -> None:
        return None


def _frame(ident: int, data: bytes) -> Any:
    import can

    return can.Message(arbitration_id=ident, is_extended_id=False, data=data)


def _recorded(*items: tuple[int, int, bytes, bool]) -> list[RecordedFrame]:
    return [RecordedFrame(t, _frame(i, d), fsw, n + 1) for n, (t, i, d, fsw) in enumerate(items)]


def test_the_feed_sends_device_frames_only_up_to_each_answer_and_catches_an_extra(
        tmp_path: Path) -> None:
    frames = _recorded((10, 0x010, b"\x01", False), (20, 0x011, b"\x02", False),
                       (30, 0x701, b"\xaa", True), (40, 0x240, b"\x03", False),
                       (50, 0x0B0, b"\xbb", True))
    bus = _ScriptedBus([_frame(0x701, b"\xaa"), _frame(0x0B0, b"\xbb"),
                        _frame(0x410, b"\xcc")])
    result = ReplayResult("s")
    _feed(bus, frames, result, 1.0, 1.0, _Alive(), tmp_path / "log")  # type: ignore[arg-type]
    assert [m.arbitration_id for m in bus.sent] == [0x010, 0x011, 0x240]
    assert bus.sent_before_answer[:2] == [2, 3]  # the answer is awaited before going on
    assert result.fsw_frames_matched == 2 and result.device_frames_sent == 3
    d = result.first_difference
    assert d is not None and d.kind == "extra" and d.index == 2 and d.t_ns == 40
    assert d.replayed is not None and d.replayed.arbitration_id == 0x410


def test_the_feed_stops_at_the_first_mismatch(tmp_path: Path) -> None:
    frames = _recorded((10, 0x010, b"\x01", False), (30, 0x701, b"\xaa", True),
                       (40, 0x240, b"\x03", False), (50, 0x0B0, b"\xbb", True))
    bus = _ScriptedBus([_frame(0x701, b"\xab"), _frame(0x0B0, b"\xbb")])
    result = ReplayResult("s")
    _feed(bus, frames, result, 1.0, 1.0, _Alive(), tmp_path / "log")  # type: ignore[arg-type]
    d = result.first_difference
    assert d is not None and (d.kind, d.index, d.t_ns, d.line) == ("mismatch", 0, 30, 2)
    assert len(bus.sent) == 1  # nothing after the difference
    text = result.report(load_database())
    assert "t = 0.000000 s" in text and "FSW_Heartbeat" in text


# -- the command line's refusals ------------------------------------------------------------


@pytest.mark.parametrize(("args", "words"), [
    (["--fsw-id", "zz"], "argument --fsw-id: expected a hex CAN id such as 0x412"),
    (["--fsw-id", "20000000"], "argument --fsw-id: expected a hex CAN id"),  # > 29 bits
    (["--until", "-5"], "argument --until: expected seconds ≥ 0, got '-5'"),
    (["--settle", "-1"], "argument --settle: expected seconds ≥ 0, got '-1'"),
    (["--timeout", "0"], "argument --timeout: expected seconds > 0, got '0'"),
    (["--timeout", "nan"], "argument --timeout: expected seconds > 0, got 'nan'"),
    (["--join-timeout", "-1"], "argument --join-timeout: expected seconds > 0"),
])
def test_bad_values_are_usage_errors(args: list[str], words: str, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        replay_main([str(tmp_path), *args])
    assert exit_.value.code == 2
    assert words in capsys.readouterr().err


def test_hex_ids_are_read_with_or_without_0x(tmp_path: Path) -> None:
    from hil.replay import hex_can_id

    assert hex_can_id("0x412") == hex_can_id("412") == 0x412
    assert hex_can_id("1FFFFFFF") == 0x1FFFFFFF


def test_a_json_path_that_cannot_be_written_is_refused_before_the_replay(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # tmp_path is no run folder: the --json error coming first shows nothing was started
    for path, words in [(Path("/nonexistent/x.json"), "there is no folder /nonexistent"),
                        (tmp_path, "is a folder; give a file name")]:
        assert replay_main([str(tmp_path), "--json", str(path)]) == 2
        err = capsys.readouterr().err
        assert f"hil replay: error: --json {path}: {words}" in err, err


@pytest.mark.system
def test_an_out_that_cannot_be_created_is_refused(
        run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    afile = tmp_path / "afile"
    afile.write_text("")
    assert replay_main([str(run_dir), "--out", str(afile)]) == 2
    assert f"--out {afile}: is a file, not a folder" in capsys.readouterr().err
    assert replay_main([str(run_dir), "--out", "/proc/x"]) == 2
    assert ("cannot create the replay's folder /proc/x: No such file or directory"
            in capsys.readouterr().err)


@pytest.mark.system
def test_a_flight_software_that_stops_at_once_is_reported_with_its_last_words(
        run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert replay_main([str(run_dir), "--set", "step_dg=0.5", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "the flight software exited with code 2 before it joined the bus" in err
    assert (f"the last line of {tmp_path / 'fsw.log'}: flightsw: unknown config key "
            "'step_dg'") in err


@pytest.mark.system
def test_the_wait_for_the_flight_software_to_join_is_join_timeout(
        run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # a program that never joins; --timeout (each frame's wait) does not shorten the join
    never = f"{sys.executable} -c 'import time; time.sleep(600)'"
    t0 = time.monotonic()
    status = replay_main([str(run_dir), "--fsw-cmd", never, "--timeout", "1",
                          "--join-timeout", "2", "--out", str(tmp_path)])
    took = time.monotonic() - t0
    assert status == 2
    assert ("the flight software did not join the bus within 2 s (--join-timeout)"
            in capsys.readouterr().err)
    assert 2.0 <= took < 30.0  # the join wait, not the former fixed 60 s
