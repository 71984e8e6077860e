"""MCAP recording of a run (hil.recording): every zenoh sample and CAN frame, with schemas.

The unit tests feed the recorder hand-made payloads; the system tests record a real short
run of ``scenarios/single-sail.toml`` (the launcher, subclassed here only to hand the
recorder a zenoh session, as the launcher will) and compare the MCAP file with what the
launcher wrote independently: the candump log and telemetry.csv.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cv2
import numpy as np
import pytest

from envsim.wire import Actuation, ClockTick, EffectsDone, LedEmission, SunSensorImage, Truth
from hil.recording import (
    McapRecorder,
    RecordingError,
    iter_messages,
    mcap_from_run,
    mcap_main,
    parse_candump_line,
    read_counts,
    read_schemas,
)

ROOT = Path(__file__).resolve().parent.parent
SINGLE = ROOT / "scenarios" / "single-sail.toml"
DURATION_S = 12
RUN = "rtest"


def _k(*parts: str) -> str:
    return "/".join(("ants", RUN, *parts))


def _schema_problems(value: Any, schema: dict[str, Any], where: str = "") -> list[str]:
    """A small JSON-schema check (type, properties, items, anyOf): what does not conform."""
    if "anyOf" in schema:
        if all(_schema_problems(value, s, where) for s in schema["anyOf"]):
            return [f"{where}: {value!r} matches none of anyOf"]
        return []
    kinds = schema.get("type")
    if kinds is not None:
        kinds = [kinds] if isinstance(kinds, str) else kinds
        ok = {"object": isinstance(value, dict), "array": isinstance(value, list),
              "string": isinstance(value, str), "boolean": isinstance(value, bool),
              "integer": isinstance(value, int) and not isinstance(value, bool),
              "number": isinstance(value, int | float) and not isinstance(value, bool),
              "null": value is None}
        if not any(ok[k] for k in kinds):
            return [f"{where}: {value!r} is not {kinds}"]
    out: list[str] = []
    if isinstance(value, dict):
        for name, sub in schema.get("properties", {}).items():
            if name in value:
                out += _schema_problems(value[name], sub, f"{where}.{name}")
        out += [f"{where}: missing {r}" for r in schema.get("required", []) if r not in value]
    if isinstance(value, list) and "items" in schema:
        for i, v in enumerate(value):
            out += _schema_problems(v, schema["items"], f"{where}[{i}]")
    return out


def _json_schemas(path: Path) -> dict[str, dict[str, Any]]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None, "a closed file has a summary"
    by_id = {s.id: s for s in summary.schemas.values()}
    return {ch.topic: json.loads(by_id[ch.schema_id].data) for ch in summary.channels.values()
            if ch.message_encoding == "json"}


# -- unit: hand-made payloads ---------------------------------------------------------------------


def test_each_message_kind_lands_on_its_topic_with_its_schema_and_sim_time(tmp_path: Path) -> None:
    path = tmp_path / "unit.mcap"
    pixels = (np.arange(12 * 20, dtype=np.uint16).reshape(12, 20) * 17) % 4096
    with McapRecorder(path, images=True, run_id=RUN) as rec:
        rec.on_zenoh(_k("clock"), ClockTick(5_000_000_000).pack(), 1)
        rec.on_zenoh(_k("act", "s0", "actuator"), Actuation(5_000_000_000, 2, 0.5).pack(), 2)
        rec.on_zenoh(_k("act", "s0", "led"),
                     LedEmission(6_000_000_000, 100_000, 0xFF, 50.0, (1.0,) * 8).pack(), 3)
        rec.on_zenoh(_k("act", "s0", "led"), EffectsDone(7_000_000_000).pack(), 4)
        rec.on_zenoh(_k("sense", "s0", "sunsensor"),
                     SunSensorImage(8_000_000_000, 200_000, 600, 610, 20, 12, 0,
                                    pixels.astype("<u2").tobytes()).pack(), 5)
        rec.on_zenoh(_k("truth"), Truth(9_000_000_000, ()).pack(), 6)
        rec.on_zenoh(_k("ctl", "start"), b"", 7)
        rec.on_zenoh(_k("act", "s0", "mystery"), b"\xee\x01junk", 8)
        rec.on_zenoh("ants/otherrun/clock", ClockTick(1).pack(), 9)  # another run: not ours
        msg = can.Message(timestamp=9.5, arbitration_id=0x0B0, is_extended_id=False,
                          data=bytes([0x5D, 0x10, 0x32, 0]))
        rec.on_can("s0", msg, sender="fsw")
    counts = read_counts(path)
    assert counts == {"/clock": 1, "/act/s0/actuator": 1, "/act/s0/led": 1,
                      "/act/s0/led/done": 1, "/sense/s0/sunsensor": 1,
                      "/sense/s0/sunsensor/image": 1, "/truth": 1, "/ctl/start": 1,
                      "/act/s0/mystery": 1, "/can/s0": 1}
    schemas = read_schemas(path)
    assert schemas["/clock"] == ("ants.ClockTick", "jsonschema")
    assert schemas["/act/s0/led/done"] == ("ants.EffectsDone", "jsonschema")
    assert schemas["/sense/s0/sunsensor/image"] == ("foxglove.CompressedImage", "jsonschema")
    assert schemas["/can/s0"] == ("ants.CanFrame", "jsonschema")
    assert schemas["/ctl/start"][1] == "ants-binary-layout"
    got = {topic: (t, m) for topic, t, m in iter_messages(path)}
    # log_time is the payload's own sim time; a sample without one takes the latest seen
    assert got["/clock"] == (5_000_000_000, {"sim_time_ns": 5_000_000_000})
    assert got["/act/s0/actuator"][1] == {"sim_time_ns": 5_000_000_000, "turning": 2,
                                          "step_deg": 0.5}
    assert got["/act/s0/led/done"][0] == 7_000_000_000
    assert got["/ctl/start"] == (9_000_000_000, b"")
    assert got["/act/s0/mystery"][1] == b"\xee\x01junk"
    header = got["/sense/s0/sunsensor"][1]
    assert (header["width"], header["height"], header["pixels_bytes"]) == (20, 12, 480)
    image = got["/sense/s0/sunsensor/image"][1]
    assert image["format"] == "png" and image["timestamp"] == {"sec": 8, "nsec": 0}
    png = np.frombuffer(base64.b64decode(image["data"]), dtype=np.uint8)
    back = cv2.imdecode(png, cv2.IMREAD_UNCHANGED)
    assert back is not None and back.dtype == np.uint16
    assert np.array_equal(back, pixels)  # lossless, bit for bit
    frame = got["/can/s0"][1]
    assert got["/can/s0"][0] == 9_500_000_000
    assert (frame["arbitration_id"], frame["dlc"], frame["data"], frame["sender"]) == (
        0x0B0, 4, [0x5D, 0x10, 0x32, 0], "fsw")
    assert frame["name"] == "ACT_TurnCmd" and frame["signals"]["Step_deg"] == 0.5
    for topic, schema in _json_schemas(path).items():
        for t, _, m in iter_messages(path, [topic]):
            assert _schema_problems(m, schema, t) == []


def test_images_are_left_out_unless_asked(tmp_path: Path) -> None:
    path = tmp_path / "noimg.mcap"
    img = SunSensorImage(0, 1, 0, 0, 2, 2, 0, bytes(8)).pack()
    rec = McapRecorder(path, images=False, run_id=RUN)
    rec.on_zenoh(_k("sense", "s0", "sunsensor"), img, 0)
    rec.on_zenoh(_k("clock"), ClockTick(0).pack(), 0)
    rec.close()
    assert read_counts(path) == {"/clock": 1}
    assert rec.stats["skipped_images"] == 1
    assert not any("sense" in k or "/tx" in k or k.endswith("/can/**")
                   for k in rec.key_exprs(RUN))
    with McapRecorder(tmp_path / "img.mcap", images=True) as img_rec:
        assert f"ants/{RUN}/sense/**" in img_rec.key_exprs(RUN)
    with McapRecorder(tmp_path / "all.mcap", images=True, transport=True) as all_rec:
        assert all_rec.key_exprs(RUN) == [f"ants/{RUN}/**"]


def test_transport_messages_only_when_asked(tmp_path: Path) -> None:
    from hil.vcan.wire import Idle

    idle = Idle(5).pack()
    for transport, expected in ((False, {}), (True, {"/can/s0/tx/fsw": 1})):
        path = tmp_path / f"t{transport}.mcap"
        with McapRecorder(path, transport=transport, run_id=RUN) as rec:
            rec.on_zenoh(_k("can", "s0", "tx", "fsw"), idle, 0)
        assert read_counts(path) == expected
        if transport:
            assert read_schemas(path)["/can/s0/tx/fsw"] == ("ants.vcan.Transport",
                                                            "ants-binary-layout")
            assert [m for _, _, m in iter_messages(path)] == [idle]


def test_many_threads_at_once_lose_nothing(tmp_path: Path) -> None:
    path = tmp_path / "threads.mcap"
    rec = McapRecorder(path, run_id=RUN)
    per_thread, threads = 2000, 4

    def feed(i: int) -> None:
        for n in range(per_thread):
            rec.on_zenoh(_k("act", f"s{i}", "actuator"), Actuation(n, 0, 0.5).pack(), n)

    workers = [threading.Thread(target=feed, args=(i,)) for i in range(threads)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    rec.close()
    assert read_counts(path) == {f"/act/s{i}/actuator": per_thread for i in range(threads)}


_KILLED_WRITER = """
import sys, time
from envsim.wire import ClockTick
from hil.recording import McapRecorder
rec = McapRecorder(sys.argv[1], run_id="rtest", flush_interval_s=3600)
for n in range(500):
    rec.on_zenoh("ants/rtest/clock", ClockTick(n).pack(), n)
