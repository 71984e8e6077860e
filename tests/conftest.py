"""Shared fixtures: arbiter processes and helper processes, always reaped.

Readiness is always a signal from the child (a line on its stdout), never a sleep; the
deadlines below only turn a hang into a failure.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import pytest

REPO = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent
READY_TIMEOUT_S = 60.0  # a failure guard: a cold numba cache can take a while on 2 cores
POOL_CHANNELS = 48  # channels of the shared arbiter: one fresh bus per test


class LineReader:
    """Lines of a child's pipe, read without blocking past a deadline."""

    def __init__(self, pipe: IO[bytes]) -> None:
        self._fd = pipe.fileno()
        self._buf = b""
        self.lines: list[str] = []
        self.eof = False

    def _fill(self, timeout: float) -> None:
        readable, _, _ = select.select([self._fd], [], [], max(timeout, 0.0))
        if not readable:
            return
        chunk = os.read(self._fd, 65536)
        if not chunk:
            self.eof = True
            return
        self._buf += chunk
        *complete, self._buf = self._buf.split(b"\n")
        self.lines.extend(line.decode(errors="replace") for line in complete)

    def wait_for(self, prefix: str, timeout: float, start: int = 0) -> str:
        """The first line from index ``start`` that starts with ``prefix``.

        :raises AssertionError: on EOF or when ``timeout`` s pass first.
        """
        deadline = time.monotonic() + timeout
        checked = start
        while True:
            for i in range(checked, len(self.lines)):
                if self.lines[i].startswith(prefix):
                    return self.lines[i]
            checked = max(checked, len(self.lines))
            if self.eof:
                raise AssertionError(f"child closed its output before {prefix!r}: {self.lines}")
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {prefix!r} line within {timeout} s: {self.lines}")
            self._fill(left)


def reap(proc: subprocess.Popen[bytes], timeout: float = 10.0) -> int:
    """Stop a child we started (SIGTERM, then SIGKILL) and wait for it; its exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()
    return proc.returncode


class ArbiterProcess:
    """A ``hil canbus`` child process and a client session to query it."""

    def __init__(self, proc: subprocess.Popen[bytes], ready: str, stderr_path: Path) -> None:
        self.proc = proc
        self.ready = ready
        fields = ready.split()
        self.endpoint = fields[1]
        opts = dict(f.split("=", 1) for f in fields[2:])
        self.run = opts["run"]
        self.channels = opts["channels"].split(",")
        self.mode = opts["mode"]
        self.stderr_path = stderr_path
        self._session: Any = None
        self._pool = iter(self.channels)

    def take_channel(self) -> str:
        """A channel no earlier caller got (the shared arbiter's pool)."""
        channel = next(self._pool, None)
        if channel is None:
            raise AssertionError(f"all {len(self.channels)} channels of the shared arbiter are "
                                 "taken: raise POOL_CHANNELS in tests/conftest.py")
        return channel

    def session(self) -> Any:
        """A zenoh client session to the arbiter's router (opened once)."""
        if self._session is None:
            import zenoh

            from envsim.wire import zenoh_config

            self._session = zenoh.open(zenoh_config(connect=[self.endpoint], mode="client"))
        return self._session

    def stats(self, channel: str, timeout: float = 10.0) -> dict[str, Any]:
        """The arbiter's stats of ``channel``, queried from this client session."""
        from hil.vcan.wire import stats_key, unpack_stats

        for reply in self.session().get(stats_key(self.run, channel), timeout=timeout):
            if reply.ok is not None:
                return unpack_stats(reply.ok.payload.to_bytes())
        raise AssertionError(f"the arbiter did not answer a stats query for {channel}")

    def alive(self) -> bool:
        """Whether the arbiter process is still running."""
        return self.proc.poll() is None

    def stop(self) -> int:
        """Close our session and stop the arbiter; its exit status."""
        if self._session is not None:
            self._session.close()
            self._session = None
        return reap(self.proc)


def start_arbiter(
    channels: Sequence[str], log_dir: Path, *, run: str | None = None,
    mode: str = "realtime", extra: Sequence[str] = (),
) -> ArbiterProcess:
    """Start ``python -m hil.cli canbus`` and wait for its READY line."""
    from envsim.wire import new_run_id

    run = run or new_run_id()
    stderr_path = log_dir / f"arbiter-{run}.stderr"
    with open(stderr_path, "wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "hil.cli", "canbus", *channels, "--run", run,
             "--mode", mode, *extra],
            stdout=subprocess.PIPE, stderr=err, cwd=REPO,
        )
    assert proc.stdout is not None
    try:
        ready = LineReader(proc.stdout).wait_for("READY ", READY_TIMEOUT_S)
    except BaseException:
        reap(proc)
        raise AssertionError(f"arbiter did not start: {stderr_path.read_text()}") from None
    return ArbiterProcess(proc, ready, stderr_path)


