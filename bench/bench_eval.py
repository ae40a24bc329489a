"""Benchmark: GraspNet AP evaluation time per frame for 50 / 200 / 1000 predicted grasps.

Scene: 6 boxes and cylinders (3–8 cm) on a table (graspnetAPI's 93,750-point table grid), camera 0.5 m away.
Predictions: grasps aimed at random model-surface points with jittered approach, angle, width and depth
(a realistic mix of successes, collisions and misses).

Both contact backends are timed (``sdf``: graspnetAPI's Dex-Net march on a voxel SDF, here computed from each
mesh with 32 cells along its longest side; ``mesh``: exact raycasts). Printed ratios, all measured in this process:
* vs a per-grasp loop: the same collision + force-closure stages called one grasp at a time
  (the structure of graspnetAPI's evaluator, without its SDF cost);
* vs the reference: graspnetAPI spends ≈ 0.4 s per non-colliding grasp in Dex-Net force closure
  (spec, measured on 2-core x86-64); ratio = 0.4 s × non-colliding grasps / our frame time.

Usage: OMP_NUM_THREADS=1 .venv/bin/python bench/bench_eval.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import open3d as o3d

from modfl.grasp.eval import ObjectModel, SceneGeometry, evaluate_frame
from modfl.grasp.eval.frame import CROP_MARGIN
from modfl.grasp.eval.scene import sample_surface, table_grid_points, voxel_downsample
from modfl.grasp.eval.frame import CONTACT_MODES
from modfl.grasp.forceclosure import grasp_min_friction
from modfl.grasp.geometry import make_grasp_array, viewpoint_params_to_matrix
from modfl.grasp.gripper import check_points

REFERENCE_S_PER_GRASP = 0.4


def build_scene(seed: int = 0) -> SceneGeometry:
    rng = np.random.default_rng(seed)
    objects, poses = [], []
    for i in range(6):
        if i % 2 == 0:
            size = rng.uniform(0.03, 0.08, 3)
            mesh = o3d.geometry.TriangleMesh.create_box(*size)
            mesh.translate(-size / 2)
            height = size[2]
        else:
            r, height = rng.uniform(0.015, 0.035), rng.uniform(0.04, 0.08)
            mesh = o3d.geometry.TriangleMesh.create_cylinder(r, height, resolution=32, split=4)
        v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        objects.append(ObjectModel(i, voxel_downsample(sample_surface(v, t, 0.004, seed=i)), v, t))
        pose = np.eye(4)
        yaw = rng.uniform(0, np.pi)
        pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
        pose[:3, 3] = [(i % 3 - 1) * 0.1, (i // 3 - 0.5) * 0.1, 0.55 - height / 2]
        poses.append(pose)
    to_table = np.diag([1.0, -1.0, -1.0, 1.0])
    to_table[2, 3] = 0.55
    to_cam = np.linalg.inv(to_table)
    return SceneGeometry(
        objects=objects,
        poses=np.stack(poses),
        table_plane=to_table[2].copy(),
        table_points=table_grid_points() @ to_cam[:3, :3].T + to_cam[:3, 3],
    )


def predicted_grasps(scene: SceneGeometry, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    posed = scene.posed_points()
    cloud = np.concatenate(posed)
    target = cloud[rng.integers(0, len(cloud), n)]
    approach = np.array([0.0, 0.0, 1.0]) + rng.normal(scale=0.4, size=(n, 3))
    rot = viewpoint_params_to_matrix(approach, rng.uniform(0, np.pi, n))
    depth = rng.choice([0.01, 0.02, 0.03, 0.04], n)
    trans = target + rng.normal(scale=0.005, size=(n, 3)) - depth[:, None] * rot[:, :, 0]
    return make_grasp_array(rng.random(n), rng.uniform(0.04, 0.1, n), depth, rot, trans)


def per_grasp_loop(scene: SceneGeometry, res, contacts: str) -> float:
    """The collision + force-closure stages one grasp at a time, on the grasps the evaluator kept."""
    posed = scene.posed_points()
    models = np.concatenate(posed)
    lo, hi = models.min(axis=0) - CROP_MARGIN, models.max(axis=0) + CROP_MARGIN
    tp = scene.table_points
    cloud = np.concatenate(posed + [tp[np.all((tp > lo) & (tp < hi), axis=1)]])  # same pre-crop as the evaluator
    t0 = time.perf_counter()
    for g, i in zip(res.grasps, res.object_index):
        rot, trans, w, d = g[4:13].reshape(1, 3, 3), g[13:16][None], g[1:2], g[3:4]
        lo, hi = posed[i].min(axis=0) - CROP_MARGIN, posed[i].max(axis=0) + CROP_MARGIN
        crop = cloud[np.all((cloud > lo) & (cloud < hi), axis=1)]
        local = (crop - trans) @ rot[0]
        hit = (np.abs(local[:, 2]) < 0.01) & (local[:, 0] > -0.03) & (local[:, 0] < d) & (np.abs(local[:, 1]) < w / 2 + 0.01)
        chk = check_points(crop[hit], rot, trans, w, d)
        if not chk.failed[0]:
            pose = scene.poses[i]
            grasp_min_friction(scene.objects[i].contact_surface(contacts), pose[:3, :3].T @ rot,
                               (trans - pose[:3, 3]) @ pose[:3, :3], w, d)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    scene = build_scene()
    for o in scene.objects:  # built once per object, as the dump evaluator caches them
        _ = o.raycaster, o.sdf
    for mode in CONTACT_MODES:
        evaluate_frame(predicted_grasps(scene, 50, 99), scene, contacts=mode)  # warm-up
    print(f"{'N':>5} {'contacts':>8} {'frame ms':>9} {'evaluated':>9} {'non-coll':>8} {'succ':>5} {'AP':>6} "
          f"{'loop ms':>8} {'vs loop':>8} {'vs ref':>8}")
    for n in (50, 200, 1000):
        for mode in CONTACT_MODES:
            times, loops = [], []
            for r in range(args.repeats):
                g = predicted_grasps(scene, n, seed=r)
                t0 = time.perf_counter()
                res = evaluate_frame(g, scene, contacts=mode)
                times.append(time.perf_counter() - t0)
                loops.append(per_grasp_loop(scene, res, mode))
            t = float(np.median(times))
            loop = float(np.median(loops))
            non_colliding = int((~(res.collision | res.empty)).sum())
            ref = REFERENCE_S_PER_GRASP * non_colliding
            print(
                f"{n:5d} {mode:>8} {1e3 * t:9.1f} {len(res.min_friction):9d} {non_colliding:8d} "
                f"{int((res.min_friction > 0).sum()):5d} {res.ap:6.1f} {1e3 * loop:8.1f} {loop / t:7.1f}x {ref / t:7.0f}x"
            )
    print("vs loop = per-grasp collision+force-closure loop time / full vectorised frame time; "
          "vs ref = (0.4 s × non-colliding grasps) / frame time (last repeat's grasps)")


if __name__ == "__main__":
    main()
