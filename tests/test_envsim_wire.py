"""envsim.wire's zenoh helpers, over a real loopback link."""

from __future__ import annotations

import threading
from collections import Counter
from typing import Any

import zenoh

from envsim.wire import (
    direct_callback,
    free_tcp_port,
    key,
    loopback_endpoint,
    new_run_id,
    zenoh_config,
)

WAIT_S = 10.0


def test_a_direct_callback_keeps_its_threads_python_state_from_call_to_call() -> None:
    """Each of zenoh's threads gets its Python thread state once, not once a sample: a
    thread-local set in one call is still there in the next call on that thread (it would
    be gone each time if the state were made and deleted around every call)."""
    endpoint, run = loopback_endpoint(free_tcp_port()), new_run_id()
    n = 200
    local = threading.local()
    calls: Counter[int] = Counter()
    fresh: Counter[int] = Counter()
    first, done = threading.Event(), threading.Event()

    def on_sample(sample: Any) -> None:
        thread = threading.get_ident()
        calls[thread] += 1
        if not getattr(local, "seen", False):
            fresh[thread] += 1
            local.seen = True
        first.set()
        if sum(calls.values()) > n:
            done.set()

    router = zenoh.open(zenoh_config(listen=[endpoint], mode="router"))
    client = zenoh.open(zenoh_config(connect=[endpoint], mode="client"))
    try:
        sub = router.declare_subscriber(key(run, "t"), direct_callback(on_sample))
        pub = client.declare_publisher(key(run, "t"))
        for _ in range(int(WAIT_S / 0.05)):  # until the client's route to the router is up
            pub.put(b"?")
            if first.wait(0.05):
                break
        assert first.is_set(), "no sample reached the router's subscriber"
        for _ in range(n):
            pub.put(b"x")
        assert done.wait(WAIT_S), f"{sum(calls.values())} of {n + 1} samples arrived"
        sub.undeclare()
    finally:
        client.close()
        router.close()
    assert threading.get_ident() not in calls  # they ran on zenoh's threads, not this one
    assert fresh == Counter(dict.fromkeys(calls, 1)), (fresh, calls)
