"""The fault catalogue: validation (exit 2), and each kernel against counted truth."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from devices.fault_hooks import FaultSet, FaultSpec
from devices.node import AckResult, Out, SailClockModel
from devices.sunsensor import SunSensorDevice
from envsim.world import image_fault
from hil.cli import main as hil_main
from hil.faults import (
    DeviceFault,
    ImageFault,
    ProcessFault,
    catalogue,
    family_of,
    from_table,
)
from hil.scenario import ScenarioError

SAILS = {"sail0": ["sunsensor", "actuator", "clock"]}
NS = 1_000_000_000


def _spec(kind: str, start_s: float = 10.0, end_s: float | None = 20.0, **params: object
          ) -> FaultSpec:
    f = from_table({"kind": kind, "sail": "sail0", "start_s": start_s,
                    **({"end_s": end_s} if end_s is not None else {}), **params}, sails=SAILS)
    return FaultSpec.from_json(json.loads(f.wire(3)))


def test_every_catalogue_entry_validates() -> None:
    entries = catalogue("sail0", ["sunsensor", "actuator", "clock", "led"])
    kinds = {e.table["kind"] for e in entries}
    assert len(kinds) == 30  # 7 bus + 8 device + 6 image + 2 actuator + 2 LED + 2 clock + 3
    for e in entries:
        f = from_table({**e.table, "start_s": 1.0, "end_s": 2.0},
                       sails={"sail0": ["sunsensor", "actuator", "clock", "led"]})
        assert isinstance(f, family_of(e.table["kind"]))
        assert f.start_ns == NS and f.end_ns == 2 * NS


@pytest.mark.parametrize(("table", "field", "words"), [
    ({"kind": "melt", "sail": "sail0"}, "fault.kind", "one of"),
    ({"kind": "dead", "sail": "sail9"}, "fault.sail", "name of a sail"),
    ({"kind": "dead", "bus": "sail0"}, "fault.bus", "names its target with 'sail'"),
    ({"kind": "bias", "sail": "sail0"}, "fault.bias_deg", "needs it"),
    ({"kind": "bias", "sail": "sail0", "bias_deg": 5.0, "pixels": 3}, "fault.pixels",
     "does not apply"),
    ({"kind": "stuck", "sail": "sail0", "device": "clock"}, "fault.device", "sun sensor"),
    ({"kind": "led_out", "sail": "sail0"}, "fault.sail", "no led"),
    ({"kind": "pause", "sail": "sail0", "process": "actuator", "restart": True},
     "fault.restart", "only a 'kill'"),
    ({"kind": "kill", "sail": "sail0"}, "fault.process", "names its process: one of fsw"),
    ({"kind": "dead", "sail": "sail0", "start_s": 5.0, "duration_s": -1.0}, "fault.duration_s",
     "> 0"),
    ({"kind": "dead", "sail": "sail0", "start_s": 5.0, "end_s": 5.0}, "fault.end_s",
     "after start_s"),
    ({"kind": "noise", "sail": "sail0", "sigma_deg": 0.0}, "fault.sigma_deg", "> 0"),
    ({"kind": "blur", "sail": "sail0", "radius_px": 99}, "fault.radius_px", "1 … 15"),
])
def test_bad_fault_tables_name_the_field(table: dict[str, object], field: str,
                                         words: str) -> None:
    with pytest.raises(ScenarioError) as e:
        from_table(table, sails=SAILS)
    assert e.value.path == field and words in str(e.value)


def test_hil_run_exits_2_on_a_bad_fault(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                        ) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[[sail]]\nname = 'sail0'\n[[fault]]\nkind = 'noise'\nsail = 'sail0'\n")
    assert hil_main(["run", str(p), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "fault[0].sigma_deg" in err and "needs it" in err
    assert not (tmp_path / "run").exists()  # refused before anything started


def test_duration_and_seed_defaults() -> None:
    f = from_table({"kind": "kill", "sail": "sail0", "process": "fsw", "start_s": 3.0,
                    "duration_s": 2.0, "restart": True}, sails=SAILS, run_seed=42)
    assert isinstance(f, ProcessFault) and f.proc_name == "sail0-fsw"
    assert (f.start_ns, f.end_ns, f.seed, f.restart) == (3 * NS, 5 * NS, 42, True)
    d = from_table({"kind": "slow", "sail": "sail0", "delay_ms": 250.0}, sails=SAILS)
    assert isinstance(d, DeviceFault) and d.delay_ns == 250_000_000 and d.end_ns is None


def _sun_record(dev: SunSensorDevice, t_ns: int) -> list[Out]:
    img = np.full((32, 32), dev.datasheet.bias_dn, dtype=np.uint16)
    img[14:18, 14:18] = 3000  # a spot off centre
    return dev.on_image(t_ns, img, 100, 100, 1_000_000, NS)


def _fs(*specs: FaultSpec) -> tuple[FaultSet, SunSensorDevice]:
    dev = SunSensorDevice(SailClockModel())
    return FaultSet(dev.db, list(specs)), dev


def test_dead_and_reboot_send_nothing_inside_their_window() -> None:
    fs, dev = _fs(_spec("dead"))
    inside = fs.filter(_sun_record(dev, 12 * NS), 12 * NS)
    outside = fs.filter(_sun_record(dev, 25 * NS), 25 * NS)
    assert inside == [] and len(outside) == 4  # angles, irradiance, heartbeat, status
    assert fs.dropped == 4


def test_intermittent_is_deterministic_and_loses_whole_records() -> None:
    def lost(seed_run: int) -> list[int]:
        f = from_table({"kind": "intermittent", "sail": "sail0", "probability": 0.5,
                        "seed": seed_run}, sails=SAILS)
        fs, dev = _fs(FaultSpec.from_json(json.loads(f.wire(0))))
        out = []
        for k in range(200):
            outs = _sun_record(dev, k * NS)
            kept = fs.filter(outs[:2], k * NS)  # the two frames of the record
            assert len(kept) in (0, 2)
            out.append(len(kept))
        return out

    a, b = lost(7), lost(7)
    assert a == b != lost(8)
    assert 70 < a.count(0) < 130  # binomial(200, 0.5): ±4 σ


def test_slow_delays_every_frame_by_its_delay() -> None:
    fs, dev = _fs(_spec("slow", delay_ms=2500.0))
    outs = _sun_record(dev, 12 * NS)
    late = fs.filter(outs, 12 * NS)
    assert [o.at_ns for o in late] == [(o.at_ns or 0) + 2_500_000_000 for o in outs]


def test_bias_edits_alpha_and_keeps_the_frame_valid() -> None:
    fs, dev = _fs(_spec("bias", bias_deg=5.0))
    outs = _sun_record(dev, 12 * NS)
    edited = fs.filter(outs, 12 * NS)
    m = dev.db.get_message_by_name("SUN_SunAngles")
    a0: Any = m.decode(bytes(outs[0].msg.data))
    a1: Any = m.decode(bytes(edited[0].msg.data))
    assert a1["Alpha_deg"] == pytest.approx(a0["Alpha_deg"] + 5.0, abs=0.01)
    assert a1["Beta_deg"] == a0["Beta_deg"] and a1["Counter"] == a0["Counter"]
    rx = SunSensorDevice(SailClockModel())  # a receiver's E2E check passes (CRC redone)
    checked = rx.check(edited[0].msg)
    assert checked is not None and checked.result is AckResult.ACCEPTED


def test_stuck_repeats_the_first_measurement() -> None:
    fs, dev = _fs(_spec("stuck"))
    m = dev.db.get_message_by_name("SUN_SunAngles")
    first = fs.filter(_sun_record(dev, 12 * NS), 12 * NS)
    img = np.full((32, 32), dev.datasheet.bias_dn, dtype=np.uint16)
    img[4:8, 24:28] = 3000  # the sun moved
    moved = dev.on_image(13 * NS, img, 100, 100, 1_000_000, NS)
    truth: Any = m.decode(bytes(moved[0].msg.data))
    later: Any = m.decode(bytes(fs.filter(moved, 13 * NS)[0].msg.data))
    f0: Any = m.decode(bytes(first[0].msg.data))
    assert truth["Alpha_deg"] != f0["Alpha_deg"]
    assert later["Alpha_deg"] == f0["Alpha_deg"] and later["Counter"] == truth["Counter"]


def test_actuator_faults_change_the_turning() -> None:
    fs = FaultSet(SunSensorDevice(SailClockModel()).db,
                  [_spec("no_turn", 0.0, 10.0), _spec("double_turn", 10.0, 20.0)])
    assert fs.actuation((5 * NS, 1, 0.5)) == (5 * NS, 0, 0.0)
    assert fs.actuation((15 * NS, 2, 0.5)) == (15 * NS, 2, 1.0)
    assert fs.actuation((25 * NS, 2, 0.5)) == (25 * NS, 2, 0.5)


def test_transitions_come_once_in_time_order() -> None:
    fs = FaultSet(SunSensorDevice(SailClockModel()).db, [_spec("reboot", 10.0, 12.0)])
    assert fs.transitions(9 * NS) == []
    (s, began), = fs.transitions(10 * NS)
    assert began and s.kind == "reboot"
    assert [b for _, b in fs.transitions(30 * NS)] == [False]
    assert fs.transitions(31 * NS) == []


def test_malformed_fault_payloads_are_refused() -> None:
    fs = FaultSet(SunSensorDevice(SailClockModel()).db)
    for bad in (b"", b"{", b'{"schema": 1, "kind": "melt", "start_ns": 0}',
                b'{"schema": 1, "kind": "dead", "start_ns": 1.5}', b"[]"):
        with pytest.raises(ValueError):
            fs.add_json(bad)
    assert fs.specs == []


def test_image_kernels() -> None:
    full = 4095
    img = np.full((32, 32), 64, dtype=np.uint16)
    img[15:17, 15:17] = 2000
    dead = image_fault(img, "dead_pixels", {"pixels": 50}, 1, 0, full)
    assert dead is not None and int((dead == 0).sum()) == 50
    again = image_fault(img, "dead_pixels", {"pixels": 50}, 1, 5 * NS, full)
    assert again is not None and np.array_equal(dead, again)  # defects stay put
    hot = image_fault(img, "hot_pixels", {"pixels": 10}, 1, 0, full)
    assert hot is not None and int((hot == full).sum()) == 10
    blur = image_fault(img, "blur", {"radius_px": 2}, 1, 0, full)
    assert blur is not None and blur.max() < 2000 and blur[16, 16] > 64
    # a box blur keeps the light (within rounding) away from the edges
    assert abs(int(blur.astype(np.int64).sum()) - int(img.astype(np.int64).sum())) < 32 * 32
    glint = image_fault(img, "stray_light", {"level_dn": 1000}, 1, 0, full)
    assert glint is not None and int(glint[0, 0]) == 64 + 1000 and int(glint[31, 31]) == 64
    sat = image_fault(img, "saturation", {}, 1, 0, full)
    assert sat is not None and int((sat == full).sum()) == 4
    kept = sum(image_fault(img, "dropped_frame", {"probability": 0.25}, 3, k * NS, full)
               is not None for k in range(400))
    assert 260 < kept < 340  # binomial(400, 0.75): ±4 σ


def test_image_faults_reach_the_world_config() -> None:
    from hil.scenario import validate
    from hil.topology import device_config, world_config

    sc = validate({"sail": [{"name": "sail0"}], "fault": [
        {"kind": "blur", "sail": "sail0", "radius_px": 3, "start_s": 5.0},
        {"kind": "bias", "sail": "sail0", "bias_deg": 1.0}]})
    w = world_config(sc, "r", "tcp/127.0.0.1:1")
    assert [f["kind"] for f in w["image_faults"]] == ["blur"]
    assert w["image_faults"][0]["start_ns"] == 5 * NS
    d = device_config(sc, sc.sails[0], "sunsensor", "r", "tcp/127.0.0.1:1")
    assert [f["kind"] for f in d["faults"]] == ["bias"]
    assert isinstance(from_table(sc.data["fault"][0], sails=SAILS), ImageFault)


def test_can_message_of_edit_keeps_fd_flags() -> None:
    fs, dev = _fs(_spec("noise", sigma_deg=1.0))
    outs = _sun_record(dev, 12 * NS)
    e = fs.filter(outs, 12 * NS)[0].msg
    assert isinstance(e, can.Message) and e.arbitration_id == 0x240
    assert len(e.data) == len(outs[0].msg.data)


def test_a_kill_with_restart_unsaid_follows_the_sails_restart_list(tmp_path: Path) -> None:
    """``restart = true`` restarts at the fault's end, ``false`` never; unsaid, the sail's
    ``restart`` list decides, as it does for any other death of its processes."""
    from hil.faults import from_scenario
    from hil.launcher import Run
    from hil.scenario import load

    kill = "[[fault]]\nkind = 'kill'\nsail = 'sail0'\nstart_s = 3\nend_s = 8\n"
    p = tmp_path / "s.toml"
    p.write_text("[[sail]]\nname = 'sail0'\nrestart = ['sunsensor']\n"
                 + kill + "process = 'sunsensor'\n"
                 + kill + "process = 'sunsensor'\nrestart = false\n"
                 + kill + "process = 'actuator'\n"
                 + kill + "process = 'actuator'\nrestart = true\n")
    sc = load(p)
    run = Run(sc, tmp_path / "run")
    assert [run._restart_due(f) for f in from_scenario(sc)] == [8 * NS, None, None, 8 * NS]
