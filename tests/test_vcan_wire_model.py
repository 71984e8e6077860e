"""hil.vcan.wire_model: the pure model of one bus, stepped by hand in simulated time.

Truth is counted independently: frame lengths from the reference bit stream
(``frame_bitstream``, 1 bit = 1000 ns at 1 Mbit/s), frames counted per node, ISO 11898-1
counter arithmetic done by hand in the comments.
"""

from __future__ import annotations

import dataclasses

import pytest

from hil.vcan import confinement as C
from hil.vcan.bits import frame_bitstream
from hil.vcan.confinement import NodeState
from hil.vcan.wire_model import Delivery, FaultRule, Frame, SubmitStatus, WireModel

US = 1_000
MS = 1_000_000
S = 1_000_000_000


def wire_bits(f: Frame) -> int:
    """Bits of a classical frame on the wire, from the reference encoder."""
    n = len(f.data) if f.dlc is None else f.dlc
    return len(frame_bitstream(f.arbitration_id, is_extended=f.is_extended,
                               is_remote=f.is_remote, dlc=n, data=f.data))


def filled(f: Frame) -> Frame:
    """``f`` as the wire delivers it: dlc filled in."""
    return dataclasses.replace(f, dlc=len(f.data) if f.dlc is None else f.dlc)


def bus(*nodes: str, **kw: object) -> WireModel:
    w = WireModel(**kw)  # type: ignore[arg-type]
    for n in nodes:
        w.attach(n)
    return w


def frames_only(ds: list[Delivery]) -> list[Delivery]:
    return [d for d in ds if not d.frame.is_error_frame]


def run_events(w: WireModel, until: int) -> list[Delivery]:
    """Advance from event to event, as a real-time arbiter would."""
    out: list[Delivery] = []
    for _ in range(1_000_000):
        t = w.next_event_ns()
        if t is None or t > until:
            break
        out += w.advance(t)
    return out + w.advance(until)


# -- arbitration and timing -----------------------------------------------------------------


def test_same_instant_lower_id_first() -> None:
    w = bus("a", "b")
    fa, fb = Frame(0x200, b"\x01" * 8), Frame(0x100, b"\x02" * 8)
    assert w.submit("a", fa, 0) is SubmitStatus.OK
    assert w.submit("b", fb, 0) is SubmitStatus.OK
    ds = w.advance(MS)
    assert [(d.sender, d.frame) for d in ds] == [("b", filled(fb)), ("a", filled(fa))]
    assert [d.seq for d in ds] == [0, 1]
    assert all(d.to is None for d in ds)


def test_arbitration_rules_on_the_wire() -> None:
    w = bus("a", "b", "c")
    w.submit("a", Frame((0x123 << 18) | 5, is_extended=True), 0)
    w.submit("b", Frame(0x123, dlc=0, is_remote=True), 0)
    w.submit("c", Frame(0x123), 0)
    order = [d.sender for d in w.advance(MS)]
    assert order == ["c", "b", "a"]  # data > remote > extended with same base


def test_back_to_back_timing_equals_bit_durations() -> None:
    w = bus("a", "b")
    fs = [Frame(0x10 + i, bytes([i]) * (i % 9)) for i in range(10)]
    for f in fs:
        w.submit("a", f, 5 * US)
    ds = w.advance(10 * MS)
    t = 5 * US
    for d, f in zip(ds, fs, strict=True):
        assert d.t_start_ns == t
        assert d.t_end_ns == t + wire_bits(f) * 1000
        t = d.t_end_ns


def test_loser_retries_at_next_idle_and_late_frame_waits() -> None:
    w = bus("a", "b")
    w.submit("a", Frame(0x300, bytes(8)), 0)
    w.advance(10 * US)  # a's frame is on the wire
    w.submit("b", Frame(0x001, bytes(8)), 10 * US)  # higher priority, but too late
    ds = w.advance(MS)
    assert [d.sender for d in ds] == ["a", "b"]
    assert ds[1].t_start_ns == ds[0].t_end_ns


