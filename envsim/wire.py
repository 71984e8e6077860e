"""The zenoh side of the bench: network-rule-abiding session configs, keys and clock messages.

Every process of a run talks zenoh on loopback only. :func:`zenoh_config` is the one place
that builds a :class:`zenoh.Config`, and it enforces DESIGN.md's network rules:

- multicast scouting and gossip are switched off (the defaults send multicast and
  discover peers on every interface);
- ``listen/endpoints`` and ``connect/endpoints`` are always set explicitly, and every
  endpoint must be ``tcp/127.0.0.1:<port>`` (never an all-interfaces address, an IPv6
  wildcard or a host name);
- ports are picked per run with :func:`free_tcp_port`;
- every key is built by :func:`key`, so it lives under ``ants/<run>/``.

One setting for safety, the same in every session of a run: congestion control BLOCK for
every publication under ``ants/`` (zenoh's default drops under load: a dropped tick,
exposure or actuation stalls a lockstep frame until its deadline and makes two runs
differ). The default unicast transport, not the low-latency one (see :func:`zenoh_config`).

:class:`ClockTick` is the lockstep clock message that the world process publishes at
``key(run, "clock")``; listeners (the CAN arbiter in lockstep mode, devices) take its
``sim_time_ns`` as "now". Simulated time is an integer count of nanoseconds. The world's
other messages (:mod:`envsim.messages`) are re-exported here, so devices import only this
module.

This module imports nothing from ``hil`` or ``devices`` (devices import it).
"""

from __future__ import annotations

import ctypes
import json
import re
import socket
import struct
import threading
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import zenoh

from envsim import EnvsimError, WireFormatError

__all__ = [
    "CLOCK_KEY_PART",
    "ClockTick",
    "NetworkRuleError",
    "WireFormatError",
    "clock_key",
    "direct_callback",
    "free_tcp_port",
    "key",
    "loopback_endpoint",
    "new_run_id",
    "tick_sent_at",
    "tick_sent_at_of",
    "zenoh_config",
]

ROOT = "ants"
CLOCK_KEY_PART = "clock"

ZenohMode = Literal["peer", "client", "router"]

_ENDPOINT_RE = re.compile(r"tcp/127\.0\.0\.1:(?P<port>[0-9]{1,5})")
# One key chunk: no separators, no zenoh wildcards or reserved characters, no spaces.
_CHUNK_RE = re.compile(r"[A-Za-z0-9_.\-]+")


class NetworkRuleError(EnvsimError, ValueError):
    """A zenoh configuration would break the bench's network rules (DESIGN.md).

    The message names the offending value and what to use instead.
    """


def loopback_endpoint(port: int) -> str:
    """The zenoh endpoint string ``tcp/127.0.0.1:<port>`` for a TCP port (1–65535)."""
    if not isinstance(port, int) or not 1 <= port <= 65535:
        raise NetworkRuleError(f"port must be an integer in 1..65535, got {port!r}")
    return f"tcp/127.0.0.1:{port}"


def _check_endpoints(what: str, endpoints: Iterable[str]) -> list[str]:
    checked: list[str] = []
    for endpoint in endpoints:
        match = _ENDPOINT_RE.fullmatch(endpoint) if isinstance(endpoint, str) else None
        if match is None or not 1 <= int(match["port"]) <= 65535:
            raise NetworkRuleError(
                f"{what} endpoint {endpoint!r} is not allowed: the bench only talks zenoh on "
                "loopback TCP, as 'tcp/127.0.0.1:<port>' (pick a port with "
                "envsim.wire.free_tcp_port()); all-interfaces addresses, host names, udp "
                "and multicast are refused"
            )
        checked.append(endpoint)
    return checked


