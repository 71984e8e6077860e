"""Device drivers: each turns accepted frames into the flight software's view of a device.

Drivers are pure state machines fed by :class:`flightsw.icd.Rx` records and the sail time;
they never raise inside the flight loop. Health is judged in sail time against the cycle
times of the ICD: *fresh* within 1.5 cycles, *stale* until 3 cycles, then *failed*.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from flightsw.firefly import Flash
from flightsw.icd import Rx

NS = 1_000_000_000
IRRADIANCE_1AU_W_M2 = 1361.0  # the sensor's calibration reference (ICD, sensor conventions)


class Health(enum.Enum):
    """A device's health as the flight software sees it."""

    UNKNOWN = "unknown"
    FRESH = "fresh"
    STALE = "stale"
    FAILED = "failed"


def judge(last_ns: int | None, now_ns: int | None, cycle_ns: int,
          since_ns: int | None = None) -> Health:
    """Health from the sail time of the last good data and the device's cycle time.

    Never heard: UNKNOWN for 3 cycles after ``since_ns`` (the flight software's boot), then
    FAILED.
    """
    if now_ns is None:
        return Health.UNKNOWN
    if last_ns is None:
        if since_ns is None:
            return Health.UNKNOWN
        return Health.FAILED if now_ns - since_ns > 3 * cycle_ns else Health.UNKNOWN
    age = now_ns - last_ns
    if age <= 1.5 * cycle_ns:
        return Health.FRESH
    return Health.STALE if age <= 3 * cycle_ns else Health.FAILED


def extend_us(t32_us: int, reference_us: int) -> int:
    """A truncated µs timestamp extended with a full reference (ICD, Time)."""
    return reference_us + ((t32_us - reference_us + 2**31) % 2**32) - 2**31


class ClockDriver:
    """Sail time from the two-step beacon (CLK_TimeSync, then CLK_TimeFollowUp)."""

    RUNNING, DEGRADED = 1, 2

    def __init__(self) -> None:
        self._pending: tuple[int, int, int] | None = None  # counter, seconds, status
        self.sail_time_ns: int | None = None
        self.beacons = 0

    def on_rx(self, rx: Rx) -> bool:
        """Feed a frame; True when a beacon completed and the sail time moved."""
        if rx.name == "CLK_TimeSync":
            s = rx.signals
            self._pending = (int(s["Counter"]), int(s["Seconds"]), int(s["ClockStatus"]))
            return False
        if rx.name == "CLK_TimeFollowUp" and self._pending is not None:
            counter, seconds, status = self._pending
            self._pending = None
            if int(rx.signals["Counter"]) != counter or status not in (self.RUNNING,
                                                                       self.DEGRADED):
                return False
            t = seconds * NS + int(rx.signals["Nanoseconds"])
            if self.sail_time_ns is not None and t <= self.sail_time_ns:
                return False  # a clock never runs backwards; ignore it
            self.sail_time_ns = t
            self.beacons += 1
            return True
        return False


@dataclass(frozen=True)
class SunRecord:
    """One complete sun-sensor record (angles in degrees, sail time in ns)."""

    valid: bool
    alpha_deg: float
    beta_deg: float
    irradiance_w_m2: float
    snr_db: float
    saturated: bool
    exposure_ns: int

    @property
    def theta_deg(self) -> float:
        """In-plane θ of the sail normal turned away from the sun.

        The sensor looks along the body's +e3; when it sees the sun, +e3 points sunward and
        the facing normal is −e3, so θ = −α (see envsim.attitude's sketch: the ICD says the
        same in words).
        """
        return -self.alpha_deg

    @property
    def cone_deg(self) -> float:
        """Angle between the sunlight and the normal: atan(sqrt(tan²α + tan²β))."""
        ta = math.tan(math.radians(self.alpha_deg))
        tb = math.tan(math.radians(self.beta_deg))
        return math.degrees(math.atan(math.hypot(ta, tb)))

    @property
    def sun_distance_au(self) -> float | None:
        """Distance from the sun by the inverse-square law from calibrated irradiance."""
        if not self.valid or self.irradiance_w_m2 <= 0.0:
            return None
        return math.sqrt(IRRADIANCE_1AU_W_M2 / self.irradiance_w_m2)


