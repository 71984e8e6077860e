"""Hostile CAN traffic to every device: any id, any payload, wrong DLCs, floods.

Each device's logic must stay alive (no exception escapes a frame handler), keep sending
its heartbeat, and count what it refused. Property tests over the DBC's messages.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from devices.icd import dbc_path, frame_crc, load_database
from devices.node import NS, DeviceNode, NodeState, SailClockModel
from devices.process import make_device
from flightsw.icd import Codec

CLOCK = SailClockModel(offset_ns=5 * NS, drift_ppm=20.0)
DB = load_database()
KINDS = ("clock", "actuator", "sunsensor", "led", "shutter", "stereo")


def _device(kind: str) -> DeviceNode:
    return make_device(kind, {"frame_ns": NS, "clock_offset_ns": CLOCK.offset_ns,
                              "clock_drift_ppm": CLOCK.drift_ppm})


def _handle(dev: DeviceNode, msg: can.Message, sim_ns: int) -> None:
    on_frame: Callable[[can.Message, int], Any] = dev.on_frame  # type: ignore[attr-defined]
    on_frame(msg, sim_ns)


def _tick(dev: DeviceNode, sim_ns: int) -> list[can.Message]:
    """Whatever drives the device each frame; returns the frames it schedules."""
    if hasattr(dev, "on_image"):
        frame = np.full((32, 32), 64, dtype=np.uint16)
        outs = dev.on_image(sim_ns, frame, 0, 0, 200_000, NS)
    else:
        outs = dev.on_tick(sim_ns, NS)  # type: ignore[attr-defined]
    if isinstance(outs, tuple):
        outs = outs[0]
    return [o.msg for o in outs]


ICD_IDS = sorted(m.frame_id for m in DB.messages)
frames = st.builds(
    lambda ident, data, fd, ext: can.Message(arbitration_id=ident, data=data, is_fd=fd,
                                             is_extended_id=ext, check=False),
    st.one_of(st.sampled_from(ICD_IDS), st.integers(0, 0x7FF)),
    st.binary(min_size=0, max_size=64),
    st.booleans(),
    st.booleans(),
)


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(burst=st.lists(frames, min_size=1, max_size=40))
def test_random_frames_never_crash_a_device(kind: str, burst: list[can.Message]) -> None:
    dev = _device(kind)
    _tick(dev, 0)
    for j, msg in enumerate(burst):
        _handle(dev, msg, 1_000_000 + j * 1000)
    # Still alive: the next frame's heartbeat goes out, with the device's node id.
    hb = DB.get_message_by_name(dev.HEARTBEAT)
    sent = [m for m in _tick(dev, NS) if m.arbitration_id == hb.frame_id]
    assert len(sent) == 1 and sent[0].data[0] == dev.NODE_ID


def _commands_for(dev: DeviceNode) -> list[Any]:
    """The ICD messages the FSW sends this device (its receivers list names the node)."""
    return [m for m in DB.messages if m.senders == ["FSW"] and dev.NAME in m.receivers
            and m.frame_id < 0x500]


@pytest.mark.parametrize("kind", KINDS)
def test_every_bad_crc_and_wrong_dlc_is_counted(kind: str) -> None:
    dev, codec = _device(kind), Codec(dbc_path())
    _tick(dev, 0)
    sent = 0
    for m in _commands_for(dev):
        good = codec.encode(m.name)
        bad_crc = can.Message(arbitration_id=m.frame_id,
                              data=bytes([good.data[0] ^ 0x5A, *good.data[1:]]),
                              is_extended_id=False)
        short = can.Message(arbitration_id=m.frame_id, data=bytes(good.data[:-1]),
                            is_extended_id=False)
        for msg in (bad_crc, short):
            _handle(dev, msg, NS // 2)
            sent += 1
    assert dev.e2e_errors == sent
    hb = next(m for m in _tick(dev, NS) if m.arbitration_id == 0x700 + dev.NODE_ID)
    rx = codec.decode(hb)
    assert rx.ok and rx.signals["State"] == NodeState.OPERATIONAL
    assert rx.signals["E2eErrorCount"] == min(255, sent)


@pytest.mark.parametrize("kind", KINDS)
def test_a_flood_of_one_command_leaves_the_device_working(kind: str) -> None:
    dev = _device(kind)
    _tick(dev, 0)
    for m in _commands_for(dev):
        data = bytearray(m.length)
        data[0] = frame_crc(m.frame_id, data)  # a valid Crc over zeros, the same Counter
        msg = can.Message(arbitration_id=m.frame_id, data=bytes(data), is_extended_id=False)
        for j in range(300):
            _handle(dev, msg, NS // 4 + j * 100)
    ids = {m.arbitration_id for m in _tick(dev, NS)}
    assert 0x700 + dev.NODE_ID in ids
    # The repeated Counter is stale after the first copy: each repeat is refused and counted.
    assert dev.e2e_errors >= 299 * len(_commands_for(dev))