def test_lockstep_ticks_fit_capacity_none_lost_fifo_per_node() -> None:
    w = bus("a", "b", "c")
    sent: dict[str, list[Frame]] = {"a": [], "b": []}
    for i in range(100):
        node = "a" if i % 2 else "b"
        f = Frame(0x700 - i if node == "a" else 0x100 + i, bytes([i]) * 8)
        sent[node].append(f)
        assert w.submit(node, f, 0) is SubmitStatus.OK
    got: list[Delivery] = []
    for tick in range(1, 30):
        lo, hi = (tick - 1) * MS, tick * MS
        ds = w.advance(hi)
        # bus time spent inside this tick by what it delivered (a frame may have started
        # in the previous tick)
        assert sum(min(d.t_end_ns, hi) - max(d.t_start_ns, lo) for d in ds) <= MS
        assert all((tick - 1) * MS < d.t_end_ns <= tick * MS for d in ds)
        got += ds
    assert len(got) == 100
    for node, frames in sent.items():
        # FIFO per node
        assert [d.frame for d in got if d.sender == node] == [filled(f) for f in frames]
    assert [d.seq for d in got] == list(range(100))


def test_tick_size_does_not_change_the_wire() -> None:
    def scenario(step: int | None) -> list[tuple[int, int, int, str]]:
        w = bus("a", "b", seed=7)
        w.add_fault(FaultRule("corrupt", probability=0.3))
        w.add_fault(FaultRule("duplicate", probability=0.2, ids=frozenset({0x22})))
        for i in range(40):
            w.submit("a" if i % 3 else "b", Frame(0x20 + i % 4, bytes([i])), i * 50 * US)
        ds: list[Delivery] = []
        if step is None:
            ds = run_events(w, 10 * MS)
        else:
            for t in range(0, 10 * MS + 1, step):
                ds += w.advance(t)
        return [(d.seq, d.t_end_ns, d.frame.arbitration_id, d.to or "*") for d in ds]

    ref = scenario(None)
    assert ref == scenario(MS) == scenario(37 * US) == scenario(10 * MS)


def test_advance_started_gives_the_same_wire_as_each_frame_starts() -> None:
    """What a realtime arbiter publishes at each start of frame is what ``advance`` gives
    at each end: same deliveries, same order and seq, none later than its own start."""
    def faulty() -> WireModel:
        w = bus("a", "b", "c", seed=7)
        w.add_fault(FaultRule("corrupt", probability=0.3))
        w.add_fault(FaultRule("duplicate", probability=0.2, ids=frozenset({0x22})))
        w.add_fault(FaultRule("stuck_dominant", start_ns=4 * MS, end_ns=5 * MS))
        for i in range(60):
            w.submit("abc"[i % 3], Frame(0x20 + i % 4, bytes([i])), i * 110 * US)
        return w

    def key(d: Delivery) -> tuple[object, ...]:
        return (d.seq, d.t_start_ns, d.t_end_ns, d.sender, d.frame, d.to)

    ref = run_events(faulty(), 20 * MS)
    w = faulty()
    got: list[tuple[int, Delivery]] = []
    for _ in range(1_000_000):
        t = w.next_start_ns()
        if t is None or t > 20 * MS:
            break
        got += [(t + 1, d) for d in w.advance_started(t + 1)]
    got += [(20 * MS, d) for d in w.advance_started(20 * MS)]
    assert [key(d) for _, d in got] == [key(d) for d in ref]
    assert any(d.frame.is_error_frame for d in ref) and len(frames_only(ref)) > 60
    frames = [(t, d) for t, d in got if not d.frame.is_error_frame]
    assert all(t <= d.t_start_ns + 1 for t, d in frames), "out when it starts, not later"
    assert sum(t < d.t_end_ns for t, d in frames) == len(frames)


def test_next_event_ns() -> None:
    w = bus("a", "b")
    assert w.next_event_ns() is None
    f = Frame(0x10, b"\x01")
    w.submit("a", f, 100)
    assert w.next_event_ns() == 100 + wire_bits(f) * 1000
    assert w.advance(w.next_event_ns() or 0)[0].frame == filled(f)
    assert w.next_event_ns() is None


def test_advance_backwards_raises() -> None:
    w = bus("a")
    w.advance(10)
    with pytest.raises(ValueError, match="backwards"):
        w.advance(5)