def zenoh_config(
    *,
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    mode: ZenohMode = "peer",
) -> zenoh.Config:
    """Build a zenoh session config that obeys the bench's network rules.

    :param listen: endpoints to listen on, each ``tcp/127.0.0.1:<port>``. A router must
        listen on at least one.
    :param connect: endpoints to connect to, each ``tcp/127.0.0.1:<port>``. A client must
        connect to at least one (its router).
    :param mode: zenoh mode, ``"peer"``, ``"client"`` or ``"router"``.
    :raises NetworkRuleError: for any endpoint that is not loopback TCP with an explicit
        port, for an unknown mode, or for a router without listen / a client without
        connect endpoints.
    """
    if mode not in ("peer", "client", "router"):
        raise NetworkRuleError(f"mode must be 'peer', 'client' or 'router', got {mode!r}")
    listen_endpoints = _check_endpoints("listen", listen)
    connect_endpoints = _check_endpoints("connect", connect)
    if mode == "router" and not listen_endpoints:
        raise NetworkRuleError("a router needs a listen endpoint 'tcp/127.0.0.1:<port>'")
    if mode == "client" and not connect_endpoints:
        raise NetworkRuleError("a client needs a connect endpoint 'tcp/127.0.0.1:<port>'")
    settings = {
        "mode": mode,
        # Explicit lists replace zenoh's per-mode defaults (tcp/[::]:7447, tcp/[::]:0).
        "listen": {"endpoints": listen_endpoints},
        "connect": {"endpoints": connect_endpoints},
        "scouting": {
            "multicast": {"enabled": False},
            "gossip": {"enabled": False},
        },
        # Not zenoh's low-latency transport: measured here, it lost 1–3 % of samples in
        # bursts (20–64 kB, one publisher, BLOCK, reliable) and never fragments, so a
        # stereo frame (600 kB) never arrived and lockstep stalled on it. The default
        # transport lost none in the same test.
        "transport": {"unicast": {"qos": {"enabled": False}}},
        "qos": {"publication": [{"key_exprs": [f"{ROOT}/**"],
                                 "config": {"congestion_control": "block"}}]},
    }
    return zenoh.Config.from_json5(json.dumps(settings))


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the kernel picks it).

    Another process may take it before you bind it; callers that own the listener retry
    with a new port when binding fails.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def new_run_id() -> str:
    """A fresh run id, safe as a key chunk (e.g. ``r3f9a0c12``)."""
    return "r" + uuid.uuid4().hex[:8]


def key(run: str, *parts: str) -> str:
    """The zenoh key ``ants/<run>/<part>/<part>...``.

    Each part must be one key chunk of letters, digits, ``_``, ``.`` or ``-``; a part may
    also be exactly ``*`` or ``**`` (whole-chunk wildcards, for subscriptions).

    :raises NetworkRuleError: for an empty run or part, or one with ``/``, spaces or zenoh
        special characters.
    """
    if not isinstance(run, str) or not _CHUNK_RE.fullmatch(run):
        raise NetworkRuleError(
            f"run id {run!r} must be one key chunk of letters, digits, '_', '.' or '-'"
        )
    for part in parts:
        if part in ("*", "**"):
            continue
        if not isinstance(part, str) or not _CHUNK_RE.fullmatch(part):
            raise NetworkRuleError(
                f"key part {part!r} must be one key chunk of letters, digits, '_', '.' or "
                "'-' (or exactly '*' / '**')"
            )
    return "/".join((ROOT, run, *parts))


_thread_state = threading.local()


def direct_callback(fn: Callable[[Any], None]) -> Any:
    """A zenoh handler that runs ``fn`` on zenoh's own receiving thread (no hand-over to a
    Python thread: what a lockstep round waits on).

    zenoh's threads are not Python threads: on each call pyo3 makes a Python thread state
    for the thread and deletes it afterwards, with its 16-KiB frame stack mapped and
    unmapped (and the TLB flushed on every core) each time. Measured here, that was 13 of
    the 65 µs of CPU each side spends on a round trip. So the first call on each of zenoh's
    threads takes one more hold on the thread's state, never given back: the state then
    lives as long as the thread, and later calls only take the GIL.
    """

    def run(sample: Any) -> None:
        if not getattr(_thread_state, "kept", False):
            ctypes.pythonapi.PyGILState_Ensure()  # this thread holds the GIL: a count only
            _thread_state.kept = True
        fn(sample)

    return zenoh.handlers.Callback(run, indirect=False)


