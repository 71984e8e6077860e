"""Scenario schema: every bad input refused with file, field, value and what was expected."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from hil.scenario import ScenarioError, dumps_toml, load, validate

ROOT = Path(__file__).resolve().parent.parent
MINIMAL = """
[run]
name = "t"
duration_s = 10
[[sail]]
name = "sail0"
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def test_defaults_fill_a_minimal_file(tmp_path: Path) -> None:
    sc = load(write(tmp_path, MINIMAL))
    sail = sc.sails[0]
    assert sail["theta_deg"] == 90.0 and sail["devices"] == ["sunsensor", "actuator", "clock"]
    assert sc.data["run"]["time_mode"] == "lockstep"
    assert sc.data["bus"]["bitrate"] == 1_000_000
    assert isinstance(sc.data["run"]["duration_s"], float)


@pytest.mark.parametrize(
    ("text", "field", "fragment"),
    [
        ("[run]\nduration_s = -5\n[[sail]]\nname='a'", "run.duration_s", "> 0"),
        ("[run]\nduration_s = 'long'\n[[sail]]\nname='a'", "run.duration_s", "'long' (text)"),
        ("[run]\nspeed = 2\n[[sail]]\nname='a'", "run.speed",
         "unknown field; did you mean 'realtime_factor'?"),
        ("[run]\nduraton_s = 5\n[[sail]]\nname='a'", "run.duraton_s",
         "did you mean 'duration_s'?"),
        ("[[sail]]\nname='a'\n[[fault]]\nkind='drop'\nbus='a'\nstart=5", "fault[0].start",
         "did you mean 'start_s'?"),
        ("[[sail]]\nname='a'\nr_au = -1", "sail[0].r_au", "> 0"),
        ("[[sail]]\nname='a'\nclock_offset_s = -200", "sail[0].clock_offset_s", "epoch"),
        ("[[sail]]\nname='a'\ndevices=['sunsensor','laser']", "sail[0].devices", "device kinds"),
        ("[[sail]]\nr_au = 1", "sail[0].name", "missing"),
        ("[[sail]]\nname='a'\n[[sail]]\nname='a'", "sail[1].name", "unique"),
        ("[run]\ntime_mode='fast'\n[[sail]]\nname='a'", "run.time_mode", "'lockstep'"),
        ("[run]\nseed=true\n[[sail]]\nname='a'", "run.seed", "whole number"),
        ("[run]\nname='x'", "sail", "at least one"),
        ("[[sail]]\nname='a'\n[sail.fsw]\nbehaviour='dance'", "sail[0].fsw.behaviour", "one of"),
        ("[[sail]]\nname='a'\n[[fault]]\nkind='drop'\nbus='b'", "fault[0].bus", "name of a sail"),
        ("[[sail]]\nname='a'\n[[fault]]\nkind='melt'\nbus='a'", "fault[0].kind", "one of"),
        ("[[sail]]\nname='a'\n[[fault]]\nkind='drop'\nbus='a'\nstart_s=5\nend_s=1",
         "fault[0].end_s", "after start_s"),
        ("sail = 3", "sail", "list of tables"),
        ("[[sail]]\nname='a'\ndevices=['actuator']", "sail[0].devices", "needs 'sunsensor'"),
        ("[[sail]]\nname='a'\n[sail.fsw]\nfirefly_frame_rate_hz=30",
         "sail[0].fsw.firefly_frame_rate_hz", "10, 16, 20, 25"),
    ],
)
def test_bad_values_name_file_field_and_expectation(
    tmp_path: Path, text: str, field: str, fragment: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as err:
        load(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: {field}: "), msg
    assert fragment in msg, msg


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load(write(tmp_path, "[run\n"))
    with pytest.raises(ScenarioError, match="cannot read it"):
        load(tmp_path / "nope.toml")


def test_overrides_by_dotted_path(tmp_path: Path) -> None:
    path = write(tmp_path, MINIMAL)
    sc = load(path, ["run.duration_s=60", "sail.0.fsw.theta_deg=-20", "run.name=other",
                     "sail.0.devices=['sunsensor', 'actuator', 'clock']"])
    assert sc.data["run"]["duration_s"] == 60.0
    assert sc.sails[0]["fsw"]["theta_deg"] == -20.0
    assert sc.data["run"]["name"] == "other"
    with pytest.raises(ScenarioError, match="no item '3'"):
        load(path, ["sail.3.r_au=2"])
    with pytest.raises(ScenarioError, match="KEY=VALUE"):
        load(path, ["run.duration_s"])
    with pytest.raises(ScenarioError, match=r"run\.duration_s: got -1"):
        load(path, ["run.duration_s=-1"])


def test_overrides_as_the_messages_write_fields_and_items_by_name(tmp_path: Path) -> None:
    path = write(tmp_path, MINIMAL + "[[sail]]\nname = 'sail1'\n")
    sc = load(path, ["sail[1].fsw.theta_deg=-20", "sail.sail0.r_au=1.5", "sail[*].phase_deg=3"])
    assert sc.sails[1]["fsw"]["theta_deg"] == -20.0 and sc.sails[0]["fsw"]["theta_deg"] != -20
    assert sc.sails[0]["r_au"] == 1.5 and sc.sails[1]["r_au"] == 1.0
    assert [s["phase_deg"] for s in sc.sails] == [3.0, 3.0]
    # the message a bad value gets names the field the way --set takes it
    with pytest.raises(ScenarioError, match=r"sail\[1\]\.r_au: got -1") as err:
        load(path, ["sail[1].r_au=-1"])
    assert str(err.value).startswith("--set: sail[1].r_au=-1: ")  # the override, not the file
    field = str(err.value).split(": got")[0].rsplit(": ", 1)[1]
    assert load(path, [field + "=2"]).sails[1]["r_au"] == 2.0
    with pytest.raises(ScenarioError, match=r"sail\[5\]: no item '5'; the list has 2 "
                                            r"\(indices 0 … 1, or by name: sail0, sail1\)"):
        load(path, ["sail[5].r_au=2"])
    with pytest.raises(ScenarioError, match="no item 'bob'"):
        load(path, ["sail.bob.r_au=2"])
    with pytest.raises(ScenarioError, match="an empty part"):
        load(path, ["run..duration_s=2"])
    with pytest.raises(ScenarioError, match=r"sail\[0\]\.name is not a table"):
        load(path, ["sail[0].name.x=2"])


def test_a_star_overrides_every_item_of_a_list() -> None:
    sc = load(ROOT / "scenarios" / "grouping.toml",
              ["sail.*.fsw.agent.rule=closest", "sail.*.fsw.agent.explore=tack"])
    assert len(sc.sails) == 10
    assert {(s["fsw"]["agent"]["rule"], s["fsw"]["agent"]["explore"]) for s in sc.sails} == {
        ("closest", "tack")}
    with pytest.raises(ScenarioError, match=r"explore: got 'spin'"):
        load(ROOT / "scenarios" / "grouping.toml", ["sail.*.fsw.agent.explore=spin"])


def test_scenario_as_run_round_trips(tmp_path: Path) -> None:
    sc = load(write(tmp_path, MINIMAL + "[[ball]]\nname='ball'\n"), ["sail.0.theta_deg=10"])
    again = validate(tomllib.loads(sc.to_toml()), "again")
    assert again.data == sc.data
    assert "theta_deg = 10.0" in dumps_toml(sc.data)


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_scenario_validates(path: Path) -> None:
    load(path)


@pytest.mark.parametrize(("overrides", "warned"), [
    ((), False),  # lockstep
    (("run.time_mode=realtime", "run.realtime_factor=4"), False),  # 10 ms / 4 = 2.5 ms
    (("run.time_mode=realtime", "run.realtime_factor=20"), True),  # 0.5 ms
    (("run.time_mode=realtime", "run.realtime_factor=20", "sail.0.sunsensor.latency_ms=40"),
     False),  # 2 ms
])
def test_real_time_too_fast_for_the_icds_timing_is_said_before_the_run(
        overrides: tuple[str, ...], warned: bool) -> None:
    from hil.topology import realtime_warnings

    warnings = realtime_warnings(load(ROOT / "scenarios" / "single-sail.toml", overrides))
    assert len(warnings) == int(warned), warnings
    if warned:
        assert "sail0" in warnings[0] and "0.50 ms of wall time" in warnings[0]
        assert "at most 5x keeps it" in warnings[0]
