"""The local link: a node on the arbiter's host talks to it over a Unix socket.

zenoh carries a bus's control traffic (liveliness tokens, stats, faults, pause notices, the
log for recorders) and, for nodes on other hosts, its frames too. A node on the arbiter's
own host sends its frames and answers, and receives its deliveries and events, over one
``SOCK_SEQPACKET`` Unix socket to the arbiter instead: the same messages (:mod:`hil.vcan.wire`),
one per datagram, in order. Why: a zenoh sample between two Python processes costs three
thread hand-overs on each side (the caller's to zenoh's transmit task, its receive task, the
Python callback), and a lockstep frame makes five rounds of them on every bus; a socket
write from the caller's thread and a reader thread that blocks in ``recv`` cost one wake-up
each. Measured with ``python -m hil.bench loop``: see the README.

The socket lives in Linux's abstract namespace (``@ants-hil/<run>/<channel>/<pid>-<hex>``):
no file to leave behind when the arbiter is killed, and, like the loopback TCP port it
serves beside it, it is reachable from this network namespace only; nothing listens on a
network interface. The arbiter answers a zenoh query on ``ants/<run>/can/<ch>/local`` with
the address.

Opening: the node connects and sends ``HELLO`` (JSON: run, channel, node name, zenoh
session id, route); the arbiter checks the run and channel and answers ``OK`` (or ``NO``
and a reason, and closes). Only then does the node declare its liveliness token, so when
the token attaches it, the arbiter already knows to send its stream here. A node whose
process dies closes its socket; the arbiter drops the link at once (its token going away
detaches it, as for any node), and a node whose arbiter dies sees the socket close.

The arbiter never blocks on a node: its sends are non-blocking, and what a socket cannot
take now (a node stopped with SIGSTOP does not read) waits in that link's backlog, in
order, until the socket can take it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import selectors
import socket
import threading
from collections import deque
from collections.abc import Callable

from hil import WireFormatError
from hil.vcan.wire import ROUTES

__all__ = ["LOCAL_MAX_MESSAGE", "ArbiterLink", "LinkHub", "LocalListener", "connect",
           "local_address"]

log = logging.getLogger(__name__)

HELLO = b"H"
OK = b"K"
NO = b"N"
HELLO_SCHEMA = 1
# The largest message either side sends: an RxBatch of MAX_RX_BATCH deliveries of 64-byte
# CAN FD frames is about 100 kB. SOCK_SEQPACKET keeps message boundaries; a message longer
# than the receive buffer would be cut, so the buffer is this large.
LOCAL_MAX_MESSAGE = 1 << 18
_ABSTRACT_MAX = 107  # sun_path is 108 bytes; the abstract namespace uses a leading NUL


def local_address(run: str, channel: str) -> str:
    """A fresh abstract-namespace address for one bus's listener, as text (``@…``)."""
    return f"@ants-hil/{run}/{channel}/{os.getpid()}-{secrets.token_hex(4)}"


def _sockaddr(address: str) -> str:
    if not address.startswith("@") or len(address) > _ABSTRACT_MAX:
        raise ValueError(f"not a local-link address: {address!r}")
    return "\0" + address[1:]


def pack_hello(run: str, channel: str, node: str, session_id: str, route: str) -> bytes:
    return HELLO + json.dumps({"schema": HELLO_SCHEMA, "run": run, "channel": channel,
                               "node": node, "session": session_id, "route": route}).encode()


def unpack_hello(payload: bytes) -> dict[str, str]:
    """The HELLO's fields (raises WireFormatError)."""
    if payload[:1] != HELLO:
        raise WireFormatError("the first message on a local link must be HELLO")
    try:
        d = json.loads(payload[1:].decode())
    except (UnicodeDecodeError, ValueError) as exc:
        raise WireFormatError(f"HELLO is not JSON: {exc}") from None
    fields = ("run", "channel", "node", "session", "route")
    if not isinstance(d, dict) or d.get("schema") != HELLO_SCHEMA or any(
            not isinstance(d.get(f), str) or not d.get(f) for f in fields):
        raise WireFormatError(f"HELLO needs schema {HELLO_SCHEMA} and text {', '.join(fields)}")
    if d["route"] not in ROUTES:
        raise WireFormatError(f"HELLO route {d['route']!r} is not one of {ROUTES}")
    return {f: d[f] for f in fields}


