"""Swap the pre-issue-25 kernels (`modfl/models/ops/reference.py`) in for the current ones, for same-process
before/after benchmarks. Not used by modfl."""

from __future__ import annotations

import contextlib

import torch
from torch import nn

from modfl.models.ops import pointwise, quantize, reference, sparse_conv, sparse_tensor

_NEW = {}


def _old_conv_forward(self, x):
    f = x.F
    if self.kernel_size == 1:
        out = f @ self.kernel
    else:
        out = reference.submanifold_conv_reference(f, self.kernel, x.level.kernel_map(self.kernel_size))
    if self.bias is not None:
        out = out + self.bias
    return x.replace(out)


def _old_point_scores(self, feats, inverse, b, n):
    # upstream's layout: per-point features (B, C, N) copied from the voxels, the 1x1 head over all points
    self._old_point_feats = feats[inverse].view(b, n, -1).transpose(1, 2)
    return self.graspable(self._old_point_feats)


def _old_seed_features(self, feats, inverse, idx):
    pf = self._old_point_feats
    return torch.gather(pf, 2, idx.unsqueeze(1).expand(-1, pf.shape[1], -1))


def _old_first_layer(self, rel, seed_features, flat):
    b, _, m, ns = rel.shape
    c = seed_features.shape[1]
    grouped = torch.gather(seed_features, 2, flat.unsqueeze(1).expand(-1, c, -1)).view(b, c, m, ns)
    return self.mlps.layer0(torch.cat([rel, grouped], dim=1))


def _targets():
    import modfl.models.economicgrasp.heads as eg_heads
    import modfl.models.economicgrasp.model as eg_model
    return [(sparse_conv.SparseConv3d, "forward", _old_conv_forward),
            (eg_model.EconomicGrasp, "_point_scores", _old_point_scores),
            (eg_model.EconomicGrasp, "_seed_features", _old_seed_features),
            (eg_heads.CylinderGrouping, "first_layer", _old_first_layer),
            (quantize, "unique_rows", reference.unique_rows_reference),
            (sparse_tensor, "unique_rows", reference.unique_rows_reference),
            (pointwise.PointwiseConv1d, "forward", nn.Conv1d.forward),
            (pointwise.PointwiseConv2d, "forward", nn.Conv2d.forward)]


def use_old() -> None:
    for owner, name, old in _targets():
        _NEW.setdefault((owner, name), getattr(owner, name))
        setattr(owner, name, old)


def use_new() -> None:
    for (owner, name), fn in _NEW.items():
        setattr(owner, name, fn)


@contextlib.contextmanager
def old_kernels():
    use_old()
    try:
        yield
    finally:
        use_new()
