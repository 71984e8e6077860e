"""The bench as a pytest fixture: bring up a scenario, wait in simulated time, inject
faults, assert on what the buses carried — with every process reaped however the test ends.

Registered as a pytest plugin (entry point ``pytest11``: ``hil``)::

    def test_sail_holds_theta(hil_bench):
        bench = hil_bench("scenarios/single-sail.toml", "run.duration_s=300")
        t = bench.await_telemetry(lambda t: abs(t.body("sail0").theta_deg + 35.3) < 0.3,
                                  within_sim_s=200)
        bench.assert_can("sail0", 0x0B0, within_sim_s=5)      # a turn command goes out

Faults (the catalogue of :mod:`hil.faults`) go in while the bench runs, at simulated
times; the outcome is asserted in simulated time::

        bench.inject({"kind": "dead", "sail": "sail0"}, at=20.0, until=40.0)
        ev = bench.await_event("fault_fired", within_sim_s=30)
        t_safe = bench.assert_mode("sail0", Mode.SAFE, after_s=20.0, within_sim_s=4.0)

A fault is best injected before the world starts (right after ``hil_bench(...)``: the
launcher sends it with the start, so it is in place at its time exactly); one injected
later applies at its time only if it reaches its process first, and one whose time the
world has passed is refused (ValueError).

Waits are bounded in *simulated* seconds; a wall-clock guard only stops a stuck bench from
hanging the test (and fails it, saying so).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import pytest

from hil.launcher import Run
from hil.scenario import load

WALL_GUARD_S = 300.0


class BenchTimeout(AssertionError):
    """A wait ran out of simulated time (or the wall-clock guard fired)."""


class TruthView:
    """A frame's truth with lookup by body name."""

    def __init__(self, truth: Any) -> None:
        self.truth = truth
        self.sim_time_ns: int = truth.sim_time_ns
        self.sim_time_s = truth.sim_time_ns / 1e9

    def body(self, name: str) -> Any:
        """The body called ``name``."""
        for b in self.truth.bodies:
            if b.name == name:
                return b
        raise KeyError(f"no body {name!r}; bodies: {[b.name for b in self.truth.bodies]}")


