"""The `toy` task: a synthetic teacher-student problem with non-IID clients.

A fixed random teacher network maps x in R^16 to a class (4 classes) and a 2-d regression target. Client c draws x from
N(mu_c, I) with mu_c = heterogeneity * e_c (a client-specific shift), so clients see different input regions and their
updates disagree more as heterogeneity grows. The test split draws x from the mixture of all clients' distributions.
Metrics: accuracy (primary) and regression MSE.
"""

from __future__ import annotations

import torch
from torch import nn

from modfl.core.params import Configurable, Knob
from modfl.core.plugins import TaskSpec
from modfl.core.task import Task
from modfl.models.toy import IN_DIM, N_CLASSES, REG_DIM


class ToyTask(Task, Configurable):
    splits = ("test",)
    primary_metric = "accuracy"
    config_where = "task toy"
    # the task's parameters, declared once (flags, config keys and validation derive from them)
    samples_per_client = Knob(int, 64, "training samples per client", min=1)
    heterogeneity = Knob(float, 1.0, "client input shift (0 = IID)", min=0.0)
    test_samples = Knob(int, 512, "test split size", min=1)
    batch_size = Knob(int, 16, "local batch size", min=1)

    def __init__(self, num_clients: int, seed: int, **knobs):
        self.configure(knobs)
        samples_per_client, heterogeneity, test_samples = self.samples_per_client, self.heterogeneity, self.test_samples
        g = torch.Generator().manual_seed(1234)          # the teacher is part of the task, not of the run seed
        self.teacher_w1 = torch.randn(IN_DIM, 32, generator=g)
        self.teacher_w2 = torch.randn(32, N_CLASSES + REG_DIM, generator=g) / 4
        gd = torch.Generator().manual_seed(seed)
        dirs = torch.randn(num_clients, IN_DIM, generator=gd)
        dirs = dirs / dirs.norm(dim=1, keepdim=True)
        self._clients = []
        for c in range(num_clients):
            x = torch.randn(samples_per_client, IN_DIM, generator=gd) + heterogeneity * dirs[c]
            self._clients.append(self._label(x))
        pick = torch.randint(0, num_clients, (test_samples,), generator=gd)
        xt = torch.randn(test_samples, IN_DIM, generator=gd) + heterogeneity * dirs[pick]
        self._test = self._label(xt)
        self._n = num_clients

    def _label(self, x):
        out = torch.tanh(x @ self.teacher_w1) @ self.teacher_w2
        y = out[:, :N_CLASSES].argmax(1)
        r = out[:, N_CLASSES:]
        return [{"x": x[i], "y": y[i], "r": r[i]} for i in range(len(x))]

    @property
    def num_clients(self) -> int:
        return self._n

    def client_dataset(self, client_id: int):
        return self._clients[client_id]

    def evaluate(self, model: nn.Module, split: str) -> dict[str, float]:
        batch = self.collate(self._test)
        logits, reg = model(batch["x"])
        acc = float((logits.argmax(1) == batch["y"]).float().mean())
        mse = float(((reg - batch["r"]) ** 2).mean())
        return {"accuracy": acc, "mse": mse}


def build(num_clients: int, seed: int, hints: dict | None = None, **knobs) -> ToyTask:
    # the session passes the model's hints to any factory taking **knobs; the toy task needs none of them
    return ToyTask(num_clients, seed, **{k: v for k, v in knobs.items() if v is not None})


PLUGIN = TaskSpec(
    name="toy",
    description="synthetic teacher-student classification+regression with shifted (non-IID) clients",
    factory=build,
    config=ToyTask,           # the parameters are ToyTask's knobs
)
