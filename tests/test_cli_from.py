"""``hil candump/cansend --from RUN_DIR``: the live bus's address from the run folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil import ConfigError
from hil.cli import live_bus_address, main


def _events(tmp_path: Path, *events: dict[str, object], tail: str = "") -> Path:
    (tmp_path / "events.jsonl").write_text(
        "".join(json.dumps(e) + "\n" for e in events) + tail)
    return tmp_path


def test_the_last_arbiter_ready_gives_the_address_and_a_half_written_line_is_skipped(
        tmp_path: Path) -> None:
    d = _events(tmp_path, {"event": "arbiter_ready", "endpoint": "tcp/127.0.0.1:4001",
                           "run": "r1"},
                {"event": "process_start", "name": "sail0-fsw"},
                {"event": "arbiter_ready", "endpoint": "tcp/127.0.0.1:4002", "run": "r1"},
                tail='{"event": "fra')
    assert live_bus_address(str(d)) == ("tcp/127.0.0.1:4002", "r1")


@pytest.mark.parametrize(("events", "words"), [
    (None, "no events.jsonl"),
    ([{"event": "process_start"}], "not up yet"),
    ([{"event": "arbiter_ready", "endpoint": "tcp/127.0.0.1:4001", "run": "r1"},
      {"event": "run_end"}], "that run has ended"),
])
def test_a_folder_without_a_live_bus_says_why(tmp_path: Path, events: list[dict[str, object]]
                                              | None, words: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    if events is not None:
        _events(tmp_path, *events)
    with pytest.raises(ConfigError, match=words):
        live_bus_address(str(tmp_path))
    assert main(["cansend", "sail0", "123#00", "--from", str(tmp_path)]) == 2
    assert words in capsys.readouterr().err


def test_the_default_run_folder_of_a_run_in_the_same_second_gets_a_suffix(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import time

    from hil.cli import default_out

    monkeypatch.setattr(time, "strftime", lambda fmt, *a: "20261224-120000")
    first = default_out("demo", tmp_path)
    assert first == tmp_path / "demo-20261224-120000"
    first.mkdir()
    second = default_out("demo", tmp_path)
    assert second == tmp_path / "demo-20261224-120000-2"
    second.mkdir()
    assert default_out("demo", tmp_path).name == "demo-20261224-120000-3"
