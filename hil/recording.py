"""Every stream of a run in one MCAP file: zenoh samples, CAN frames, optionally images.

MCAP is the Foxglove/ROS recording format (https://mcap.dev); the file opens in Foxglove
and in every MCAP reader (``mcap`` on PyPI, the ``mcap`` CLI). Two ways in:

- live, during ``hil run``: :class:`McapRecorder` subscribes to the run's keys on the
  launcher's zenoh session (:meth:`McapRecorder.subscribe`) and writes ``run.mcap``;
- offline, for an existing run folder: :func:`mcap_from_run` converts its candump logs,
  ``telemetry.csv`` and ``events.jsonl`` into ``offline.mcap``.

Topics (one MCAP channel each; the zenoh key without its ``ants/<run>`` prefix)::

    /can/<bus>                 ants.CanFrame       every frame on the wire, in wire order,
                                                   the same frames as can/<bus>.log (from
                                                   the arbiter's can/<bus>/log stream)
    /can/<bus>/events          ants.vcan.BusEvent  the arbiter's events (attach, lockstep TIME)
    /can/<bus>/stats           ants.vcan.BusStats  the arbiter's counters (JSON)
    /can/<bus>/tx/<node>, /can/<bus>/rx[/<node>/<zid>]
                               raw                 the transport's own messages: node →
                                                   arbiter batches, Idle, deliveries to
                                                   nodes (only with ``transport``)
    /clock                     ants.ClockTick      the world's lockstep clock
    /truth                     ants.Truth          every body, every frame
    /world/status              ants.WorldStatus
    /act/<sail>/<device>       ants.Actuation, ants.LedEmission, ants.FlashSensorConfig,
                               ants.StereoRigState, ants.ShutterPattern (+ /raw) …
    /act/<sail>/<device>/done  ants.EffectsDone    (a mark that shares its device's key)
    /ctl/start                 raw (empty)
    /liveliness                ants.Liveliness     process and bus-node tokens coming and going
    /sense/<sail>/<device>     the header of each sensor readout (only with ``images``),
    /sense/<sail>/<device>/image   foxglove.CompressedImage: the pixels as a 16-bit PNG,
    /sense/<sail>/sunsensor/flash  ants.FlashImage (+ /flash/raw) …; …/backflash the back head
    /events                    ants.RunEvent       (offline only: events.jsonl)

Encodings. Decoded structures are JSON messages with a ``jsonschema`` schema named
``ants.<Type>`` (derived from the message dataclass, so it always matches the wire); blobs
inside them (pixels, cut-outs, slot patterns) are left out of the JSON and their byte
counts given as ``<field>_bytes``, the whole payload then going to ``<topic>/raw``.
Anything else (the transport's own tx traffic, an empty control message, a kind this code
does not know) is written as its zenoh payload unchanged, message encoding
``ants-binary``, schema encoding ``ants-binary-layout``: the schema's data is the layout
in words (the message class's docstring). Non-finite floats become JSON ``null``.

A CAN frame (``ants.CanFrame``) is ``timestamp_ns`` (start of frame, bus time),
``t_end_ns``, ``seq`` (the wire's sequence number; null offline), ``arbitration_id``,
``is_extended``, ``is_fd``, ``is_remote``, ``is_error``, ``bitrate_switch``,
``error_state_indicator``, ``dlc``, ``data`` (a list of byte values), ``data_hex``,
``sender`` (the node name as the bus announced it, live; offline the DBC's sender of the
id, lower-cased; null where unknown), ``name`` and ``signals`` (the DBC's decoding, raw
numbers, where the id is in the DBC).

Times. Every ``log_time`` is simulated time in integer nanoseconds: the message's own
``sim_time_ns`` where it carries one (all of envsim's messages do), a CAN frame's start
of frame and a bus event's ``bus_time_ns`` (in lockstep bus time is sim time; in
real-time mode the bus runs on the arbiter's clock, and the recorder maps it to sim time
with ``bus_to_sim``, the launcher's: by the world's ticks that have reached it when the
frame is written, so a frame whose tick is still on its way lands at the end of the frame
before; the message keeps the bus time); a sample without a time of its own (stats, tx
batches, control) gets the latest sim time the recorder had seen when it arrived.
``publish_time`` is the wall-clock receive time (``time.time_ns()``), for latency studies
only: nothing is ordered by it.

Durability. Messages go into zstd-compressed chunks; the writer thread closes a chunk and
flushes the file at least every ``flush_interval_s`` (1 s) and whenever ``chunk_size``
(256 KiB) of messages has gathered. A SIGKILL therefore loses the messages of at most the
last ``flush_interval_s`` of wall time (those still queued or in the open chunk) and the
file's summary and footer: :func:`read_counts` and :func:`iter_messages` read such a file
sequentially to its last whole chunk, and ``mcap recover`` rebuilds its index.
"""

from __future__ import annotations

import base64
import contextlib
import csv
import dataclasses
import functools
import json
import math
import queue
import sys
import threading
import time
import types
import typing
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

from hil import HilError

__all__ = [
    "McapRecorder",
    "RecordingError",
    "add_mcap_args",
    "iter_messages",
    "mcap_command",
    "mcap_from_run",
    "mcap_main",
    "parse_candump_line",
    "read_counts",
    "read_schemas",
]

DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_FLUSH_INTERVAL_S = 1.0
LIVE_FILE = "run.mcap"
OFFLINE_FILE = "offline.mcap"
RAW_ENCODING = "ants-binary"
RAW_SCHEMA_ENCODING = "ants-binary-layout"
PROFILE = ""  # no ROS profile: plain JSON and raw channels


_CAN_FRAME_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "ants.CanFrame",
    "description": "One CAN frame as it passed on a sail's bus (see hil.recording).",
    "properties": {
        "timestamp_ns": {"type": "integer", "description": "start of frame, bus time (ns)"},
        "t_end_ns": {"type": ["integer", "null"], "description": "end of frame, bus time"},
        "seq": {"type": ["integer", "null"], "description": "the wire's sequence number"},
        "arbitration_id": {"type": "integer"},
        "is_extended": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "is_remote": {"type": "boolean"},
        "is_error": {"type": "boolean"},
        "bitrate_switch": {"type": "boolean"},
        "error_state_indicator": {"type": "boolean"},
        "dlc": {"type": "integer"},
        "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}},
        "data_hex": {"type": "string"},
        "sender": {"type": ["string", "null"], "description": "node that sent it"},
        "name": {"type": ["string", "null"], "description": "DBC message name"},
        "signals": {"type": ["object", "null"], "description": "DBC decoding, raw numbers"},
    },
    "required": ["timestamp_ns", "arbitration_id", "is_extended", "is_fd", "dlc", "data"],
}

