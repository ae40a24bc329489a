"""Code shape: no function in product code (modfl/) runs over 60 lines, but for the few named below, each with why.

A function's length counts from its `def` line to the last line of its body (the docstring included, decorators not).
Methods and nested functions are named by their dotted path (`Class.method`, `outer.inner`). The allow-list cannot go
stale: an entry whose function is gone or back within the limit fails too, so it is removed when its reason ends.
"""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "modfl"
MAX_LINES = 60

# "path:function" -> why it may stay over MAX_LINES (none today: keep it that way)
ALLOWED: dict[str, str] = {}


def _walk(node: ast.AST, prefix: str):
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
            name = prefix + child.name
            yield name, child.end_lineno - child.lineno + 1
            yield from _walk(child, name + ".")
        elif isinstance(child, ast.ClassDef):
            yield from _walk(child, prefix + child.name + ".")
        else:
            yield from _walk(child, prefix)


def function_lengths() -> dict[str, int]:
    """{"modfl/...py:qualified.name": lines} of every function under modfl/ (the longest where a name repeats)."""
    lengths: dict[str, int] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(REPO).as_posix()
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=rel)
        for name, n in _walk(tree, ""):
            key = f"{rel}:{name}"
            lengths[key] = max(n, lengths.get(key, 0))
    return lengths


def test_the_scan_sees_the_package():
    lengths = function_lengths()
    assert "modfl/core/plan.py:plan_phase" in lengths
    assert "modfl/core/federation.py:Federation._run_phase" in lengths


def test_no_function_is_over_60_lines():
    long = {k: n for k, n in function_lengths().items() if n > MAX_LINES and k not in ALLOWED}
    assert not long, (f"functions over {MAX_LINES} lines (split them into named helpers, or add them to ALLOWED in "
                      f"{Path(__file__).name} with a reason): "
                      + ", ".join(f"{k} ({n})" for k, n in sorted(long.items(), key=lambda kv: -kv[1])))


def test_the_allow_list_is_current():
    lengths = function_lengths()
    gone = sorted(k for k in ALLOWED if k not in lengths)
    short = sorted(f"{k} ({lengths[k]})" for k in ALLOWED if k in lengths and lengths[k] <= MAX_LINES)
    assert not gone, f"allow-listed functions that no longer exist (remove them from ALLOWED): {', '.join(gone)}"
    assert not short, f"allow-listed functions now within {MAX_LINES} lines (remove them from ALLOWED): {', '.join(short)}"
    assert all(isinstance(why, str) and why.strip() for why in ALLOWED.values()), "every allow-list entry needs a reason"
