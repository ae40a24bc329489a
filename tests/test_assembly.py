"""One way to assemble a run (docs/architecture.md, "How a run is assembled"): every entry point refuses a bad config
with the same message, run parameters are flags everywhere without a second declaration, the transport's kind decides
what is built, and no module imports a higher layer."""

from __future__ import annotations

import ast
import json
import sys
from pathlib import Path

import click
import pytest
import typer
from safetensors.torch import load_file

import modfl
from modfl import cli
from modfl.core.runparams import RUN_PARAMS
from modfl.errors import UserError
from cliutil import main  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# toy has 5 modules: zeta 9 is refused by the strategy's own check against the model's partition
BAD = ["--model", "toy", "--strategy", "adaptive", "--zeta", "9", "--clients", "2", "--rounds", "1"]
BAD_MESSAGE = "zeta must be in 1..5"


def _error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, err
    return lines[0]


def test_one_bad_config_one_message_on_every_entry_point(capsys, tmp_path):
    messages = {}
    for transport in ("memory", "filedrop", "flower"):
        out = tmp_path / transport
        code, _, err = main(capsys, "train", *BAD, "--transport", transport, "--out", str(out))
        assert code == 2 and "Traceback" not in err, err
        messages[f"train/{transport}"] = _error_line(err)
        assert not out.exists() or not any(out.iterdir()), "a refused start leaves no run directory"
    code, _, err = main(capsys, "drop", "init", str(tmp_path / "home"), *BAD)
    assert code == 2 and "Traceback" not in err, err
    messages["drop init"] = _error_line(err)
    assert not (tmp_path / "home").exists(), "a refused federation is not written"
    with pytest.raises(UserError) as e:
        modfl.train({"run": {"clients": 2, "rounds": 1, "out": str(tmp_path / "api")}, "model": {"name": "toy"},
                     "strategy": {"name": "adaptive", "zeta": 9}})
    messages["modfl.train"] = f"error: {e.value}"
    assert len(set(messages.values())) == 1, messages
    assert BAD_MESSAGE in messages["modfl.train"]


def test_a_remote_transport_is_refused_by_modfl_train_with_its_own_command(capsys, tmp_path):
    for name, launcher in (("filedrop-serve", "modfl drop serve"), ("flower-deployment", "flwr run")):
        code, _, err = main(capsys, "train", "--model", "toy", "--rounds", "1", "--clients", "2", "--transport", name,
                            "--out", str(tmp_path))
        assert code == 2 and launcher in _error_line(err) and "Traceback" not in err, err
    assert not any(tmp_path.iterdir())


def test_lr_flag_equals_lr_in_the_config_bitwise(capsys, tmp_path):
    common = ["--model", "toy", "--strategy", "adaptive", "--clients", "2", "--rounds", "2", "--eval-every", "0",
              "--threads", "1", "--samples-per-client", "16", "--json"]
    code, out, err = main(capsys, "train", *common, "--lr", "0.003", "--out", str(tmp_path / "flag"))
    assert code == 0, err
    by_flag = Path(json.loads(out)["run_dir"])
    cfg = tmp_path / "lr.toml"
    cfg.write_text("[run]\nlr = 0.003\n")
    code, out, err = main(capsys, "train", *common, "--config", str(cfg), "--out", str(tmp_path / "file"))
    assert code == 0, err
    by_file = Path(json.loads(out)["run_dir"])
    a, b = (load_file(str(d / "final.safetensors")) for d in (by_flag, by_file))
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    code, out, err = main(capsys, "train", *common, "--out", str(tmp_path / "default"))
    c = load_file(str(Path(json.loads(out)["run_dir"]) / "final.safetensors"))
    assert any(not (a[k] == c[k]).all() for k in a), "the lr must reach training"
    assert "lr = 0.003" in (by_flag / "config.toml").read_text()


def _command(group: typer.Typer, *path: str) -> click.Command:
    cmd = typer.main.get_command(group)
    for name in path:
        cmd = cmd.commands[name]
    return cmd


def _flags(cmd: click.Command) -> set[str]:
    return {o for p in cmd.params for o in getattr(p, "opts", ())}


