"""The `reach` task: behaviour cloning of a reach-and-grasp expert by a fleet of robots with different cameras.

Client c is robot c: its targets cluster in its own part of the workspace and its camera has its own lighting, background
and clutter (see scene.Robot), so clients are non-IID in both input modalities. Samples are (image, proprio) ->
(expert velocity, gripper label). The test split mixes all robots' conditions.

Evaluation:
  success         closed loop: the policy drives the arm for `horizon` steps from a random start, seeing a freshly
                  rendered image each step; success = within SUCCESS_RADIUS of the target with the gripper closed
                  at the end (primary metric)
  final_distance  mean end-effector-to-target distance at the end of the episodes
  action_mse      open loop: velocity error in units of VMAX on held-out samples
  grip_accuracy   open loop: gripper command accuracy on held-out samples
All randomness comes from generators seeded by the task seed, so evaluation is a pure function of the model.
"""

from __future__ import annotations

import torch
from torch import nn

from modfl.core.params import Param
from modfl.core.plugins import TaskSpec
from modfl.core.task import Task
from modfl.errors import ConfigError
from modfl_visuomotor import scene


class ReachTask(Task):
    splits = ("test",)
    primary_metric = "success"

    def __init__(self, num_clients: int, seed: int, samples_per_client: int = 64, image_size: int = 16,
                 heterogeneity: float = 1.0, test_samples: int = 256, episodes: int = 32, horizon: int = 12,
                 batch_size: int = 16):
        if image_size < 8:
            raise ConfigError(f"--image-size {image_size} is too small to show a target; use 8 or more")
        self.batch_size = batch_size
        self.image_size = image_size
        self.horizon = horizon
        self.seed = seed
        gen = torch.Generator().manual_seed(seed)
        self.robots = scene.make_robots(num_clients, heterogeneity, gen)
        self._clients = [self._samples(torch.full((samples_per_client,), c), gen) for c in range(num_clients)]
        test_which = torch.randint(0, num_clients, (test_samples,), generator=gen)
        self._test = self._samples(test_which, gen)
        ep_which = torch.randint(0, num_clients, (episodes,), generator=gen)
        self._episodes = scene.draw_layout(self.robots, ep_which, gen)
        self._episode_start = scene.draw_start(self._episodes, gen, near=0.0)

    def _samples(self, which: torch.Tensor, gen: torch.Generator) -> list[dict]:
        layout = scene.draw_layout(self.robots, which, gen)
        ee = scene.draw_start(layout, gen)
        images = scene.render(layout, self.image_size, gen)
        action = scene.expert_action(ee, layout.target)
        grip = scene.grip_label(ee, layout.target)
        return [{"image": images[i], "proprio": ee[i], "action": action[i], "grip": grip[i]} for i in range(len(ee))]

    @property
    def num_clients(self) -> int:
        return len(self._clients)

    def client_dataset(self, client_id: int):
        return self._clients[client_id]

    def describe(self) -> dict:
        return {"robots": [vars(r) for r in self.robots]}

    @torch.no_grad()
    def evaluate(self, model: nn.Module, split: str) -> dict[str, float]:
        if split not in self.splits:
            raise ConfigError(f"task reach has no split {split!r}; splits: {', '.join(self.splits)}")
        batch = self.collate(self._test)
        pred = model.predict(batch)
        action_mse = float((((pred["action"] - batch["action"]) / scene.VMAX) ** 2).mean())
        grip_acc = float((pred["grip"] == batch["grip"]).float().mean())
        success, final = self.rollout(model)
        return {"success": success, "final_distance": final, "action_mse": action_mse, "grip_accuracy": grip_acc}

    def rollout(self, model: nn.Module) -> tuple[float, float]:
        """Closed-loop episodes, all in one batch: (success rate, mean final distance)."""
        gen = torch.Generator().manual_seed(self.seed + 7919)       # fresh per call: evaluation is repeatable
        ee = self._episode_start.clone()
        target = self._episodes.target
        grip = torch.zeros(len(ee))
        for _ in range(self.horizon):
            image = scene.render(self._episodes, self.image_size, gen)
            pred = model.predict({"image": image, "proprio": ee})
            ee = (ee + scene.clip_length(pred["action"], scene.VMAX)).clamp(-1, 1)
            grip = pred["grip"]
        dist = (target - ee).norm(dim=1)
        ok = (dist < scene.SUCCESS_RADIUS) & (grip > 0.5)
        return float(ok.float().mean()), float(dist.mean())


def build(num_clients: int, seed: int, **knobs) -> ReachTask:
    return ReachTask(num_clients, seed, **{k: v for k, v in knobs.items() if v is not None})


PLUGIN = TaskSpec(
    name="reach",
    description="visuomotor reach-and-grasp by imitation, one robot per client with its own camera (example plugin)",
    factory=build,
    # the task's vocabulary for reports of runs that recorded none (unfinished ones); the class declares it once
    splits=ReachTask.splits,
    primary_metric=ReachTask.primary_metric,
    params=(
        Param("samples_per_client", int, 64, "demonstration samples per robot", min=1),
        Param("image_size", int, 16, "camera image side in pixels", min=8),
        Param("heterogeneity", float, 1.0, "how different the robots' workspaces and cameras are (0 = IID)", min=0.0),
        Param("test_samples", int, 256, "held-out samples for the open-loop metrics", min=1),
        Param("episodes", int, 32, "closed-loop evaluation episodes", min=1),
        Param("horizon", int, 12, "steps per closed-loop episode", min=1),
        Param("batch_size", int, 16, "local batch size", min=1),
    ),
)