assert rec.flush()
print("FLUSHED 500", flush=True)
for n in range(500, 600):
    rec.on_zenoh("ants/rtest/clock", ClockTick(n).pack(), n)
print("QUEUED 600", flush=True)
sys.stdin.readline()
"""


def test_a_killed_writer_leaves_a_readable_file_up_to_its_last_flush(
        tmp_path: Path, spawn: Callable[..., Any]) -> None:
    path = tmp_path / "killed.mcap"
    child = spawn(sys.executable, "-c", _KILLED_WRITER, str(path))
    child.wait_for("FLUSHED 500", 60)
    child.wait_for("QUEUED 600", 60)
    os.kill(child.proc.pid, signal.SIGKILL)
    assert child.wait_exit(30) == -signal.SIGKILL
    n = read_counts(path).get("/clock", 0)
    # Everything before the flush is there; what came after is lost (no flush for an hour)
    assert n == 500
    times = [t for _, t, _ in iter_messages(path, ["/clock"])]
    assert times == list(range(500))


def test_candump_lines_parse_exactly() -> None:
    t, ch, m = parse_candump_line("(899.011206) slow 410#5420000000000104")  # type: ignore[misc]
    assert (t, ch, m.arbitration_id, bytes(m.data)) == (899_011_206_000, "slow", 0x410,
                                                        bytes.fromhex("5420000000000104"))
    _, _, fd = parse_candump_line("(1.000000) s 578##1" + "AB" * 64)  # type: ignore[misc]
    assert fd.is_fd and fd.bitrate_switch and len(fd.data) == 64
    _, _, err = parse_candump_line("(2.5) s 20000004#0000000000000000")  # type: ignore[misc]
    assert err.is_error_frame and err.arbitration_id == 4
    assert parse_candump_line("   ") is None
    with pytest.raises(RecordingError, match="not a candump log line"):
        parse_candump_line("garbage")


def test_offline_conversion_refuses_a_folder_that_is_no_run(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="not a run folder"):
        mcap_from_run(tmp_path)


def _run_folder(d: Path, bad: tuple[int, str, str] | None = None, tail: str = "") -> Path:
    """A run folder of 5 frames of one sail's telemetry (the launcher's columns), field
    ``column`` of data row ``k`` (line k + 2) replaced by ``value`` for ``bad=(k, column,
    value)``, ``tail`` appended to the file as it is."""
    import csv
    import io

    from hil.launcher import Recorder

    d.mkdir()
    (d / "scenario.toml").write_text("[run]\n")
    header = Recorder.TELEMETRY_FIELDS
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for k in range(5):
        row = [str(k * 1_000_000_000), "sail0", *["0.5"] * 13, "0", "1", *["1.0"] * 3]
        if bad is not None and bad[0] == k:
            row[header.index(bad[1])] = bad[2]
        w.writerow(row)
    (d / "telemetry.csv").write_text(buf.getvalue() + tail)
    (d / "events.jsonl").write_text('{"event": "run_start", "wall_time": 1.0}\n')
    return d


def _mcap_cli(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=120, check=False)


@pytest.mark.parametrize("module", ["hil.recording", "hil mcap"])
def test_a_bad_number_in_telemetry_is_named_by_line_and_column_and_nothing_is_written(
        tmp_path: Path, module: str) -> None:
    run = _run_folder(tmp_path / "run", bad=(4, "x_m", "abc"))
    done = _mcap_cli([*module.split(), str(run)])
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines() == [
        f"hil mcap: error: {run / 'telemetry.csv'}: line 6, column x_m: 'abc' is not a "
        "number"]
    assert sorted(p.name for p in run.iterdir()) == ["events.jsonl", "scenario.toml",
                                                     "telemetry.csv"]  # no partial file


def test_a_failed_conversion_leaves_an_earlier_file_as_it_was(tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "run", bad=(0, "turning", "1.5"))
    earlier = run / "offline.mcap"
    earlier.write_bytes(b"earlier")
    with pytest.raises(RecordingError, match=r"line 2, column turning: '1.5' is not a whole"):
        mcap_from_run(run)
    assert earlier.read_bytes() == b"earlier"
    assert sorted(p.name for p in run.iterdir()) == ["events.jsonl", "offline.mcap",
                                                     "scenario.toml", "telemetry.csv"]


def test_a_bad_events_line_is_named_by_file_and_line(tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "run")
    with (run / "events.jsonl").open("a") as f:
        f.write("{not json\n{\"event\": \"run_end\"}\n")
    with pytest.raises(RecordingError, match=r"events.jsonl: line 2 is not JSON"):
        mcap_from_run(run)
    assert not (run / "offline.mcap").exists()


def test_the_half_written_last_lines_of_a_stopped_run_are_left_out_with_a_note(
        tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "run", tail="5000000000,sail0,0.5,0.")
    with (run / "events.jsonl").open("a") as f:
        f.write('{"event": "proc')
    (run / "can").mkdir()
    (run / "can" / "sail0.log").write_text("(1.000000) sail0 123#DEADBEEF\n(1.5000")
    notes: list[str] = []
    path = mcap_from_run(run, notes=notes)
    assert read_counts(path) == {"/truth": 5, "/events": 1, "/can/sail0": 1}
    assert notes == ["can/sail0.log: the last line (2) is incomplete and was ignored",
                     "telemetry.csv: the last line (7) is incomplete and was ignored",
                     "events.jsonl: the last line (2) is incomplete and was ignored"]
    truth = [m for _, _, m in iter_messages(path, ["/truth"])]
    assert truth[4]["bodies"][0]["pos_m"] == [0.5, 0.5, 0.5]
    assert truth[4]["bodies"][0]["turning"] == 0 and truth[4]["bodies"][0]["sun_visible"]


# -- system: a real run -------------------------------------------------------------------------


def _lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real short run recorded live by the launcher, with the images (module-wide: one
    bench for the file)."""
    from hil.launcher import Run
    from hil.scenario import load

    out = tmp_path_factory.mktemp("recorded") / "run"
    run = Run(load(SINGLE, [f"run.duration_s={DURATION_S}", "outputs.mcap_images=true"]), out,
                       progress=open(os.devnull, "w"))  # noqa: SIM115
    try:
        assert run.execute() == 0, run.failure
    finally:
        run.stop_all()  # reaps every child even if execute() did not get to
        run.progress_stream.close()
    return out


