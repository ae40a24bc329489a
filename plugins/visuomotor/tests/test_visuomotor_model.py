"""visuomotor + reach: scene math, the spatial-softmax encoder, the evaluator, the modfl contracts, module-wise runs."""

from __future__ import annotations

from importlib import metadata

import pytest
import torch
from torch import nn

from modfl.core.plugins import load
from modfl.core.vocabulary import Vocabulary
from modfl.strategies.adaptive import Adaptive
from modfl.strategies.fedavg import FedAvg
from modfl.strategies.static import StaticModules
from modfl.testing import build_federation, check_cost_matches_ledger, check_model_plugin
from modfl_visuomotor import scene
from modfl_visuomotor.model import MODULES, PLUGIN as MODEL, SpatialSoftmax, build
from modfl_visuomotor.task import PLUGIN as TASK, ReachTask

SMALL = {"samples_per_client": 24, "test_samples": 64, "episodes": 8, "horizon": 6}


def test_expert_and_labels():
    ee = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.5, 0.5]])
    target = torch.tensor([[1.0, 0.0], [0.1, 0.0], [0.55, 0.5]])
    a = scene.expert_action(ee, target)
    assert torch.allclose(a, torch.tensor([[0.25, 0.0], [0.05, 0.0], [0.025, 0.0]]))   # clipped to VMAX, else GAIN*d
    assert scene.grip_label(ee, target).tolist() == [0.0, 1.0, 1.0]


def test_render_puts_the_brightest_pixel_at_the_target():
    gen = torch.Generator().manual_seed(0)
    target = torch.tensor([[-0.6, 0.2], [0.4, -0.8]])
    lay = scene.Layout(target, torch.zeros(2, 2), torch.zeros(2), torch.ones(2), torch.zeros(2), torch.zeros(2))
    img = scene.render(lay, 21, gen)
    assert img.shape == (2, 1, 21, 21)
    axis = torch.linspace(-1, 1, 21)
    for i in range(2):
        row, col = divmod(int(img[i, 0].argmax()), 21)
        assert abs(axis[col] - target[i, 0]) <= 0.1 and abs(axis[row] - target[i, 1]) <= 0.1


def test_spatial_softmax_finds_a_peak_at_any_image_size():
    ss = SpatialSoftmax()
    with torch.no_grad():
        ss.log_temperature.fill_(-4.0)                  # sharp: the expectation sits on the peak
    for size in (9, 16, 33):
        f = torch.zeros(1, 2, size, size)
        f[0, 0, 2, size - 3] = 1.0                      # row 2 (y), column size-3 (x)
        f[0, 1, size // 2, size // 2] = 1.0
        kp = ss(f)
        axis = torch.linspace(-1, 1, size)
        assert torch.allclose(kp[0], torch.tensor([axis[size - 3], axis[size // 2], axis[2], axis[size // 2]]),
                              atol=1e-3)
    model = build("tiny")
    for size in (12, 20):
        a, g = model(torch.randn(3, 1, size, size), torch.randn(3, 2))
        assert a.shape == (3, 2) and g.shape == (3,)


def test_robots_are_non_iid_unless_heterogeneity_is_zero():
    far = ReachTask(4, 0, heterogeneity=1.0, **SMALL)
    same = ReachTask(4, 0, heterogeneity=0.0, **SMALL)
    centers = torch.tensor([r.center for r in far.robots])
    assert torch.cdist(centers, centers).max() > 0.5
    assert {(r.center, r.gain, r.offset, r.clutter) for r in same.robots} == {((0.0, 0.0), 1.0, 0.0, 0.0)}


class Oracle(nn.Module):
    """Reads the target off the image's brightest pixel and acts like the expert: what the evaluator should reward."""

    def predict(self, batch):
        img = batch["image"][:, 0]
        s = img.shape[-1]
        axis = torch.linspace(-1, 1, s)
        idx = img.flatten(1).argmax(1)
        target = torch.stack([axis[idx % s], axis[idx // s]], dim=1)
        return {"action": scene.expert_action(batch["proprio"], target),
                "grip": scene.grip_label(batch["proprio"], target)}


def test_evaluator_rewards_a_good_policy_and_not_a_bad_one():
    task = ReachTask(3, 1, heterogeneity=0.0, samples_per_client=8, test_samples=128, episodes=64, horizon=12,
                     image_size=24)
    good = task.evaluate(Oracle(), "test")
    assert good["success"] >= 0.9 and good["grip_accuracy"] >= 0.9 and good["action_mse"] < 0.05
    torch.manual_seed(0)
    bad = task.evaluate(build("tiny").eval(), "test")
    assert bad["success"] <= 0.1 and bad["final_distance"] > 2 * good["final_distance"]
    assert task.evaluate(Oracle(), "test") == good


def test_passes_the_modfl_model_and_task_contracts():
    check_model_plugin(MODEL, TASK, task_knobs=SMALL)
    assert build("tiny").partition().names == MODULES
    # the spec names the task's vocabulary (reports of unfinished runs read it) as the task does
    assert TASK.vocabulary() == Vocabulary.of(ReachTask(2, 0, **SMALL)) == Vocabulary(("test",), "success", None)


@pytest.mark.parametrize("make", [lambda: StaticModules(modules="45"), lambda: Adaptive(zeta=2),
                                  lambda: StaticModules(modules="vision,fusion")])
def test_module_wise_strategies_run_unchanged_and_bytes_match(make):
    torch.manual_seed(0)
    ledger = check_cost_matches_ledger(make, build("tiny"), ReachTask(3, 0, **SMALL), rounds=2)
    uploaded = {row.module for row in ledger.rows if row.direction == "up" and row.phase == "partial"}
    assert uploaded and uploaded < set(MODULES)


def test_federated_training_reduces_the_action_error():
    torch.manual_seed(0)
    task = ReachTask(3, 0, samples_per_client=96, test_samples=128, episodes=8, horizon=4, batch_size=8)
    model = build("tiny")
    before = task.evaluate(model.eval(), "test")["action_mse"]
    fed = build_federation(model, task, FedAvg(), rounds=4, seed=0, local_epochs=2)
    summary = fed.run()
    after = summary["final_eval"]["test/action_mse"]
    assert after < 0.8 * before, (before, after)       # measured: 0.354 -> 0.238


def test_installed_and_registered():
    eps = {(ep.group, ep.name, ep.value) for ep in metadata.distribution("modfl-visuomotor").entry_points}
    assert eps == {("modfl.models", "visuomotor", "modfl_visuomotor.model:PLUGIN"),
                   ("modfl.tasks", "reach", "modfl_visuomotor.task:PLUGIN")}
    assert load("models", "visuomotor") is MODEL and load("tasks", "reach") is TASK
