"""The ``hil`` command line refuses a bad option, value, path or configuration with status 2
and one line saying what is wrong and what is expected, never a traceback.

Each case runs ``python -m hil`` as a user types it; none of them gets as far as starting
a process of the bench (the errors come before), so nothing here needs reaping but the
``hil`` process itself, which ``subprocess.run`` waits for (its timeout kills it).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SINGLE = str(ROOT / "scenarios" / "single-sail.toml")
GUARD_S = 120.0  # turns a hang into a failure


def hil(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """``python -m hil ARGS`` to completion, its output as text."""
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=ROOT, env=env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=GUARD_S)


def assert_usage_error(out: subprocess.CompletedProcess[str], *words: str) -> str:
    """Status 2, no traceback, and the last line of stderr holding ``words``; that line."""
    assert out.returncode == 2, (out.returncode, out.stderr)
    assert "Traceback" not in out.stderr, out.stderr
    last = out.stderr.strip().splitlines()[-1]
    for w in words:
        assert w in last, (w, out.stderr)
    return last


def test_a_misspelt_option_gets_the_subcommands_usage_not_the_top_levels() -> None:
    out = hil("run", SINGLE, "--sett", "run.duration_s=30")
    assert_usage_error(out, "hil run: error: unrecognized arguments: --sett run.duration_s=30")
    assert out.stderr.startswith("usage: hil run "), out.stderr
    out = hil("replay", "nowhere", "--bogus")
    assert_usage_error(out, "hil replay: error: unrecognized arguments: --bogus")
    assert out.stderr.startswith("usage: hil replay "), out.stderr
    # before any subcommand it is the top level's
    out = hil("--bogus")
    assert_usage_error(out, "hil: error: unrecognized arguments: --bogus")
