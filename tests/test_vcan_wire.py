"""hil.vcan.wire control messages: what the bench puts to an arbiter, and what it refuses."""

from __future__ import annotations

import pytest

from hil import WireFormatError
from hil.vcan.wire import pack_pause, pause_key, unpack_pause


def test_a_pause_notice_round_trips_under_the_runs_bus_key() -> None:
    assert unpack_pause(pack_pause("sunsensor", True)) == ("sunsensor", True)
    assert unpack_pause(pack_pause("fsw", False)) == ("fsw", False)
    assert pause_key("r1", "sail0") == "ants/r1/can/sail0/pause"


@pytest.mark.parametrize("payload", [
    b"", b"\xff\xfe", b"[]", b'{"node": "b", "paused": true}',  # no schema
    b'{"schema": 1, "node": "", "paused": true}', b'{"schema": 1, "node": "b"}',
    b'{"schema": 1, "node": "b", "paused": 1}', b'{"schema": 2, "node": "b", "paused": true}',
])
def test_a_malformed_pause_notice_is_refused_with_a_reason(payload: bytes) -> None:
    with pytest.raises(WireFormatError, match="pause notice"):
        unpack_pause(payload)


def test_a_wait_for_bus_time_and_the_time_on_request_flag_round_trip() -> None:
    from hil.vcan.wire import NEVER_NS, Subscribe, WantTime

    for t in (0, 1_000_000, NEVER_NS):
        assert WantTime.unpack(WantTime(t).pack()) == WantTime(t)
    sub = Subscribe(((0x100, 0x7FF, 0),), False, want_time=True, time_on_request=True)
    assert Subscribe.unpack(sub.pack()) == sub
    assert not Subscribe.unpack(Subscribe(want_time=True).pack()).time_on_request
    for bad in (b"", WantTime(5).pack()[:-1], WantTime(5).pack() + b"\x00",
                b"\x06" + WantTime(5).pack()[1:]):
        with pytest.raises(WireFormatError, match="WantTime"):
            WantTime.unpack(bad)


def test_a_frames_log_goes_in_one_bundle_and_reads_back_in_order() -> None:
    from hil.vcan.wire import BUNDLE_PART_MAX, bundle_all, iter_unbundled, pack_bundle

    small = [bytes([2, k]) for k in range(3)]
    big = b"\x02" * (BUNDLE_PART_MAX + 1)  # too long for a bundle's u16 length: alone
    assert bundle_all([]) == [] and bundle_all(small[:1]) == small[:1]
    out = bundle_all([*small, big, small[0]])
    assert len(out) == 3 and out[1] is big and out[2] == small[0]
    assert [p for o in out for p in iter_unbundled(o)] == [*small, big, small[0]]
    with pytest.raises(WireFormatError, match="inside a bundle"):
        list(iter_unbundled(pack_bundle([small[0], pack_bundle(small)])))
    with pytest.raises(WireFormatError, match="truncated"):
        list(iter_unbundled(out[0][:-1]))


def test_the_recorders_take_each_frame_once_and_no_nodes_own_controller_state() -> None:
    from hil.vcan.wire import FLAG_ERROR, on_the_wire

    def rec(seq: int, to: int, flags: int = 0) -> tuple[int, int, int, int, int, int, int,
                                                          int, bytes]:
        return (seq, seq * 100, seq * 100 + 50, 1, to, 0x123, flags, 1, b"\x00")

    records = [rec(7, 2), rec(8, 2), rec(8, 3),  # frame 8 to two nodes: one on the wire
               rec(9, 2, FLAG_ERROR),  # an error frame addressed to node 2: its own state
               rec(10, 0, FLAG_ERROR)]  # an error frame on the wire, to every node
    # 7 was the last frame of the bus log's message before: a copy of it is not new.
    assert [r[0] for r in on_the_wire(records, 7)] == [8, 10]
    assert [r[0] for r in on_the_wire(records, -1)] == [7, 8, 10]
