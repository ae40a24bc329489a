"""Grasp-frame geometry in torch: template views and view/angle rotations (GraspNet conventions).

Shared by the GPD model plugins (EconomicGrasp, GraspNet-baseline). Kept in the models package (rather than importing
`modfl.grasp`) so a model depends on `core` only; `modfl.grasp.geometry`'s torch twin is this rotation, and a test
checks that views and rotations match its numpy ones.
"""

from __future__ import annotations

import math

import torch


def grasp_views(num_views: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(V, 3) Fibonacci-sphere view directions: z_i = (2i+1)/V - 1, azimuth 2*pi*i*phi with phi = (sqrt 5 - 1)/2."""
    i = torch.arange(num_views, dtype=torch.float64)
    phi = (math.sqrt(5.0) - 1.0) / 2.0
    z = (2.0 * i + 1.0) / num_views - 1.0
    rxy = torch.sqrt(torch.clamp(1.0 - z * z, min=0.0))
    ang = 2.0 * math.pi * i * phi
    views = torch.stack([rxy * torch.cos(ang), rxy * torch.sin(ang), z], dim=-1)
    return views.to(device=device, dtype=dtype)


def viewpoint_to_matrix(towards: torch.Tensor, angle: torch.Tensor | float) -> torch.Tensor:
    """(..., 3) approach vectors and (...) in-plane angles -> (..., 3, 3) rotations R = [x y z] @ Rx(angle).

    x = approach / |approach|; y = (-x_y, x_x, 0) normalised, or (0, 1, 0) when the approach is parallel to z;
    z = x cross y (taken along the last dim; upstream omits `dim`, which only matters for 3-row batches).
    """
    angle = torch.as_tensor(angle, dtype=towards.dtype, device=towards.device).expand(towards.shape[:-1])
    x = towards / towards.norm(dim=-1, keepdim=True)
    zeros = torch.zeros_like(x[..., 0])
    y = torch.stack([-x[..., 1], x[..., 0], zeros], dim=-1)
    ny = y.norm(dim=-1, keepdim=True)
    degenerate = ny == 0
    y = torch.where(degenerate, torch.tensor([0.0, 1.0, 0.0], dtype=towards.dtype, device=towards.device),
                    y / torch.where(degenerate, torch.ones_like(ny), ny))
    z = torch.cross(x, y, dim=-1)
    base = torch.stack([x, y, z], dim=-1)
    c, s = torch.cos(angle), torch.sin(angle)
    one = torch.ones_like(c)
    rx = torch.stack([torch.stack([one, zeros, zeros], -1), torch.stack([zeros, c, -s], -1),
                      torch.stack([zeros, s, c], -1)], dim=-2)
    return base @ rx
