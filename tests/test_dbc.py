"""The ICD: devices/ants_sail.dbc, its helpers in devices.icd, and devices/ICD.md agree."""

from __future__ import annotations

import functools
import itertools
import math
import re
import subprocess
import sys
from typing import Any

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices import DeviceError
from devices.icd import (
    IcdError,
    check_crc,
    crc8,
    dbc_path,
    encode_with_crc,
    frame_crc,
    load_database,
)

ICD_MD = dbc_path().with_name("ICD.md")

#: Identifier ranges of ICD.md, in priority order (lower id = higher priority).
GROUP_RANGES = {
    "NMT": (0x000, 0x00F),
    "TIME": (0x010, 0x03F),
    "EMCY": (0x040, 0x07F),
    "COMMAND": (0x080, 0x1FF),
    "DATA": (0x200, 0x3FF),
    "STATUS": (0x400, 0x4FF),
    "BULK": (0x500, 0x6FF),
    "HEARTBEAT": (0x700, 0x77F),
}
#: Groups whose id is base + 0x10 * NodeId + k.
BLOCK_BASES = {"COMMAND": 0x080, "DATA": 0x200, "STATUS": 0x400, "BULK": 0x500}
E2E_GROUPS = {"NMT", "TIME", "EMCY", "COMMAND", "DATA", "STATUS"}
RECORDS = [
    ("CLK_TimeSync", "CLK_TimeFollowUp"),
    ("SUN_SunAngles", "SUN_SunIrradiance"),
    ("SUN_FlashFrame", "SUN_Flash"),
    ("STR_ImageA", "STR_ImageB", "STR_Angles"),
]
FD_LENGTHS = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64}
HYPOTHESIS = settings(max_examples=40, deadline=None, derandomize=True)


@functools.cache
def db() -> Any:
    return load_database()


def all_names() -> list[str]:
    return sorted(m.name for m in db().messages)


def protected_names() -> list[str]:
    return [m.name for m in db().messages if group(m) in E2E_GROUPS]


def group(message: Any) -> str:
    choices = db().dbc.attribute_definitions["IcdGroup"].choices
    return str(choices[message.dbc.attributes["IcdGroup"].value])


def node_ids() -> dict[str, int]:
    return {n.name: int(n.dbc.attributes["NodeId"].value) for n in db().nodes}


def raw_bounds(signal: Any) -> tuple[int, int]:
    """Raw integer range allowed by the signal's bit length and its [min|max]."""
    if signal.is_signed:
        lo, hi = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    else:
        lo, hi = 0, (1 << signal.length) - 1
    if signal.minimum is not None:
        lo = max(lo, math.ceil((signal.minimum - signal.offset) / signal.scale - 1e-9))
    if signal.maximum is not None:
        hi = min(hi, math.floor((signal.maximum - signal.offset) / signal.scale + 1e-9))
    return lo, hi


def physical(signal: Any, raw: int) -> float | int:
    if signal.scale == 1 and signal.offset == 0:
        return raw
    return raw * signal.scale + signal.offset


def draw_signals(data: st.DataObject, message: Any) -> dict[str, float | int]:
    values = {}
    for signal in message.signals:
        lo, hi = raw_bounds(signal)
        values[signal.name] = physical(signal, data.draw(st.integers(lo, hi), signal.name))
    return values


# ---- loading, identifiers, priority ------------------------------------------------------


def test_dbc_loads_strict_and_is_a_can_bus_with_seven_nodes() -> None:
    database = cantools.database.load_file(str(dbc_path()), strict=True)
    assert isinstance(database, cantools.database.can.Database)
    assert len(database.messages) == len(db().messages) > 0
    nodes = {n.name for n in database.nodes}
    assert nodes == {"FSW", "SUNSENSOR", "ACTUATOR", "CLOCK", "LED", "STEREO", "SHUTTER"}
    assert dbc_path().parent.name == "devices"
    assert database.dbc is not None
    assert database.dbc.attributes["Baudrate"].value == 1_000_000
    assert database.dbc.attributes["BusType"].value == "CAN FD"


def test_icd_page_names_the_dbcs_version() -> None:
    # "raise the DBC VERSION and update this page": the page's heading went stale at 1.1
    version = re.search(r'^VERSION "ants-sail-icd ([0-9.]+)"', dbc_path().read_text(
        encoding="ascii"), re.M)
    assert version is not None
    heading = ICD_MD.read_text(encoding="utf-8").splitlines()[0]
    assert heading.endswith(f"(ICD {version.group(1)})"), heading


