"""The README's Python example runs as written (each ```python block of its ``## Python``
section, in order, in one namespace)."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    """The ```python blocks of README.md's ``## Python`` section."""
    text = README.read_text(encoding="utf-8")
    start = text.index("\n## Python\n")
    end = text.find("\n## ", start + 1)
    section = text[start : end if end >= 0 else len(text)]
    return re.findall(r"^```python\n(.*?)^```$", section, flags=re.S | re.M)


def test_the_readme_python_example_runs():
    blocks = _python_blocks()
    assert blocks, "README.md's ## Python section has no ```python block"
    scope: dict = {"__name__": "__readme__"}
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        for i, code in enumerate(blocks):
            exec(compile(code, f"README.md (python block {i + 1})", "exec"), scope)
    printed = buf.getvalue().splitlines()
    # The single push recovers; the batch prints a line per impulse, the smallest recovered.
    assert re.fullmatch(r"recovered True, margin \+\d\.\d{3}", printed[0]), printed
    assert len(printed) == 5 and "10 N s: recovered True" in printed[1], printed
