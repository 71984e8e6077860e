"""Commands whose output is piped to a reader that stops early (``| head -1``) end quietly
with status 1, as Python's own exit for it, never with a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _run_into_a_closed_pipe(args: list[str]) -> subprocess.CompletedProcess[bytes]:
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the command writes its first byte
    try:
        return subprocess.run(args, stdout=w, stderr=subprocess.PIPE, cwd=ROOT, timeout=120,
                              check=False)
    finally:
        os.close(w)


@pytest.mark.parametrize("args", [
    [sys.executable, "-m", "envsim.cli", "table1"],
    [sys.executable, "-m", "envsim.cli", "lightforce"],
    # the arbiter announces itself on stdout, then shuts its buses down and exits
    [sys.executable, "-m", "hil.cli", "canbus", "sail0", "--run", "pipes"],
], ids=["envsim table1", "envsim lightforce", "hil canbus"])
def test_a_reader_that_went_away_ends_the_command_quietly(args: list[str]) -> None:
    done = _run_into_a_closed_pipe(args)
    assert done.returncode == 1, done.stderr.decode()
    assert b"Traceback" not in done.stderr and b"BrokenPipe" not in done.stderr


def test_the_soak_table_into_a_closed_pipe(tmp_path: Path) -> None:
    d = tmp_path / "run"
    d.mkdir()
    (d / "memory.csv").write_text("wall_s,sim_time_ns,process,rss_kib\n0,0,world,100\n"
                                  "1,1000000000,world,100\n")
    (d / "telemetry.csv").write_text("sim_time_ns,body\n0,sail0\n1000000000,sail0\n")
    done = _run_into_a_closed_pipe([sys.executable, "-m", "hil.soak", str(d)])
    assert done.returncode == 1 and done.stderr == b"", done.stderr.decode()


@pytest.mark.system
def test_a_run_whose_reader_went_away_still_writes_its_report(tmp_path: Path) -> None:
    # `hil run … 2>&1 | head -3`: the run is over when the pipe breaks; its report and its
    # status are its own, not the broken pipe's (before: status 1, the report cut short)
    out = tmp_path / "run"
    r, w = os.pipe()
    os.close(r)
    try:
        done = subprocess.run([sys.executable, "-m", "hil", "run",
                               str(ROOT / "scenarios" / "single-sail.toml"),
                               "--set", "run.duration_s=10", "--out", str(out)],
                              stdout=w, stderr=w, cwd=ROOT, timeout=300, check=False,
                              stdin=subprocess.DEVNULL)
    finally:
        os.close(w)
    assert done.returncode == 0
    assert (out / "report.html").stat().st_size > 0 and (out / "report" / "orbits.png").exists()
