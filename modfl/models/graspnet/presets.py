"""Named graspnet-baseline configurations (knob name -> value).

Every preset has the released network's layer widths (1,025,964 parameters, 162 state-dict keys), so checkpoints
move between presets; they differ in how many points and seeds are sampled. `official` is `GraspNet()` with its
defaults (20000 points; SA npoints 2048/1024/512/256, so 1024 seeds); `tiny` is the CPU preset, sized by measurement
on 2 cores (docs/graspnet.md, docs/BENCHMARKS.md).
"""

from __future__ import annotations

_COMMON = dict(
    num_view=300,
    num_angle=12,
    num_depth=4,
    cylinder_radius=0.05,
    hmin=-0.02,
    hmax_list=(0.01, 0.02, 0.03, 0.04),
    crop_nsample=64,
    sa_radii=(0.04, 0.1, 0.2, 0.3),
    sa_nsamples=(64, 32, 16, 16),
    # upstream's BN momentum during its first two epochs (train.py halves it every 2 epochs); a constant here
    bn_momentum=0.5,
)

PRESETS: dict[str, dict] = {
    "official": dict(_COMMON, num_points=20000, sa_npoints=(2048, 1024, 512, 256)),
    # 5000 points, 256 seeds, 32 points per crop cylinder (the widths, and so the parameters, are unchanged)
    "tiny": dict(_COMMON, num_points=5000, sa_npoints=(1024, 256, 128, 64), crop_nsample=32),
}