def test_fd_frame_uses_data_bitrate() -> None:
    w = bus("a", "b", bitrate=500_000, data_bitrate=2_000_000)
    f = Frame(0x10, bytes(64), is_fd=True, bitrate_switch=True)
    w.submit("a", f, 0)
    (d,) = w.advance(S)
    from hil.vcan.bits import frame_bits

    fb = frame_bits(0x10, is_extended=False, is_remote=False, dlc=15, data=bytes(64),
                    is_fd=True, bitrate_switch=True)
    assert d.t_end_ns - d.t_start_ns == fb.nominal_bits * 2000 + fb.data_bits * 500
    assert d.frame.dlc == 64


def test_fd_length_rounds_up_and_pads() -> None:
    w = bus("a", "b")
    w.submit("a", Frame(0x10, b"\x01" * 10, is_fd=True), 0)
    (d,) = w.advance(S)
    assert d.frame.dlc == 12 and d.frame.data == b"\x01" * 10 + b"\x00\x00"


# -- rejection --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("frame", "status"),
    [
        (Frame(0x10, dlc=9), SubmitStatus.REJECTED_DLC),
        (Frame(0x10, bytes(9)), SubmitStatus.REJECTED_DATA_LENGTH),
        (Frame(0x10, bytes(3), dlc=2), SubmitStatus.REJECTED_DATA_LENGTH),
        (Frame(0x10, bytes(8), dlc=10, is_fd=True), SubmitStatus.REJECTED_DLC),
        (Frame(0x10, bitrate_switch=True), SubmitStatus.REJECTED_FD_FLAGS),
        (Frame(0x10, error_state_indicator=True), SubmitStatus.REJECTED_FD_FLAGS),
        (Frame(0x800), SubmitStatus.REJECTED_ID_RANGE),
        (Frame(-1), SubmitStatus.REJECTED_ID_RANGE),
        (Frame(1 << 29, is_extended=True), SubmitStatus.REJECTED_ID_RANGE),
        (Frame(0x10, is_remote=True, is_fd=True), SubmitStatus.REJECTED_REMOTE_FD),
        (Frame(0x10, b"\x01", is_remote=True), SubmitStatus.REJECTED_REMOTE_DATA),
        (Frame(0x10, is_error_frame=True), SubmitStatus.REJECTED_ERROR_FRAME),
        (Frame(0x10, "text"), SubmitStatus.REJECTED_MALFORMED),  # type: ignore[arg-type]
    ],
)
def test_malformed_frames_rejected_and_counted(frame: Frame, status: SubmitStatus) -> None:
    w = bus("a", "b")
    assert w.submit("a", frame, 0) is status
    assert w.submit("a", frame, 0) is status
    assert w.stats.rejected == {status.name: 2}
    assert w.advance(S) == []


def test_unknown_node_and_queue_limit() -> None:
    w = bus("a", tx_queue_limit=2)
    assert w.submit("ghost", Frame(1), 0) is SubmitStatus.REJECTED_UNKNOWN_NODE
    assert w.submit("a", Frame(1), 0) is SubmitStatus.OK
    assert w.submit("a", Frame(1), 0) is SubmitStatus.OK
    assert w.submit("a", Frame(1), 0) is SubmitStatus.REJECTED_QUEUE_FULL
    assert w.stats.rejected == {"REJECTED_UNKNOWN_NODE": 1, "REJECTED_QUEUE_FULL": 1}


def test_detach_drops_queue_but_frame_on_wire_completes() -> None:
    w = bus("a", "b")
    for i in range(5):
        w.submit("a", Frame(0x10 + i, bytes(8)), 0)
    w.advance(1)  # first frame started
    w.detach("a")
    ds = w.advance(S)
    assert [d.frame.arbitration_id for d in ds] == [0x10]
    assert w.stats.detach_dropped == 4
    with pytest.raises(KeyError):
        w.node_counters("a")


# -- errors and fault confinement on the wire -----------------------------------------------


