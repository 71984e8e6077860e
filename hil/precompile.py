"""Compile the bench's numba kernels into their disk cache: ``python -m hil.precompile``.

Every render and on-board kernel is ``njit(cache=True)``; on a fresh install the first run
compiles each one the first time it is used, and a kernel first used in the middle of a
lockstep run (a flash frame's detection, a read-only frame's specialisation) can hold the
world past its frame deadline, so that the run no longer repeats byte for byte. The devices
and the world warm up what they can at start-up; this runs short real scenarios once, at
setup (scripts/setup.sh), so that every path — world renders, devices' processing of the
frames as the wire delivers them — is compiled before anyone's first run.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# scenario, seconds: each path its kernels (flashes and LEDs, the stereo rig, the shutters)
RUNS = (("firefly.toml", 12), ("stereo-ranging.toml", 4), ("bulk-link.toml", 152))


def main(argv: list[str] | None = None) -> int:
    """Run the short scenarios of :data:`RUNS`; 0 once every one has run, 1 if one failed."""
    argparse.ArgumentParser(
        prog="python -m hil.precompile",
        description="compile the bench's numba kernels into their disk cache (setup runs "
                    "it; about a minute)").parse_args(argv)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="hil-precompile-") as tmp:
        for name, seconds in RUNS:
            print(f"hil.precompile: {name} ({seconds} sim s)", file=sys.stderr, flush=True)
            r = subprocess.run([sys.executable, "-m", "hil", "run", str(ROOT / "scenarios" / name),
                                "--no-report", "--set", f"run.duration_s={seconds}",
                                "--out", str(Path(tmp) / name)],
                               stdin=subprocess.DEVNULL, capture_output=True, text=True,
                               timeout=900)
            if r.returncode != 0:
                print(f"hil.precompile: {name} failed (exit {r.returncode}):\n{r.stderr}",
                      file=sys.stderr)
                return 1
    print(f"hil.precompile: kernels compiled and cached in {time.monotonic() - t0:.0f} s",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