_BUS_EVENT_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "ants.vcan.BusEvent",
    "properties": {
        "event": {"type": "string"}, "node_id": {"type": "integer"},
        "node": {"type": "string"}, "bus_time_ns": {"type": "integer"},
        "bitrate_bps": {"type": "integer"}, "data_bitrate_bps": {"type": "integer"},
        "mode": {"type": "string"}, "detail": {"type": "string"},
    },
}

_LIVELINESS_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "ants.Liveliness",
    "properties": {"key": {"type": "string"}, "alive": {"type": "boolean"}},
}

_RUN_EVENT_SCHEMA: dict[str, Any] = {
    "type": "object", "title": "ants.RunEvent",
    "description": "One line of the run's events.jsonl",
    "properties": {"event": {"type": "string"}}, "additionalProperties": True,
}

_OBJECT_SCHEMA: dict[str, Any] = {"type": "object", "additionalProperties": True}

_TIME_SCHEMA: dict[str, Any] = {
    "type": "object", "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
}

# foxglove.CompressedImage, as Foxglove's JSON schemas describe it.
_COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}


class RecordingError(HilError):
    """The recording cannot be written or read; the message says which file and why."""


# -- message kinds -----------------------------------------------------------------------------


def _json_schema_of(tp: Any) -> dict[str, Any]:
    """A JSON schema for a dataclass field type (ints, floats, bools, strings, tuples,
    nested dataclasses, optionals)."""
    origin = typing.get_origin(tp)
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": ["number", "null"]}
    if tp is str:
        return {"type": "string"}
    if origin is tuple:
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        item = _json_schema_of(args[0]) if args else {}
        return {"type": "array", "items": item}
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_json_schema_of(a) if a is not type(None) else {"type": "null"}
                          for a in typing.get_args(tp)]}
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _dataclass_schema(tp)
    return {}


