"""The README's pytest examples, run as they are written there: docs that match the code.

Each ```python block of README.md that defines a ``test_…(hil_bench)`` function is compiled
from the README's own text and called with this suite's ``hil_bench`` fixture, from the
repository's root (the README's scenario paths are relative to it).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"


def _examples() -> dict[str, str]:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    return {m.group(1): code for code in blocks
            if (m := re.search(r"^def (test_\w+)\(hil_bench\)", code, flags=re.M))}


def test_the_readme_has_its_pytest_examples() -> None:
    assert len(_examples()) == 2  # the fault-injection one and the plugin's own


@pytest.mark.system
@pytest.mark.parametrize("name", sorted(_examples()))
def test_a_readme_example_passes(name: str, hil_bench: Any,
                                 monkeypatch: pytest.MonkeyPatch) -> None:
    namespace: dict[str, Any] = {}
    exec(compile(_examples()[name], f"README.md:{name}", "exec"), namespace)
    monkeypatch.chdir(ROOT)
    namespace[name](hil_bench)
