"""A plugin that fails to load is listed by `modfl plugins` with its error and breaks nothing else.

The broken distribution is never installed: a `*.dist-info` folder with an `entry_points.txt` in a temporary directory
on PYTHONPATH is all importlib.metadata needs to find it, so the test leaves the environment untouched.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def broken_path(tmp_path):
    info = tmp_path / "modfl_brokenplug-0.0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: modfl-brokenplug\nVersion: 0.0.1\n")
    (info / "entry_points.txt").write_text(
        "[modfl.strategies]\n"
        "needsdep = brokenplug_needsdep:PLUGIN\n"
        "wrongtype = brokenplug_wrongtype:PLUGIN\n"
        "misnamed = brokenplug_misnamed:PLUGIN\n"
        "typo = brokenplug_typo:PLUGIN\n"
        "exits = brokenplug_exits:PLUGIN\n"
        "chatty = brokenplug_chatty:PLUGIN\n"
        "[modfl.models]\n"
        "ghost = brokenplug_not_there:PLUGIN\n")
    (tmp_path / "brokenplug_needsdep.py").write_text("import modfl_plugin_dependency_that_is_absent  # noqa\n")
    (tmp_path / "brokenplug_wrongtype.py").write_text("def PLUGIN():\n    return None\n")
    (tmp_path / "brokenplug_misnamed.py").write_text(
        "from modfl.strategies.fedavg import PLUGIN as _p\nimport dataclasses\n"
        "PLUGIN = dataclasses.replace(_p, name='other')\n")
    (tmp_path / "brokenplug_typo.py").write_text("import math\n\nPLUGIN = undefined_name_here\n")
    (tmp_path / "brokenplug_exits.py").write_text("import sys\nsys.exit('no GPU here')\n")
    (tmp_path / "brokenplug_chatty.py").write_text(
        "print('hello from a plugin import')\nfrom modfl.strategies.fedavg import PLUGIN as _p\nimport dataclasses\n"
        "PLUGIN = dataclasses.replace(_p, name='chatty')\n")
    return tmp_path


def modfl(*args, path=None, env=None):
    e = {k: v for k, v in os.environ.items() if k != "MODFL_DISABLE_PLUGIN_AUTOLOAD"}
    if path is not None:
        e["PYTHONPATH"] = os.pathsep.join([str(path), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    e["COLUMNS"] = "250"
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "modfl.cli", *args], capture_output=True, text=True, timeout=300,
                          env=e, cwd=ROOT)


@pytest.mark.slow
def test_broken_plugins_are_listed_with_their_errors(broken_path):
    r = modfl("plugins", "--json", path=broken_path)
    assert r.returncode == 0, r.stderr
    rows = {(x["group"], x["name"]): x for x in json.loads(r.stdout)}
    need = rows[("strategies", "needsdep")]
    assert need["distribution"] == "modfl-brokenplug" and need["version"] == "0.0.1"
    # the error says where the import broke: the plugin's file and line
    assert need["error"] == (f"at {broken_path / 'brokenplug_needsdep.py'}:1: ModuleNotFoundError: No module named "
                             "'modfl_plugin_dependency_that_is_absent'")
    assert rows[("strategies", "typo")]["error"].startswith(f"at {broken_path / 'brokenplug_typo.py'}:3: NameError")
    # sys.exit at import is a failure like any other, and `modfl plugins` still lists everything
    assert "SystemExit: no GPU here" in rows[("strategies", "exits")]["error"]
    # a plugin that prints on import does not pollute --json on stdout (json.loads above parsed it)
    assert rows[("strategies", "chatty")]["error"] is None
    assert "hello from a plugin import" in r.stderr
    assert "resolves to function, expected a modfl.core.plugins.StrategySpec" in rows[("strategies", "wrongtype")]["error"]
    assert "spec is named 'other'" in rows[("strategies", "misnamed")]["error"]
    assert "No module named 'brokenplug_not_there'" in rows[("models", "ghost")]["error"]
    # the healthy plugins are unaffected
    for key in [("strategies", "fedavg"), ("strategies", "adaptive"), ("models", "toy"), ("tasks", "toy")]:
        assert rows[key]["error"] is None and rows[key]["description"]
    table = modfl("plugins", path=broken_path)
    assert table.returncode == 0, table.stderr
    line = next(ln for ln in table.stdout.splitlines() if "needsdep" in ln)
    assert "modfl-brokenplug" in line and "error: at " in line and "ModuleNotFoundError" in line
    verbose = modfl("plugins", "--verbose", path=broken_path)
    assert verbose.returncode == 0 and "Traceback (most recent call last)" in verbose.stderr
    assert "undefined_name_here" in verbose.stderr
    # the user's switch keeps third-party code out entirely
    off = modfl("plugins", "--json", path=broken_path, env={"MODFL_DISABLE_PLUGIN_AUTOLOAD": "1"})
    assert off.returncode == 0 and "brokenplug" not in off.stdout


@pytest.mark.slow
def test_other_commands_work_and_the_broken_one_fails_in_one_line(broken_path, tmp_path):
    ok = modfl("train", "--strategy", "fedavg", "--model", "toy", "--clients", "2", "--rounds", "1",
               "--samples-per-client", "8", "--eval-every", "0", "--out", str(tmp_path / "runs"), "--json",
               path=broken_path)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert json.loads(ok.stdout)["rounds_completed"] == 1
    models = modfl("models", path=broken_path)
    assert models.returncode == 0 and "toy" in models.stdout and "ghost" in models.stdout
    bad = modfl("train", "--strategy", "needsdep", "--model", "toy", "--rounds", "1", "--out", str(tmp_path / "runs"),
                path=broken_path)
    assert bad.returncode == 2
    err = bad.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "strategy plugin 'needsdep' (modfl-brokenplug) failed to load at " in err
    assert "brokenplug_needsdep.py:1: ModuleNotFoundError" in err
    cost = modfl("cost", "--model", "toy", "--clients", "2", "--rounds", "1", path=broken_path)
    assert cost.returncode == 0, cost.stderr
