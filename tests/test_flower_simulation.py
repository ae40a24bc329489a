"""`modfl train --transport flower` on Flower's Simulation Engine (Ray, 4 virtual clients on CPU) writes the run
directory of the in-memory engine: the same final model bitwise, ledger, metrics and checkpoints, and it resumes."""

import csv
import json
import subprocess
from pathlib import Path

import pytest
from safetensors.torch import load_file

pytest.importorskip("flwr")
pytest.importorskip("ray")

import modfl  # noqa: E402

pytestmark = pytest.mark.slow


def _mem(out: Path, rounds: int, codec: dict | None = None) -> Path:
    cfg = {"run": {"name": "mem", "rounds": rounds, "clients": 4, "out": str(out), "seed": 5},
           "model": {"name": "toy"}, "strategy": {"name": "adaptive", "zeta": 2},
           "task": {"name": "toy", "samples_per_client": 24}, **({"codec": codec} if codec else {})}
    return Path(modfl.train(cfg)["run_dir"])


def _flower(modfl_bin, args) -> dict:
    r = subprocess.run([modfl_bin, "train", *args, "--json"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)


def _same_model(a: Path, b: Path) -> bool:
    x, y = load_file(str(a)), load_file(str(b))
    return x.keys() == y.keys() and all((x[k] == y[k]).all() for k in x)


def _metrics(d: Path):
    drop = ("wall_s", "compute_s")
    return [{k: v for k, v in json.loads(ln).items() if k not in drop}
            for ln in (d / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("codec", [None, {"up": "topk:0.05", "down": "int8:stochastic"}], ids=["plain", "codec"])
def test_flower_simulation_equals_memory_engine_and_resumes(modfl_bin, tmp_path, codec):
    """With a codec too: coded messages through Ray's actors, the residuals in the checkpoint's client states (pulled
    from the nodes) and back to fresh nodes on resume, still bitwise the memory engine."""
    mem2, mem3 = _mem(tmp_path / "m2", 2, codec), _mem(tmp_path / "m3", 3, codec)
    cfg = mem2 / "config.toml"
    s = _flower(modfl_bin, ["--config", str(cfg), "--transport", "flower", "--out", str(tmp_path / "f"),
                            "--log", "tensorboard"])
    fl = Path(s["run_dir"])
    assert _same_model(fl / "final.safetensors", mem2 / "final.safetensors")
    assert (fl / "ledger.csv").read_text() == (mem2 / "ledger.csv").read_text()
    assert _metrics(fl) == _metrics(mem2)
    for f in ("checkpoints/latest.json", "summary.json", "plots/similarity.png", "config.toml"):
        assert (fl / f).exists(), f
    info = json.loads((fl / "checkpoints/latest.json").read_text())
    assert info["clients"], "the checkpoint holds the clients' states (pulled from the Flower nodes)"
    if codec:
        clients = load_file(str(fl / "checkpoints" / info["clients"]))
        assert any(k.startswith("0/codec/residual/") for k in clients), "the nodes' residuals are in the checkpoint"
    # every tensor byte the ledger counts went through a Flower message exactly once
    rows = list(csv.DictReader((fl / "flower_messages.csv").open()))
    moved = {d: sum(int(r["tensor_bytes"]) for r in rows if r["direction"] == d and
                    (r["record"] in ("download", "update") or r["record"].startswith("broadcast-")))
             for d in ("up", "down")}
    assert moved == {"up": s["bytes_up"], "down": s["bytes_down"]}
    # resumed on Flower for a third round: the end of an uninterrupted 3-round run
    s3 = _flower(modfl_bin, ["--resume", str(fl), "--rounds", "3"])
    assert s3["rounds_completed"] == 3
    # the ServerApp's observers: TensorBoard's series once per step across the run and its resume
    from modfl.tracking.tensorboard import read_scalars
    tb = read_scalars(fl / "tensorboard")
    assert [s for s, _ in tb["eval/test/accuracy"]] == [0, 1, 2, 3] and [s for s, _ in tb["loss/full"]] == [1, 2, 3]
    assert _same_model(fl / "final.safetensors", mem3 / "final.safetensors")
    assert (fl / "ledger.csv").read_text() == (mem3 / "ledger.csv").read_text()
