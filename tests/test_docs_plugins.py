"""The runnable examples of docs/plugins.md ("What an author must know") execute as written."""

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"


def _blocks() -> list[str]:
    text = DOC.read_text(encoding="utf-8")
    return re.findall(r"<!-- runs in tests -->\s*```python\n(.*?)```", text, flags=re.S)


def test_the_guide_has_runnable_examples():
    assert len(_blocks()) >= 5


def test_every_runnable_example_executes_in_order():
    namespace: dict = {"__name__": "docs_plugins_example"}
    for i, code in enumerate(_blocks()):
        exec(compile(code, f"{DOC.name} example {i + 1}", "exec"), namespace)