@pytest.mark.system
def test_live_mcap_has_every_frame_of_the_candump_log(recorded_run: Path) -> None:
    counts = read_counts(recorded_run / "run.mcap")
    log = _lines(recorded_run / "can" / "sail0.log")
    assert counts["/can/sail0"] == len(log) == DURATION_S * 13  # 13 frames per second
    frames = [m for _, _, m in iter_messages(recorded_run / "run.mcap", ["/can/sail0"])]
    # Frame by frame the same as the log, and the sender as the bus announced it.
    for line, f in zip(log, frames, strict=True):
        t_ns, _, msg = parse_candump_line(line)  # type: ignore[misc]
        assert (f["timestamp_ns"] // 1000, f["arbitration_id"], f["data_hex"]) == (
            t_ns // 1000, msg.arbitration_id, bytes(msg.data).hex().upper())
    senders = {f["arbitration_id"]: f["sender"] for f in frames}
    assert senders[0x0B0] == senders[0x410] == "fsw"
    assert senders[0x010] == "clock" and senders[0x240] == "sunsensor"


@pytest.mark.system
def test_live_mcap_has_the_world_streams_and_images(recorded_run: Path) -> None:
    path = recorded_run / "run.mcap"
    counts = read_counts(path)
    tele_rows = len(_lines(recorded_run / "telemetry.csv")) - 1
    assert counts["/truth"] * 2 == tele_rows  # two bodies per frame
    assert counts["/truth"] == counts["/clock"] == DURATION_S
    assert counts["/act/sail0/actuator"] == DURATION_S
    # one exposure a second (the sun sensor's 1 Hz), each with its picture
    assert counts["/sense/sail0/sunsensor"] == counts["/sense/sail0/sunsensor/image"] \
        == DURATION_S
    assert counts["/ctl/start"] == 1
    for _, _, img in iter_messages(path, ["/sense/sail0/sunsensor/image"]):
        png = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8),
                           cv2.IMREAD_UNCHANGED)
        assert png is not None and png.dtype == np.uint16
        assert png.shape == (32, 32) and png.max() <= 4095  # the 12-bit CCD's ROI
    truth_times = [t for _, t, _ in iter_messages(path, ["/truth"])]
    assert truth_times == [k * 1_000_000_000 for k in range(DURATION_S)]
    for topic, schema in _json_schemas(path).items():
        for _, _, m in iter_messages(path, [topic]):
            assert _schema_problems(m, schema, topic) == []
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert {a.name for a in summary.attachment_indexes} == {"scenario.toml", "summary.json"}


