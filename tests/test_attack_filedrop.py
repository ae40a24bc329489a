"""An attack with real processes over the file drop (issue 26): five enrolled robots, one of which (c0) re-signs its
update, with its own enrolled key, scaled by 1e6 before the server reads it. The update is well-formed, finite and
authentic, so the drop accepts it (authentication is not validation); with the mean the federation's model is blown
up, with the median it stays with the clean run (docs/filedrop.md, security model)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load as st_load, load_file

from modfl.transports.filedrop import DropLayout, pack, peek, read_bundle

MODFL = str(Path(sys.executable).parent / "modfl")
NAMES = [f"c{i}" for i in range(5)]
TOY = ["--model", "toy", "--strategy", "fedavg", "--rounds", "1", "--clients", "5", "--samples-per-client", "24",
       "--eval-every", "0", "--seed", "3"]


def _ok(*args) -> str:
    # 900 s: each step is a process that imports torch, on a loaded 2-core machine
    res = subprocess.run([MODFL, *map(str, args)], capture_output=True, text=True, timeout=900,
                         env=dict(os.environ, COLUMNS="250"))
    assert res.returncode == 0, f"exit {res.returncode}\n{res.stdout}\n{res.stderr}"
    return res.stdout


def _resign_scaled(home: Path, name: str, path: Path, scale: float) -> None:
    """What a hostile robot does: its honest update times `scale`, signed again with its own enrolled key."""
    data = path.read_bytes()
    meta = peek(path)
    tensors = {k: v * scale for k, v in st_load(data).items()}
    fields = {"federation": meta["federation"], "round": int(meta["round"]), "phase": int(meta["phase"]),
              "phase_name": meta["phase_name"], "sender": meta["sender"], "base": meta["base"],
              "body": json.loads(meta["body"])}
    path.write_bytes(pack("update", tensors, fields, read_bundle(home / "bundles" / name).key))


def _attacked_drop(root: Path, rule: str) -> dict[str, torch.Tensor]:
    home = root / "home"
    _ok("drop", "init", home, *TOY, "--aggregate", rule)
    for name in NAMES:
        _ok("drop", "enroll", home, name, "--samples", 24)
    _ok("drop", "serve", home, "--once")
    for i, name in enumerate(NAMES):
        _ok("drop", "client", home / "bundles" / name, "--drop", home / "drop", "--shard", f"{i}/{len(NAMES)}")
    _resign_scaled(home, "c0", DropLayout(home / "drop").update_path("c0", 0, 0), 1e6)
    assert "federation finished" in _ok("drop", "serve", home, "--once")
    return load_file(str(home / "run" / "final.safetensors"))


def _memory(root: Path, rule: str, rounds: int = 1) -> dict[str, torch.Tensor]:
    """The same federation in memory, unattacked (rounds=0: the initial model)."""
    args = list(TOY)
    args[args.index("--rounds") + 1] = str(rounds)
    out = _ok("train", *args, "--aggregate", rule, "--out", root, "--json")
    return load_file(str(Path(json.loads(out)["run_dir"]) / "final.safetensors"))


def _dist(a, b) -> float:
    return sum(float((a[k].double() - b[k].double()).square().sum()) for k in a if a[k].is_floating_point()) ** 0.5


@pytest.mark.parametrize("rule", ["mean", "median"])
def test_one_robot_resigning_its_update_x1e6(tmp_path, rule):
    hit = _attacked_drop(tmp_path / "drop", rule)
    clean = _memory(tmp_path / "clean", rule)
    init = _memory(tmp_path / "init", rule, rounds=0)
    moved, off = _dist(clean, init), _dist(hit, clean)
    if rule == "mean":
        assert off > 1e4 * moved            # the mean goes wherever the attacker sends it
    else:
        assert off < 0.7 * moved            # nearer the clean model than the clean model moved in its round
