"""The smallest flight software of your own that the bench keeps running: written from
``devices/ICD.md`` and the DBC alone, with nothing imported from this project.

It keeps every device OPERATIONAL and the attitude held:

* it takes only the frames the DBC addresses to FSW (acceptance filters: in lockstep a node
  owes the bus an answer for every frame it takes);
* it checks each one by the ICD's receiver rules (DLC, CRC-8, Counter) and counts refusals;
* on each time beacon (CLK_TimeSync + CLK_TimeFollowUp) it sends its FSW_Heartbeat, without
  which the devices go SAFE after 3 s;
* on each complete sun record (SUN_SunAngles + SUN_SunIrradiance) it commands the cycle's
  turning, NONE, without which the actuator goes SAFE after 3 cycles.

What it leaves out, to stay small: it never asks the sun sensor for flash frames (their
SUN_Flash frames share one Counter per record, so the ICD keys them by Counter and
FlashIndex, a rule this program lacks); a sun record that does not come gets no NONE of
its own (after 3 such cycles the actuator goes SAFE, as the ICD says); it turns nothing.

Run it in a scenario with ``[sail.fsw] command = ["python", "examples/own_fsw.py"]``: the
bench appends the path of a JSON config whose ``bus`` entry holds the ``can.Bus`` arguments
and whose ``dbc`` entry the DBC's path. It stops on SIGTERM (the bench's stop) and prints
one JSON line of what it counted, which lands in the run's ``logs/<sail>-fsw.log``.
"""

from __future__ import annotations

import json
import signal
import sys
from collections import Counter
from typing import Any

import can
import cantools

E2E_BELOW = 0x500  # ids with Crc and Counter (NMT, TIME, EMCY, COMMAND, DATA, STATUS)
OPERATIONAL = 1


def crc8(data: bytes) -> int:
    """CRC-8/SAE-J1850, as ICD.md gives it."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def frame_crc(ident: int, payload: bytes) -> int:
    return crc8(bytes([ident & 0xFF, ident >> 8]) + payload[1:])


class OwnFsw:
    def __init__(self, config: dict[str, Any]) -> None:
        db = cantools.database.load_file(config["dbc"])
        assert isinstance(db, cantools.database.can.Database), "a CAN DBC"
        self.db = db
        mine = [m for m in self.db.messages if "FSW" in m.receivers]
        self.bus = can.Bus(**config["bus"], can_filters=[
            {"can_id": m.frame_id, "can_mask": 0x7FF, "extended": False} for m in mine])
        self.dlc = {m.frame_id: m.length for m in mine}
        self.last_counter: dict[int, int] = {}
        self.tx_counter: Counter[int] = Counter()
        self.seen: Counter[str] = Counter()
        self.refused = 0
        self.lost = 0
        self.sync: tuple[int, int] | None = None  # (Counter, Seconds) of the last beacon
        self.first_ns: int | None = None
        self.angles_counter: int | None = None
        self.stop = False

    def accept(self, msg: can.Message) -> bool:
        """The ICD's receiver rules for one frame."""
        ident, data = msg.arbitration_id, bytes(msg.data)
        if len(data) != self.dlc.get(ident):
            self.refused += 1
            return False
        if ident >= E2E_BELOW:
            return True  # heartbeats carry a Counter only, not checked here; bulk, neither
        if data[0] != frame_crc(ident, data):
            self.refused += 1
            return False
        counter, last = data[1] & 0x0F, self.last_counter.get(ident)
        if counter == last:
            self.refused += 1  # a repeat: a stale sender
            return False
        if last is not None and (counter - last) % 16 > 1:
            self.lost += 1
        self.last_counter[ident] = counter
        return True

    def send(self, name: str, **signals: int) -> None:
        m = self.db.get_message_by_name(name)
        counter = self.tx_counter[m.frame_id] % 16
        self.tx_counter[m.frame_id] += 1
        data = bytearray(m.encode({"Crc": 0, "Counter": counter, **signals}
                                  if m.frame_id < E2E_BELOW else
                                  {"Counter": counter, **signals}))
        if m.frame_id < E2E_BELOW:
            data[0] = frame_crc(m.frame_id, bytes(data))
        self.bus.send(can.Message(arbitration_id=m.frame_id, data=data,
                                  is_extended_id=False))

    def on_frame(self, msg: can.Message) -> None:
        m = self.db.get_message_by_frame_id(msg.arbitration_id)
        self.seen[m.name] += 1
        raw = m.decode(bytes(msg.data), decode_choices=False, scaling=False)
        assert isinstance(raw, dict)
        s = {k: v for k, v in raw.items() if isinstance(v, int)}  # raw: all integers
        if m.name == "CLK_TimeSync":
            self.sync = (s["Counter"], s["Seconds"])
        elif m.name == "CLK_TimeFollowUp" and self.sync and self.sync[0] == s["Counter"]:
            sail_ns = self.sync[1] * 1_000_000_000 + s["Nanoseconds"]
            self.first_ns = sail_ns if self.first_ns is None else self.first_ns
            self.sync = None
            self.send("FSW_Heartbeat", NodeId=1, State=OPERATIONAL,
                      Uptime_s=(sail_ns - self.first_ns) // 1_000_000_000,
                      CanTec=0, E2eErrorCount=min(self.refused, 255))
        elif m.name == "SUN_SunAngles":
            self.angles_counter = s["Counter"]
        elif m.name == "SUN_SunIrradiance" and self.angles_counter == s["Counter"]:
            self.angles_counter = None
            self.seen["sun records"] += 1
            self.send("ACT_TurnCmd", Turn=0, Step_deg=0)  # NONE: hold the attitude

    def run(self) -> None:
        while not self.stop:
            msg = self.bus.recv(timeout=0.5)
            if msg is not None and not msg.is_error_frame and self.accept(msg):
                self.on_frame(msg)
        self.bus.shutdown()
        print(json.dumps({"seen": dict(self.seen), "refused": self.refused,
                          "lost": self.lost, "sent": sum(self.tx_counter.values())}),
              flush=True)


def main() -> None:
    with open(sys.argv[-1]) as f:
        fsw = OwnFsw(json.load(f))

    def on_term(*_: object) -> None:
        fsw.stop = True

    signal.signal(signal.SIGTERM, on_term)
    fsw.run()


if __name__ == "__main__":
    main()