def clock_key(run: str) -> str:
    """The key the world process publishes :class:`ClockTick` messages on."""
    return key(run, CLOCK_KEY_PART)


@dataclass(frozen=True)
class ClockTick:
    """Lockstep clock: "simulated time is now ``sim_time_ns``".

    Published by the world process at :func:`clock_key`. Packed little-endian as
    ``u8 kind (0x20), u8 schema version, i64 sim_time_ns`` (10 bytes), the header
    convention of :mod:`envsim.messages`.

    :ivar sim_time_ns: simulated time, integer nanoseconds since the run's epoch.
    """

    KIND: ClassVar[int] = 0x20
    VERSION: ClassVar[int] = 1
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<BBq")

    sim_time_ns: int

    def pack(self) -> bytes:
        """Encode to bytes (see the class docstring for the layout)."""
        return self._STRUCT.pack(self.KIND, self.VERSION, self.sim_time_ns)

    @classmethod
    def unpack(cls, payload: bytes) -> ClockTick:
        """Decode bytes made by :meth:`pack`.

        :raises WireFormatError: for a wrong length, kind or schema version.
        """
        if len(payload) != cls._STRUCT.size:
            raise WireFormatError(f"ClockTick is {cls._STRUCT.size} bytes, got {len(payload)}")
        kind, version, sim_time_ns = cls._STRUCT.unpack(payload)
        if kind != cls.KIND or version != cls.VERSION:
            raise WireFormatError(
                f"ClockTick: kind 0x{kind:02X} schema {version}; this code reads kind "
                f"0x{cls.KIND:02X} schema {cls.VERSION}"
            )
        return cls(sim_time_ns)


_SENT_AT = struct.Struct("<q")


def tick_sent_at(monotonic_ns: int) -> bytes:
    """Real time: the zenoh attachment of a :class:`ClockTick`, the world's
    ``CLOCK_MONOTONIC`` (ns) when it sent the tick, packed as one little-endian i64.

    The buses run on the wall clock in real time, so the bench dates their frames by the
    world's ticks: by when the tick was sent, not by when it reached the bench (a receiver
    busy elsewhere would date a frame that came just after the tick into the frame before).
    Lockstep ticks carry none: there the buses run in sim time.
    """
    return _SENT_AT.pack(monotonic_ns)


def tick_sent_at_of(attachment: bytes | None) -> int | None:
    """The sending time packed by :func:`tick_sent_at`, or None if there is none or it is
    not 8 bytes."""
    if attachment is None or len(attachment) != _SENT_AT.size:
        return None
    return int(_SENT_AT.unpack(attachment)[0])


# The world's messages live beside it in envsim.messages; devices import them from here.
from envsim.messages import (  # noqa: E402
    Actuation,
    BodyTruth,
    EffectsDone,
    SunSensorImage,
    Truth,
    WorldStatus,
)

__all__ += ["Actuation", "BodyTruth", "EffectsDone", "SunSensorImage", "Truth", "WorldStatus"]

# The optical devices' messages (LEDs and flashes; the shutter bank's bulk link).
from envsim.messages_optical import (  # noqa: E402
    UNTIL_FURTHER_NOTICE,
    BackFlashImage,
    FlashImage,
    FlashSensorConfig,
    LedEmission,
)
from envsim.messages_shutter import (  # noqa: E402
    ShutterBits,
    ShutterFrames,
    ShutterPattern,
    ShutterSamples,
)

__all__ += ["UNTIL_FURTHER_NOTICE", "BackFlashImage", "FlashImage", "FlashSensorConfig",
            "LedEmission", "ShutterBits", "ShutterFrames", "ShutterPattern", "ShutterSamples"]

# The stereo camera rig's messages.
from envsim.messages_stereo import StereoImage, StereoRigState  # noqa: E402

__all__ += ["StereoImage", "StereoRigState"]