class ArbiterLink:
    """The arbiter's end of one node's socket: sends never block, the rest waits in order."""

    def __init__(self, sock: socket.socket, wake: Callable[[], None]) -> None:
        self.sock = sock
        self.hello: dict[str, str] | None = None
        self.backlog: deque[bytes] = deque()
        self.closed = False
        self._lock = threading.Lock()
        self._wake = wake  # tells the listener's thread to wait for room

    def send(self, payload: bytes) -> None:
        with self._lock:
            if self.closed:
                return
            if self.backlog:
                self.backlog.append(payload)
                return
            try:
                self.sock.send(payload)
            except BlockingIOError:
                self.backlog.append(payload)
                self._wake()
            except OSError:
                self.closed = True  # the node went: its token's withdrawal detaches it

    def flush(self) -> bool:
        """Send what waits while the socket takes it; True when nothing waits."""
        with self._lock:
            while self.backlog and not self.closed:
                try:
                    self.sock.send(self.backlog[0])
                except BlockingIOError:
                    return False
                except OSError:
                    self.closed = True
                    break
                self.backlog.popleft()
            if self.closed:
                self.backlog.clear()
            return True

    def close(self) -> None:
        with self._lock:
            self.closed = True
            self.backlog.clear()
        with contextlib.suppress(OSError):
            self.sock.close()


class LinkHub:
    """One thread that serves the local links of every bus of an arbiter process.

    One thread, not one per bus: the buses share the process's GIL anyway, and threads
    that pass it to each other at every message cost a context switch each time. Each
    pass reads every link that has something, then hands each bus its messages at once.
    """

    def __init__(self, name: str = "arbiter-local") -> None:
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._listeners: list[LocalListener] = []
        self._calls: deque[Callable[[], None]] = deque()
        self._stop = False
        self._started = False
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)

    def add(self, listener: LocalListener) -> None:
        """Serve ``listener`` (before :meth:`start`)."""
        self._listeners.append(listener)
        self._sel.register(listener.sock, selectors.EVENT_READ, listener)

    def start(self) -> None:
        if not self._started:
            self._started = True
            self._thread.start()

    def wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._wake_w, b"\x01")

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on the hub's thread, in order with the links' messages (another
        thread's work that would otherwise contend with it for the GIL)."""
        self._calls.append(fn)
        self.wake()

    def close(self) -> None:
        """Stop the thread and close every listener and link (idempotent)."""
        if self._stop:
            return
        self._stop = True
        self.wake()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        for listener in self._listeners:
            listener.close()
        with contextlib.suppress(OSError):
            self._sel.close()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def _serve(self) -> None:
        while not self._stop:
            items: dict[LocalListener, list[tuple[str, bytes]]] = {}
            closed: list[tuple[LocalListener, ArbiterLink]] = []
            for sk, mask in self._sel.select():
                data = sk.data
                if data is None:  # the wake pipe: a call, or a backlog to wait on
                    with contextlib.suppress(BlockingIOError):
                        os.read(self._wake_r, 4096)
                    self._watch_backlogs()
                    while self._calls:
                        self._calls.popleft()()
                elif isinstance(data, LocalListener):
                    self._accept(data)
                else:
                    listener, link = data
                    if mask & selectors.EVENT_WRITE and link.flush():
                        self._modify(listener, link, selectors.EVENT_READ)
                    if mask & selectors.EVENT_READ and not listener.read(
                            link, items.setdefault(listener, [])):
                        closed.append((listener, link))
            if self._stop:
                return
            for listener, got in items.items():
                if got:
                    listener.on_messages(got)
            for listener, link in closed:  # after what they sent before closing
                with contextlib.suppress(KeyError, ValueError, OSError):
                    self._sel.unregister(link.sock)
                listener.drop(link)

    def _modify(self, listener: LocalListener, link: ArbiterLink, events: int) -> None:
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._sel.modify(link.sock, events, (listener, link))

    def _watch_backlogs(self) -> None:
        for listener in self._listeners:
            for link in listener.links:
                if link.backlog and not link.closed:
                    self._modify(listener, link, selectors.EVENT_READ | selectors.EVENT_WRITE)

    def _accept(self, listener: LocalListener) -> None:
        while True:
            try:
                sock, _ = listener.sock.accept()
            except OSError:  # BlockingIOError: none left
                return
            sock.setblocking(False)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, LOCAL_MAX_MESSAGE)
            link = ArbiterLink(sock, self.wake)
            listener.links.add(link)
            self._sel.register(sock, selectors.EVENT_READ, (listener, link))


