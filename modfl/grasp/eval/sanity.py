"""Evaluator sanity on a GraspNet-format root: ground-truth grasps, perturbed ones and random ones.

Ground truth follows graspnetAPI's ``loadGrasp``: for every label point p, view v, angle a, depth d of
an object with 0 < μ ≤ max_mu and no scene collision, a grasp at p with rotation
pose_R · R(−view_v, angle), score 1.1 − μ, moved into the frame's camera by the object's pose.

``python -m modfl.grasp.eval.sanity ROOT [--camera kinect] [--n 200] [--contacts sdf|mesh]`` prints AP for the three sets.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from modfl.errors import DataError
from modfl.grasp.eval.frame import evaluate_frame
from modfl.grasp.eval.scene import SceneLoader, scenes_in_root
from modfl.grasp.geometry import generate_views, make_grasp_array, viewpoint_params_to_matrix


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DataError(f"{path}: missing; ground-truth grasps need the object and scene grasp labels")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def ground_truth_grasps(root: Path, scene_id: int, ann_id: int, loader: SceneLoader, max_mu: float = 0.4) -> np.ndarray:
    """All collision-free GT grasps with 0 < μ ≤ max_mu of one frame, (N, 17) in its camera frame."""
    root = Path(root)
    sdir = root / "scenes" / f"scene_{scene_id:04d}"
    scene_ids = [int(x) for x in (sdir / "object_id_list.txt").read_text().split()]
    collision = _load_npz(root / "collision_label" / f"scene_{scene_id:04d}" / "collision_labels.npz")
    ann_ids, poses = loader.poses(scene_id, ann_id)
    pose_of = dict(zip(ann_ids, poses))
    views = generate_views()
    out = []
    for i, obj_id in enumerate(scene_ids):
        lab = _load_npz(root / "grasp_label" / f"{obj_id:03d}_labels.npz")
        mu = lab["scores"]
        ok = (mu > 0) & (mu <= max_mu) & ~collision[f"arr_{i}"].astype(bool)
        p, v, a, d = np.nonzero(ok)
        if len(p) == 0 or obj_id not in pose_of:
            continue
        offs = lab["offsets"][p, v, a, d]
        rot = viewpoint_params_to_matrix(-views[v], offs[:, 0])
        pose = pose_of[obj_id]
        out.append(
            make_grasp_array(
                1.1 - mu[p, v, a, d],
                offs[:, 2],
                offs[:, 1],
                np.einsum("ij,gjk->gik", pose[:3, :3], rot),
                lab["points"][p] @ pose[:3, :3].T + pose[:3, 3],
                object_ids=obj_id,
            )
        )
    return np.concatenate(out) if out else np.zeros((0, 17))


def _axis_angle(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    k = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    kx = np.zeros((len(k), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx = kx - np.swapaxes(kx, 1, 2)
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def perturb_grasps(grasps: np.ndarray, rng: np.random.Generator, shift: float = 0.005, angle_deg: float = 10.0) -> np.ndarray:
    """Each grasp moved by ``shift`` metres and turned by ``angle_deg`` about random axes."""
    g = grasps.copy()
    n = len(g)
    direction = rng.normal(size=(n, 3))
    g[:, 13:16] += shift * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    turn = _axis_angle(rng.normal(size=(n, 3)), np.full(n, np.radians(angle_deg)))
    g[:, 4:13] = (turn @ g[:, 4:13].reshape(-1, 3, 3)).reshape(-1, 9)
    return g


def random_grasps(scene, n: int, rng: np.random.Generator) -> np.ndarray:
    """Random poses near the objects' surfaces: uniform rotations, widths and depths."""
    cloud = np.concatenate(scene.posed_points())
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rot = _axis_angle(q[:, 1:] + 1e-12, 2 * np.arccos(np.clip(np.abs(q[:, 0]), 0, 1)))
    trans = cloud[rng.integers(0, len(cloud), n)] + rng.normal(scale=0.01, size=(n, 3))
    return make_grasp_array(rng.random(n), rng.uniform(0.01, 0.1, n), rng.choice([0.01, 0.02, 0.03, 0.04], n), rot, trans)


def run(root: Path, camera: str = "kinect", n: int = 200, split: str = "all", seed: int = 0, top_k: int = 50,
        contacts: str = "sdf") -> dict:
    loader = SceneLoader(root, camera)
    rng = np.random.default_rng(seed)
    aps: dict[str, list[float]] = {"gt": [], "perturbed": [], "random": []}
    for scene_id in scenes_in_root(root, split):
        for ann in loader.frame_ids(scene_id):
            frame = loader.frame(scene_id, ann)
            gt = ground_truth_grasps(root, scene_id, ann, loader)
            gt = gt[rng.permutation(len(gt))[:n]]
            aps["gt"].append(evaluate_frame(gt, frame, top_k, contacts=contacts).ap)
            aps["perturbed"].append(evaluate_frame(perturb_grasps(gt, rng), frame, top_k, contacts=contacts).ap)
            aps["random"].append(evaluate_frame(random_grasps(frame, n, rng), frame, top_k, contacts=contacts).ap)
    return {k: float(np.mean(v)) if v else None for k, v in aps.items()} | {"frames": len(aps["gt"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--camera", default="kinect")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--split", default="all")
    ap.add_argument("--top-k", type=int, default=50)
    ap.add_argument("--contacts", default="sdf", choices=("sdf", "mesh"))
    args = ap.parse_args()
    print(run(args.root, args.camera, args.n, args.split, top_k=args.top_k, contacts=args.contacts))


if __name__ == "__main__":
    main()
