"""The reaching scene: a planar arm's end effector, a target it must reach and grasp, and a top-down camera.

Coordinates are in the square workspace [-1, 1]^2. The camera renders a single-channel image in which the target is a
bright Gaussian blob and an optional distractor a dimmer one, under a robot-specific gain (lighting), offset
(background) and pixel noise. The end effector is not drawn: its position comes from proprioception, so a policy must
fuse both inputs - the image says where to go, proprioception where the arm is.

Expert (what the policy imitates): step toward the target, v = clip(GAIN * (target - ee)) to length VMAX, and close
the gripper when within GRIP_RADIUS. An episode succeeds when, after the horizon, the end effector is within
SUCCESS_RADIUS of the target and the gripper is closed.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

GAIN = 0.5
VMAX = 0.25
GRIP_RADIUS = 0.15
SUCCESS_RADIUS = 0.1
TARGET_BOX = 0.85
DISTRACTOR_LEVEL = 0.5


@dataclass(frozen=True)
class Robot:
    """One client's camera and workspace: where its targets tend to be and how its images look."""
    center: tuple[float, float]      # mean target position
    spread: float                    # std of target positions around the center
    gain: float                      # blob brightness
    offset: float                    # background level
    noise: float                     # pixel noise std
    clutter: float                   # probability of a distractor in view


def make_robots(n: int, heterogeneity: float, gen: torch.Generator) -> list[Robot]:
    """n robots; heterogeneity 0 gives identical robots (IID clients), larger values more distinct ones."""
    h = float(heterogeneity)
    angle = torch.rand((), generator=gen) * 2 * torch.pi + torch.arange(n) * (2 * torch.pi / max(n, 1))
    radius = 0.55 * min(h, 1.0)
    u = torch.rand(n, 4, generator=gen)
    return [Robot(center=(float(radius * torch.cos(angle[c])), float(radius * torch.sin(angle[c]))),
                  spread=0.45 - 0.2 * min(h, 1.0),
                  gain=float(1.0 + 0.3 * h * (2 * u[c, 0] - 1)),
                  offset=float(0.2 * h * (2 * u[c, 1] - 1)),
                  noise=float(0.03 + 0.04 * u[c, 2]),
                  clutter=float(min(0.8, 0.6 * h * u[c, 3])))
            for c in range(n)]


def clip_length(v: torch.Tensor, vmax: float) -> torch.Tensor:
    """Scale rows of v down to length vmax where they are longer."""
    norm = v.norm(dim=-1, keepdim=True)
    return v * torch.clamp(vmax / norm.clamp_min(1e-12), max=1.0)


def expert_action(ee: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return clip_length(GAIN * (target - ee), VMAX)


def grip_label(ee: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return ((target - ee).norm(dim=-1) < GRIP_RADIUS).to(torch.float32)


@dataclass
class Layout:
    """Per-sample scene parameters (all tensors with a leading sample dimension)."""
    target: torch.Tensor        # (N, 2)
    distractor: torch.Tensor    # (N, 2)
    has_distractor: torch.Tensor  # (N,) float 0/1
    gain: torch.Tensor          # (N,)
    offset: torch.Tensor        # (N,)
    noise: torch.Tensor         # (N,)


def draw_layout(robots: list[Robot], which: torch.Tensor, gen: torch.Generator) -> Layout:
    """Targets and camera conditions for samples whose robots are `which` (indices into robots)."""
    n = len(which)
    center = torch.tensor([r.center for r in robots])[which]
    spread = torch.tensor([r.spread for r in robots])[which]
    target = (center + spread[:, None] * torch.randn(n, 2, generator=gen)).clamp(-TARGET_BOX, TARGET_BOX)
    distractor = torch.rand(n, 2, generator=gen) * 2 * TARGET_BOX - TARGET_BOX
    clutter = torch.tensor([r.clutter for r in robots])[which]
    has = (torch.rand(n, generator=gen) < clutter).to(torch.float32)
    pick = lambda attr: torch.tensor([getattr(r, attr) for r in robots])[which]  # noqa: E731
    return Layout(target, distractor, has, pick("gain"), pick("offset"), pick("noise"))


def draw_start(layout: Layout, gen: torch.Generator, near: float = 0.3) -> torch.Tensor:
    """End-effector positions: uniform in the workspace, or (with probability `near`) already within grip range."""
    n = len(layout.target)
    far = torch.rand(n, 2, generator=gen) * 2 - 1
    ang = torch.rand(n, generator=gen) * 2 * torch.pi
    rad = torch.rand(n, generator=gen) * GRIP_RADIUS
    close = layout.target + torch.stack([rad * torch.cos(ang), rad * torch.sin(ang)], dim=1)
    is_near = (torch.rand(n, generator=gen) < near)[:, None]
    return torch.where(is_near, close, far).clamp(-1, 1)


def render(layout: Layout, size: int, gen: torch.Generator) -> torch.Tensor:
    """(N, 1, size, size) camera images of the layouts, with fresh pixel noise from gen."""
    axis = torch.linspace(-1, 1, size)
    gy, gx = torch.meshgrid(axis, axis, indexing="ij")            # row = y, column = x
    sigma2 = 2 * (1.5 * 2.0 / size) ** 2                          # a blob about 1.5 pixels wide at any size

    def blob(p: torch.Tensor) -> torch.Tensor:
        d2 = (gx[None] - p[:, 0, None, None]) ** 2 + (gy[None] - p[:, 1, None, None]) ** 2
        return torch.exp(-d2 / sigma2)

    img = (layout.offset[:, None, None]
           + layout.gain[:, None, None] * (blob(layout.target)
                                           + DISTRACTOR_LEVEL * layout.has_distractor[:, None, None]
                                           * blob(layout.distractor))
           + layout.noise[:, None, None] * torch.randn(len(layout.target), size, size, generator=gen))
    return img[:, None]
