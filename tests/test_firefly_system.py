"""The firefly link with every process real: three sails talk by LED flashes on the bench.

``hil run scenarios/firefly.toml``: each sail's flight software sends its messages as
LED_Sequence frames, its LED array plays them on its own clock, the world renders them into
the other sails' sun-sensor flash frames, and their flight software decodes them. Checked
from the candump logs alone, each side against the other:

- what was sent: every LED_Sequence decoded here from the symbols on the bus (preamble,
  sync, destuffing and CRC-16 written from the firefly docstring's layout, not the
  kernel's code), its source the sending sail's id; aborts are the LED_Cmd OFFs;
- what was received: each receiver's FSW_Link (RxMessages with the last source, type and
  sequence) against the transmissions that ended just before, and every counter against
  the other side's;
- that the LED array played what it was given (LED_Status PulseCount = the lit runs);
- that a repeat of the run's first 40 s gives the same bytes.

Marked ``system``: each run starts an arbiter, a world, 12 devices and 3 flight programs.
"""

from __future__ import annotations

import binascii
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

pytestmark = pytest.mark.system
ROOT = Path(__file__).resolve().parent.parent
SCENARIO = str(ROOT / "scenarios" / "firefly.toml")


def _load_dbc() -> cantools.database.can.Database:
    db = cantools.database.load_file(str(ROOT / "devices" / "ants_sail.dbc"))
    assert isinstance(db, cantools.database.can.Database)
    return db


DB = _load_dbc()
SAILS = ("rear", "out", "front")
NODE = {name: i + 1 for i, name in enumerate(SAILS)}  # the bench's firefly ids
DURATION_S = 200.0
SYMBOL_S = 0.3  # 3 frames of 100 ms
PREAMBLE = "101010101010"
SYNC = "1111100110101"
BROADCAST = 255


def _run(out: Path, *overrides: str) -> None:
    sets = [a for o in overrides for a in ("--set", o)]
    subprocess.run([sys.executable, "-m", "hil", "run", SCENARIO, "--no-report", "--out",
                    str(out), *sets], check=True, timeout=900, stdin=subprocess.DEVNULL,
                   capture_output=True)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("firefly") / "full"
    _run(out)
    return out


def frames(run: Path, sail: str) -> Iterator[tuple[float, int, dict[str, Any], bytes]]:
    for m in can.LogReader(str(run / "can" / f"{sail}.log")):
        if m.arbitration_id in (0x550, 0x0D0, 0x411, 0x450):
            data = bytes(m.data)
            head = data[:8] + bytes(40) if m.arbitration_id == 0x550 else data
            sig = DB.decode_message(m.arbitration_id, head, decode_choices=False)
            assert isinstance(sig, dict)
            yield m.timestamp, m.arbitration_id, sig, data


@dataclass
class Tx:
    """One transmission as the bus shows it."""

    sail: str
    t_s: float
    symbols: str
    lit_runs: int
    src: int = -1
    dst: int = -1
    kind: int = -1
    seq: int = -1
    aborted_s: float | None = None

    @property
    def end_s(self) -> float:
        return self.t_s + SYMBOL_S * len(self.symbols)


def decode(symbols: str) -> tuple[int, int, int, int, bytes] | None:
    """src, dst, type, seq, payload of a symbol stream, or None."""
    body = symbols.lstrip("0")
    if not body.startswith(PREAMBLE + SYNC):
        return None
    bits, run_bit, run = [], "", 0
    for s in body[len(PREAMBLE + SYNC):-1]:  # the last symbol is the final "1"
        if run == 4:  # a stuff bit, the complement of the run before it
            if s == run_bit:
                return None
            run_bit, run = s, 1
            continue
        bits.append(s)
        run = run + 1 if s == run_bit else 1
        run_bit = s
    raw = bytes(int("".join(bits[i:i + 8]), 2) for i in range(0, len(bits) - 7, 8))
    n = raw[2] & 0x0F
    if len(raw) != 3 + n + 2 or binascii.crc_hqx(raw[:-2], 0xFFFF) != int.from_bytes(
            raw[-2:], "big"):
        return None
    return raw[0], raw[1], raw[2] >> 6, (raw[2] >> 4) & 3, raw[3:3 + n]


def transmissions(run: Path, sail: str) -> tuple[list[Tx], list[dict[str, Any]], int]:
    """The sail's transmissions, its FSW_Link reports (with their time) and its LED's last
    PulseCount."""
    txs: list[Tx] = []
    links: list[dict[str, Any]] = []
    pulses = 0
    for t, fid, sig, data in frames(run, sail):
        if fid == 0x550:
            assert sig["SymbolPeriod_us"] == 300_000 and 1 <= sig["NSymbols"] <= 320
            word = int.from_bytes(data[8:48], "little")
            chunk = "".join(str((word >> k) & 1) for k in range(int(sig["NSymbols"])))
            if sig["Append"] == 0:
                txs.append(Tx(sail, t, chunk, 0))
            else:
                txs[-1].symbols += chunk
            txs[-1].lit_runs = len([r for r in txs[-1].symbols.split("0") if r])
        elif fid == 0x0D0 and sig["Mode"] == 0:
            assert txs and t < txs[-1].end_s and txs[-1].aborted_s is None
            txs[-1].aborted_s = t
        elif fid == 0x411:
            links.append({"t": t, **sig})
        elif fid == 0x450:
            pulses = int(sig["PulseCount"])
    for tx in txs:
        got = decode(tx.symbols)
        assert got is not None, (sail, tx.t_s, tx.symbols)
        tx.src, tx.dst, tx.kind, tx.seq, _ = got
    return txs, links, pulses


