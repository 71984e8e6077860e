"""The sail clock: its own time (offset, drift) told on its bus by a two-step beacon.

Each second of sim time it queues CLK_TimeSync with the whole sail seconds; when the sync
has gone out it sees its own frame come back with the bus's start-of-frame timestamp and
sends CLK_TimeFollowUp with the nanoseconds of that instant (ICD, "Time"). So a receiver
gets the exact sail time of the sync's start of frame, free of arbitration delay.
"""

from __future__ import annotations

import can

from devices.node import NS, DeviceNode, NodeState, Out

BOOT = 0
RUNNING = 1
MAX_FOLLOW_UP_NS = 2**32 - 1  # CLK_TimeFollowUp.Nanoseconds is 32 bits
HEARTBEAT_OFFSET_NS = 500_000_000  # housekeeping together, mid-frame: one lockstep round


class ClockDevice(DeviceNode):
    """Logic of the CLOCK node."""

    NAME = "CLOCK"
    NODE_ID = 2
    HEARTBEAT = "CLK_Heartbeat"
    SYNC_ID = 0x010

    def __init__(self, *args: object, beacon_ns: int = NS, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.beacon_ns = beacon_ns
        self._pending: dict[int, int] = {}  # counter → whole seconds of each queued sync
        self.beacons = 0
        self.stale_syncs = 0  # syncs that went out too late for their follow-up
        self.before_epoch = 0  # syncs sent BOOT: the sail time was negative

    def on_tick(self, sim_ns: int, frame_ns: int) -> list[Out]:
        """Frames for the frame [sim_ns, sim_ns + frame_ns): beacons and heartbeat."""
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
        out: list[Out] = []
        if self.state is not NodeState.FAULT:
            t = sim_ns
            while t < sim_ns + frame_ns:
                seconds = self.clock.sail_ns(t) // NS
                if seconds < 0:
                    # Before the clock's epoch (a step back past it): no valid time to
                    # tell; BOOT says so, and no follow-up comes (ICD "Time").
                    out.append(Out(self.encode("CLK_TimeSync", ClockStatus=BOOT, Seconds=0),
                                   t))
                    self.before_epoch += 1
                    t += self.beacon_ns
                    continue
                msg = self.encode("CLK_TimeSync", ClockStatus=RUNNING, Seconds=seconds)
                self._pending[self.last_counter("CLK_TimeSync")] = seconds
                out.append(Out(msg, t))
                t += self.beacon_ns
        out.append(Out(self.heartbeat(sim_ns), sim_ns + HEARTBEAT_OFFSET_NS))
        return out

    def on_frame(self, msg: can.Message, sim_ns: int) -> list[Out]:
        """A frame seen on the bus; our own sync's echo gives its start-of-frame instant.

        ``sim_ns`` is the frame's start of frame in bus time (the echo's timestamp).
        """
        if msg.arbitration_id == self.SYNC_ID and len(msg.data) > 1:
            counter = msg.data[1] & 0xF
            seconds = self._pending.pop(counter, None)
            if seconds is None:
                return []
            ns = self.clock.sail_ns(sim_ns) - seconds * NS
            if not 0 <= ns <= MAX_FOLLOW_UP_NS:
                # Held back longer than a follow-up can say (a bus-off, a stuck bus): no
                # follow-up; receivers drop a sync without one (ICD "Time").
                self.stale_syncs += 1
                return []
            self.beacons += 1
            return [Out(self.encode("CLK_TimeFollowUp", counter=counter,
                                    Nanoseconds=ns))]
        if msg.arbitration_id == 0x000:  # only NMT is addressed to the clock
            c = self.check(msg)
            if c is not None:
                self.on_nmt(c, sim_ns)
        return []