def test_ids_and_names_unique_in_the_text() -> None:
    # cantools would silently keep one of two BO_ with the same id, so read the text too.
    text = dbc_path().read_text(encoding="ascii")
    rows = re.findall(r"^BO_ (\d+) (\w+):", text, flags=re.MULTILINE)
    ids = [int(i) for i, _ in rows]
    names = [n for _, n in rows]
    assert len(rows) == len(db().messages)
    assert len(set(ids)) == len(ids)
    assert len(set(names)) == len(names)


def test_standard_ids_only_and_none_in_the_forbidden_range() -> None:
    for m in db().messages:
        assert not m.is_extended_frame, m.name
        assert 0 <= m.frame_id < 0x7F0, m.name


def test_group_ranges_are_disjoint_and_in_priority_order() -> None:
    order = list(db().dbc.attribute_definitions["IcdGroup"].choices)
    assert order == list(GROUP_RANGES)
    bounds = list(GROUP_RANGES.values())
    for (_, hi), (lo, _) in itertools.pairwise(bounds):
        assert hi < lo


@pytest.mark.parametrize("name", all_names())
def test_each_id_in_its_group_range_and_device_block(name: str) -> None:
    m = db().get_message_by_name(name)
    g = group(m)
    lo, hi = GROUP_RANGES[g]
    assert lo <= m.frame_id <= hi, f"{name} {m.frame_id:#x} outside {g} {lo:#x}-{hi:#x}"
    ids = node_ids()
    (sender,) = m.senders
    if g in BLOCK_BASES and sender == "FSW" and not set(m.receivers) - {"Vector__XXX"}:
        # The flight computer's own housekeeping, for the recorder and the ground.
        assert (m.frame_id - BLOCK_BASES[g]) // 0x10 == ids["FSW"], name
    elif g in BLOCK_BASES:
        devices = ({sender} | set(m.receivers)) - {"FSW"}
        assert len(devices) == 1, name
        (device,) = devices
        assert (m.frame_id - BLOCK_BASES[g]) // 0x10 == ids[device], name
    elif g == "EMCY":
        assert m.frame_id == 0x040 + ids[sender]
    elif g == "HEARTBEAT":
        assert m.frame_id == 0x700 + ids[sender]


def test_sorting_by_id_sorts_by_group() -> None:
    order = list(GROUP_RANGES)
    groups = [order.index(group(m)) for m in sorted(db().messages, key=lambda m: m.frame_id)]
    assert groups == sorted(groups)


def test_record_frames_have_ascending_adjacent_ids() -> None:
    for record in RECORDS:
        ids = [db().get_message_by_name(n).frame_id for n in record]
        assert ids == list(range(ids[0], ids[0] + len(ids))), record


# ---- nodes, senders, timing ----------------------------------------------------------------


def test_every_node_transmits_and_has_its_heartbeat() -> None:
    ids = node_ids()
    assert sorted(ids.values()) == list(range(1, len(ids) + 1))
    by_id = {m.frame_id: m for m in db().messages}
    for node, nid in ids.items():
        assert any(node in m.senders for m in db().messages), node
        heartbeat = by_id[0x700 + nid]
        assert heartbeat.senders == [node]
        assert heartbeat.cycle_time == 1000
        nid_signal = heartbeat.get_signal_by_name("NodeId")
        assert nid_signal.minimum == nid_signal.maximum == nid


def test_one_sender_and_known_receivers() -> None:
    nodes = set(node_ids())
    for m in db().messages:
        assert len(m.senders) == 1 and m.senders[0] in nodes, m.name
        assert set(m.receivers) <= nodes - set(m.senders), m.name
        # Only the flight computer's housekeeping may have no receiver on the bus.
        assert m.receivers or m.name in ("FSW_Estimates", "FSW_Link", "FSW_Agent",
                                         "FSW_Ranging", "FSW_Health"), m.name
        if group(m) == "COMMAND":
            assert m.senders == ["FSW"], m.name


def test_cyclic_messages_have_a_cycle_time_and_events_none() -> None:
    for m in db().messages:
        assert m.send_type in ("Cyclic", "Event", "IfActive"), m.name
        if m.send_type == "Event":
            assert m.cycle_time is None, m.name
        else:
            assert m.cycle_time and m.cycle_time > 0, m.name


def test_cyclic_bus_load_is_small() -> None:
    # Worst-case stuffed classic frame: 55 + 10 n bits (reference/anchors.md, CAN).
    bits_per_s = sum(
        (55 + 10 * m.length) * 1000 / m.cycle_time for m in db().messages if m.cycle_time
    )
    assert bits_per_s / 1e6 < 0.01
    assert all(not m.is_fd for m in db().messages if m.cycle_time)


# ---- frame formats -------------------------------------------------------------------------


