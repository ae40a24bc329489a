"""TDUnet: the 14-layer sparse 3D UNet backbone (MinkUNet14 topology with custom PLANES), module `backbone.`.

Layer names and kernel shapes follow the official checkpoint (`conv0p1s1`, `block5.0.conv1.kernel`, ...), so a
released state dict loads unchanged.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from modfl.models.ops import (SparseBatchNorm, SparseConv3d, SparseConvDown, SparseConvTransposeUp, SparseTensor,
                              sparse_cat, sparse_relu)


class BasicBlock(nn.Module):
    """conv3 -> BN -> ReLU -> conv3 -> BN, plus the (projected when widths differ) input, then ReLU."""

    def __init__(self, cin: int, planes: int):
        super().__init__()
        self.conv1 = SparseConv3d(cin, planes, 3)
        self.norm1 = SparseBatchNorm(planes)
        self.conv2 = SparseConv3d(planes, planes, 3)
        self.norm2 = SparseBatchNorm(planes)
        self.downsample = nn.Sequential(SparseConv3d(cin, planes, 1), SparseBatchNorm(planes)) if cin != planes else None

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = sparse_relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        residual = self.downsample(x) if self.downsample is not None else x
        return out.replace(torch.relu(out.F + residual.F))


def _block(cin: int, planes: int) -> nn.Sequential:
    # a Sequential of one block, because the checkpoint names are `blockN.0.*` (LAYERS = 1 everywhere)
    return nn.Sequential(BasicBlock(cin, planes))


class TDUnet(nn.Module):
    """Sparse UNet: k5 stem, four stride-2 stages, four transposed stages with skip concatenation, k1 output layer."""

    def __init__(self, in_channels: int, out_channels: int, planes: Sequence[int], init_dim: int):
        super().__init__()
        if len(planes) != 8:
            raise ValueError(f"TDUnet needs 8 plane widths, got {len(planes)}")
        p, i = list(planes), init_dim
        self.conv0p1s1 = SparseConv3d(in_channels, i, 5)
        self.bn0 = SparseBatchNorm(i)
        self.conv1p1s2 = SparseConvDown(i, i)
        self.bn1 = SparseBatchNorm(i)
        self.block1 = _block(i, p[0])
        self.conv2p2s2 = SparseConvDown(p[0], p[0])
        self.bn2 = SparseBatchNorm(p[0])
        self.block2 = _block(p[0], p[1])
        self.conv3p4s2 = SparseConvDown(p[1], p[1])
        self.bn3 = SparseBatchNorm(p[1])
        self.block3 = _block(p[1], p[2])
        self.conv4p8s2 = SparseConvDown(p[2], p[2])
        self.bn4 = SparseBatchNorm(p[2])
        self.block4 = _block(p[2], p[3])
        self.convtr4p16s2 = SparseConvTransposeUp(p[3], p[4])
        self.bntr4 = SparseBatchNorm(p[4])
        self.block5 = _block(p[4] + p[2], p[4])
        self.convtr5p8s2 = SparseConvTransposeUp(p[4], p[5])
        self.bntr5 = SparseBatchNorm(p[5])
        self.block6 = _block(p[5] + p[1], p[5])
        self.convtr6p4s2 = SparseConvTransposeUp(p[5], p[6])
        self.bntr6 = SparseBatchNorm(p[6])
        self.block7 = _block(p[6] + p[0], p[6])
        self.convtr7p2s2 = SparseConvTransposeUp(p[6], p[7])
        self.bntr7 = SparseBatchNorm(p[7])
        self.block8 = _block(p[7] + i, p[7])
        self.final = SparseConv3d(p[7], out_channels, 1, bias=True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        p1 = sparse_relu(self.bn0(self.conv0p1s1(x)))
        b1p2 = self.block1(sparse_relu(self.bn1(self.conv1p1s2(p1))))
        b2p4 = self.block2(sparse_relu(self.bn2(self.conv2p2s2(b1p2))))
        b3p8 = self.block3(sparse_relu(self.bn3(self.conv3p4s2(b2p4))))
        out = self.block4(sparse_relu(self.bn4(self.conv4p8s2(b3p8))))
        # decoder: upsample onto the encoder's voxels, then [upsampled, skip] as in ME.cat
        out = self.block5(sparse_cat(sparse_relu(self.bntr4(self.convtr4p16s2(out))), b3p8))
        out = self.block6(sparse_cat(sparse_relu(self.bntr5(self.convtr5p8s2(out))), b2p4))
        out = self.block7(sparse_cat(sparse_relu(self.bntr6(self.convtr6p4s2(out))), b1p2))
        out = self.block8(sparse_cat(sparse_relu(self.bntr7(self.convtr7p2s2(out))), p1))
        return self.final(out)