def receptions(links: list[dict[str, Any]]) -> list[tuple[float, int, int, int]]:
    """(time, source, type, seq) of each message a sail's FSW_Link reports received."""
    out, last = [], 0
    for r in links:
        n = int(r["RxMessages"]) - last
        assert n in (0, 1), r  # messages last 20 s or more: one a second at most here
        if n:
            out.append((r["t"], int(r["LastSource"]), int(r["LastType"]), int(r["LastSeq"])))
        last = int(r["RxMessages"])
    return out


def test_sails_talk_by_firefly_and_both_sides_agree(run_dir: Path) -> None:
    txs, links, pulses = {}, {}, {}
    for s in SAILS:
        txs[s], links[s], pulses[s] = transmissions(run_dir, s)
    end_s = max(r["t"] for s in SAILS for r in links[s])
    assert end_s > DURATION_S - 2
    rx = {s: receptions(links[s]) for s in SAILS}
    # A message is decoded once its CRC's last symbol has been seen: the tail symbol and
    # up to a stuff bit before its light ends, and reported at the beacon after the
    # record (a world frame's records come at the next one), so from 1 s before its end
    # to 2.5 s after. Those that end by 2.5 s before the last report must be in it.
    early_s, late_s = 1.0, 2.5
    meant: dict[str, list[Tx]] = {s: [] for s in SAILS}
    for s in SAILS:
        assert txs[s], f"{s} never transmitted"
        for tx in txs[s]:
            assert tx.src == NODE[s]  # its own id in every frame it sends
            assert tx.symbols[0] == "0"  # the dark lead (FireflyConfig.lead_symbols)
            if tx.aborted_s is None:
                for r in SAILS:
                    if r != s and tx.dst in (BROADCAST, NODE[r]):
                        meant[r].append(tx)
        # The sender's own counts are what its bus shows.
        done = [t for t in txs[s] if t.aborted_s is None and t.end_s <= end_s]
        final = links[s][-1]
        assert final["TxCompleted"] == len(done), s
        assert final["TxAborted"] == sum(t.aborted_s is not None for t in txs[s]), s
        # The LED array accepted and played every sequence: one pulse per lit run.
        assert pulses[s] == sum(t.lit_runs for t in txs[s]), s
    for r in SAILS:
        # Each message meant for r (to it, or broadcast) and not aborted was received once,
        # from the right source with its type and sequence, and nothing else was.
        got = rx[r]
        want = sorted(meant[r], key=lambda tx: tx.end_s)
        want = [tx for tx in want if tx.end_s - early_s <= end_s]
        must = [tx for tx in want if tx.end_s + late_s <= end_s]
        assert len(must) <= len(got) <= len(want), (r, got, [w.end_s for w in want])
        for (t, src, kind, seq), tx in zip(got, want, strict=False):
            assert (src, kind, seq) == (tx.src, tx.kind, tx.seq), (r, t, tx)
            assert tx.end_s - early_s <= t <= tx.end_s + late_s, (r, t, tx.end_s)
        final = links[r][-1]
        assert final["ChecksumFailures"] == 0 and final["FramingErrors"] == 0, r
        assert final["Neighbours"] == len({src for _, src, _, _ in got}) == 2, r
    # Every sail got a message through, and rear's service request was answered.
    assert all(any(t.aborted_s is None for t in txs[s]) for s in SAILS)
    assert any(tx.kind == 1 and tx.dst == NODE["out"] for tx in meant["out"])
    assert any(src == NODE["out"] and kind == 2 for _, src, kind, _ in rx["rear"])


def test_a_repeat_gives_the_same_bytes(run_dir: Path, tmp_path: Path) -> None:
    # The whole run takes a minute; the first 40 s (the first hello, sent and received)
    # repeated must give the same bytes up to its last second.
    short = tmp_path / "short"
    _run(short, "run.duration_s=40")

    def upto(path: Path, t_max: float) -> list[str]:
        lines = path.read_text().splitlines()
        if path.suffix == ".log":
            return [ln for ln in lines if float(ln[1:ln.index(")")]) < t_max]
        head, *rows = lines
        return [head] + [r for r in rows if int(r.split(",", 1)[0]) < t_max * 1e9]

    for name in ("telemetry.csv", *(f"can/{s}.log" for s in SAILS)):
        a, b = upto(run_dir / name, 39.0), upto(short / name, 39.0)
        assert len(a) > 100 and a == b, name
    rx = receptions([{"t": t, **sig} for t, fid, sig, _ in frames(short, "rear")
                     if fid == 0x411])
    assert rx, "the first hello should reach rear within 40 s"
