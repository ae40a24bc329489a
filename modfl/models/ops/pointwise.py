"""1x1 convolutions computed as matrix products, with nn.Conv1d / nn.Conv2d's parameters and state-dict names.

torch's CPU build runs a 1x1 Conv1d/Conv2d through its generic `_slow_conv2d` kernels (im2col buffers per sample); in
an EconomicGrasp `paper` train step they took a quarter of the time (issue 25). A 1x1 convolution is the product
W (C_out, C_in) @ x over the channel axis, so the same parameters give the same values (to float rounding: the
products are summed in another order) from one GEMM per sample, and autograd's matmul backward. Checkpoints load
unchanged (they are still `weight` (C_out, C_in, 1[, 1]) and `bias`). A channels-last input stays channels-last.
"""

from __future__ import annotations

import torch
from torch import nn


def _pointwise(weight: torch.Tensor, bias: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
    b, c = x.shape[:2]
    last = x.movedim(1, -1)
    if not x.is_contiguous() and last.is_contiguous():
        # channels-last input (a permuted token tensor): multiply in that layout and hand back a channels-last view,
        # instead of a transposing copy (BatchNorm and ReLU keep the layout, so a chain of layers never transposes)
        out = torch.matmul(last, weight.reshape(weight.shape[0], c).t())
        if bias is not None:
            out = out + bias
        return out.movedim(-1, 1)
    flat = x.reshape(b, c, -1)
    out = torch.matmul(weight.reshape(weight.shape[0], c), flat)
    if bias is not None:
        out = out + bias.unsqueeze(-1)
    return out.view(b, weight.shape[0], *x.shape[2:])


class PointwiseConv1d(nn.Conv1d):
    """nn.Conv1d(cin, cout, 1) as a matmul; input (B, C_in, L)."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__(in_channels, out_channels, 1, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _pointwise(self.weight, self.bias, x)


class PointwiseConv2d(nn.Conv2d):
    """nn.Conv2d(cin, cout, 1) as a matmul; input (B, C_in, H, W)."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__(in_channels, out_channels, 1, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _pointwise(self.weight, self.bias, x)