def test_lone_node_goes_error_passive_never_bus_off() -> None:
    w = bus("solo")
    w.submit("solo", Frame(0x10, b"\x00"), 0)
    ds = w.advance(S)  # one second of retries: thousands of attempts
    assert w.node_counters("solo") == (NodeState.ERROR_PASSIVE, 128, 0)
    assert w.stats.failed_attempts > 1000
    assert frames_only(ds) == []
    warn, passive = ds
    assert warn.to == passive.to == "solo" and warn.sender == ""
    assert passive.frame.arbitration_id & C.CAN_ERR_CRTL
    assert passive.frame.data[1] == C.CAN_ERR_CRTL_TX_PASSIVE and passive.frame.data[6] == 128
    # a second node arrives: the frame is acknowledged and delivered
    w.attach("other")
    ds = w.advance(S + MS)
    (d,) = frames_only(ds)
    assert d.frame.arbitration_id == 0x10 and w.node_counters("solo")[1] == 127
    (ev,) = [e for e in ds if e.frame.is_error_frame]  # TEC 127: back to error-active
    assert ev.to == "solo" and ev.frame.data[1] == C.CAN_ERR_CRTL_TX_WARNING


def test_lone_node_attempt_period() -> None:
    # Active: frame to the ACK slot, then 6 flag + 8 delimiter + 3 intermission bits.
    w = bus("solo", berr_reporting=True)
    f = Frame(0x10, b"\x00")
    w.submit("solo", f, 0)
    ds = w.advance(5 * MS)
    berr = [d for d in ds if d.frame.arbitration_id & C.CAN_ERR_BUSERROR]
    assert berr[0].frame.arbitration_id & C.CAN_ERR_ACK
    assert berr[0].t_end_ns == (wire_bits(f) - 11 + 17) * 1000
    assert berr[1].t_start_ns == berr[0].t_end_ns
    # Passive: plus 8 bits of suspend transmission.
    late = berr[-1].t_end_ns - berr[-2].t_end_ns
    assert late == (wire_bits(f) - 11 + 17 + 8) * 1000


def test_corrupt_destroys_then_retransmits() -> None:
    w = bus("a", "b")
    w.add_fault(FaultRule("corrupt", ids=frozenset({0x42}), end_ns=100 * US))
    w.submit("a", Frame(0x42, b"\x99"), 0)
    ds = frames_only(w.advance(MS))
    assert len(ds) == 1 and ds[0].t_start_ns >= 100 * US  # first attempt after the window
    # each corrupted attempt: TEC + 8 (sender), REC + 1 (receiver); success: - 1 each
    n = w.stats.failed_attempts
    assert n >= 1
    assert w.node_counters("a") == (NodeState.ERROR_ACTIVE, 8 * n - 1, 0)
    assert w.node_counters("b")[2] == n - 1
    assert [e["kind"] for e in w.fault_log] == ["corrupt"] * n


def test_corrupt_forever_drives_sender_bus_off_then_recovers() -> None:
    w = bus("a", "b")
    w.add_fault(FaultRule("corrupt", node="a", end_ns=50 * MS))
    w.submit("a", Frame(0x42, b"\x99"), 0)
    ds = w.advance(100 * MS)
    assert w.stats.failed_attempts >= 32
    kinds = [d.frame.arbitration_id for d in ds if d.to == "a" and d.frame.is_error_frame]
    assert any(k & C.CAN_ERR_BUSOFF for k in kinds)
    assert any(k & C.CAN_ERR_RESTARTED for k in kinds)
    assert frames_only(ds)[-1].frame.arbitration_id == 0x42  # delivered after the window


def test_drop_hides_frame_from_receivers_sender_told_ok() -> None:
    w = bus("a", "b", "c")
    w.add_fault(FaultRule("drop", ids=frozenset({0x5})))
    w.submit("a", Frame(0x5, b"\x01"), 0)
    w.submit("a", Frame(0x6, b"\x02"), 0)
    ds = w.advance(MS)
    assert [(d.frame.arbitration_id, d.to) for d in ds] == [(0x5, "a"), (0x6, None)]
    assert w.fault_log == [{"t_ns": 0, "kind": "drop", "node": "a", "arbitration_id": 5}]
    assert w.stats.frames_dropped == 1


