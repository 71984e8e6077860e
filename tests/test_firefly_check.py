"""hil.firefly_check: its accounting, and the setups it refuses."""

from __future__ import annotations

import pytest

from hil.firefly_check import Setup, run


def test_a_payload_too_short_to_tell_messages_apart_is_refused() -> None:
    # With fewer than 3 bytes (sender and a 16-bit counter) every message of one sender
    # looked the same, and deliveries were matched to the wrong transmissions.
    with pytest.raises(ValueError, match="payload_bytes 2: expected 3"):
        Setup(sails=3, payload_bytes=2)
    with pytest.raises(ValueError, match="payload_bytes 16"):
        Setup(sails=3, payload_bytes=16)


@pytest.mark.parametrize("payload", [3, 15])
def test_deliveries_never_exceed_what_was_sent(payload: int) -> None:
    r = run(Setup(sails=3, seconds=300.0, period_s=30.0, payload_bytes=payload))
    assert 0 < r.delivered <= r.transmissions * (r.sails - 1)
    assert r.stats["data_delivered"] <= r.stats["offered"]
    assert 0.0 <= r.collision_rate <= 1.0