def test_fd_frames_are_bulk_marked_and_at_most_64_bytes() -> None:
    fd = [m for m in db().messages if m.is_fd]
    assert {m.name for m in fd} == {"LED_Sequence", "SHU_TxSegment", "SHU_RxSegment"}
    for m in db().messages:
        if m.is_fd:
            assert group(m) == "BULK"
            assert m.length <= 64 and m.length in FD_LENGTHS
            assert m.dbc.attributes["CANFD_BRS"].value == 1
        else:
            assert m.length <= 8, m.name


def test_e2e_layout_rule() -> None:
    for m in db().messages:
        layout = {s.name: (s.start, s.length, s.is_signed) for s in m.signals}
        if group(m) in E2E_GROUPS:
            assert layout["Crc"] == (0, 8, False), m.name
            assert layout["Counter"] == (8, 4, False), m.name
        elif group(m) == "HEARTBEAT":
            assert layout["NodeId"] == (0, 8, False) and layout["Counter"] == (8, 4, False)
            assert "Crc" not in layout
        else:
            assert "Crc" not in layout and "Counter" not in layout, m.name


def test_signals_documented_with_units_and_enums_in_range() -> None:
    for m in db().messages:
        assert m.comment, m.name
        for s in m.signals:
            assert s.comment, f"{m.name}.{s.name}"
            assert s.byte_order == "little_endian", f"{m.name}.{s.name}"
            assert s.minimum is not None and s.maximum is not None, f"{m.name}.{s.name}"
            if s.scale != 1 or s.offset != 0:
                assert s.unit, f"{m.name}.{s.name} is scaled but has no unit"
            for value in s.choices or {}:
                assert s.minimum <= value <= s.maximum, f"{m.name}.{s.name}={value}"


def test_requested_resolutions_and_ranges() -> None:
    def sig(message: str, signal: str) -> Any:
        return db().get_message_by_name(message).get_signal_by_name(signal)

    for name in ("Alpha_deg", "Beta_deg"):
        s = sig("SUN_SunAngles", name)
        assert s.scale <= 0.001 and s.minimum == -60 and s.maximum == 60
    irradiance = sig("SUN_SunIrradiance", "Irradiance_Wm2")
    assert irradiance.minimum <= 100 and irradiance.maximum >= 2000
    assert sig("STR_ImageA", "X_px").scale == 1 / 64
    assert sig("ACT_TurnCmd", "Step_deg").scale == 0.01
    assert sig("SHU_ControlCmd", "ToggleRate_Hz").maximum == 10_000
    assert sig("SHU_ControlCmd", "Shutters").maximum == 64
    turns = {str(v) for v in sig("ACT_TurnCmd", "Turn").choices.values()}
    assert turns == {"NONE", "CC", "CW", "UP", "DOWN"}
    seconds, nanoseconds = sig("CLK_TimeSync", "Seconds"), sig("CLK_TimeFollowUp", "Nanoseconds")
    assert (seconds.unit, nanoseconds.unit) == ("s", "ns")


# ---- round trip ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", all_names())
@HYPOTHESIS
@given(data=st.data())
def test_round_trip_within_scaling(name: str, data: st.DataObject) -> None:
    m = db().get_message_by_name(name)
    values = draw_signals(data, m)
    encoded = m.encode(values, strict=True)
    assert len(encoded) == m.length
    decoded = m.decode(encoded, decode_choices=False)
    for s in m.signals:
        assert math.isclose(decoded[s.name], values[s.name], rel_tol=0, abs_tol=s.scale / 2), s.name
    assert m.encode(decoded, strict=True) == encoded


def test_bulk_segment_payload_bytes_map_to_data_words() -> None:
    m = db().get_message_by_name("SHU_TxSegment")
    chunk = bytes(range(100, 156))
    words = {f"Data{i}": int.from_bytes(chunk[8 * i : 8 * i + 8], "little") for i in range(7)}
    frame = m.encode({"TransferId": 9, "SegmentIndex": 3, "TotalLength_B": 1000, **words})
    assert frame[0] == 9 and frame[1:3] == (3).to_bytes(2, "little")
    assert frame[3:6] == (1000).to_bytes(3, "little") and frame[6:8] == b"\0\0"
    assert frame[8:64] == chunk


# ---- CRC and counter -------------------------------------------------------------------------


def test_crc8_catalogue_values() -> None:
    assert crc8(b"123456789") == 0x4B
    assert crc8(b"") == 0x00
    assert frame_crc(0x0B0, bytes.fromhex("ff256400")) == 0x17


