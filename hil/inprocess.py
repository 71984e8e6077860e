"""The whole bench in one process: the same world, device logic, wire model and flight
software as a real run, stepped by hand with no zenoh and no processes.

For tests of behaviour (does the sail hold θ? does it fall behind the ball?), for the
flight software's developers who want a run in a debugger, and for large swarms. The bus
is the same :class:`~hil.vcan.wire_model.WireModel` the arbiter runs; a node answers a
frame at the instant the frame ends, and scheduled frames enter the wire at their time, so
the order and timing on each bus are those of an ideal real-time system. Deterministic.

``python -m hil.inprocess SCENARIO [--set KEY=VALUE]... [--every S] [--json]`` runs a
scenario so, for long swarm experiments (an hour of ``grouping.toml`` in about 9 min
here, against about 10 on the bench): a line every ``--every`` simulated seconds (groups, the
largest group's share, nearest-neighbour distances, collisions), then the swarm's
``group`` block of ``summary.json`` (:class:`hil.launcher.SwarmMetrics`) as JSON.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from devices.actuator import ActuatorDevice
from devices.clock import ClockDevice
from devices.led import LedDevice
from devices.node import DeviceNode, Out
from devices.process import make_device
from devices.sunsensor import SunSensorDevice
from envsim.messages import Truth
from envsim.messages_optical import BackFlashImage, FlashSensorConfig, LedEmission
from envsim.world import World, WorldConfig
from flightsw.app import Config as FswConfig
from flightsw.app import FlightSoftware
from hil.scenario import Scenario, ScenarioError, load
from hil.topology import device_config, fsw_config, world_config
from hil.vcan.wire_model import Delivery, Frame, WireModel

Handler = Callable[[can.Message], list[Out]]


def to_frame(msg: can.Message) -> Frame:
    """A python-can message as the wire model's frame."""
    return Frame(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                 dlc=msg.dlc if msg.is_remote_frame else None, is_extended=msg.is_extended_id,
                 is_remote=msg.is_remote_frame, is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
                 error_state_indicator=msg.error_state_indicator)


def to_message(d: Delivery, channel: str) -> can.Message:
    """A delivery as python-can sees it; the timestamp is the frame's start of frame (s)."""
    f = d.frame
    return can.Message(timestamp=d.t_start_ns / 1e9, arbitration_id=f.arbitration_id,
                       data=f.data, dlc=f.dlc, is_extended_id=f.is_extended,
                       is_remote_frame=f.is_remote, is_fd=f.is_fd, bitrate_switch=f.bitrate_switch,
                       error_state_indicator=f.error_state_indicator,
                       is_error_frame=f.is_error_frame, channel=channel)


@dataclass
class Bus:
    """One sail's bus: its wire, its nodes and frames waiting for their time."""

    name: str
    wire: WireModel
    handlers: dict[str, Handler] = field(default_factory=dict)
    echo: set[str] = field(default_factory=set)
    pending: list[tuple[int, int, str, can.Message]] = field(default_factory=list)
    log: list[can.Message] = field(default_factory=list)
    _order: itertools.count = field(default_factory=itertools.count)

    def schedule(self, node: str, outs: list[Out], now_ns: int) -> None:
        for o in outs:
            at = now_ns if o.at_ns is None else max(o.at_ns, now_ns)
            heapq.heappush(self.pending, (at, next(self._order), node, o.msg))

    def run_until(self, end_ns: int) -> None:
        """Run the wire and every node's answers up to (not including) ``end_ns``."""
        inf = end_ns + 1
        while True:
            t_pending = self.pending[0][0] if self.pending else inf
            nxt = self.wire.next_event_ns()
            t_wire = inf if nxt is None else nxt
            if min(t_pending, t_wire) >= end_ns:
                return
            if t_pending <= t_wire:
                self._deliver(self.wire.advance(t_pending))
                while self.pending and self.pending[0][0] == t_pending:
                    _, _, node, msg = heapq.heappop(self.pending)
                    self.wire.submit(node, to_frame(msg), t_pending)
            else:
                self._deliver(self.wire.advance(t_wire))

    def _deliver(self, deliveries: list[Delivery]) -> None:
        for d in deliveries:
            msg = to_message(d, self.name)
            if d.to is None:
                self.log.append(msg)
            for node, handle in self.handlers.items():
                if d.to is not None and d.to != node:
                    continue
                if node == d.sender and node not in self.echo:
                    continue
                self.schedule(node, handle(msg), d.t_end_ns)


