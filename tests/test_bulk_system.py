"""Bulk data on the bench: a worker's survey log through its shutters to a messenger.

scenarios/bulk-link.toml, every process real. Truth is independent of the link: the bytes
the worker's flight software loaded (its bus log's SHU_TxSegment frames) against the bytes
the messenger's shutter node delivered (its bus log's SHU_RxSegment frames), zlib's CRC-32
against both ends' Crc32, and the bytes read back as the survey log they must be (one sun
record a second, θ = −α = −35.3°, 1361 W/m² at 1 AU within the sensor's 1 %).
"""

from __future__ import annotations

import itertools
import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import can
import pytest

from hil.recording import parse_candump_line

pytestmark = pytest.mark.system
ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "bulk-link.toml"


def _run(out: Path, *sets: str) -> dict[str, dict]:
    args = [a for s in sets for a in ("--set", s)]
    subprocess.run([sys.executable, "-m", "hil", "run", str(SCENARIO), "--out", str(out),
                    *args], check=True, timeout=300, stdin=subprocess.DEVNULL,
                   capture_output=True)
    summary = json.loads((out / "summary.json").read_text())
    return {p["name"]: p for p in summary["processes"]}


def _frames(log: Path, ident: int) -> list[can.Message]:
    out = []
    for line in log.read_text().splitlines():
        got = parse_candump_line(line)
        if got is not None and got[2].arbitration_id == ident:
            out.append(got[2])
    return out


def _segments(frames: list[can.Message]) -> bytes:
    parts = {int.from_bytes(bytes(m.data)[1:3], "little"): bytes(m.data)[8:] for m in frames}
    length = int.from_bytes(bytes(frames[0].data)[3:6], "little")
    assert sorted(parts) == list(range(-(-length // 56)))
    return b"".join(parts[i] for i in sorted(parts))[:length]


def test_the_survey_log_arrives_whole_and_checked_end_to_end(tmp_path: Path) -> None:
    procs = _run(tmp_path / "run")
    can_dir = tmp_path / "run" / "can"
    sent = _segments(_frames(can_dir / "worker.log", 0x570))
    got = _segments(_frames(can_dir / "messenger.log", 0x578))
    assert got == sent and len(sent) == 3000  # 150 records of 20 bytes, sent at 150 s
    (tx_end,) = _frames(can_dir / "worker.log", 0x571)
    (rx_end,) = _frames(can_dir / "messenger.log", 0x579)
    crc = zlib.crc32(sent)
    assert int.from_bytes(bytes(tx_end.data)[4:8], "little") == crc
    assert int.from_bytes(bytes(rx_end.data)[4:8], "little") == crc
    # what the bytes are: the worker's sun records, one a second of its own clock
    recs = [struct.unpack_from("<qfff", sent, 20 * k) for k in range(150)]
    times = [r[0] for r in recs]
    assert all(0.999e9 < b - a < 1.001e9 for a, b in itertools.pairwise(times))
    # θ to the sensor's 0.01°; irradiance to its calibration (1 %)
    assert all(abs(r[1] - 35.3) < 0.05 and abs(r[2]) < 0.05 and abs(r[3] - 1361) < 13.6
               for r in recs)
    # the light carried it: the segments came out of the messenger's shutter node after
    # the worker's START_TX, and both flight softwares say so
    (start,) = [m for m in _frames(can_dir / "worker.log", 0x0F0)]
    assert min(m.timestamp for m in _frames(can_dir / "messenger.log", 0x578)) > start.timestamp
    rx = procs["messenger-fsw"]["bulk_received"]
    assert rx == [{"transfer_id": 0, "bytes": 3000, "complete": True, "crc_ok": True,
                   "crc32": crc}]
    assert procs["worker-fsw"]["bulk_sent"] == {"phase": "sent", "bytes": 3000, "crc32": crc,
                                                "failure": ""}
    assert procs["world"]["shutter_frames_sent"] > 0 and procs["world"]["shutter_box_unseen"] == 0


def test_a_messenger_behind_the_box_gets_nothing(tmp_path: Path) -> None:
    # 1 km behind instead of ahead: the worker's box faces away from it (125° off its face)
    procs = _run(tmp_path / "run", "sail.1.phase_deg=-3.83e-7")
    assert procs["worker-fsw"]["bulk_sent"]["phase"] == "sent"
    assert procs["messenger-fsw"]["bulk_received"] == []
    assert not _frames(tmp_path / "run" / "can" / "messenger.log", 0x578)
    assert procs["world"]["shutter_frames_sent"] == 0 and procs["world"]["shutter_box_unseen"] > 0
