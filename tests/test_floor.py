"""``python -m hil.floor``: the bench's processes and lockstep messages with no work."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from hil.floor import NODES, ROUNDS, floor, main


def _children() -> list[int]:
    """This process's live children (zombies too: an unreaped child shows as one)."""
    me, out = os.getpid(), []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == me:
                out.append(int(d.name))
    return out


def test_the_skeleton_runs_frames_with_every_process_and_reaps_them() -> None:
    before = set(_children())
    r = floor(3, 0.5)
    assert r.sails == 3 and r.processes == 4 * 3 + 4  # hub, world, recorder, launcher (us)
    assert r.realtime_factor > 10.0  # frames really went round (a stuck hub makes none)
    assert r.node_wakeups_per_sail_frame == sum(map(len, ROUNDS)) + 1 == 10
    assert {n for rnd in ROUNDS for n in rnd} == set(NODES)  # every node is in a round
    assert set(r.cpu_ms_per_frame_by_role) == {"hub", "world", "recorder", "node"}
    assert all(v > 0.0 for v in r.cpu_ms_per_frame_by_role.values())
    assert set(_children()) == before


def test_bad_arguments_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--sails", "0"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        main(["--sails", "two"])
    assert "expected sail counts" in capsys.readouterr().err
