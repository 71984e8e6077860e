"""The campaign's data-lost figures: frames counted per CAN id from candump logs."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from hil.campaign import compare_frames, frames_by_id

LOG = """\
(0.000000) sail0 010#541041000000
(0.010000) sail0 240#5010BED431000070
(0.010118) sail0 240#6F006E6AA012EF03
(0.020000) sail0 12345678#00
(0.030000) sail0 0B0#R
(0.040000) sail0 20000080#0000000000000000
(0.050000) sail0 414##100112233
garbage line
(0.060000) sail0 XYZ#00
"""


def test_frames_are_counted_per_id_without_error_frames(tmp_path: Path) -> None:
    log = tmp_path / "sail0.log"
    log.write_text(LOG)
    assert frames_by_id(log) == Counter(
        {0x010: 1, 0x240: 2, 0x12345678: 1, 0x0B0: 1, 0x414: 1})
    assert frames_by_id(tmp_path / "none.log") == Counter()


def test_frames_a_fault_adds_do_not_hide_those_it_takes_away() -> None:
    ref = Counter({0x240: 10, 0x241: 10, 0x701: 10})
    run = Counter({0x240: 4, 0x241: 10, 0x701: 9, 0x7FF: 5000})  # a babbler's 5000
    assert compare_frames(ref, run) == (7, 5000, "240:6 701:1")
    assert compare_frames(ref, ref) == (0, 0, "")
