"""A robust rule over the file drop: `modfl train --transport filedrop --aggregate median` (real client processes,
signed updates) ends bitwise where the memory run with the same rule ends, because aggregation is the server loop's
whichever transport delivered the replies (docs/architecture.md, "Robust aggregation"); and `--dp local`'s noise, added
by each robot before it uploads, is the memory run's too."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

MODFL = str(Path(sys.executable).parent / "modfl")
TOY = ["train", "--model", "toy", "--strategy", "adaptive", "--zeta", "1", "--rounds", "2", "--clients", "3",
       "--samples-per-client", "24", "--eval-every", "0", "--seed", "3", "--aggregate", "median", "--json"]


def _train(*args, base=TOY) -> Path:
    env = dict(os.environ, COLUMNS="250")
    # 900 s: the toy over the drop starts a client process per client, each importing torch on a loaded machine
    res = subprocess.run([MODFL, *base, *map(str, args)], capture_output=True, text=True, timeout=900, env=env)
    assert res.returncode == 0, f"exit {res.returncode}\n{res.stdout}\n{res.stderr}"
    return Path(json.loads(res.stdout)["run_dir"])


def test_median_over_the_file_drop_equals_memory_bitwise(tmp_path):
    drop = _train("--transport", "filedrop", "--poll-s", "0.05", "--out", tmp_path / "drop")
    mem = _train("--out", tmp_path / "mem")
    a, b = load_file(str(drop / "final.safetensors")), load_file(str(mem / "final.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    phases = lambda d: [{k: v for k, v in json.loads(x).items() if k not in ("wall_s", "compute_s")}
                        for x in (d / "metrics.jsonl").read_text().splitlines() if json.loads(x)["type"] == "phase"]
    assert phases(drop) == phases(mem) and all(p["aggregate"] == {"rule": "median"} for p in phases(drop))


LOCAL_DP = [*TOY[: TOY.index("--aggregate")], "--json", "--dp", "local", "--noise-multiplier", "1.0", "--clip", "0.05"]


def test_local_dp_noise_is_added_by_each_robot_and_equals_memory_bitwise(tmp_path):
    # each robot clips and noises its own update before it signs and uploads it, seeded by (run, round, phase, client)
    drop = _train("--transport", "filedrop", "--poll-s", "0.05", "--out", tmp_path / "drop", base=LOCAL_DP)
    mem = _train("--out", tmp_path / "mem", base=LOCAL_DP)
    a, b = load_file(str(drop / "final.safetensors")), load_file(str(mem / "final.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    summary = json.loads((drop / "summary.json").read_text())["privacy"]
    assert summary["mode"] == "local" and summary["releases"] == 4 and summary["epsilon"] > 0
