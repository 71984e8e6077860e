"""``hil run``'s progress: a bar on a terminal, a plain line now and then elsewhere."""

from __future__ import annotations

import io

import pytest

import hil.launcher as launcher
from hil.launcher import Progress, wall_duration


class _Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize(("seconds", "text"), [
    (0.4, "0 s"), (42.4, "42 s"), (725, "12 min 05 s"), (5 * 3600 + 28 * 60 + 7, "5 h 28 min"),
    (float("inf"), "?"),
])
def test_wall_durations_read_as_people_say_them(seconds: float, text: str) -> None:
    assert wall_duration(seconds) == text


def test_without_a_terminal_a_line_comes_every_period_with_the_eta(
        monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr(launcher.time, "monotonic", clock)
    out = io.StringIO()
    p = Progress(3600 * 10**9, out)  # an hour of sim time
    for wall_s in range(1, 95):  # 94 s of wall time at 20× real time
        clock.t = 1000.0 + wall_s
        p.update(20 * wall_s * 10**9)
    p.update(1880 * 10**9, force=True)  # the run's last update: no line of its own
    p.done()
    lines = out.getvalue().splitlines()
    assert len(lines) == 3 and "\r" not in out.getvalue()  # at 30, 60 and 90 s
    assert lines[0] == "hil run: sim 600.0 of 3600.0 s (16.7 %), 20.0× real time, ETA 2 min 30 s"
    assert lines[2].endswith("(50.0 %), 20.0× real time, ETA 1 min 30 s")


def test_on_a_terminal_the_bar_is_redrawn_in_place(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr(launcher.time, "monotonic", clock)
    out = _Tty()
    p = Progress(100 * 10**9, out)
    clock.t += 5.0
    p.update(50 * 10**9)
    p.done()
    text = out.getvalue()
    assert text.startswith("\r[" + "#" * 15 + " " * 15 + "]") and text.endswith("\n")
    assert "10.0× real time" in text and "ETA" in text and "5 s" in text


def test_a_broken_stream_silences_the_progress_and_never_stops_the_run(
        monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr(launcher.time, "monotonic", clock)

    class Broken(io.StringIO):
        writes = 0

        def write(self, s: str) -> int:
            Broken.writes += 1
            raise BrokenPipeError(32, "Broken pipe")  # the reader (| head) has gone

    p = Progress(3600 * 10**9, Broken())
    for wall_s in (31, 62, 93):
        clock.t = 1000.0 + wall_s
        p.update(wall_s * 10**9)  # no exception reaches the run
    p.done()
    assert Broken.writes == 1  # tried once, then quiet
