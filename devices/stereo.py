"""The stereo camera rig: two cameras on a movable board, commanded over CAN (paper §6.2).

Commands (E2E-checked; acknowledged in STR_Status, one Ack pair per command):

- ``STR_CameraCmd``: Mode IDLE / CAPTURE / TRACK and the pans of cameras A and B. CAPTURE
  slews to the pans, then takes one exposure pair and sends one stereo record. TRACK
  starts from the pans and servoes cameras and board itself until a = b (centring the
  target in both, :func:`devices.stereo_optics.track_step`), capturing every frame and
  reporting every record. Pans beyond ±``pan_limit_deg`` are REJECTED_RANGE.
- ``STR_BoardCmd``: board angle (about the sail normal) and length (baseline), within
  ±180° and ``length_limits_m``. In TRACK the servo drives the board angle thereafter.

The mechanics move at finite rates (``pan_rate_deg_s``, ``board_rate_deg_s``,
``length_rate_m_s``: 10°/s, 5°/s and 5 cm/s by default); while anything moves RigState is
SLEWING, and STR_Status reports the board angle and length as they stand (the value to range
with). SAFE comes with NMT ENTER_SAFE or when FSW_Heartbeat has been missing for 3 s (ICD,
states and timeouts; a SAFE of the second kind ends when the heartbeat returns): every
command but NMT is REJECTED_STATE, the rig holds still (TRACK stops servoing) but keeps
capturing and reporting. Frames that fail the E2E checks are counted (heartbeat
E2eErrorCount) and acknowledged as REJECTED_CRC / REJECTED_COUNTER / REJECTED_RANGE (wrong
length).

Timing (the bench's effects protocol): on the tick of the frame at t the rig moves its
mechanics to t, publishes a :class:`envsim.wire.StereoRigState` (``take_effects``) that
asks the world for an exposure pair at t if it wants one, and sends heartbeat and status.
The pair comes back as two :class:`envsim.wire.StereoImage` (``on_stereo_image``); once
both are in, the record
(STR_ImageA, STR_ImageB, STR_Angles, one Counter) goes out ``latency_ns`` after t, computed
with the pose the pair was exposed at. The auto-exposure sets the next pair's exposure.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import can
import numpy as np

from devices.node import NS, AckResult, DeviceNode, NodeState, Out
from devices.stereo_optics import (
    StereoDatasheet,
    StereoDatasheetError,
    TargetMeasurement,
    line_angle_deg,
    measure_target,
    next_exposure_s,
    track_step,
)
from envsim.wire import StereoRigState

__all__ = ["RigState", "StereoDevice", "StereoMode"]

STATUS_OFFSET_NS = 500_000_000
HEARTBEAT_OFFSET_NS = 500_000_000  # housekeeping together, mid-frame: one lockstep round
FSW_WATCHDOG_NS = 3 * NS
X_LIMIT_PX = 2047.984375


class StereoMode(enum.IntEnum):
    """STR_CameraCmd Mode."""

    IDLE = 0
    CAPTURE = 1
    TRACK = 2


class RigState(enum.IntEnum):
    """STR_Status RigState."""

    IDLE = 0
    SLEWING = 1
    CAPTURING = 2
    TRACKING = 3


@dataclass(frozen=True, slots=True)
class _Pose:
    pan_a_deg: float
    pan_b_deg: float
    board_angle_deg: float
    board_length_m: float


def _toward(x: float, goal: float, step: float) -> float:
    return goal if abs(goal - x) <= step else x + math.copysign(step, goal - x)


class StereoDevice(DeviceNode):
    """Logic of the STEREO node."""

    NAME = "STEREO"
    NODE_ID = 6
    HEARTBEAT = "STR_Heartbeat"
    CAMERA_ID = 0x0E0
    BOARD_ID = 0x0E1
    FSW_HEARTBEAT_ID = 0x701

    def __init__(self, *args: object, datasheet: StereoDatasheet | None = None,
                 latency_ns: int = 20_000_000, board_length_m: float = 1.0,
                 pan_rate_deg_s: float = 10.0, board_rate_deg_s: float = 5.0,
                 length_rate_m_s: float = 0.05, pan_limit_deg: float = 80.0,
                 length_limits_m: tuple[float, float] = (0.1, 20.0),
                 converge_tolerance_deg: float = 0.002, exposure_s: float = 2e-4,
                 track_roi_px: int = 0, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.datasheet = datasheet if datasheet is not None else StereoDatasheet()
        self.latency_ns = latency_ns
        self.pan_rate = pan_rate_deg_s
        self.board_rate = board_rate_deg_s
        self.length_rate = length_rate_m_s
        self.pan_limit_deg = pan_limit_deg
        self.length_limits_m = length_limits_m
        self.tolerance_deg = converge_tolerance_deg
        self.track_roi_px = track_roi_px
        self.pose = _Pose(0.0, 0.0, 0.0, board_length_m)
        self.goal = self.pose
        self.mode = StereoMode.IDLE
        self.capture_pending = False
        self.exposure_s = exposure_s
        self.pose_ns: int | None = None
        self.cam_ack = (0, AckResult.NONE)
        self.board_ack = (0, AckResult.NONE)
        self.hints: list[tuple[float, float] | None] = [None, None]
        self.exposed: dict[int, _Pose] = {}  # pose of each requested pair, by its sim time
        self.images: dict[tuple[int, int], tuple[int, np.ndarray, int, int]] = {}
        self.effects: list[bytes] = []
        self.records = 0
        self.converged = False
        self.last: tuple[TargetMeasurement, TargetMeasurement] | None = None
        self.last_fsw_ns: int | None = None
        self.safe_by_watchdog = False

    # -- mechanics ---------------------------------------------------------------------
    def _move(self, sim_ns: int) -> None:
        """Run the mechanics from the last update to ``sim_ns`` at their slew rates."""
        if self.pose_ns is None or sim_ns <= self.pose_ns:
            self.pose_ns = sim_ns if self.pose_ns is None else self.pose_ns
            return
        dt = (sim_ns - self.pose_ns) / NS
        p, g = self.pose, self.goal
        if self.state is not NodeState.SAFE:  # in SAFE the rig holds still
            self.pose = _Pose(_toward(p.pan_a_deg, g.pan_a_deg, self.pan_rate * dt),
                              _toward(p.pan_b_deg, g.pan_b_deg, self.pan_rate * dt),
                              _toward(p.board_angle_deg, g.board_angle_deg,
                                      self.board_rate * dt),
                              _toward(p.board_length_m, g.board_length_m,
                                      self.length_rate * dt))
        self.pose_ns = sim_ns

    @property
    def slewing(self) -> bool:
        """True while a pan, the board angle or its length is still moving."""
        return self.pose != self.goal and self.state is not NodeState.SAFE

    @property
    def rig_state(self) -> RigState:
        """STR_Status RigState."""
        if self.slewing:
            return RigState.SLEWING
        if self.mode is StereoMode.TRACK:
            return RigState.TRACKING
        if self.capture_pending:
            return RigState.CAPTURING
        return RigState.IDLE

    # -- bus side ----------------------------------------------------------------------
    def on_frame(self, msg: can.Message, sim_ns: int) -> list[Out]:
        """A frame addressed to the rig: NMT and its two commands."""
        if msg.arbitration_id not in (0x000, self.CAMERA_ID, self.BOARD_ID,
                                      self.FSW_HEARTBEAT_ID):
            return []
        c = self.check(msg)
        if c is None:
            return []
        if c.name == "FSW_Heartbeat":
            if c.result is AckResult.ACCEPTED:
                self.last_fsw_ns = sim_ns
                if self.state is NodeState.SAFE and self.safe_by_watchdog:
                    self._move(sim_ns)  # it held still until now
                    self.state = NodeState.OPERATIONAL
                    self.safe_by_watchdog = False
            return []
        if c.name == "NMT_NodeCmd":
            addressed = (c.result is AckResult.ACCEPTED and int(c.signals["Magic"]) == 0xA55A
                         and int(c.signals["TargetNodeId"]) in (0, self.NODE_ID))
            command = int(c.signals["Command"]) if addressed else 0
            self._move(sim_ns)
            self.on_nmt(c, sim_ns)
            if command in (1, 3, 4):  # reboot, or a state set by hand
                self.safe_by_watchdog = False
                self.last_fsw_ns = sim_ns
            if command == 1:
                self._reboot()
            return []
        self._move(sim_ns)
        result = c.result
        if result is AckResult.ACCEPTED and self.state is not NodeState.OPERATIONAL:
            result = AckResult.REJECTED_STATE
        if result is AckResult.ACCEPTED:
            result = (self._camera_cmd(c.signals) if c.name == "STR_CameraCmd"
                      else self._board_cmd(c.signals))
        if result is not AckResult.ACCEPTED:
            self.rejected += 1
        ack = (max(c.counter, 0), result)
        if c.name == "STR_CameraCmd":
            self.cam_ack = ack
        else:
            self.board_ack = ack
        return []

    def _camera_cmd(self, s: dict[str, float]) -> AckResult:
        mode, pan_a, pan_b = int(s["Mode"]), float(s["PanA_deg"]), float(s["PanB_deg"])
        if mode not in (0, 1, 2) or max(abs(pan_a), abs(pan_b)) > self.pan_limit_deg:
            return AckResult.REJECTED_RANGE
        self.mode = StereoMode(mode)
        self.goal = _Pose(pan_a, pan_b, self.goal.board_angle_deg, self.goal.board_length_m)
        self.capture_pending = self.mode is StereoMode.CAPTURE
        self.converged = False
        self.hints = [None, None]
        return AckResult.ACCEPTED

    def _board_cmd(self, s: dict[str, float]) -> AckResult:
        angle, length = float(s["BoardAngle_deg"]), float(s["BoardLength_m"])
        lo, hi = self.length_limits_m
        if not (abs(angle) <= 180.0 and lo <= length <= hi):
            return AckResult.REJECTED_RANGE
        self.goal = _Pose(self.goal.pan_a_deg, self.goal.pan_b_deg, angle, length)
        self.converged = False
        return AckResult.ACCEPTED

    def _reboot(self) -> None:
        """RESET_NODE: the rig's electronics restart; the mechanics stay where they are."""
        self.mode = StereoMode.IDLE
        self.capture_pending = False
        self.goal = self.pose
        self.cam_ack = (0, AckResult.NONE)
        self.board_ack = (0, AckResult.NONE)
        self.exposed.clear()
        self.images.clear()
        self.hints = [None, None]
        self.converged = False

    # -- world side --------------------------------------------------------------------
    def on_tick(self, sim_ns: int, frame_ns: int) -> list[Out]:
        """The frame at ``sim_ns`` starts: move, ask for a pair if wanted, housekeeping."""
        if self.boot_sim_ns is None:
            self.boot(sim_ns)
        self._move(sim_ns)
        if self.last_fsw_ns is None:
            self.last_fsw_ns = self.boot_sim_ns
        if (self.state is NodeState.OPERATIONAL and self.last_fsw_ns is not None
                and sim_ns - self.last_fsw_ns > FSW_WATCHDOG_NS):
            self.state = NodeState.SAFE  # the flight computer is lost: hold still
            self.safe_by_watchdog = True
        want = self.state is not NodeState.FAULT and (
            self.mode is StereoMode.TRACK or (self.capture_pending and not self.slewing))
        p = self.pose
        windows = self._windows() if want else ((0, 0, 0, 0), (0, 0, 0, 0))
        state = StereoRigState(sim_ns, p.pan_a_deg, p.pan_b_deg, p.board_angle_deg,
                               p.board_length_m, want, max(1, round(self.exposure_s * NS)),
                               *windows)
        self.effects.append(state.pack())
        if want:
            self.exposed[sim_ns] = p
            for old in [t for t in self.exposed if t < sim_ns - 10 * frame_ns]:
                del self.exposed[old]  # pairs that never came
        status = self.encode(
            "STR_Status", RigState=int(self.rig_state), CamAckCounter=self.cam_ack[0],
            CamAckResult=int(self.cam_ack[1]), BoardAckCounter=self.board_ack[0],
            BoardAckResult=int(self.board_ack[1]),
            BoardAngle_deg=max(-180.0, min(180.0, p.board_angle_deg)),
            BoardLength_m=p.board_length_m)
        return [Out(self.heartbeat(sim_ns), sim_ns + HEARTBEAT_OFFSET_NS),
                Out(status, sim_ns + STATUS_OFFSET_NS)]

    def take_effects(self) -> list[bytes]:
        """The rig's effects on the world since the last call (packed StereoRigState)."""
        out, self.effects = self.effects, []
        return out

    def _windows(self) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
        """Readout windows: full frames, or tracking windows on the last centroids."""
        n = self.track_roi_px
        ds = self.datasheet
        out = []
        for hint in self.hints:
            if n <= 0 or hint is None or self.mode is not StereoMode.TRACK:
                out.append((0, 0, 0, 0))
                continue
            x0 = int(min(max(round(hint[0]) - n // 2, 0), ds.width_px - n))
            y0 = int(min(max(round(hint[1]) - n // 2, 0), ds.height_px - n))
            out.append((x0, y0, n, n))
        return out[0], out[1]

    def on_stereo_image(self, sim_ns: int, camera: int, image: np.ndarray, roi_x0: int,
                        roi_y0: int, exposure_ns: int, frame_counter: int) -> list[Out]:
        """One camera's exposure at ``sim_ns``; the stereo record once both are in."""
        if camera not in (0, 1) or sim_ns not in self.exposed:
            self.rejected += 1  # not a pair this rig asked for
            return []
        self.images[(sim_ns, camera)] = (frame_counter, image, roi_x0, roi_y0)
        if (sim_ns, 1 - camera) not in self.images:
            return []
        pose = self.exposed.pop(sim_ns)
        (fa, img_a, xa, ya) = self.images.pop((sim_ns, 0))
        (_, img_b, xb, yb) = self.images.pop((sim_ns, 1))
        ds = self.datasheet
        try:
            ma = measure_target(img_a, xa, ya, ds, self.hints[0])
            mb = measure_target(img_b, xb, yb, ds, self.hints[1])
        except StereoDatasheetError:  # a window too small to measure: refused, counted
            self.rejected += 1
            return []
        self.last = (ma, mb)
        self.hints = [(ma.u_px, ma.v_px) if ma.found else None,
                      (mb.u_px, mb.v_px) if mb.found else None]
        # camera B's X_px counts positive towards camera A (the DBC): its column negated
        xa_px, xb_px = ma.x_px, -mb.x_px
        valid = ma.valid and mb.valid
        a = line_angle_deg(pose.pan_a_deg, xa_px, ds.focal_px) if ma.found else math.nan
        b = line_angle_deg(pose.pan_b_deg, xb_px, ds.focal_px) if mb.found else math.nan
        if valid:
            step = track_step(pose.pan_a_deg, pose.pan_b_deg, pose.board_angle_deg, xa_px,
                              xb_px, ds.focal_px, self.tolerance_deg)
            self.converged = step.converged
            if self.mode is StereoMode.TRACK and self.state is NodeState.OPERATIONAL:
                lim = self.pan_limit_deg
                self.goal = _Pose(max(-lim, min(lim, step.pan_a_deg)),
                                  max(-lim, min(lim, step.pan_b_deg)),
                                  max(-180.0, min(180.0, step.board_angle_deg)),
                                  self.goal.board_length_m)
        else:
            self.converged = False
        exp = exposure_ns / NS
        self.exposure_s = min(next_exposure_s(ma, exp, ds), next_exposure_s(mb, exp, ds))
        counter = fa % 4096  # the pair's number, as camera A's image carries it
        at = sim_ns + self.latency_ns
        img_a_msg = self.encode("STR_ImageA", Valid=int(ma.valid), FrameCounter=counter,
                                X_px=_clip(xa_px) if ma.found else 0.0,
                                Y_px=_clip(ma.y_px) if ma.found else 0.0)
        primary = self.last_counter("STR_ImageA")
        img_b_msg = self.encode("STR_ImageB", counter=primary, Valid=int(mb.valid),
                                FrameCounter=counter,
                                X_px=_clip(xb_px) if mb.found else 0.0,
                                Y_px=_clip(mb.y_px) if mb.found else 0.0)
        angles = self.encode("STR_Angles", counter=primary, Valid=int(valid),
                             Converged=int(valid and self.converged),
                             AngleA_deg=_clip_deg(a) if valid else 0.0,
                             AngleB_deg=_clip_deg(b) if valid else 0.0)
        if self.mode is StereoMode.CAPTURE:
            self.capture_pending = False
        self.records += 1
        return [Out(img_a_msg, at), Out(img_b_msg, at), Out(angles, at)]


def _clip(x: float) -> float:
    return max(-X_LIMIT_PX, min(X_LIMIT_PX, x)) if math.isfinite(x) else 0.0


def _clip_deg(x: float) -> float:
    return max(-90.0, min(90.0, x)) if math.isfinite(x) else 0.0
