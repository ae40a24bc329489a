"""Headless debug pictures of a GraspNet-format root (raycast + matplotlib; never an OpenGL window).

`render_figures(root, out_dir, scene_id=0)` writes three PNGs: the noisy depth / label / RGB of frame 0, the
sampled point cloud coloured by object (what the model sees), and a few collision-free labelled grasps drawn
as GraspNet gripper boxes, raycast together with the scene from the frame's camera.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from modfl.grasp import layout
from modfl.grasp.fileio import load_mat, load_npz, load_png
from modfl.grasp.gripper import GRASPNET_GRIPPER


def _box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return c, f


def gripper_mesh(R: np.ndarray, t: np.ndarray, width: float, depth: float, g=GRASPNET_GRIPPER):
    """Triangle mesh (V,3),(F,3) of the gripper boxes of one grasp, plus a short approach handle."""
    h, fw, db = g.height / 2, g.finger_width, g.depth_base
    parts = [
        _box([-db, -width / 2 - fw, -h], [depth, -width / 2, h]),
        _box([-db, width / 2, -h], [depth, width / 2 + fw, h]),
        _box([-db - fw, -width / 2 - fw, -h], [-db, width / 2 + fw, h]),
        _box([-db - fw - 0.04, -fw / 2, -fw / 2], [-db - fw, fw / 2, fw / 2]),
    ]
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v @ R.T + t)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def render_figures(root: str | Path, out_dir: str | Path, scene_id: int = 0, camera: str = layout.DEFAULT_CAMERA,
                   n_grasps: int = 6, seed: int = 0) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import open3d as o3d

    root, out_dir = Path(root), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = layout.frame_paths(root, scene_id, camera, 0)
    depth = load_png(paths["depth"], np.uint16)
    return [
        _depth_figure(plt, depth, load_png(paths["label"], np.uint8), load_png(paths["rgb"], np.uint8),
                      out_dir / "data_scene_depth.png"),
        _cloud_figure(plt, root, scene_id, camera, seed, out_dir / "data_scene_cloud.png"),
        _grasps_figure(plt, o3d, root, scene_id, camera, paths, depth.shape, n_grasps, seed,
                       out_dir / "data_scene_grasps.png"),
    ]


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _depth_figure(plt, depth: np.ndarray, seg: np.ndarray, rgb: np.ndarray, path: Path) -> Path:
    """The noisy depth, the label image and the RGB of a frame, side by side."""
    fig, ax = plt.subplots(1, 3, figsize=(15, 3.2))
    d = np.where(depth > 0, depth / 1000.0, np.nan)
    im = ax[0].imshow(d, cmap="viridis")
    fig.colorbar(im, ax=ax[0], label="depth [m]", fraction=0.03)
    ax[0].set_title("depth (Kinect-like noise, holes = 0)")
    ax[1].imshow(seg, cmap="tab20", interpolation="nearest")
    ax[1].set_title("label: obj_id+1 (0: table, background, no depth)")
    ax[2].imshow(rgb)
    ax[2].set_title("rgb (shaded, for completeness)")
    for a in ax:
        a.axis("off")
    return _save(plt, fig, path)


def _cloud_figure(plt, root: Path, scene_id: int, camera: str, seed: int, path: Path) -> Path:
    """The sampled point cloud of frame 0 (what the model sees), coloured by object."""
    from modfl.grasp.reader import GraspNetFrames
    from modfl.grasp.synth.scene import object_color

    s = GraspNetFrames(root, scene_ids=[scene_id], camera=camera, num_points=20000, labels=False).load_frame(
        scene_id, 0, np.random.default_rng(seed))
    pts, sg = s["point_clouds"], s["seg"]
    col = np.array([object_color(int(v) - 1) if v > 0 else (0.75, 0.75, 0.75) for v in sg])
    fig = plt.figure(figsize=(7, 6))
    a3 = fig.add_subplot(projection="3d")
    order = np.argsort(sg)  # table first, objects on top
    a3.scatter(pts[order, 0], pts[order, 1], pts[order, 2], c=col[order], s=0.6, depthshade=False)
    a3.view_init(elev=-70, azim=-90)
    a3.set_xlabel("x [m]")
    a3.set_ylabel("y [m]")
    a3.set_zlabel("z [m]")
    a3.set_title("sampled cloud (20000 points, workspace mask) coloured by object")
    return _save(plt, fig, path)


def _grasps_figure(plt, o3d, root: Path, scene_id: int, camera: str, paths: dict, shape: tuple[int, int],
                   n_grasps: int, seed: int, path: Path) -> Path:
    """A few collision-free labelled grasps as gripper boxes, raycast with the scene from camera 0."""
    from modfl.grasp.synth.scene import object_color

    meta = load_mat(paths["meta"])
    coll = load_npz(layout.collision_label_path(root, scene_id))
    rng = np.random.default_rng(seed)
    rs = o3d.t.geometry.RaycastingScene()
    colors = {}

    def add(v, f, color):
        gid = rs.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
        colors[gid] = color

    cam_to_table = np.load(layout.camera_dir(root, scene_id, camera) / "cam0_wrt_table.npy")
    T_tc = np.linalg.inv(cam_to_table)  # table -> camera 0
    tv = np.array([[x, y, 0.0] for y in (-0.6, 0.6) for x in (-0.6, 0.6)])
    add(tv @ T_tc[:3, :3].T + T_tc[:3, 3], np.array([[0, 1, 2], [1, 3, 2]]), np.array([0.7, 0.7, 0.7]))
    grasp_list = _labelled_grasps(root, meta, coll, lambda v, f, oid: add(v, f, object_color(oid)))
    chosen = _one_per_object(grasp_list, rng, n_grasps)
    for gv, gf in _grasp_meshes(grasp_list, chosen):
        add(gv, gf, np.array([0.9, 0.1, 0.1]))
    img = _shaded_image(o3d, rs, colors, meta["intrinsic_matrix"], shape)
    fig, ax = plt.subplots(figsize=(8, 4.8))
    ax.imshow(np.clip(img, 0, 1))
    ax.set_title(f"scene {scene_id}: {len(chosen)} collision-free labelled grasps (mu <= 0.4) as gripper boxes")
    ax.axis("off")
    return _save(plt, fig, path)


def _labelled_grasps(root: Path, meta: dict, coll: dict, add_object) -> list[tuple]:
    """Every collision-free (`coll`: the scene's collision labels) labelled grasp with mu <= 0.4 of the frame's
    objects; `add_object(v, f, obj_id)` gets each object's posed mesh on the way."""
    poses = meta["poses"]
    ids = (meta["cls_indexes"].reshape(-1) - 1).astype(int)
    grasp_list = []
    for i, oid in enumerate(ids):
        v, f = _read_obj(layout.model_dir(root, oid) / "textured.obj")
        P = poses[:, :, i]
        add_object(v @ P[:, :3].T + P[:, 3], f, int(oid))
        lab = load_npz(layout.object_label_path(root, oid))
        mu, width = lab["scores"], lab["offsets"][..., 2]
        good = (mu > 0) & (mu <= 0.4) & ~coll[f"arr_{i}"]
        for p_i, v_i, a_i, d_i in np.argwhere(good):
            grasp_list.append((i, p_i, v_i, a_i, d_i, lab["points"][p_i], width[p_i, v_i, a_i, d_i], P))
    return grasp_list


def _one_per_object(grasp_list: list[tuple], rng: np.random.Generator, n_grasps: int) -> list[int]:
    """Up to `n_grasps` grasps in a random order, one per object (it keeps the picture readable)."""
    seen_obj, chosen = set(), []
    for j in rng.permutation(len(grasp_list)) if grasp_list else []:
        if grasp_list[j][0] not in seen_obj:
            seen_obj.add(grasp_list[j][0])
            chosen.append(j)
        if len(chosen) >= n_grasps:
            break
    return chosen


def _grasp_meshes(grasp_list: list[tuple], chosen: list[int]):
    from modfl.grasp.geometry import ANGLE_BINS, DEPTH_BINS, generate_views, viewpoint_params_to_matrix

    views = generate_views(300)
    for j in chosen:
        i, p_i, v_i, a_i, d_i, pt, w, P = grasp_list[j]
        R_obj = viewpoint_params_to_matrix(-views[v_i], ANGLE_BINS[a_i])
        R = P[:, :3] @ R_obj
        t = P[:, :3] @ pt + P[:, 3]
        yield gripper_mesh(R, t, float(w), float(DEPTH_BINS[d_i]))


def _shaded_image(o3d, rs, colors: dict, K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) picture of the raycast scene from a pinhole camera at the origin, each geometry in its colour."""
    h, w_img = shape
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(np.array(K.tolist(), dtype=np.float64)), o3d.core.Tensor(np.eye(4)), w_img, h)
    hit = rs.cast_rays(rays)
    gid = hit["geometry_ids"].numpy()
    nrm = hit["primitive_normals"].numpy()
    dirs = rays.numpy()[..., 3:]
    dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    shade = 0.35 + 0.65 * np.abs(np.einsum("hwk,hwk->hw", nrm, dirs))
    img = np.ones((h, w_img, 3))
    for g, c in colors.items():
        m = gid == g
        img[m] = np.asarray(c) * shade[m, None]
    return img


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    v, f = [], []
    for line in Path(path).read_text().splitlines():
        if line.startswith("v "):
            v.append([float(t) for t in line.split()[1:4]])
        elif line.startswith("f "):
            f.append([int(t.split("/")[0]) - 1 for t in line.split()[1:4]])
    return np.asarray(v), np.asarray(f, dtype=np.int64)