@pytest.mark.system
def test_offline_conversion_of_the_run_folder(recorded_run: Path, tmp_path: Path) -> None:
    path = mcap_from_run(recorded_run, tmp_path / "offline.mcap")
    counts = read_counts(path)
    assert counts["/can/sail0"] == len(_lines(recorded_run / "can" / "sail0.log"))
    assert counts["/truth"] * 2 == len(_lines(recorded_run / "telemetry.csv")) - 1
    events = _lines(recorded_run / "events.jsonl")
    assert counts["/events"] == len(events)
    schemas = read_schemas(path)
    assert schemas["/can/sail0"] == ("ants.CanFrame", "jsonschema")
    assert schemas["/truth"] == ("ants.Truth", "jsonschema")
    # The offline /truth is the live one, number for number (from telemetry.csv's repr).
    live = [m for _, _, m in iter_messages(recorded_run / "run.mcap", ["/truth"])]
    offline = [m for _, _, m in iter_messages(path, ["/truth"])]
    assert [b["pos_m"] for m in offline for b in m["bodies"]] == \
        [b["pos_m"] for m in live for b in m["bodies"]]
    frames = [m for _, _, m in iter_messages(path, ["/can/sail0"])]
    assert {f["sender"] for f in frames if f["arbitration_id"] == 0x0B0} == {"fsw"}
    # the same from the command line
    assert mcap_main([str(recorded_run), "--out", str(tmp_path / "cli.mcap")]) == 0
    assert read_counts(tmp_path / "cli.mcap") == counts
    for topic, schema in _json_schemas(path).items():
        for _, _, m in iter_messages(path, [topic]):
            assert _schema_problems(m, schema, topic) == []