class LocalListener:
    """One bus's listening socket and its links, served by a :class:`LinkHub`.

    ``on_hello(link, hello)`` returns None to accept (the link is then the node's), or the
    reason to refuse; ``on_messages(items)`` gets each batch of ``(node, payload)`` read
    in one pass; ``on_gone(link)`` is told when an accepted link closes; ``on_malformed()``
    counts a link that did not open with a valid HELLO. Without a hub it makes its own
    (one thread for this bus).
    """

    def __init__(self, address: str, on_hello: Callable[[ArbiterLink, dict[str, str]], str | None],
                 on_messages: Callable[[list[tuple[str, bytes]]], None],
                 on_gone: Callable[[ArbiterLink], None],
                 on_malformed: Callable[[], None], hub: LinkHub | None = None) -> None:
        self.address = address
        self._on_hello = on_hello
        self.on_messages = on_messages
        self._on_gone = on_gone
        self._on_malformed = on_malformed
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.sock.bind(_sockaddr(address))
        self.sock.listen(64)
        self.sock.setblocking(False)
        self.links: set[ArbiterLink] = set()
        self._own_hub = hub is None
        self.hub = hub if hub is not None else LinkHub()
        self.hub.add(self)

    def start(self) -> None:
        self.hub.start()

    def close(self) -> None:
        if self._own_hub:
            self._own_hub = False
            self.hub.close()  # closes us too
            return
        for link in list(self.links):
            link.close()
        self.links.clear()
        with contextlib.suppress(OSError):
            self.sock.close()

    def drop(self, link: ArbiterLink) -> None:
        self.links.discard(link)
        link.close()
        if link.hello is not None:
            self._on_gone(link)

    def read(self, link: ArbiterLink, items: list[tuple[str, bytes]]) -> bool:
        """Read what the link holds into ``items``; False once it has closed (or is
        refused): drop it after handling ``items``."""
        while True:
            try:
                payload = link.sock.recv(LOCAL_MAX_MESSAGE)
            except BlockingIOError:
                return True
            except OSError:
                payload = b""
            if not payload:
                return False
            if link.hello is None:
                try:
                    hello = unpack_hello(payload)
                except WireFormatError as exc:
                    log.debug("local link refused: %s", exc)
                    self._on_malformed()
                    with contextlib.suppress(OSError):
                        link.sock.send(NO + str(exc).encode())
                    return False
                reason = self._on_hello(link, hello)
                if reason is not None:
                    with contextlib.suppress(OSError):
                        link.sock.send(NO + reason.encode())
                    return False
                link.hello = hello
                link.send(OK)
                continue
            items.append((link.hello["node"], payload))


def connect(address: str, hello: bytes, timeout: float) -> socket.socket:
    """Open a node's link: connect, say HELLO, wait for the answer. The socket is blocking.

    :raises OSError: nobody listens there (another host, another network namespace).
    :raises ConnectionRefusedError: the arbiter said no (the reason is the message).
    """
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, LOCAL_MAX_MESSAGE)
        sock.settimeout(timeout)
        sock.connect(_sockaddr(address))
        sock.send(hello)
        answer = sock.recv(LOCAL_MAX_MESSAGE)
        if answer != OK:
            reason = answer[1:].decode(errors="replace") if answer[:1] == NO else (
                "the link closed" if not answer else "an unexpected answer")
            raise ConnectionRefusedError(f"the arbiter refused the local link: {reason}")
        sock.settimeout(None)
        return sock
    except BaseException:
        sock.close()
        raise
