"""The bulk link's pure parts: the flight software's sender and receiver (flightsw.bulk),
and the world's pattern store and geometry (envsim.bulklink)."""

from __future__ import annotations

import math
import zlib

import numpy as np

from envsim.bulklink import ShutterLink, box_view
from envsim.messages_shutter import ShutterPattern
from flightsw.bulk import BulkReceiver, BulkSender, SenderPhase, State


def test_the_sender_loads_one_segment_per_frame_then_closes_starts_and_finishes() -> None:
    data = bytes(range(256)) * 3  # 768 bytes: 14 segments
    tx = BulkSender()
    tx.start(data)
    segs = [tx.pace() for _ in range(14)]
    assert all(len(s) == 1 and s[0][0] == "SHU_TxSegment" for s in segs)
    ((name, end),) = tx.pace()
    assert name == "SHU_TxEnd" and end == {"TransferId": 1, "TotalLength_B": 768,
                                           "Crc32": zlib.crc32(data)}
    assert tx.pace() == []  # nothing until the shutter says LOADED
    ((name, cmd),) = tx.on_status(State.LOADED, 1, 1)
    assert name == "SHU_ControlCmd" and cmd["Action"] == 1 and cmd["TransferId"] == 1
    tx.on_status(State.TRANSMITTING, 1, 0)
    tx.on_status(State.LOADED, 1, 1)
    assert tx.phase is SenderPhase.SENT
    # the receiver puts the very payloads back together and checks the CRC
    rx = BulkReceiver()
    for s in segs:
        rx.on_segment(s[0][1])  # type: ignore[arg-type]
    r = rx.on_end(1, 768, zlib.crc32(data))
    assert r.complete and r.crc_ok and r.data == data


def test_a_missing_segment_or_a_wrong_crc_is_caught() -> None:
    data = b"survey" * 30
    tx = BulkSender()
    tx.start(data)
    segs = [tx.pace()[0][1] for _ in range(4)]
    rx = BulkReceiver()
    for s in segs[:2] + segs[3:]:
        rx.on_segment(s)  # type: ignore[arg-type]
    assert not rx.on_end(1, len(data), zlib.crc32(data)).complete
    for s in segs:
        rx.on_segment(s)  # type: ignore[arg-type]
    r = rx.on_end(1, len(data), zlib.crc32(data) ^ 1)
    assert r.complete and not r.crc_ok


def test_a_stop_cuts_the_pattern_running_through_it_and_drops_the_rest() -> None:
    link = ShutterLink(2, seed=1)
    slots = np.ones((100, 64), np.uint8)  # 100 slots of 100 µs: 10 ms
    link.add(0, ShutterPattern.unpack(ShutterPattern.from_slots(0, 100_000_000, slots).pack()))
    link.add(0, ShutterPattern.unpack(ShutterPattern.from_slots(20_000_000, 100_000_000,
                                                                slots).pack()))
    link.add(0, ShutterPattern.stop(5_000_000))
    (seg,) = link.segments[0]
    assert seg.seg.slots.shape[0] == 50 and seg.end_ns == 5_000_000
    assert link.active(0, 10_000_000) == [0] and link.active(6_000_000, 10_000_000) == []
    link.prune(6_000_000)
    assert link.segments[0] == []


def test_the_box_is_seen_from_in_front_and_lit_from_in_front_only() -> None:
    au = 1.495978707e11
    sender = np.array([au, 0.0, 0.0])
    face = np.array([-math.cos(math.radians(35.3)), math.sin(math.radians(35.3)), 0.0])
    ahead = sender + np.array([0.0, 1000.0, 0.0])
    v = box_view(sender, face, ahead, 1361.0)
    assert v is not None
    assert abs(v.view_angle_deg - 54.7) < 1e-9 and abs(v.sun_incidence_deg - 35.3) < 1e-9
    assert abs(v.distance_m - 1000.0) < 1e-9
    assert box_view(sender, face, sender - np.array([0.0, 1000.0, 0.0]), 1361.0) is None
    assert box_view(sender, -face, sender - np.array([0.0, 1000.0, 0.0]), 1361.0) is None  # unlit