class InProcessBench:
    """A scenario run in one process. ``run()`` returns the truth of every frame."""

    def __init__(self, sc: Scenario) -> None:
        self.scenario = sc
        self.world = World(WorldConfig.from_dict(world_config(sc, "inprocess", "")))
        self.frame_ns = self.world.cfg.frame_ns
        self.buses: list[Bus] = []
        self.fsw: list[FlightSoftware] = []
        self.devices: list[dict[str, DeviceNode]] = []
        self.actuations: dict[int, tuple[int, int, float]] = {}
        bus_cfg = sc.data["bus"]
        for i, sail in enumerate(sc.sails):
            bus = Bus(sail["name"], WireModel(bitrate=bus_cfg["bitrate"],
                                               data_bitrate=bus_cfg["data_bitrate"],
                                               seed=int(sc.data["run"]["seed"]) + i))
            fcfg = fsw_config(sc, sail, "inprocess", "")
            fsw = FlightSoftware(FswConfig.from_dict(fcfg))
            bus.handlers["fsw"] = self._fsw_handler(fsw)
            devs: dict[str, DeviceNode] = {}
            for kind in sail["devices"]:
                dev = make_device(kind, device_config(sc, sail, kind, "inprocess", ""))
                devs[kind] = dev
                bus.handlers[kind] = self._handler(i, dev)
            bus.echo.add("clock")
            for node in bus.handlers:
                bus.wire.attach(node)
            self.buses.append(bus)
            self.fsw.append(fsw)
            self.devices.append(devs)
        self.truths: list[Truth] = []

    @staticmethod
    def _fsw_handler(fsw: FlightSoftware) -> Handler:
        def handle(msg: can.Message) -> list[Out]:
            return [Out(m) for m in fsw.on_frame(msg)]

        return handle

    def _handler(self, sail: int, dev: DeviceNode) -> Handler:
        def handle(msg: can.Message) -> list[Out]:
            if msg.is_error_frame:
                return []
            t = round(msg.timestamp * 1e9)
            if isinstance(dev, ActuatorDevice):
                outs, act = dev.on_frame(msg, t)
                if act is not None:
                    self.actuations[sail] = act
                return outs
            if isinstance(dev, ClockDevice | SunSensorDevice):
                return dev.on_frame(msg, t)
            if isinstance(dev, LedDevice):
                outs, emission = dev.on_frame(msg, t)
                for e in emission if isinstance(emission, list) else [emission]:
                    if e is not None:
                        self.world.add_emission(sail, LedEmission(*e))
                return outs
            return []

        return handle

    def step(self) -> Truth:
        """One world frame: sense, run every bus through the frame, actuate, step."""
        w = self.world
        t, end = w.t_ns, w.t_ns + self.frame_ns
        sun_truths = {}
        self.actuations.clear()
        for i, bus in enumerate(self.buses):
            devs = self.devices[i]
            sun = devs.get("sunsensor")
            led = devs.get("led")
            if isinstance(led, LedDevice):
                outs, emission = led.on_tick(t, self.frame_ns)
                if emission is not None:
                    w.add_emission(i, LedEmission(*emission))
                bus.schedule("led", outs, t)
            if isinstance(sun, SunSensorDevice):
                for cfg in sun.take_effects():
                    w.set_flash_config(i, FlashSensorConfig(*cfg))
                if t > 0:  # the frame that ended: its LED commands are all in
                    for flash in w.sense_flash_heads(i, t - self.frame_ns, t):
                        face = int(isinstance(flash, BackFlashImage))
                        bus.schedule("sunsensor", sun.on_flash_image(flash, t, face), t)
                img, st = w.sense_sunsensor(i)
                sun_truths[i] = st
                bus.schedule("sunsensor", sun.on_image(t, img.image(), img.roi_x0, img.roi_y0,
                                                       img.exposure_ns, self.frame_ns), t)
            for kind in ("clock", "actuator"):
                dev = devs.get(kind)
                if isinstance(dev, ClockDevice | ActuatorDevice):
                    bus.schedule(kind, dev.on_tick(t, self.frame_ns), t)
            bus.run_until(end)
        for i, (frame_t, turning, step) in self.actuations.items():
            if frame_t == t:
                w.actuate(i, turning, step)
        truth = w.truth(sun_truths)
        self.truths.append(truth)
        w.prune_emissions(t)
        w.step()
        return truth

    def run(self, frames: int | None = None) -> list[Truth]:
        """Run ``frames`` frames (default: the scenario's duration)."""
        n = -(-self.world.cfg.duration_ns // self.frame_ns) if frames is None else frames
        for _ in range(n):
            self.step()
        return self.truths


KEEP_TRUTHS = 1000  # frames of truth main() keeps (a long run would hold them all)


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.inprocess``: see the module's docstring. Exit 2 on a bad scenario."""
    p = argparse.ArgumentParser(prog="python -m hil.inprocess",
                                description="Run a scenario in one process (no zenoh, no "
                                            "processes) and print its swarm metrics.")
    p.add_argument("scenario")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--every", type=float, default=600.0, metavar="S",
                   help="simulated seconds between progress lines (default 600)")
    p.add_argument("--json", action="store_true", help="only the final JSON")
    args = p.parse_args(argv)
    try:
        sc = load(args.scenario, args.set)
        if not args.every > 0:
            raise ScenarioError("--every", str(args.every), "expected > 0 simulated seconds")
    except ScenarioError as exc:
        print(f"hil.inprocess: {exc}", file=sys.stderr)
        return 2
    from hil.launcher import swarm_metrics_for

    bench = InProcessBench(sc)
    bench.world.warm_up()
    swarm = swarm_metrics_for(sc)
    frames = -(-bench.world.cfg.duration_ns // bench.frame_ns)
    every = max(1, round(args.every * 1e9 / bench.frame_ns))
    t0 = time.monotonic()
    for k in range(1, frames + 1):
        truth = bench.step()
        row = swarm.update(truth)[0] if swarm is not None else {}
        if len(bench.truths) > 2 * KEEP_TRUTHS:
            del bench.truths[:-KEEP_TRUTHS]
        if not args.json and (k % every == 0 or k == frames):
            wall = time.monotonic() - t0
            sim_s = k * bench.frame_ns / 1e9  # simulated time at the end of frame k
            line = f"t {sim_s:8.0f} s  wall {wall:6.0f} s ({sim_s / max(wall, 1e-9):5.1f}×)"
            if row:
                line += (f"  groups {row['group_groups_n']:2d}  share "
                         f"{row['group_share']:.2f}  nn min {row['group_nn_min_m']:6.0f} m  "
                         f"nn mean {row['group_nn_mean_m']:6.0f} m  collisions "
                         f"{row['group_collisions_n']}")
            print(line, flush=True)
    out = {"scenario": str(args.scenario), "overrides": args.set,
           "sim_seconds": frames * bench.frame_ns / 1e9,
           "wall_seconds": round(time.monotonic() - t0, 1),
           "group": swarm.summary() if swarm is not None else None,
           "modes": {s["name"]: f.mode.name for s, f in zip(sc.sails, bench.fsw, strict=True)},
           # the firefly link, per sail: hellos sent, messages decoded, neighbours tracked
           "link": {s["name"]: {"hellos": f.hellos, "decoded": f.link_rx_count,
                                "tracked": len(f.agent.tracks) if f.agent else None}
                    for s, f in zip(sc.sails, bench.fsw, strict=True)}}
    print(json.dumps(out, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    from envsim.cli import pipe_safe

    sys.exit(pipe_safe(main))