def test_delay_holds_frame_before_arbitration() -> None:
    w = bus("a", "b")
    w.add_fault(FaultRule("delay", node="a", delay_ns=3 * MS))
    w.submit("a", Frame(0x1, b"\x01"), 0)
    w.submit("b", Frame(0x7, b"\x02"), 0)
    ds = w.advance(10 * MS)
    assert [d.sender for d in ds] == ["b", "a"]
    assert ds[1].t_start_ns == 3 * MS
    assert [e["kind"] for e in w.fault_log] == ["delay"]


def test_duplicate_receivers_get_it_twice() -> None:
    w = bus("a", "b", "c")
    w.add_fault(FaultRule("duplicate", ids=frozenset({0x9})))
    f = Frame(0x9, b"\x05")
    w.submit("a", f, 0)
    ds = w.advance(MS)
    seen = {n: [d for d in ds if d.to in (n, None)] for n in "abc"}
    assert len(seen["b"]) == len(seen["c"]) == 2
    assert len(seen["a"]) == 1  # the sender's echo once, for the retransmission
    first, second = seen["b"]
    assert first.t_end_ns == (wire_bits(f) - 4) * 1000  # accepted at the 6th EOF bit
    assert second.t_start_ns == (wire_bits(f) - 3 + 17) * 1000
    assert w.node_counters("a") == (NodeState.ERROR_ACTIVE, 7, 0)  # + 8 then - 1
    assert [e["kind"] for e in w.fault_log] == ["duplicate"]


def test_babble_starves_lower_priority() -> None:
    w = bus("a", "b")
    w.add_fault(FaultRule("babble", node="rogue", babble_id=0x000, babble_data=bytes(8),
                          start_ns=1 * MS, end_ns=11 * MS))
    for i in range(50):
        w.submit("a", Frame(0x100, bytes([i])), i * 200 * US)
    ds = w.advance(30 * MS)
    inside = [d for d in ds if 1 * MS + 200 * US < d.t_end_ns <= 11 * MS]
    assert inside and all(d.sender == "rogue" for d in inside)
    assert len([d for d in ds if d.sender == "a"]) == 50  # nothing lost, only late
    assert [e["kind"] for e in w.fault_log] == ["babble"]


def test_stuck_dominant_all_bus_off_then_recovery() -> None:
    w = bus("a", "b", "c")
    w.add_fault(FaultRule("stuck_dominant", start_ns=1 * MS, end_ns=2 * MS))
    got: list[Delivery] = []
    for k in range(100):
        t = k * 100 * US
        for n in "abc":
            w.submit(n, Frame(0x100 + ord(n), b"\x11"), t)
        got += w.advance(t + 100 * US)
        if t == 1_500_000:
            assert all(w.node_counters(n)[0] is NodeState.BUS_OFF for n in "abc")
    assert all(w.node_counters(n)[0] is NodeState.ERROR_ACTIVE for n in "abc")
    # no frame ends inside the window; traffic resumes after end + 11 + 128 x 11 bits
    resume = 2 * MS + (11 + 128 * 11) * 1000
    ends = [d.t_end_ns for d in frames_only(got)]
    assert not [t for t in ends if 1 * MS < t <= resume]
    assert any(t > resume for t in ends)
    restarted = [d for d in got
                 if d.frame.is_error_frame and d.frame.arbitration_id & C.CAN_ERR_RESTARTED]
    assert sorted(d.to or "" for d in restarted) == ["a", "b", "c"]
    assert all(d.t_end_ns == 2 * MS + 128 * 11 * 1000 for d in restarted)
    assert w.fault_log[0]["kind"] == "stuck_dominant"


def test_the_arbiter_stops_at_its_horizon_when_a_stuck_window_starts_there() -> None:
    """A stuck window starting exactly at the horizon is an event at the horizon that
    advancing to it does not act on: the arbiter's loop spun on it for ever (a bench run
    with a stuck-dominant fault at a whole second froze). It must stop there, and go on
    through the window once the horizon moves."""
    from hil.vcan.arbiter import run_wire

    w = bus("a", "b")
    w.add_fault(FaultRule("stuck_dominant", start_ns=10 * MS, end_ns=12 * MS))
    w.submit("a", Frame(0x100, b"\x11"), 9 * MS)
    out: list[Delivery] = []
    assert w.next_event_ns() is not None
    assert run_wire(w, 10 * MS, 1 * MS, out, lambda got: False) is False
    assert w.now_ns == 10 * MS and w.next_event_ns() == 10 * MS
    assert [d.sender for d in frames_only(out)] == ["a"]  # sent before the window
    w.submit("a", Frame(0x101, b"\x22"), 10 * MS)
    assert run_wire(w, 11 * MS, 1 * MS, out, lambda got: False) is False
    assert w.node_counters("a")[0] is NodeState.BUS_OFF
    assert [d.frame.arbitration_id for d in frames_only(out)] == [0x100]  # none in the window


