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
