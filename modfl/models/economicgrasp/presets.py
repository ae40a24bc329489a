"""Named EconomicGrasp configurations (knob name -> value).

`official` is the released network (PLANES 32,64,128,256,192x4, 15,750,238 parameters); `paper` uses the FL paper's
reduced backbone (3/8 of the widths, INIT_DIM 12; 3,191,658 parameters) with the heads unchanged; `tiny` keeps the
same architecture and five modules but is small enough to train on 2 CPU cores in tests and the quick default run.
"""

from __future__ import annotations

_COMMON = dict(
    voxel_size=0.005,
    num_view=300,
    num_angle=12,
    num_depth=4,
    nsample=16,
    cylinder_radius=0.05,
    hmin=-0.02,
    hmax=0.04,
    graspness_threshold=0.1,
    label_distance=0.005,
    crop_dim=256,
    head_dim=64,
    seed_feat_dim=512,
    num_points=20000,
    num_seeds=1024,
    score_decode="softmax",
)

PRESETS: dict[str, dict] = {
    "official": dict(_COMMON, planes=(32, 64, 128, 256, 192, 192, 192, 192), init_dim=32),
    "paper": dict(_COMMON, planes=(12, 24, 48, 96, 72, 72, 72, 72), init_dim=12),
    "tiny": dict(_COMMON, planes=(8, 16, 24, 32, 24, 24, 24, 24), init_dim=8, seed_feat_dim=48, crop_dim=48,
                 head_dim=16, num_points=10000, num_seeds=128),
}
