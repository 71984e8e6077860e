"""The attitude actuator: executes the turning commanded on the bus, once per frame.

It accepts ACT_TurnCmd (E2E-checked), reports the turning of each frame to the world
(:class:`envsim.wire.Actuation` — the world applies it to the sail's attitude), and says
what it did in ACT_Status. A frame that ends with no command is reported as NONE. Three
seconds of sail time without a valid command put it in SAFE: it holds the attitude and
rejects turns until the commands come back.
"""

from __future__ import annotations

import can

from devices.node import NS, AckResult, DeviceNode, NodeState, Out

STATUS_OFFSET_NS = 500_000_000
HEARTBEAT_OFFSET_NS = 500_000_000  # housekeeping together, mid-frame: one lockstep round
WATCHDOG_NS = 3 * NS


class ActuatorDevice(DeviceNode):
    """Logic of the ACTUATOR node."""

    NAME = "ACTUATOR"
    NODE_ID = 3
    HEARTBEAT = "ACT_Heartbeat"
    TURN_ID = 0x0B0

    def __init__(self, *args: object, frame_ns: int = NS, max_step_deg: float = 5.0,
                 **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.frame_ns = frame_ns
        self.max_step_deg = max_step_deg
        self.last_valid_ns: int | None = None
        self.reported_frame: int | None = None
        self.last_turn = 0
        self.last_step_deg = 0.0
        self.executed = 0
        self.ack_counter = 0
        self.ack_result = AckResult.NONE

    def on_tick(self, sim_ns: int, frame_ns: int) -> list[Out]:
        """Heartbeat and status for the frame that starts at ``sim_ns``; the watchdog."""
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
            self.last_valid_ns = sim_ns
        if (self.state is NodeState.OPERATIONAL and self.last_valid_ns is not None
                and sim_ns - self.last_valid_ns > WATCHDOG_NS):
            self.state = NodeState.SAFE
        status = self.encode("ACT_Status", LastTurn=self.last_turn, AckCounter=self.ack_counter,
                             AckResult=int(self.ack_result), Busy=0,
                             Fault=int(self.state is NodeState.FAULT),
                             LastStep_deg=self.last_step_deg, ExecutedCount=self.executed % 65536)
        return [Out(self.heartbeat(sim_ns), sim_ns + HEARTBEAT_OFFSET_NS),
                Out(status, sim_ns + STATUS_OFFSET_NS)]

    def on_frame(
        self, msg: can.Message, sim_ns: int
    ) -> tuple[list[Out], tuple[int, int, float] | None]:
        """A frame addressed to us; returns frames to send and, once per frame, the
        actuation for the world as (frame start ns, turning, step in degrees)."""
        if msg.arbitration_id not in (self.TURN_ID, 0x000):
            return [], None
        c = self.check(msg)
        if c is None:
            return [], None
        if self.on_nmt(c, sim_ns):
            if self.state is NodeState.OPERATIONAL and self.resets:
                self.last_valid_ns = sim_ns
            return [], None
        frame = sim_ns // self.frame_ns
        if self.reported_frame == frame:
            # One command per frame (and per second) at most: later ones in the frame are
            # neither executed nor acked (bad ones still counted). So status and heartbeat
            # say the same whenever the world's next tick comes, however many were queued
            # (a backlog after a bus fault).
            if c.result is not AckResult.ACCEPTED:
                self.rejected += 1
            return [], None
        turn, step = 0, 0.0
        result = c.result
        if result is AckResult.ACCEPTED:
            turn = int(c.signals["Turn"])
            step = float(c.signals["Step_deg"])
            if not 0 <= turn <= 4 or not 0.0 <= step <= self.max_step_deg:
                result = AckResult.REJECTED_RANGE
            elif self.state is NodeState.SAFE:
                self.last_valid_ns = sim_ns  # commands are back: leave SAFE next time
                self.state = NodeState.OPERATIONAL
                result = AckResult.REJECTED_STATE
            elif self.state is not NodeState.OPERATIONAL:
                result = AckResult.REJECTED_STATE
            else:
                self.last_valid_ns = sim_ns
        else:
            self.rejected += 1
        self.ack_counter, self.ack_result = max(c.counter, 0), result
        self.reported_frame = frame
        if result is not AckResult.ACCEPTED:
            turn, step = 0, 0.0
        if turn:
            self.executed += 1
            self.last_turn, self.last_step_deg = turn, step
        return [], (frame * self.frame_ns, turn, step)

    def on_frame_end(self, end_ns: int) -> tuple[int, int, float] | None:
        """Every frame up to bus time ``end_ns`` (a frame's end) is in: if the frame that
        ends there brought no command, its turning is NONE — reported once, as for a
        command (None if it was already)."""
        frame = end_ns // self.frame_ns - 1
        if frame < 0 or self.answered(end_ns):
            return None
        self.reported_frame = frame
        return frame * self.frame_ns, 0, 0.0

    def answered(self, end_ns: int) -> bool:
        """Whether the turning of the frame that ends at ``end_ns`` is reported already."""
        frame = end_ns // self.frame_ns - 1
        return self.reported_frame is not None and self.reported_frame >= frame