def test_transceiver_off_neither_sends_nor_receives() -> None:
    w = bus("a", "b", "c")
    w.add_fault(FaultRule("transceiver_off", node="c", start_ns=0, end_ns=5 * MS))
    w.submit("a", Frame(0x1, b"\x01"), 0)
    w.submit("c", Frame(0x2, b"\x02"), 0)
    ds = w.advance(10 * MS)
    first = [d for d in ds if d.frame.arbitration_id == 0x1]
    assert sorted(d.to or "*" for d in first) == ["a", "b"]  # not c
    (late,) = [d for d in ds if d.frame.arbitration_id == 0x2]
    assert late.t_start_ns == 5 * MS and late.to is None
    assert [e["kind"] for e in w.fault_log] == ["transceiver_off"]


def test_fault_rule_validation() -> None:
    with pytest.raises(ValueError, match="kind 'melt'"):
        FaultRule("melt")
    with pytest.raises(ValueError, match="probability"):
        FaultRule("drop", probability=1.5)
    with pytest.raises(ValueError, match="end_ns"):
        FaultRule("drop", start_ns=10, end_ns=5)
    with pytest.raises(ValueError, match="needs node"):
        FaultRule("babble")
    with pytest.raises(ValueError, match="delay_ns"):
        FaultRule("delay", delay_ns=-1)
    assert FaultRule("drop", ids={1, 2}).ids == frozenset({1, 2})  # type: ignore[arg-type]


def test_determinism_with_seed() -> None:
    def run(seed: int) -> list[tuple[int, int, str | None]]:
        w = bus("a", "b", seed=seed)
        w.add_fault(FaultRule("drop", probability=0.5))
        w.add_fault(FaultRule("delay", probability=0.5, delay_ns=300 * US))
        for i in range(200):
            w.submit("a", Frame(i % 0x7FF, bytes([i % 256])), i * 150 * US)
        return [(d.t_end_ns, d.frame.arbitration_id, d.to) for d in w.advance(S)]

    assert run(1) == run(1)
    assert run(1) != run(2)


def test_the_load_history_stays_bounded_and_keeps_the_runs_figures() -> None:
    # A soak found one dict entry per second per bus: 2.6 M entries a month.
    from hil.vcan.wire_model import LOAD_SECONDS_KEPT

    w = bus("a", "b")
    n = LOAD_SECONDS_KEPT + 200
    for k in range(n):
        w.submit("a", Frame(0x100, b"\x01" * (8 if k == 3 else 1)), k * S)
        w.advance(k * S + 500 * MS)
    loads = w.stats.load_per_second()
    assert len(loads) == LOAD_SECONDS_KEPT and loads[-1][0] == n - 1
    assert w.stats.seconds() == n
    big = wire_bits(Frame(0x100, b"\x01" * 8)) * 1000 / 1e9  # second 3, long gone
    assert w.stats.max_load() == pytest.approx(big)


def test_load_per_second_matches_bits_over_bitrate() -> None:
    w = bus("a", "b", bitrate=250_000)
    frames = [Frame(0x100 + i % 50, bytes([i % 256]) * (i % 9)) for i in range(1000)]
    for i, f in enumerate(frames):
        w.submit("a", f, i * MS)  # one per ms: all inside second 0 and 1
    w.advance(3 * S)
    bits = [wire_bits(f) for f in frames]
    load = dict(w.stats.load_per_second())
    assert load[0] == pytest.approx(sum(bits) / 250_000, rel=1e-3)
    assert w.stats.bits_busy == sum(bits)
    assert w.stats.frames_delivered == 1000