def test_every_run_parameter_is_a_flag_of_train_and_drop_init():
    from modfl.transports.filedrop import cli as drop_cli
    train = _flags(_command(cli.app, "train"))
    assert {p.flag for p in RUN_PARAMS} <= train
    init = _flags(_command(drop_cli.app, "init"))
    assert {p.flag for p in RUN_PARAMS if p.name not in drop_cli.DROP_DECIDES} <= init
    assert not {p.flag for p in RUN_PARAMS if p.name in drop_cli.DROP_DECIDES} & init
    # generated from the declaration, not a second list: a new run parameter becomes a flag of both
    from typer.testing import CliRunner
    import modfl.cliopts as co
    from modfl.core.params import Param
    extra = Param("warmup_rounds", int, 0, "a parameter added later", min=0)
    old = co.RUN_PARAMS
    try:
        co.RUN_PARAMS = (*old, extra)
        app = typer.Typer()

        @app.command()
        @co.run_options()
        def probe(run: dict) -> None:
            print(json.dumps(run))
        res = CliRunner().invoke(app, ["--warmup-rounds", "3"])
        assert res.exit_code == 0 and json.loads(res.stdout)["warmup_rounds"] == 3, res.output
    finally:
        co.RUN_PARAMS = old


def test_transport_kind_decides_what_the_session_builds(monkeypatch):
    """In-process: the session builds every node; spawns: none (client programs build their own)."""
    from modfl.core import nodes, plugins
    from modfl.core.plugins import SPAWNS, TransportSpec
    from modfl.session import Assembled, resolve_config
    built = []
    real = nodes.make_node
    monkeypatch.setattr("modfl.session.make_node", lambda *a, **k: built.append(a[2]) or real(*a, **k))
    seen = {}

    def spawning(context):
        seen["samples"] = dict(context.client_samples)
        from modfl.transports.memory import MemoryTransport
        return MemoryTransport([])
    monkeypatch.setitem(plugins._cache, ("transports", "spawning"),
                        TransportSpec("spawning", "starts its own clients", spawning, kind=SPAWNS))
    cfg = resolve_config({"model": "toy", "strategy": "fedavg", "clients": 3, "rounds": 1}, {}, None)
    Assembled(cfg, None)
    assert built == [0, 1, 2]
    built.clear()
    cfg = resolve_config({"model": "toy", "strategy": "fedavg", "clients": 3, "rounds": 1, "transport": "spawning"},
                         {}, None)
    Assembled(cfg, None)
    assert built == [] and sorted(seen["samples"]) == [0, 1, 2]


# -- the layer rule --------------------------------------------------------------------------------------------------
# lowest first; a module may import its own layer and those below it, never one above (docs/architecture.md)
ENTRY_MODULES = {"modfl", "modfl.entry", "modfl.cli", "modfl.cliopts", "modfl.transports.filedrop.cli", "modfl.grasp.data_cli",
                 "modfl.grasp.predict_cli", "modfl.grasp.eval.cli", "modfl.experiments.cli",
                 "modfl.engines.flower.server_app", "modfl.__main__"}
LAYERS = [
    ("core", ("modfl.errors", "modfl.core")),
    ("plugins and libraries", ("modfl.strategies", "modfl.models", "modfl.grasp", "modfl.transports",
                               "modfl.engines", "modfl.codecs", "modfl.aggregators", "modfl.privacy", "modfl.reporting",
                               "modfl.tracking",
                               "modfl.testing")),
    ("assembly", ("modfl.session",)),
    ("experiments", ("modfl.experiments",)),
]


def _layer(mod: str) -> int:
    if mod in ENTRY_MODULES:
        return len(LAYERS)
    best = None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if mod == p or mod.startswith(p + "."):
                best = i
    assert best is not None, f"{mod} is in no layer; add it to LAYERS"
    return best


def _imports() -> list[tuple[str, str, int]]:
    edges = []
    for f in sorted((ROOT / "modfl").rglob("*.py")):
        mod = ".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        for node in ast.walk(ast.parse(f.read_text())):
            names = ([node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else
                     [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            edges += [(mod, n, node.lineno) for n in names if n == "modfl" or n.startswith("modfl.")]
    return edges


def test_no_module_imports_a_higher_layer():
    up = [f"{m}:{line} imports {t}" for m, t, line in _imports() if t != "modfl" and _layer(t) > _layer(m)]
    assert not up, "\n".join(up)


def test_plugin_packages_import_only_core_and_themselves():
    def package(mod: str) -> str:
        parts = mod.split(".")
        return ".".join(parts[:3] if parts[1] in ("transports", "engines") and len(parts) > 2 else parts[:2])
    bad = []
    for m, t, line in _imports():
        if _layer(m) == 1 and _layer(t) == 1 and package(m) != package(t):
            bad.append(f"{m}:{line} imports {t}")
    # the GPD models read the grasp task's geometry; strategies, transports and engines are independent of each other
    allowed = ("modfl.models", "modfl.grasp")
    bad = [b for b in bad if not (b.startswith(allowed) and b.split(" imports ")[1].startswith(allowed))]
    assert not bad, "\n".join(bad)