class SunSensorDriver:
    """Assembles the sun record (SUN_SunAngles + SUN_SunIrradiance with one Counter)."""

    CYCLE_NS = NS

    def __init__(self) -> None:
        self._angles: dict[str, float] | None = None
        self.last: SunRecord | None = None
        self.last_good_ns: int | None = None
        self.incomplete_records = 0

    def on_rx(self, rx: Rx, sail_time_ns: int | None) -> SunRecord | None:
        """Feed a frame; returns a record when one completes."""
        if rx.name == "SUN_SunAngles":
            if self._angles is not None:
                self.incomplete_records += 1
            self._angles = dict(rx.signals)
            return None
        if rx.name != "SUN_SunIrradiance" or self._angles is None:
            return None
        a, self._angles = self._angles, None
        if int(a["Counter"]) != int(rx.signals["Counter"]):
            self.incomplete_records += 1
            return None
        ref_us = (sail_time_ns or 0) // 1000
        rec = SunRecord(
            valid=bool(a["Valid"]) and not bool(a["Saturated"]),
            alpha_deg=float(a["Alpha_deg"]),
            beta_deg=float(a["Beta_deg"]),
            irradiance_w_m2=float(rx.signals["Irradiance_Wm2"]),
            snr_db=float(a["SpotSnr_dB"]),
            saturated=bool(a["Saturated"]),
            exposure_ns=extend_us(int(rx.signals["ExposureTime_us"]), ref_us) * 1000,
        )
        self.last = rec
        if sail_time_ns is not None:
            self.last_good_ns = sail_time_ns
        return rec

    def health(self, now_ns: int | None, since_ns: int | None = None) -> Health:
        """Fresh, stale or failed by the age of the last complete record."""
        return judge(self.last_good_ns, now_ns, self.CYCLE_NS, since_ns)


@dataclass(frozen=True)
class FlashRecord:
    """One CCD flash frame: its mid-exposure sail time and exposure (ns), and the flashes."""

    counter: int
    frame_time_ns: int
    exposure_ns: int
    flashes: tuple[Flash, ...]