class Bench:
    """A running bench (a :class:`hil.launcher.Run` in a background thread)."""

    def __init__(self, run: Run) -> None:
        self.run = run
        self._cond = threading.Condition()
        self._truths: list[TruthView] = []
        self._frames: list[tuple[str, Any]] = []
        # Each bus's time (s): its latest frame's timestamp. The bus log comes on its own
        # path and may lag the world's truth; a wait on frames is over only once the bus
        # itself has passed its end.
        self._bus_time: dict[str, float] = {}
        self._events: list[dict[str, Any]] = []
        run.truth_listeners.append(self._on_truth)
        run.can_listeners.append(self._on_can)
        run.event_listeners.append(self._on_event)
        self.exit_code: int | None = None
        self._thread = threading.Thread(target=self._main, name="hil-bench", daemon=True)
        self._thread.start()

    def _main(self) -> None:
        try:
            self.exit_code = self.run.execute()
        finally:
            with self._cond:
                self._cond.notify_all()

    def _on_truth(self, t: Any) -> None:
        with self._cond:
            self._truths.append(TruthView(t))
            self._cond.notify_all()

    def _on_event(self, ev: dict[str, Any]) -> None:
        with self._cond:
            self._events.append(ev)
            self._cond.notify_all()

    def _on_can(self, channel: str, msg: Any) -> None:
        with self._cond:
            self._frames.append((channel, msg))
            self._bus_time[channel] = max(self._bus_time.get(channel, 0.0), msg.timestamp)
            self._cond.notify_all()

    @property
    def sim_time_s(self) -> float:
        """The latest frame's simulated time (s)."""
        with self._cond:
            return self._truths[-1].sim_time_s if self._truths else 0.0

    def _now(self, channels: Iterable[str] | None) -> float:
        """The sim time (s) everything that a wait looks at has reached: the world's truth
        and the given buses (None: every bus heard from so far). Under the caller's lock."""
        now = self._truths[-1].sim_time_s if self._truths else 0.0
        if channels is None:
            return min([now, *self._bus_time.values()])
        return min([now, *(self._bus_time.get(ch, 0.0) for ch in channels)])

    def _wait(self, done: Callable[[], Any], until_sim_s: float, what: str,
              channels: Iterable[str] | None = None) -> Any:
        guard = time.monotonic() + WALL_GUARD_S
        with self._cond:
            while True:
                got = done()
                if got is not None:
                    return got
                if self._now(channels) > until_sim_s:
                    raise BenchTimeout(f"{what}: not seen by sim time {until_sim_s:.3f} s")
                if self.run.finished.is_set():
                    raise BenchTimeout(f"{what}: the run ended first ({self.run.outcome}"
                                       f"{': ' + self.run.failure if self.run.failure else ''})")
                if time.monotonic() > guard:
                    raise BenchTimeout(f"{what}: wall-clock guard of {WALL_GUARD_S:.0f} s "
                                       "fired; the bench is stuck")
                self._cond.wait(0.2)

    def await_telemetry(self, predicate: Callable[[TruthView], bool], *,
                        within_sim_s: float) -> TruthView:
        """The first frame (from now on) whose truth satisfies ``predicate``."""
        start = len(self._truths)
        until = self.sim_time_s + within_sim_s

        def find() -> TruthView | None:
            for t in self._truths[start:]:
                if predicate(t):
                    return t
            return None

        found: TruthView = self._wait(find, until, "telemetry predicate")
        return found

    def assert_can(self, channel: str, arbitration_id: int, *, within_sim_s: float,
                   count: int = 1, predicate: Callable[[Any], bool] | None = None) -> list[Any]:
        """Wait until ``count`` frames with that id (and ``predicate``) pass on ``channel``."""
        start = len(self._frames)
        until = self.sim_time_s + within_sim_s

        def find() -> list[Any] | None:
            hits = [m for ch, m in self._frames[start:] if ch == channel
                    and m.arbitration_id == arbitration_id and (predicate is None
                                                               or predicate(m))]
            return hits if len(hits) >= count else None

        hits: list[Any] = self._wait(find, until, f"{count} × id {arbitration_id:#x} on {channel}",
                                     [channel])
        return hits

    # -- faults ------------------------------------------------------------------------------
    def inject(self, fault: dict[str, Any], *, at: float, until: float | None = None) -> Any:
        """Inject a fault (a ``[[fault]]`` table without its times) from sim second ``at``
        to ``until`` (None: to the end); returns the :mod:`hil.faults` object."""
        table = {**fault, "start_s": float(at)}
        if until is not None:
            table["end_s"] = float(until)
        return self.run.inject(table)

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        """The run's events so far (``events.jsonl`` records), of one kind if given."""
        with self._cond:
            return [e for e in self._events if kind is None or e["event"] == kind]

    def await_event(self, kind: str, /, *, within_sim_s: float,
                    after_s: float | None = None, **match: Any) -> dict[str, Any]:
        """The first event of ``kind`` (with the fields in ``match``) at sim time ≥
        ``after_s`` (default: now) — events without a sim time count from the call on —
        seen before sim time ``after_s + within_sim_s``."""
        start = len(self._events)
        t0 = self.sim_time_s if after_s is None else after_s

        def find() -> dict[str, Any] | None:
            for i, e in enumerate(self._events):
                if e["event"] != kind or any(e.get(k) != v for k, v in match.items()):
                    continue
                t = e.get("sim_time_ns")
                if (t is not None and t / 1e9 >= t0) or (t is None and i >= start):
                    return e
            return None

        found: dict[str, Any] = self._wait(find, t0 + within_sim_s, f"event {kind} {match}")
        return found

    def assert_mode(self, sail: str, mode: int, *, within_sim_s: float,
                    after_s: float | None = None) -> float:
        """Sim time (s) of the first FSW_Estimates frame of ``sail`` whose Mode is ``mode``
        (:class:`flightsw.behaviours.Mode`) at or after ``after_s`` (default: now), within
        ``within_sim_s``; raises :class:`BenchTimeout` otherwise."""
        from devices.icd import load_database

        msg_def = load_database().get_message_by_name("FSW_Estimates")
        t0 = self.sim_time_s if after_s is None else after_s

        def find() -> float | None:
            for ch, m in self._frames:
                if ch != sail or m.arbitration_id != msg_def.frame_id or m.timestamp < t0:
                    continue
                try:
                    sig: Any = msg_def.decode(bytes(m.data), decode_choices=False)
                except Exception:
                    continue
                if int(sig["Mode"]) == int(mode):
                    return float(m.timestamp)
            return None

        name = getattr(mode, "name", str(mode))
        found: float = self._wait(find, t0 + within_sim_s, f"{sail} in mode {name}", [sail])
        return found

    def stop(self) -> None:
        """Stop the run (as Ctrl-C would) and wait until every process is reaped."""
        self.run.stop_requested.set()
        self._thread.join(timeout=60)

    def wait_done(self, timeout_s: float = WALL_GUARD_S) -> int | None:
        """Wait for the run to end by itself; its exit code (0: finished)."""
        self._thread.join(timeout=timeout_s)
        return self.exit_code


@pytest.fixture
def hil_bench(tmp_path: Path) -> Iterator[Callable[..., Bench]]:
    """``hil_bench(scenario, *overrides)`` starts a bench in ``tmp_path``; torn down after."""
    benches: list[Bench] = []

    def start(scenario: str | Path, *overrides: str) -> Bench:
        sc = load(scenario, list(overrides))
        bench = Bench(Run(sc, tmp_path / f"run{len(benches)}"))
        benches.append(bench)
        return bench

    yield start
    for b in benches:
        b.stop()
        b.run.stop_all()  # reaps even if the run thread is stuck somewhere