def test_icd_md_worked_examples_match_the_code() -> None:
    text = ICD_MD.read_text(encoding="utf-8")
    turn = encode_with_crc(db(), "ACT_TurnCmd", {"Turn": "CW", "Step_deg": 1.0}, 5)
    sync = encode_with_crc(db(), "CLK_TimeSync", {"ClockStatus": "RUNNING", "Seconds": 86400}, 3)
    follow = encode_with_crc(db(), "CLK_TimeFollowUp", {"Nanoseconds": 250_000_000}, 3)
    for frame in (turn, sync, follow):
        assert f"`{frame.hex(' ')}`" in text
    assert turn == bytes.fromhex("17256400")
    decoded = [
        db().get_message_by_name(n).decode(f)
        for n, f in (("CLK_TimeSync", sync), ("CLK_TimeFollowUp", follow))
    ]
    assert decoded[0]["Seconds"] * 1_000_000_000 + decoded[1]["Nanoseconds"] == 86_400_250_000_000


@pytest.mark.parametrize("name", protected_names())
@HYPOTHESIS
@given(data=st.data())
def test_crc_detects_every_flipped_bit(name: str, data: st.DataObject) -> None:
    m = db().get_message_by_name(name)
    values = draw_signals(data, m)
    counter = values.pop("Counter")
    values.pop("Crc")
    frame = encode_with_crc(db(), name, values, int(counter))
    assert check_crc(db(), name, frame)
    assert m.decode(frame)["Counter"] == counter
    for bit in range(8 * len(frame)):
        corrupted = bytearray(frame)
        corrupted[bit // 8] ^= 1 << (bit % 8)
        assert not check_crc(db(), name, bytes(corrupted)), f"bit {bit}"


def test_crc_covers_the_identifier_and_the_length() -> None:
    sync = encode_with_crc(db(), "CLK_TimeSync", {"ClockStatus": 1, "Seconds": 12}, 0)
    assert check_crc(db(), "CLK_TimeSync", sync)
    assert not check_crc(db(), "CLK_TimeFollowUp", sync)  # same DLC, other id
    assert not check_crc(db(), "CLK_TimeSync", sync + b"\0")
    assert not check_crc(db(), "CLK_TimeSync", sync[:-1])


def test_crc_helpers_refuse_what_the_icd_does_not_define() -> None:
    with pytest.raises(IcdError, match=r"0\.\.15"):
        encode_with_crc(db(), "ACT_TurnCmd", {"Turn": 0, "Step_deg": 0}, 16)
    with pytest.raises(IcdError, match="no Crc"):
        check_crc(db(), "FSW_Heartbeat", bytes(8))
    with pytest.raises(IcdError, match="did you mean ACT_TurnCmd"):
        encode_with_crc(db(), "ACT_TurnCmnd", {}, 0)
    with pytest.raises(IcdError, match="Step_deg"):
        encode_with_crc(db(), "ACT_TurnCmd", {"Turn": "CW", "Step_deg": 500}, 0)
    assert issubclass(IcdError, DeviceError)


# ---- the document and the tools ------------------------------------------------------------


def test_icd_md_table_matches_the_dbc() -> None:
    rows = re.findall(
        r"^\| (0x[0-9A-F]{3}) \| (\w+) \| (\w+) \| ([\w, ]+) \| (\d+)( FD)? \| "
        r"(Cyclic|Event|IfActive)(?: (\d+) ms)? \|",
        ICD_MD.read_text(encoding="utf-8"),
        flags=re.MULTILINE,
    )
    assert len(rows) == len(db().messages)
    nodes = set(node_ids())
    for frame_id, name, sender, receivers, dlc, fd, send, cycle in rows:
        m = db().get_message_by_name(name)
        assert m.frame_id == int(frame_id, 16), name
        assert m.senders == [sender], name
        if receivers == "all":
            expected = nodes - {sender}
        elif receivers == "none":
            expected = set()
        else:
            expected = set(receivers.split(", "))
        assert set(m.receivers) == expected, name
        assert (m.length, m.is_fd, m.send_type) == (int(dlc), bool(fd), send), name
        assert m.cycle_time == (int(cycle) if cycle else None), name


def test_cantools_dump_runs() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(dbc_path())],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    for name in all_names():
        assert name in result.stdout


def test_candump_log_decodes_with_cantools() -> None:
    turn = encode_with_crc(db(), "ACT_TurnCmd", {"Turn": "CW", "Step_deg": 1.0}, 5)
    segment = (
        db()
        .get_message_by_name("SHU_TxSegment")
        .encode(
            {"TransferId": 1, "SegmentIndex": 0, "TotalLength_B": 56}
            | {f"Data{i}": 0 for i in range(7)}
        )
    )
    log = (
        f"(1.000000) sail0 0B0#{turn.hex().upper()}\n"
        f"(1.000500) sail0 570##1{segment.hex().upper()}\n"  # FD frame, BRS flag
    )
    result = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(dbc_path())],
        input=log,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert "ACT_TurnCmd(" in result.stdout and "Turn: CW" in result.stdout
    assert "SHU_TxSegment(" in result.stdout and "TotalLength_B: 56 B" in result.stdout
