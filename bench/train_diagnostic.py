"""Centralised training diagnostic for a GPD model plugin: one "client" holding every train scene, a persistent Adam
(or a fresh one per epoch with --fresh, as a federation's phases use), and per epoch the mean of every metric the
model's `training_loss` returns (loss terms, objectness accuracy, graspable points, valid-seed fraction) plus, every
--eval-every epochs, the task's AP per split. It sized the `cpu` suite (docs/results.md, "Diagnostics"):

    OMP_NUM_THREADS=1 .venv/bin/python bench/train_diagnostic.py --epochs 16 --eval-every 4 --lr 3e-3
    OMP_NUM_THREADS=1 .venv/bin/python bench/train_diagnostic.py --knob voxel_size=0.01 ...   # a preset knob override

`--knob` values are Python literals and go straight to the model factory (presets' knobs beyond the CLI's).
"""
from __future__ import annotations

import argparse
import ast
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from modfl.core import plugins  # noqa: E402
from modfl.core.nodes import model_hints  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="economicgrasp")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--eval-every", type=int, default=2)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--scenes", type=int, default=20, help="train scenes (the default root has 20)")
    ap.add_argument("--synth", default="default", help="synthetic benchmark preset")
    ap.add_argument("--fresh", action="store_true", help="a fresh Adam every epoch (as a federation's phases)")
    ap.add_argument("--knob", action="append", default=[], help="KEY=LITERAL, passed to the model factory")
    ap.add_argument("--eval-frames", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    knobs = {}
    for kv in a.knob:
        k, v = kv.split("=", 1)
        knobs[k] = ast.literal_eval(v)
    torch.manual_seed(a.seed)
    mspec = plugins.load("models", a.model)
    model = mspec.factory(a.preset, **knobs)
    task = plugins.load("tasks", mspec.task).factory(
        1, a.seed, hints=model_hints(mspec, model), synth_preset=a.synth, scenes_per_client=a.scenes,
        batch_size=a.batch, eval_frames=a.eval_frames)
    ds = task.client_dataset(0)
    print(json.dumps({"train_frames": len(ds), "params": sum(p.numel() for p in model.parameters())}), flush=True)
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    gen = torch.Generator().manual_seed(a.seed)
    t0, steps = time.process_time(), 0
    for ep in range(a.epochs):
        if a.fresh:
            opt = torch.optim.Adam(model.parameters(), lr=a.lr)
        model.train()
        sums: dict[str, float] = {}
        n = 0
        order = torch.randperm(len(ds), generator=gen).tolist()
        for i in range(0, len(order), a.batch):
            batch = task.collate([ds[j] for j in order[i:i + a.batch]])
            loss, metrics = model.training_loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            steps += 1
            n += 1
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + v
        model.eval()
        line = {"ep": ep, "steps": steps, "cpu": round(time.process_time() - t0, 1)}
        line.update({k: round(v / n, 3) for k, v in sums.items()})
        if (ep + 1) % a.eval_every == 0 or ep + 1 == a.epochs:
            r = task.evaluate_splits(model, ["seen", "similar", "novel"])
            line["AP"] = {s: round(r[s]["AP"], 2) for s in r}
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