@pytest.fixture
def arbiter_factory(tmp_path: Path) -> Iterator[Callable[..., ArbiterProcess]]:
    """Start arbiters for one test; every one is stopped at teardown, pass or fail."""
    started: list[ArbiterProcess] = []

    def start(channels: Sequence[str] = ("sail0",), **kwargs: Any) -> ArbiterProcess:
        arb = start_arbiter(channels, tmp_path, **kwargs)
        started.append(arb)
        return arb

    try:
        yield start
    finally:
        for arb in started:
            arb.stop()


@pytest.fixture(scope="session")
def shared_arbiter(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ArbiterProcess]:
    """One realtime arbiter for the whole session, with a pool of fresh channels."""
    arb = start_arbiter([f"t{i}" for i in range(POOL_CHANNELS)],
                        tmp_path_factory.mktemp("arbiter"))
    try:
        yield arb
    finally:
        arb.stop()


class Child:
    """A helper process with line-based stdout and a stdin to talk to."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        self.proc = proc
        self.out = LineReader(proc.stdout)
        self.err = LineReader(proc.stderr) if proc.stderr is not None else None

    def say(self, line: str) -> None:
        """Write one line to the child's stdin."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()

    def wait_for(self, prefix: str, timeout: float = 30.0) -> str:
        """The next line starting with ``prefix`` (see :meth:`LineReader.wait_for`)."""
        return self.out.wait_for(prefix, timeout)

    def wait_exit(self, timeout: float = 30.0) -> int:
        """Exit status, failing if the child runs longer than ``timeout`` s."""
        return self.proc.wait(timeout)


@contextlib.contextmanager
def sigint_as_from_a_terminal() -> Iterator[None]:
    """Children started inside get SIGINT's default action, as from a terminal.

    A non-interactive shell starts a background job (``bash .ci/run &``, ``nohup``) with
    SIGINT ignored, every descendant inherits that, and a Python program that leaves SIGINT
    to the interpreter (``python -m can.logger``) then never gets its KeyboardInterrupt:
    Ctrl-C does nothing to it. While pytest catches SIGINT, exec resets it to the default.
    """
    ignored = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    if ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Callable[..., Child]]:
    """Start helper processes (``spawn(*argv)``); all are reaped at teardown."""
    children: list[Child] = []
    counter = itertools.count()

    def start(*argv: str, env: dict[str, str] | None = None, stderr_lines: bool = False) -> Child:
        """``stderr_lines``: pipe stderr to ``child.err`` (else it goes to a file)."""
        err: Any = subprocess.PIPE
        if not stderr_lines:
            err = open(tmp_path / f"child-{next(counter)}.stderr", "wb")  # noqa: SIM115
        try:
            with sigint_as_from_a_terminal():
                proc = subprocess.Popen(
                    list(argv), stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err,
                    cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                )
        finally:
            if not stderr_lines:
                err.close()
        child = Child(proc)
        children.append(child)
        return child

    try:
        yield start
    finally:
        for child in children:
            reap(child.proc)


@pytest.fixture
def bus_on() -> Iterator[Callable[..., Any]]:
    """``bus_on(arbiter, channel="sail0", **kw)`` opens a python-can ``hil`` bus on that
    arbiter; every bus opened is shut down at teardown, pass or fail."""
    import can

    buses: list[can.BusABC] = []

    def open_bus(arb: ArbiterProcess, channel: str = "sail0", **kw: Any) -> can.BusABC:
        bus = can.Bus(interface="hil", channel=channel, endpoint=arb.endpoint, run=arb.run,
                      **kw)
        buses.append(bus)
        return bus

    try:
        yield open_bus
    finally:
        for b in buses:
            b.shutdown()