class FlashRecordDriver:
    """Assembles flash records: SUN_FlashFrame, then FlashCount × SUN_Flash with its Counter
    and FlashIndex 0 … FlashCount − 1 (ICD "Multi-frame records"); with ``face`` 1 the
    back head's, SUN_BackFlashFrame and SUN_BackFlash, its flashes tagged face 1.

    A record missing a part is dropped and counted in ``dropped``: a new header before the
    last one's flashes are all in, a flash with another Counter or out of order, or a
    flash with no header. FrameTime_us (sail µs mod 2^32) is extended against the sail
    time of the last beacon.
    """

    def __init__(self, face: int = 0) -> None:
        self.face = face
        self.head_name, self.flash_name = (("SUN_FlashFrame", "SUN_Flash") if face == 0
                                           else ("SUN_BackFlashFrame", "SUN_BackFlash"))
        self._head: tuple[int, int, int, int] | None = None  # counter, count, t_ns, exp_ns
        self._flashes: list[Flash] = []
        self._orphan: int | None = None  # Counter of flashes whose header never came
        self.records = 0
        self.flashes = 0
        self.dropped = 0
        self.last: FlashRecord | None = None

    def _complete(self) -> FlashRecord:
        assert self._head is not None
        counter, _, t_ns, exp_ns = self._head
        rec = FlashRecord(counter, t_ns, exp_ns, tuple(self._flashes))
        self._head, self._flashes = None, []
        self.records += 1
        self.flashes += len(rec.flashes)
        self.last = rec
        return rec

    def _drop(self) -> None:
        self.dropped += 1
        self._head, self._flashes = None, []

    def on_rx(self, rx: Rx, sail_time_ns: int | None) -> FlashRecord | None:
        """Feed an accepted frame; returns a record when one completes. Before the first
        beacon no record can be timed: headers are then dropped (and counted)."""
        s = rx.signals
        if rx.name == self.head_name:
            if self._head is not None:
                self._drop()
            self._orphan = None
            if sail_time_ns is None:
                self.dropped += 1
                return None
            t_us = extend_us(int(s["FrameTime_us"]), sail_time_ns // 1000)
            self._head = (int(s["Counter"]), int(s["FlashCount"]), t_us * 1000,
                          int(s["Exposure_us"]) * 1000)
            return self._complete() if self._head[1] == 0 else None
        if rx.name != self.flash_name:
            return None
        if self._head is None:
            if int(s["Counter"]) != self._orphan:  # a header lost: count its record once
                self._orphan = int(s["Counter"])
                self.dropped += 1
            return None
        counter, count, _, _ = self._head
        if int(s["Counter"]) != counter or int(s["FlashIndex"]) != len(self._flashes):
            self._drop()
            self._orphan = int(s["Counter"])
            return None
        self._flashes.append(Flash(float(s["Alpha_deg"]), float(s["Beta_deg"]),
                                   float(s["Irradiance_dBWm2"]), self.face))
        return self._complete() if len(self._flashes) == count else None


class HeartbeatMonitor:
    """Liveness of every device from its heartbeat (0x700 + NodeId), in sail time."""

    CYCLE_NS = NS

    def __init__(self) -> None:
        self.last_ns: dict[str, int] = {}
        self.state: dict[str, int] = {}

    def on_rx(self, rx: Rx, sail_time_ns: int | None) -> None:
        """Record a heartbeat's arrival."""
        if rx.name.endswith("_Heartbeat") and sail_time_ns is not None:
            self.last_ns[rx.name] = sail_time_ns
            self.state[rx.name] = int(rx.signals["State"])

    def health(self, heartbeat: str, now_ns: int | None, since_ns: int | None = None) -> Health:
        """Health of the node whose heartbeat message is ``heartbeat``."""
        return judge(self.last_ns.get(heartbeat), now_ns, self.CYCLE_NS, since_ns)


@dataclass
class ActuatorStatus:
    """What the actuator last reported (ACT_Status)."""

    last_turn: int = 0
    executed: int = 0
    ack_result: int = 0
    fault: bool = False
    last_ns: int | None = None


class ActuatorDriver:
    """Builds ACT_TurnCmd frames and tracks ACT_Status."""

    def __init__(self) -> None:
        self.status = ActuatorStatus()

    def on_rx(self, rx: Rx, sail_time_ns: int | None) -> None:
        """Feed a frame."""
        if rx.name == "ACT_Status":
            s = rx.signals
            self.status = ActuatorStatus(int(s["LastTurn"]), int(s["ExecutedCount"]),
                                         int(s["AckResult"]), bool(s["Fault"]), sail_time_ns)


@dataclass(frozen=True)
class StereoRecord:
    """One complete stereo record (STR_ImageA + STR_ImageB + STR_Angles, one Counter)."""

    valid: bool  # both cameras saw the target
    converged: bool  # the rig turned its cameras until a = b (its tolerance)
    a_deg: float
    b_deg: float
    board_m: float | None  # the board length STR_Status last reported


def stereo_range_m(a_deg: float, b_deg: float, board_m: float) -> float | None:
    """The paper's isosceles triangle: h = B / (tan a + tan b) (= B / (2 tan a) at a = b),
    a and b the camera lines from the board normal (ICD "Sensor conventions")."""
    t = math.tan(math.radians(a_deg)) + math.tan(math.radians(b_deg))
    if not board_m > 0.0 or not t > 0.0:
        return None
    return board_m / t


class StereoDriver:
    """Assembles the stereo record and keeps the board length from STR_Status."""

    def __init__(self) -> None:
        self._parts: dict[str, dict[str, float]] = {}
        self.board_m: float | None = None
        self.records = 0
        self.incomplete_records = 0

    def on_rx(self, rx: Rx) -> StereoRecord | None:
        """Feed a frame; returns a record when one completes."""
        if rx.name == "STR_Status":
            self.board_m = float(rx.signals["BoardLength_m"])
            return None
        if rx.name not in ("STR_ImageA", "STR_ImageB", "STR_Angles"):
            return None
        if rx.name == "STR_ImageA":
            if self._parts:
                self.incomplete_records += 1
            self._parts = {}
        self._parts[rx.name] = dict(rx.signals)
        if rx.name != "STR_Angles":
            return None
        parts, self._parts = self._parts, {}
        counters = {int(p["Counter"]) for p in parts.values()}
        if len(parts) != 3 or len(counters) != 1:
            self.incomplete_records += 1
            return None
        ang = parts["STR_Angles"]
        self.records += 1
        return StereoRecord(valid=bool(ang["Valid"]) and bool(parts["STR_ImageA"]["Valid"])
                            and bool(parts["STR_ImageB"]["Valid"]),
                            converged=bool(ang["Converged"]), a_deg=float(ang["AngleA_deg"]),
                            b_deg=float(ang["AngleB_deg"]), board_m=self.board_m)