def test_the_out_file_gets_its_folder_and_a_folder_is_refused(tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "run")
    out = tmp_path / "not" / "yet" / "x.mcap"
    assert mcap_from_run(run, out) == out and read_counts(out)["/truth"] == 5
    with pytest.raises(RecordingError, match=r"run is a folder; give the path of the MCAP "
                                             r"file to write \(e.g. .*run/offline.mcap\)"):
        mcap_from_run(run, run)
    with pytest.raises(RecordingError, match=r"its folder .*telemetry.csv cannot be made \(a "
                                             r"file is in the way\)"):
        mcap_from_run(run, run / "telemetry.csv" / "x.mcap")
    assert sorted(p.name for p in run.iterdir()) == ["events.jsonl", "scenario.toml",
                                                     "telemetry.csv"]


@pytest.mark.parametrize("name", ["telemetry.csv", "events.jsonl", "can/sail0.log"])
def test_a_file_that_is_not_text_is_named(tmp_path: Path, name: str) -> None:
    run = _run_folder(tmp_path / "run")
    (run / "can").mkdir()
    with (run / name).open("ab") as f:
        f.write(b"\xff\xfe\n")
    with pytest.raises(RecordingError, match=rf"{name}: not text \(byte b'\\xff' at offset "):
        mcap_from_run(run)
    assert not (run / "offline.mcap").exists()