@functools.lru_cache(maxsize=64)
def _dataclass_schema(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if tp is bytes:
            props[f"{f.name}_bytes"] = {"type": "integer", "description": f"length of {f.name}"}
        else:
            props[f.name] = _json_schema_of(tp)
    return {"type": "object", "title": f"ants.{cls.__name__}",
            "description": (cls.__doc__ or "").strip(), "properties": props}


def _finite(x: Any) -> Any:
    """``x`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


_FIELD_NAMES: dict[type, tuple[str, ...]] = {}


def _field_names(cls: type) -> tuple[str, ...]:
    names = _FIELD_NAMES.get(cls)
    if names is None:
        names = _FIELD_NAMES[cls] = tuple(f.name for f in dataclasses.fields(cls))
    return names


def _to_json_dict(obj: Any) -> dict[str, Any]:
    """A message dataclass as a JSON-ready dict; bytes fields become ``<field>_bytes``,
    non-finite floats None."""
    out: dict[str, Any] = {}
    for name in _field_names(type(obj)):
        v = getattr(obj, name)
        if isinstance(v, float):
            out[name] = v if math.isfinite(v) else None
        elif isinstance(v, int | str):
            out[name] = v
        elif isinstance(v, bytes | bytearray | memoryview):
            out[f"{name}_bytes"] = len(v)
        elif dataclasses.is_dataclass(v):
            out[name] = _to_json_dict(v)
        elif isinstance(v, tuple) and v and dataclasses.is_dataclass(v[0]):
            out[name] = [_to_json_dict(x) for x in v]
        else:
            out[name] = _finite(v)
    return out


@dataclasses.dataclass(frozen=True)
class _Kind:
    """How one message class is recorded."""

    cls: type
    image: bool = False  # has pixels to write as foxglove.CompressedImage
    suffix: str = ""  # topic suffix when it shares a key with another kind
    blob: bool = False  # has bytes fields: the full payload also goes to <topic>/raw


_BINARY: dict[int, _Kind] = {}
_JSON: dict[str, _Kind] = {}


def _kinds() -> tuple[dict[int, _Kind], dict[str, _Kind]]:
    if _BINARY:
        return _BINARY, _JSON
    from envsim import wire as w

    for k in (_Kind(w.ClockTick), _Kind(w.Actuation), _Kind(w.EffectsDone, suffix="done"),
              _Kind(w.SunSensorImage, image=True), _Kind(w.StereoImage, image=True),
              _Kind(w.StereoRigState), _Kind(w.LedEmission), _Kind(w.FlashSensorConfig),
              _Kind(w.FlashImage, suffix="flash", blob=True),
              _Kind(w.BackFlashImage, suffix="backflash", blob=True),
              _Kind(w.ShutterPattern, blob=True), _Kind(w.ShutterFrames, blob=True),
              _Kind(w.ShutterSamples, blob=True), _Kind(w.ShutterBits, blob=True),
              _Kind(w.Truth), _Kind(w.WorldStatus)):
        kind = k.cls.KIND  # type: ignore[attr-defined]
        # Binary messages have a kind byte, the low-rate JSON ones a kind string.
        if isinstance(kind, int):
            _BINARY[kind] = k
        else:
            _JSON[kind] = k
    return _BINARY, _JSON


def _png16(pixels: Any) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", pixels)
    if not ok:
        raise RecordingError("OpenCV could not encode a PNG")
    return bytes(buf)


def _stamp(t_ns: int) -> dict[str, int]:
    t = max(0, int(t_ns))
    return {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}


# -- the writer --------------------------------------------------------------------------------


class _McapFile:
    """An mcap Writer with lazily registered schemas and channels (one thread uses it)."""

    def __init__(self, path: Path, chunk_size: int, *, name: Path | None = None) -> None:
        """``name``: the file to name in errors when ``path`` is a temporary one."""
        from mcap.writer import CompressionType, Writer

        self.path = path
        try:
            self._f: IO[bytes] = path.open("wb")
        except OSError as exc:
            raise RecordingError(f"cannot write the recording {name or path}: "
                                 f"{exc.strerror or exc}") from None
        self.writer = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile=PROFILE, library="ants-hil hil.recording")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self.counts: dict[str, int] = {}

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self.writer.register_schema(name=name, encoding=encoding, data=data)
            self._schemas[name] = sid
        return sid

    def channel(self, topic: str, schema_name: str, schema: dict[str, Any] | str,
                raw: bool = False) -> int:
        """The channel id for ``topic`` with that schema (registered on first use)."""
        ch = self._channels.get((topic, schema_name))
        if ch is not None:
            return ch
        if raw:
            text = schema if isinstance(schema, str) else json.dumps(schema)
            sid = self._schema(schema_name, RAW_SCHEMA_ENCODING, text.encode())
            ch = self.writer.register_channel(topic, RAW_ENCODING, sid)
        else:
            body = json.dumps(schema, separators=(",", ":")).encode()
            sid = self._schema(schema_name, "jsonschema", body)
            ch = self.writer.register_channel(topic, "json", sid)
        self._channels[(topic, schema_name)] = ch
        return ch

    def write(self, channel_id: int, topic: str, log_ns: int, data: bytes, pub_ns: int,
              sequence: int = 0) -> None:
        self.writer.add_message(channel_id, log_time=max(0, int(log_ns)), data=data,
                                publish_time=max(0, int(pub_ns)), sequence=sequence & 0xFFFFFFFF)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def json(self, topic: str, schema_name: str, schema: dict[str, Any], log_ns: int,
             obj: Any, pub_ns: int) -> None:
        ch = self.channel(topic, schema_name, schema)
        data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        self.write(ch, topic, log_ns, data, pub_ns)

    def raw(self, topic: str, schema_name: str, layout: str, log_ns: int, payload: bytes,
            pub_ns: int) -> None:
        ch = self.channel(topic, schema_name, layout, raw=True)
        self.write(ch, topic, log_ns, payload, pub_ns)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.finish()
        self._f.close()


class _Decoder:
    """Turns zenoh samples and CAN frames into MCAP messages (one thread uses it)."""

    def __init__(self, out: _McapFile, *, images: bool, run_id: str | None,
                 dbc: str | Path | None, transport: bool = True,
                 bus_to_sim: Callable[[int], int | None] | None = None) -> None:
        self.out = out
        self._bus_to_sim = bus_to_sim
        self.images = images
        self.transport = transport
        self.skipped_transport = 0
        self.run_id = run_id
        self.now_ns = 0  # the latest sim time seen (for samples without a time)
        self.skipped_images = 0
        self.foreign = 0  # samples of another run's keys
        self.malformed = 0
        self._last_seq: dict[str, int] = {}
        self._node_names: dict[str, dict[int, str]] = {}
        self._db: Any = None
        self._dbc = dbc
        self._msg_by_id: dict[tuple[int, bool], Any] = {}
        self._topic_kind: dict[str, str] = {}

    # -- DBC --------------------------------------------------------------------------
    def _dbc_message(self, ident: int, extended: bool) -> Any:
        if self._db is None:
            import cantools

            if self._dbc is None:
                from devices.icd import dbc_path

                self._dbc = dbc_path()
            self._db = cantools.database.load_file(str(self._dbc), strict=False)
            for m in self._db.messages:
                self._msg_by_id[(m.frame_id, bool(m.is_extended_frame))] = m
        return self._msg_by_id.get((ident, extended))

    def dbc_sender(self, ident: int, extended: bool) -> str | None:
        """The node the DBC says sends ``ident`` (lower case), or None."""
        m = self._dbc_message(ident, extended)
        return m.senders[0].lower() if m is not None and m.senders else None

    # -- CAN --------------------------------------------------------------------------
    def _bus_log_ns(self, bus_ns: int) -> int:
        """The log time of a bus time: the same in lockstep; in real time the sim time the
        run maps it to, or the latest sim time seen while the run cannot map it yet."""
        if self._bus_to_sim is None:
            return bus_ns
        sim = self._bus_to_sim(bus_ns)
        return self.now_ns if sim is None else sim

    def can_frame(self, channel: str, *, t_ns: int, t_end_ns: int | None, seq: int | None,
                  ident: int, extended: bool, fd: bool, remote: bool, error: bool, brs: bool,
                  esi: bool, dlc: int, data: bytes, sender: str | None, pub_ns: int,
                  log_ns: int | None = None) -> None:
        name = None
        signals = None
        if not error and not remote:
            m = self._dbc_message(ident, extended)
            if m is not None:
                name = m.name
                try:
                    decoded = m.decode(data, decode_choices=False, scaling=True)
                except Exception:  # undecodable (wrong length, …): the frame is still kept
                    decoded = None
                if isinstance(decoded, dict):
                    signals = {k: v if not isinstance(v, float) or math.isfinite(v) else None
                               for k, v in decoded.items()}
        topic = f"/can/{channel}"
        self.out.json(topic, "ants.CanFrame", _CAN_FRAME_SCHEMA,
                      t_ns if log_ns is None else log_ns, {
            "timestamp_ns": t_ns, "t_end_ns": t_end_ns, "seq": seq, "arbitration_id": ident,
            "is_extended": extended, "is_fd": fd, "is_remote": remote, "is_error": error,
            "bitrate_switch": brs, "error_state_indicator": esi, "dlc": dlc,
            "data": list(data), "data_hex": data.hex().upper(), "sender": sender,
            "name": name, "signals": signals,
        }, pub_ns)

    def can_message(self, channel: str, msg: Any, sender: str | None, pub_ns: int) -> None:
        t_ns = round(float(msg.timestamp) * 1e9)
        self.now_ns = max(self.now_ns, t_ns)
        self.can_frame(channel, t_ns=t_ns, t_end_ns=None, seq=None,
                       ident=int(msg.arbitration_id), extended=bool(msg.is_extended_id),
                       fd=bool(msg.is_fd), remote=bool(msg.is_remote_frame),
                       error=bool(msg.is_error_frame), brs=bool(msg.bitrate_switch),
                       esi=bool(msg.error_state_indicator), dlc=int(msg.dlc),
                       data=bytes(msg.data), sender=sender, pub_ns=pub_ns)

    def _rx(self, channel: str, payload: bytes, pub_ns: int) -> None:
        from hil.vcan.wire import (
            FLAG_BRS,
            FLAG_ERROR,
            FLAG_ESI,
            FLAG_EXTENDED,
            FLAG_FD,
            FLAG_REMOTE,
            KIND_BUNDLE,
            KIND_EVENT,
            KIND_RX,
            BusEvent,
            EventKind,
            iter_rx_records,
            iter_unbundled,
            on_the_wire,
        )

        if payload[:1] == bytes((KIND_BUNDLE,)):  # a lockstep frame's log, in one sample
            try:
                parts = list(iter_unbundled(payload))
            except ValueError:
                self.malformed += 1
                return
            for part in parts:
                self._rx(channel, part, pub_ns)
            return
        if payload[:1] == bytes((KIND_EVENT,)):
            try:
                ev = BusEvent.unpack(payload)
            except ValueError:
                self.malformed += 1
                return
            if ev.event is EventKind.ATTACHED:
                self._node_names.setdefault(channel, {})[ev.node_id] = ev.node
            log_ns = self._bus_log_ns(ev.bus_time_ns)
            self.now_ns = max(self.now_ns, log_ns)
            self.out.json(f"/can/{channel}/events", "ants.vcan.BusEvent", _BUS_EVENT_SCHEMA,
                          log_ns, {
                              "event": ev.event.name, "node_id": ev.node_id, "node": ev.node,
                              "bus_time_ns": ev.bus_time_ns, "bitrate_bps": ev.bitrate_bps,
                              "data_bitrate_bps": ev.data_bitrate_bps, "mode": ev.mode.name,
                              "detail": ev.detail}, pub_ns)
            return
        if payload[:1] != bytes((KIND_RX,)):
            self._raw(f"/can/{channel}/log", payload, pub_ns, "unknown bus log message")
            return
        names = self._node_names.get(channel, {})
        try:
            records = list(iter_rx_records(payload))
        except ValueError:
            self.malformed += 1
            return
        # The frames the wire carried, as in the launcher's candump log.
        for seq, t0, t1, sender, _to, ident, flags, dlc, data in on_the_wire(
                records, self._last_seq.get(channel, -1)):
            log_ns = self._bus_log_ns(t0)
            self.now_ns = max(self.now_ns, log_ns)
            self.can_frame(channel, t_ns=t0, t_end_ns=t1, seq=seq, ident=ident, log_ns=log_ns,
                           extended=bool(flags & FLAG_EXTENDED), fd=bool(flags & FLAG_FD),
                           remote=bool(flags & FLAG_REMOTE), error=bool(flags & FLAG_ERROR),
                           brs=bool(flags & FLAG_BRS), esi=bool(flags & FLAG_ESI), dlc=dlc,
                           data=bytes(data), sender=names.get(sender), pub_ns=pub_ns)
        if records:
            self._last_seq[channel] = records[-1][0]

    # -- zenoh ------------------------------------------------------------------------
    def _raw(self, topic: str, payload: bytes, pub_ns: int, what: str,
             layout: str | None = None, name: str = "ants.raw") -> None:
        self.out.raw(topic, name, layout or (
            f"{what}: the zenoh payload as it was published (see hil.recording, "
            "envsim.messages and hil.vcan.wire for the layouts)"), self.now_ns, payload, pub_ns)

    def _topic_for(self, topic: str, kind_name: str, suffix: str) -> str:
        if suffix and not topic.endswith("/" + suffix):
            topic = f"{topic}/{suffix}"
        seen = self._topic_kind.setdefault(topic, kind_name)
        return topic if seen == kind_name else f"{topic}/{kind_name}"

    def zenoh(self, key: str, payload: bytes, pub_ns: int) -> None:
        parts = key.split("/")
        if len(parts) < 3 or parts[0] != "ants" or (self.run_id and parts[1] != self.run_id):
            self.foreign += 1
            return
        rel = parts[2:]
        topic = "/" + "/".join(rel)
        if rel[0] == "sense" and not self.images:
            self.skipped_images += 1
            return
        if rel[0] == "can" and len(rel) >= 3:
            ch, sub = rel[1], rel[2]
            if sub == "log" and len(rel) == 3:
                # The arbiter's record of the wire for recorders: every delivery and event
                # once (the rx streams carry the same deliveries again, to the nodes).
                self._rx(ch, payload, pub_ns)
                return
            if sub in ("stats", "fault"):
                try:
                    obj = json.loads(payload)
                except (ValueError, UnicodeDecodeError):
                    self._raw(topic, payload, pub_ns, f"bus {sub}")
                    return
                self.out.json(topic, f"ants.vcan.{'BusStats' if sub == 'stats' else 'FaultRule'}",
                              _OBJECT_SCHEMA, self.now_ns, _finite(obj), pub_ns)
                return
            if sub in ("tx", "rx") and not self.transport:
                self.skipped_transport += 1
                return
            self._raw(topic, payload, pub_ns, "", name="ants.vcan.Transport", layout=(
                "The virtual CAN transport's own messages: node → arbiter on tx/<node> "
                "(TxBatch kind 1, Barrier 4, TxAt 5, Idle 6, Subscribe 7, Bundle 8), arbiter "
                "→ nodes on rx and rx/<node>/<zid> (RxBatch 2, BusEvent 3): u8 kind, u8 "
                "schema version, then as hil.vcan.wire's docstring gives them."))
            return
        binary, json_kinds = _kinds()
        if payload[:1] == b"{":
            self._json_sample(topic, payload, pub_ns, json_kinds)
            return
        kind = binary.get(payload[0]) if payload else None
        if kind is None:
            self._raw(topic, payload, pub_ns, "a payload of a kind this recorder does not know")
            return
        try:
            msg = kind.cls.unpack(payload)  # type: ignore[attr-defined]
        except ValueError:
            self.malformed += 1
            self._raw(topic, payload, pub_ns, f"a malformed {kind.cls.__name__}")
            return
        t_ns = int(msg.sim_time_ns)
        self.now_ns = max(self.now_ns, t_ns)
        name = kind.cls.__name__
        topic = self._topic_for(topic, name, kind.suffix)
        self.out.json(topic, f"ants.{name}", _dataclass_schema(kind.cls), t_ns,
                      _to_json_dict(msg), pub_ns)
        if kind.image:
            frame_id = "/".join(rel[1:])
            if name == "StereoImage":
                frame_id += "/" + ("ab"[msg.camera] if msg.camera in (0, 1) else str(msg.camera))
            self.out.json(topic + "/image", "foxglove.CompressedImage",
                          _COMPRESSED_IMAGE_SCHEMA, t_ns, {
                              "timestamp": _stamp(t_ns), "frame_id": frame_id,
                              "data": base64.b64encode(_png16(msg.image())).decode(),
                              "format": "png"}, pub_ns)
        elif kind.blob:
            self._raw(topic + "/raw", payload, pub_ns, "", name=f"ants.raw.{name}",
                      layout=f"{name}, the whole payload as published. "
                             f"{(kind.cls.__doc__ or '').strip()}")

    def _json_sample(self, topic: str, payload: bytes, pub_ns: int,
                     kinds: dict[str, _Kind]) -> None:
        try:
            obj = json.loads(payload)
        except (ValueError, UnicodeDecodeError):
            self._raw(topic, payload, pub_ns, "a payload that is not JSON")
            return
        kind = kinds.get(str(obj.get("kind"))) if isinstance(obj, dict) else None
        if kind is None:
            self.out.json(topic, "ants.Json", _OBJECT_SCHEMA, self.now_ns, _finite(obj), pub_ns)
            return
        t_ns = obj.get("sim_time_ns")
        if isinstance(t_ns, int):
            self.now_ns = max(self.now_ns, t_ns)
        else:
            t_ns = self.now_ns
        name = kind.cls.__name__
        self.out.json(self._topic_for(topic, name, kind.suffix), f"ants.{name}",
                      _dataclass_schema(kind.cls), t_ns, _finite(obj), pub_ns)

    def liveliness(self, key: str, alive: bool, pub_ns: int) -> None:
        self.out.json("/liveliness", "ants.Liveliness", _LIVELINESS_SCHEMA, self.now_ns,
                      {"key": key, "alive": alive}, pub_ns)


_STOP = object()


class McapRecorder:
    """Records a run's zenoh samples and CAN frames into one MCAP file, as they come.

    ``on_zenoh``/``on_can``/``on_liveliness`` may be called from any thread: they only queue
    the sample; one writer thread decodes and writes, so a zenoh callback never waits for
    the disk (the world's publishers block on a slow subscriber). :meth:`close` drains the
    queue and writes the summary, after which the file is complete.

    :param path: the ``.mcap`` file to write (parents are created).
    :param images: also record the sensors' images (``sense/…`` keys), as
        ``foxglove.CompressedImage`` 16-bit PNGs and readout headers; large.
    :param transport: also record the virtual CAN transport's own messages (``tx/<node>``:
        frames before arbitration, lockstep Idle promises; ``rx``, ``rx/<node>/<zid>``: the
        deliveries to the nodes); a few messages for every frame on the wire, whose frames
        are all on ``/can/<bus>`` anyway (from the arbiter's ``log`` stream).
    :param run_id: only keys under ``ants/<run_id>/`` are recorded (others are counted in
        :attr:`foreign`); None takes any run.
    :param dbc: the DBC to name and decode frames with (default the ICD's).
    :param chunk_size: bytes of messages per chunk before it is closed.
    :param flush_interval_s: wall seconds after which an open chunk is closed and flushed.
    """

    def __init__(self, path: str | Path, *, images: bool = False, transport: bool = False,
                 run_id: str | None = None, dbc: str | Path | None = None,
                 chunk_size: int = DEFAULT_CHUNK_SIZE,
                 flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
                 bus_to_sim: Callable[[int], int | None] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.images = images
        self.transport = transport
        self.run_id = run_id
        self.flush_interval_s = flush_interval_s
        self._file = _McapFile(self.path, chunk_size)
        self._dec = _Decoder(self._file, images=images, transport=transport, run_id=run_id,
                             dbc=dbc, bus_to_sim=bus_to_sim)
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._closed = False
        self._close_lock = threading.Lock()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._writer, name="mcap-writer", daemon=True)
        self._thread.start()

    # -- inputs (any thread) --------------------------------------------------------------
    def on_zenoh(self, key: str, payload: bytes, recv_ns: int | None = None) -> None:
        """One zenoh sample: its full key (``ants/<run>/…``), payload bytes and the wall-clock
        receive time in ns (``time.time_ns()``; taken now when None)."""
        if not self._closed:
            self._q.put(("z", key, bytes(payload), time.time_ns() if recv_ns is None
                         else recv_ns))

    def on_can(self, channel: str, msg: Any, sender: str | None = None) -> None:
        """One CAN frame of bus ``channel`` (a ``can.Message`` whose timestamp is bus time in
        seconds, as the hil interface gives it). Use it for frames that do not come through
        :meth:`subscribe` (it already records every bus's frames from the arbiter)."""
        if not self._closed:
            self._q.put(("c", channel, msg, sender, time.time_ns()))

    def on_liveliness(self, key: str, alive: bool) -> None:
        """A liveliness token appeared (``alive``) or went."""
        if not self._closed:
            self._q.put(("l", key, alive, time.time_ns()))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A named string → string map in the file (MCAP metadata record)."""
        if not self._closed:
            self._q.put(("m", name, dict(data)))

    def attach_file(self, path: str | Path, media_type: str = "text/plain") -> None:
        """A file of the run (scenario, config, summary) as an MCAP attachment."""
        p = Path(path)
        if not self._closed and p.is_file():
            self._q.put(("a", p.name, media_type, p.read_bytes(), time.time_ns()))

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Write everything queued so far, close the open chunk and flush the file; wait
        (up to ``timeout_s``) until it is done. True when it was."""
        if self._closed:
            return False
        done = threading.Event()
        self._q.put(("f", done))
        return done.wait(timeout_s)

    # -- zenoh wiring ---------------------------------------------------------------------
    def key_exprs(self, run_id: str) -> list[str]:
        """The zenoh key expressions to subscribe to: every key of the run but the sensor
        images (``sense/**``) unless ``images``, and the transport's own traffic
        (``can/*/tx/*``, ``can/*/rx/**``) unless ``transport``."""
        if self.images and self.transport:
            return [f"ants/{run_id}/**"]
        exprs = [f"ants/{run_id}/{e}" for e in
                 ("clock", "truth", "world/**", "act/**", "ctl/**")]
        if self.transport:
            exprs.append(f"ants/{run_id}/can/**")
        else:
            exprs += [f"ants/{run_id}/can/*/{e}" for e in ("log", "stats", "fault")]
        if self.images:
            exprs.append(f"ants/{run_id}/sense/**")
        return exprs

    def subscribe(self, session: Any, run_id: str) -> list[Any]:
        """Declare, on an open zenoh session, the subscribers that feed this recorder: the
        run's keys (:meth:`key_exprs`) and its liveliness tokens. Returns them, to
        ``undeclare()`` before :meth:`close`."""
        import zenoh

        if self.run_id is None:
            self.run_id = self._dec.run_id = run_id

        def on_sample(sample: Any) -> None:
            self.on_zenoh(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

        def on_token(sample: Any) -> None:
            self.on_liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        subs = [session.declare_subscriber(k, on_sample) for k in self.key_exprs(run_id)]
        subs.append(session.liveliness().declare_subscriber(f"ants/{run_id}/**", on_token,
                                                            history=True))
        return subs

    # -- the writer thread ----------------------------------------------------------------
    def _handle(self, item: tuple[Any, ...]) -> None:
        tag = item[0]
        if tag == "z":
            self._dec.zenoh(item[1], item[2], item[3])
        elif tag == "c":
            self._dec.can_message(item[1], item[2], item[3], item[4])
        elif tag == "l":
            self._dec.liveliness(item[1], item[2], item[3])
        elif tag == "m":
            self._file.writer.add_metadata(item[1], item[2])
        elif tag == "f":
            self._file.flush()
            item[1].set()
        elif tag == "a":
            self._file.writer.add_attachment(create_time=item[4], log_time=self._dec.now_ns,
                                             name=item[1], media_type=item[2], data=item[3])

    def _writer(self) -> None:
        last_flush = time.monotonic()
        dirty = False
        while True:
            try:
                item = self._q.get(timeout=self.flush_interval_s)
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            if item is not None:
                try:
                    self._handle(item)
                    dirty = True
                except Exception as exc:  # keep recording; close() reports the first error
                    if self.error is None:
                        self.error = exc
                # Hand the GIL over after each message: a zenoh callback waiting for it
                # would otherwise wait a whole switch interval (5 ms), and the run's
                # publishers block while their subscriber lags.
                time.sleep(0)
            if dirty and time.monotonic() - last_flush >= self.flush_interval_s:
                try:
                    self._file.flush()
                except Exception as exc:  # e.g. a full disk: close() reports it
                    if self.error is None:
                        self.error = exc
                last_flush = time.monotonic()
                dirty = False

    # -- results --------------------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic so far (exact after :meth:`close`)."""
        return dict(self._file.counts)

    @property
    def stats(self) -> dict[str, int]:
        """What was not recorded: images and transport messages left out, other runs' keys;
        and payloads that did not decode (recorded raw)."""
        return {"skipped_images": self._dec.skipped_images,
                "skipped_transport": self._dec.skipped_transport, "foreign": self._dec.foreign,
                "malformed": self._dec.malformed}

    def close(self, run_dir: str | Path | None = None) -> Path:
        """Record what is still queued, attach the run folder's ``scenario.toml`` and
        ``summary.json`` if ``run_dir`` is given, write the summary and close the file.

        :raises RecordingError: if any message could not be written (the file is still
            closed and readable).
        """
        with self._close_lock:
            if self._closed:
                return self.path
            if run_dir is not None:
                d = Path(run_dir)
                self.attach_file(d / "scenario.toml", "application/toml")
                self.attach_file(d / "summary.json", "application/json")
            self._closed = True
            self._q.put(_STOP)
            self._thread.join()
            self._file.close()
        if self.error is not None:
            raise RecordingError(f"{self.path}: a message could not be recorded: "
                                 f"{self.error!r}") from self.error
        return self.path

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- reading -----------------------------------------------------------------------------------


def _records(path: Path) -> Iterator[Any]:
    """Every record of the file in order, to the last whole one (a killed writer's file
    ends mid-record, or without summary and footer)."""
    from mcap.exceptions import McapError
    from mcap.stream_reader import StreamReader

    with path.open("rb") as f:
        it = iter(StreamReader(f, skip_magic=False).records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, OSError, KeyError):
                # MCAP's own EndOfFile and friends: a truncated tail; what came before stands
                return
            yield rec


def iter_messages(path: str | Path, topics: Iterable[str] | None = None
                  ) -> Iterator[tuple[str, int, Any]]:
    """``(topic, log_time_ns, message)`` in file order; JSON messages decoded to dicts,
    raw ones as bytes. Reads files a killed writer left (to their last whole chunk)."""
    from mcap.records import Channel, Message

    want = set(topics) if topics is not None else None
    channels: dict[int, Channel] = {}
    for rec in _records(Path(path)):
        if isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None or (want is not None and ch.topic not in want):
                continue
            data: Any = json.loads(rec.data) if ch.message_encoding == "json" else rec.data
            yield ch.topic, rec.log_time, data


def read_counts(path: str | Path) -> dict[str, int]:
    """Messages per channel topic, counted by reading every message of the file (not its
    summary), so it also works on the file of a killed run."""
    from mcap.records import Channel, Message

    channels: dict[int, str] = {}
    counts: dict[str, int] = {}
    for rec in _records(Path(path)):
        if isinstance(rec, Channel):
            channels[rec.id] = rec.topic
        elif isinstance(rec, Message):
            topic = channels.get(rec.channel_id, f"<channel {rec.channel_id}>")
            counts[topic] = counts.get(topic, 0) + 1
    return counts


def read_schemas(path: str | Path) -> dict[str, tuple[str, str]]:
    """``topic → (schema name, schema encoding)`` for every channel of the file."""
    from mcap.records import Channel, Schema

    schemas: dict[int, Schema] = {}
    out: dict[str, tuple[str, str]] = {}
    for rec in _records(Path(path)):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            s = schemas.get(rec.schema_id)
            out[rec.topic] = (s.name, s.encoding) if s is not None else ("", "")
    return out


# -- offline conversion ------------------------------------------------------------------------


def parse_candump_line(line: str) -> tuple[int, str, Any] | None:
    """``(t_ns, channel, can.Message)`` of one candump log line as the bench writes them
    (``(12.000100) sail0 123#DEADBEEF``; FD ``##``, remote ``#R``, error frames with
    CAN_ERR_FLAG), the time exact to the digit. None for a blank line.

    :raises RecordingError: for a line that is not a candump log line.
    """
    import can

    from hil.cli import CAN_ERR_FLAG, parse_frame

    text = line.strip()
    if not text:
        return None
    try:
        words = text.split()
        if len(words) != 3:
            raise ValueError(f"{len(words)} words; expected 3: (timestamp) channel frame")
        stamp, channel, frame = words
        if not (stamp.startswith("(") and stamp.endswith(")")):
            raise ValueError("no (timestamp)")
        sec, _, frac = stamp[1:-1].partition(".")
        t_ns = int(sec) * 1_000_000_000 + int((frac + "000000000")[:9])
        ident_text, sep, rest = frame.partition("#")
        if sep and len(ident_text) == 8 and int(ident_text, 16) & CAN_ERR_FLAG:
            msg = can.Message(arbitration_id=int(ident_text, 16) & ~CAN_ERR_FLAG,
                              is_error_frame=True, data=bytes.fromhex(rest),
                              is_extended_id=False)
        else:
            msg = parse_frame(frame)
    except ValueError as exc:
        raise RecordingError(f"not a candump log line: {line!r} ({exc})") from None
    msg.timestamp = t_ns / 1e9
    msg.channel = channel
    return t_ns, channel, msg


_TRUTH_FLOATS = ("x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "n_s", "n_t", "n_h",
                 "theta_deg", "cone_deg", "drag_m_s2", "lift_m_s2", "sun_alpha_deg",
                 "sun_beta_deg", "irradiance_w_m2")
_TRUTH_INTS = ("sim_time_ns", "turning", "sun_visible")


def _truth_from_csv(path: Path, notes: list[str] | None = None
                    ) -> Iterator[tuple[int, dict[str, Any]]]:
    """telemetry.csv rows grouped by frame, in the live ``/truth`` messages' shape (less
    ``missed_deadlines``, which the CSV does not hold).

    A short last line (a run stopped mid-write) is left out, with a note in ``notes``.

    :raises RecordingError: naming the file, the line and the column of a field that is not
        a number (the words of ``hil report``), a missing column, a line of the wrong length.
    """
    with path.open(newline="") as f:
        rows = csv.reader(f)
        header = next(rows, None)
        if header is None:
            raise RecordingError(f"{path}: empty (not even a header line)")
        missing = [c for c in ("body", *_TRUTH_INTS, *_TRUTH_FLOATS) if c not in header]
        if missing:
            raise RecordingError(f"{path}: header lacks column(s) {', '.join(missing)}; got "
                                 f"{','.join(header)[:200]}")
        col = {c: header.index(c) for c in header}
        t_cur: int | None = None
        bodies: list[dict[str, Any]] = []
        row = next(rows, None)
        while row is not None:
            n = rows.line_num
            nxt = next(rows, None)
            if len(row) != len(header):
                if nxt is None and len(row) < len(header):
                    if notes is not None:
                        notes.append(f"{path.name}: the last line ({n}) is incomplete and "
                                     "was ignored")
                    break
                raise RecordingError(f"{path}: line {n} has {len(row)} fields, the header "
                                     f"{len(header)}")
            vals: dict[str, Any] = {}
            for c in _TRUTH_FLOATS:
                try:
                    vals[c] = float(row[col[c]])
                except ValueError:
                    raise RecordingError(f"{path}: line {n}, column {c}: {row[col[c]]!r} is "
                                         "not a number") from None
            for c in _TRUTH_INTS:
                try:
                    vals[c] = int(row[col[c]])
                except ValueError:
                    raise RecordingError(f"{path}: line {n}, column {c}: {row[col[c]]!r} is "
                                         "not a whole number") from None
            t = vals["sim_time_ns"]
            if t_cur is not None and t != t_cur:
                yield t_cur, {"sim_time_ns": t_cur, "bodies": bodies}
                bodies = []
            t_cur = t
            bodies.append({
                "name": row[col["body"]],
                "pos_m": [vals["x_m"], vals["y_m"], vals["z_m"]],
                "vel_m_s": [vals["vx_m_s"], vals["vy_m_s"], vals["vz_m_s"]],
                "normal_local": [vals["n_s"], vals["n_t"], vals["n_h"]],
                "theta_deg": vals["theta_deg"], "cone_deg": vals["cone_deg"],
                "drag_m_s2": vals["drag_m_s2"], "lift_m_s2": vals["lift_m_s2"],
                "turning": vals["turning"], "sun_visible": bool(vals["sun_visible"]),
                "sun_alpha_deg": vals["sun_alpha_deg"], "sun_beta_deg": vals["sun_beta_deg"],
                "irradiance_w_m2": vals["irradiance_w_m2"],
            })
            row = nxt
        if t_cur is not None:
            yield t_cur, {"sim_time_ns": t_cur, "bodies": bodies}


def events_from_jsonl(path: Path, notes: list[str] | None = None, *,
                      need: str | None = None) -> Iterator[dict[str, Any]]:
    """The event objects of ``events.jsonl``, in order; a half-written last line (a run
    stopped mid-write) is left out, with a note in ``notes``. ``hil mcap`` and ``hil
    report`` both read it so.

    :param need: a field every object must have (``hil report``: ``"event"``).
    :raises RecordingError: naming the file and the line that is not a JSON event object.
    """
    text = path.read_text()
    lines = text.splitlines()
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            ev = json.loads(line)
        except json.JSONDecodeError as exc:
            if n == len(lines) and not text.endswith("\n"):
                if notes is not None:
                    notes.append(f"{path.name}: the last line ({n}) is incomplete and was "
                                 "ignored")
                continue
            raise RecordingError(f"{path}: line {n} is not JSON ({exc.msg})") from None
        if not isinstance(ev, dict):
            raise RecordingError(f"{path}: line {n} is not a JSON object")
        if need is not None and need not in ev:
            raise RecordingError(f"{path}: line {n} is not an event object with an {need!r} "
                                 "field")
        yield ev


def mcap_from_run(run_dir: str | Path, out: str | Path | None = None, *,
                  dbc: str | Path | None = None,
                  progress: Callable[[str], None] | None = None,
                  notes: list[str] | None = None) -> Path:
    """Convert an existing run folder into an MCAP file; return its path.

    Reads ``can/<bus>.log`` (every frame: topic ``/can/<bus>``, the sender from the DBC),
    ``telemetry.csv`` (``/truth``, one message per frame in the shape of the live
    ``ants.Truth``), ``events.jsonl`` (``/events``) and attaches ``scenario.toml``,
    ``summary.json`` and ``config/*.json``. Log times are the files' sim times (a frame's
    candump timestamp, exact to its microsecond digits).

    The file is written under a temporary name beside ``out`` and renamed to it at the end:
    a conversion that fails leaves no partial file (and an older ``out`` untouched).

    :param out: the file to write (default ``<run_dir>/offline.mcap``).
    :param notes: if given, what was left out (a half-written last line) is appended to it.
    :raises RecordingError: when ``run_dir`` is not a run folder or a file in it is broken
        (the message names the file, the line and, in ``telemetry.csv``, the column).
    """
    d = Path(run_dir)
    if not (d / "scenario.toml").is_file():
        raise RecordingError(f"{d} is not a run folder (no scenario.toml); give the folder "
                             "`hil run` wrote")
    path = Path(out) if out is not None else d / OFFLINE_FILE
    if path.is_dir():
        raise RecordingError(f"{path} is a folder; give the path of the MCAP file to write "
                             f"(e.g. {path / OFFLINE_FILE})")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        why = ("a file is in the way" if isinstance(exc, FileExistsError | NotADirectoryError)
               else exc.strerror or str(exc))
        raise RecordingError(f"cannot write the recording {path}: its folder "
                             f"{path.parent} cannot be made ({why})") from None
    tmp = path.with_name(f".{path.name}.part")
    f = _McapFile(tmp, DEFAULT_CHUNK_SIZE, name=path)
    try:
        try:
            _convert_run(d, f, dbc, progress, notes)
        finally:
            f.close()
        try:
            tmp.replace(path)
        except OSError as exc:
            raise RecordingError(f"cannot write the recording {path}: "
                                 f"{exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


@contextlib.contextmanager
def _text_of(path: Path) -> Iterator[None]:
    """Bytes in ``path`` that are not UTF-8 text: a RecordingError naming the file."""
    try:
        yield
    except UnicodeDecodeError as exc:
        raise RecordingError(f"{path}: not text (byte {exc.object[exc.start:exc.start + 1]!r} "
                             f"at offset {exc.start}: {exc.reason})") from None


def _convert_run(d: Path, f: _McapFile, dbc: str | Path | None,
                 progress: Callable[[str], None] | None, notes: list[str] | None) -> None:
    """The body of :func:`mcap_from_run`: every file of run folder ``d`` into ``f``."""
    from envsim.messages import Truth

    dec = _Decoder(f, images=False, run_id=None, dbc=dbc)
    for log in sorted((d / "can").glob("*.log")):
        if progress:
            progress(f"can/{log.name}")
        with _text_of(log), log.open() as fh:
            for lineno, line in enumerate(fh, 1):
                try:
                    parsed = parse_candump_line(line)
                except RecordingError as exc:
                    if not line.endswith("\n"):  # the last line, cut short by a stopped run
                        if notes is not None:
                            notes.append(f"can/{log.name}: the last line ({lineno}) is "
                                         "incomplete and was ignored")
                        break
                    raise RecordingError(f"{log}:{lineno}: {exc}") from None
                if parsed is None:
                    continue
                t_ns, _, msg = parsed
                sender = None if msg.is_error_frame else dec.dbc_sender(
                    msg.arbitration_id, msg.is_extended_id)
                dec.can_frame(log.stem, t_ns=t_ns, t_end_ns=None, seq=None,
                              ident=msg.arbitration_id, extended=msg.is_extended_id,
                              fd=msg.is_fd, remote=msg.is_remote_frame,
                              error=msg.is_error_frame, brs=msg.bitrate_switch,
                              esi=msg.error_state_indicator, dlc=msg.dlc,
                              data=bytes(msg.data), sender=sender, pub_ns=0)
    end_ns = 0
    tele = d / "telemetry.csv"
    if tele.is_file():
        schema = _dataclass_schema(Truth)
        with _text_of(tele):
            for t_ns, obj in _truth_from_csv(tele, notes):
                f.json("/truth", "ants.Truth", schema, t_ns, _finite(obj), 0)
                end_ns = max(end_ns, t_ns)
    events = d / "events.jsonl"
    if events.is_file():
        started = False
        with _text_of(events):
            evs = list(events_from_jsonl(events, notes))
        for ev in evs:
            started = started or ev.get("event") == "run_start"
            t = ev.get("sim_time_ns")
            t_ns = t if isinstance(t, int) else (end_ns if started else 0)
            wall = ev.get("wall_time")
            pub_ns = round(wall * 1e9) if isinstance(wall, int | float) and math.isfinite(
                wall) else 0
            f.json("/events", "ants.RunEvent", _RUN_EVENT_SCHEMA, t_ns, _finite(ev), pub_ns)
    for name, media in (("scenario.toml", "application/toml"),
                        ("summary.json", "application/json")):
        p = d / name
        if p.is_file():
            f.writer.add_attachment(create_time=0, log_time=0, name=name,
                                    media_type=media, data=p.read_bytes())
    for p in sorted((d / "config").glob("*.json")):
        f.writer.add_attachment(create_time=0, log_time=0, name=f"config/{p.name}",
                                media_type="application/json", data=p.read_bytes())
    f.writer.add_metadata("run", {"source": str(d.resolve()), "converted_by":
                                  "hil.recording.mcap_from_run"})


# -- command line ------------------------------------------------------------------------------


def add_mcap_args(p: Any) -> None:
    """The options of ``hil mcap`` (offline conversion of a run folder)."""
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder `hil run` wrote")
    p.add_argument("--out", type=Path, help=f"the MCAP file (default RUN_DIR/{OFFLINE_FILE})")


def mcap_command(args: Any) -> int:
    """Convert a run folder to MCAP and print its messages per topic; 0, or 2 when the
    folder or a file in it is broken (one line naming the file, and where in it)."""
    notes: list[str] = []
    try:
        path = mcap_from_run(args.run_dir, args.out, notes=notes)
    except RecordingError as exc:
        print(f"hil mcap: error: {exc}", file=sys.stderr)
        return 2
    for note in notes:
        print(f"hil mcap: {note}", file=sys.stderr)
    for topic, n in sorted(read_counts(path).items()):
        print(f"{n:9d}  {topic}")
    print(f"wrote {path}")
    return 0


def mcap_main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.recording RUN_DIR [--out FILE]``."""
    import argparse

    p = argparse.ArgumentParser(prog="hil mcap",
                                description="convert a run folder into one MCAP file")
    add_mcap_args(p)
    return mcap_command(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(mcap_main())
