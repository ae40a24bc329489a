"""What the evaluator needs from a GraspNet-format root: object models, per-frame poses, the table.

This is deliberately separate from the training-sample reader: it reads only

* ``models/%03d/nontextured.ply`` — its vertices, voxel-downsampled at 8 mm (graspnetAPI), give the
  model points for object assignment and collision; its triangles (or ``textured.obj``'s, preferred)
  give the mesh for the raycast contact backend;
* ``models/%03d/textured.sdf`` — the voxel SDF graspnetAPI marches for contacts (read on first use;
  objects without one get an SDF computed from their mesh);
* ``scenes/scene_%04d/<camera>/annotations/%04d.xml`` (or ``meta/%04d.mat``) — object → camera poses,
  rounded to float32 as graspnetAPI's ``parse_posevector`` stores them;
* ``camera_poses.npy`` and ``cam0_wrt_table.npy`` — where the table is in each frame.

A coarse mesh (edges longer than two voxels, e.g. an 8-vertex box) has too few vertices to stand for
its surface, so its model points are then taken from a deterministic area-weighted surface sampling
instead; scanned GraspNet meshes are dense and keep graspnetAPI's vertex behaviour.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Optional

import numpy as np

from modfl.errors import DataError
from modfl.grasp import layout

VOXEL_SIZE = 0.008


@dataclass
class ObjectModel:
    """One object's model in its own frame."""

    obj_id: int
    points: np.ndarray  # (Ni, 3) voxelised model points
    vertices: np.ndarray  # (V, 3) mesh for contacts
    triangles: np.ndarray  # (T, 3)
    sdf_path: Optional[Path] = None  # textured.sdf, the grid graspnetAPI finds contacts on

    @cached_property
    def raycaster(self):
        from modfl.grasp.forceclosure import make_raycasting_scene

        return make_raycasting_scene((self.vertices, self.triangles))

    @cached_property
    def sdf(self):
        """The object's :class:`~modfl.grasp.sdf.SignedDistanceGrid` (from ``sdf_path``, else from the mesh)."""
        from modfl.grasp.sdf import SignedDistanceGrid

        if self.sdf_path is not None:
            return SignedDistanceGrid.from_file(self.sdf_path)
        return SignedDistanceGrid.from_mesh(self.vertices, self.triangles)

    def contact_surface(self, contacts: str):
        """What :func:`modfl.grasp.forceclosure.find_contacts` marches: the SDF ("sdf") or the mesh ("mesh")."""
        return self.sdf if contacts == "sdf" else self.raycaster


@dataclass
class SceneGeometry:
    """One frame: the objects, their object→camera poses, and the table in the camera frame.

    ``table_points`` is graspnetAPI's 1 m × 1 m × 5 cm grid of table points (8 mm spacing) and
    ``table_plane`` the same table top as an analytic plane (a, b, c, d), height = (a, b, c)·p + d;
    either may be None.
    """

    objects: list[ObjectModel]
    poses: np.ndarray  # (n, 4, 4)
    table_plane: np.ndarray | None = None
    table_points: np.ndarray | None = None
    name: str = "frame"
    _posed: list[np.ndarray] | None = field(default=None, repr=False)

    def posed_points(self) -> list[np.ndarray]:
        """Model points of every object in the camera frame."""
        if self._posed is None:
            self._posed = [o.points @ p[:3, :3].T + p[:3, 3] for o, p in zip(self.objects, self.poses)]
        return self._posed


def table_grid_points(size: float = 1.0, thickness: float = 0.05, spacing: float = 0.008) -> np.ndarray:
    """graspnetAPI's table: a grid over x, y ∈ [−size/2, size/2], z ∈ [−thickness, 0] (table frame)."""
    xs = np.linspace(0.0, size, int(size / spacing)) - size / 2
    zs = np.linspace(0.0, thickness, int(thickness / spacing)) - thickness
    gx, gy, gz = np.meshgrid(xs, xs, zs, indexing="xy")
    return np.stack([gx, gy, gz], axis=-1).reshape(-1, 3)


def voxel_downsample(points: np.ndarray, voxel: float = VOXEL_SIZE) -> np.ndarray:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(cloud.voxel_down_sample(voxel).points)


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, spacing: float, seed: int) -> np.ndarray:
    """Deterministic area-weighted surface samples, about one per spacing² of area."""
    tri = vertices[triangles]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = int(np.ceil(area.sum() / spacing**2)) + 1
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def _ply_has_faces(path: Path) -> bool:
    with open(path, "rb") as f:
        header = f.read(4096).split(b"end_header")[0]
    for line in header.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"face":
            return int(parts[2]) > 0
    return False


def load_object_model(root: Path, obj_id: int, voxel: float = VOXEL_SIZE) -> ObjectModel:
    """Read ``models/%03d`` into an :class:`ObjectModel`."""
    import open3d as o3d

    folder = Path(root) / "models" / f"{obj_id:03d}"
    ply = folder / "nontextured.ply"
    if not ply.is_file():
        raise DataError(f"{ply}: object model missing; the evaluator needs models/{obj_id:03d}/nontextured.ply")
    if _ply_has_faces(ply):
        mesh = o3d.io.read_triangle_mesh(str(ply))
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        triangles = np.asarray(mesh.triangles, dtype=np.int64)
    else:  # a points-only PLY (GraspNet's and the synthetic root's): read it as a cloud, quietly
        vertices = np.asarray(o3d.io.read_point_cloud(str(ply)).points, dtype=np.float64)
        triangles = np.zeros((0, 3), dtype=np.int64)
    if len(vertices) == 0:
        raise DataError(f"{ply}: no vertices; write the object's mesh (metres, object frame) there")
    surf_v, surf_t = vertices, triangles
    obj = folder / "textured.obj"
    if obj.is_file():
        textured = o3d.io.read_triangle_mesh(str(obj))
        if len(textured.triangles):
            surf_v = np.asarray(textured.vertices, dtype=np.float64)
            surf_t = np.asarray(textured.triangles, dtype=np.int64)
    if len(surf_t) == 0:
        raise DataError(
            f"{folder}: no triangles in nontextured.ply or textured.obj; force closure needs the object's surface mesh"
        )
    points = vertices
    if len(triangles):
        edges = vertices[triangles] - vertices[np.roll(triangles, 1, axis=1)]
        if np.linalg.norm(edges, axis=2).max() > 2 * voxel:
            points = np.concatenate([vertices, sample_surface(vertices, triangles, voxel / 2, seed=obj_id)])
    sdf = folder / "textured.sdf"
    return ObjectModel(
        obj_id=obj_id,
        points=voxel_downsample(points, voxel),
        vertices=surf_v,
        triangles=surf_t,
        sdf_path=sdf if sdf.is_file() else None,
    )


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(w, x, y, z) → 3×3, normalising the quaternion first."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def read_annotation_poses(path: Path) -> tuple[list[int], np.ndarray]:
    """Object ids and (n, 4, 4) object→camera poses from a GraspNet ``annotations/%04d.xml``."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise DataError(f"{path}: cannot read annotation XML ({exc}); regenerate the root or restore the file") from None
    ids, poses = [], []
    for i, obj in enumerate(root.iter("obj")):
        try:
            obj_id = int(obj.findtext("obj_id"))
            pos = np.array(obj.findtext("pos_in_world").split(), dtype=np.float64)
            quat = np.array(obj.findtext("ori_in_world").split(), dtype=np.float64)
        except (TypeError, ValueError, AttributeError):
            raise DataError(
                f"{path}: <obj> #{i} needs <obj_id>, <pos_in_world>x y z</pos_in_world> and "
                "<ori_in_world>qw qx qy qz</ori_in_world>"
            ) from None
        if pos.shape != (3,) or quat.shape != (4,) or not np.isfinite(pos).all() or not np.any(quat):
            raise DataError(f"{path}: <obj> #{i} (id {obj_id}) has a malformed position or quaternion")
        pose = np.eye(4)
        pose[:3, :3] = quaternion_to_matrix(quat)
        pose[:3, 3] = pos
        ids.append(obj_id)
        poses.append(pose)
    if not ids:
        raise DataError(f"{path}: no <obj> entries; a frame needs at least one annotated object")
    return ids, np.stack(poses)


def read_meta_poses(path: Path) -> tuple[list[int], np.ndarray]:
    """Object ids (0-based) and poses from a GraspNet ``meta/%04d.mat`` (poses (3,4,n), 1-based cls_indexes)."""
    from scipy.io import loadmat

    try:
        meta = loadmat(str(path))
        poses34 = np.asarray(meta["poses"], dtype=np.float64)
        cls = np.asarray(meta["cls_indexes"]).reshape(-1).astype(np.int64)
    except Exception as exc:  # scipy raises several types for corrupt files
        raise DataError(f"{path}: cannot read meta poses ({exc}); regenerate the root or restore the file") from None
    if poses34.ndim == 2:
        poses34 = poses34[:, :, None]
    if poses34.shape[:2] != (3, 4) or poses34.shape[2] != len(cls):
        raise DataError(f"{path}: poses have shape {poses34.shape}, expected (3, 4, {len(cls)})")
    poses = np.tile(np.eye(4), (len(cls), 1, 1))
    poses[:, :3, :] = np.moveaxis(poses34, 2, 0)
    return (cls - 1).tolist(), poses


class SceneLoader:
    """Frame geometries of one scene and camera; object models are cached across scenes by id."""

    def __init__(self, root: Path, camera: str, model_cache: dict[int, ObjectModel] | None = None):
        layout.check_camera(camera)
        self.root = Path(root)
        self.camera = camera
        self.models = {} if model_cache is None else model_cache
        self._table = table_grid_points()

    def camera_dir(self, scene_id: int) -> Path:
        return self.root / "scenes" / f"scene_{scene_id:04d}" / self.camera

    def frame_ids(self, scene_id: int) -> list[int]:
        """The annotated frames present for this scene (annotation XMLs, else meta files)."""
        cam = self.camera_dir(scene_id)
        for sub, ext in (("annotations", ".xml"), ("meta", ".mat")):
            files = sorted((cam / sub).glob(f"*{ext}")) if (cam / sub).is_dir() else []
            ids = [int(f.stem) for f in files if f.stem.isdigit()]
            if ids:
                return sorted(ids)
        raise DataError(f"{cam}: no annotations/*.xml or meta/*.mat; this scene has no annotated frames")

    def model(self, obj_id: int) -> ObjectModel:
        if obj_id not in self.models:
            self.models[obj_id] = load_object_model(self.root, obj_id)
        return self.models[obj_id]

    def poses(self, scene_id: int, ann_id: int) -> tuple[list[int], np.ndarray]:
        cam = self.camera_dir(scene_id)
        xml = cam / "annotations" / f"{ann_id:04d}.xml"
        if xml.is_file():
            return read_annotation_poses(xml)
        mat = cam / "meta" / f"{ann_id:04d}.mat"
        if mat.is_file():
            return read_meta_poses(mat)
        raise DataError(f"{xml}: missing (and no meta/{ann_id:04d}.mat); the frame's object poses are needed")

    def table_transform(self, scene_id: int, ann_id: int) -> np.ndarray | None:
        """camera(ann) → table frame, or None when the scene has no camera/table poses."""
        cam = self.camera_dir(scene_id)
        cp, ct = cam / "camera_poses.npy", cam / "cam0_wrt_table.npy"
        if not (cp.is_file() and ct.is_file()):
            return None
        camera_poses = np.load(cp, allow_pickle=False)
        cam0_wrt_table = np.load(ct, allow_pickle=False)
        if camera_poses.ndim != 3 or camera_poses.shape[1:] != (4, 4) or ann_id >= len(camera_poses):
            raise DataError(f"{cp}: shape {camera_poses.shape} has no 4×4 pose for frame {ann_id}")
        if cam0_wrt_table.shape != (4, 4):
            raise DataError(f"{ct}: shape {cam0_wrt_table.shape}, expected (4, 4)")
        return cam0_wrt_table @ camera_poses[ann_id]

    def frame(self, scene_id: int, ann_id: int, scene_obj_ids: list[int] | None = None) -> SceneGeometry:
        """Geometry of one frame. ``scene_obj_ids`` fixes the object set (graspnetAPI takes it from frame 0)."""
        ids, poses = self.poses(scene_id, ann_id)
        # graspnetAPI keeps object poses in float32; the same rounding keeps boundary cases identical
        poses = poses.astype(np.float32).astype(np.float64)
        if scene_obj_ids is not None and sorted(ids) != sorted(scene_obj_ids):
            raise DataError(
                f"{self.camera_dir(scene_id)}: frame {ann_id} annotates objects {ids}, frame 0 has {scene_obj_ids}"
            )
        to_table = self.table_transform(scene_id, ann_id)
        plane = points = None
        if to_table is not None:
            plane = to_table[2].copy()
            to_cam = np.linalg.inv(to_table)
            points = self._table @ to_cam[:3, :3].T + to_cam[:3, 3]
        return SceneGeometry(
            objects=[self.model(i) for i in ids],
            poses=poses,
            table_plane=plane,
            table_points=points,
            name=f"scene_{scene_id:04d}/{self.camera}/{ann_id:04d}",
        )


def scenes_in_root(root: Path, split: str) -> list[int]:
    """Scene ids of the split (seen/similar/novel/all) that exist under ``root/scenes``."""
    if split == "all":
        wanted = [s for r in layout.EVAL_SPLIT_RANGES.values() for s in r]
    elif split in layout.EVAL_SPLIT_RANGES:
        wanted = list(layout.EVAL_SPLIT_RANGES[split])
    else:
        raise DataError(f"unknown split {split!r}; use {', '.join(layout.EVAL_SPLITS)} or all")
    return [s for s in wanted if layout.scene_dir(root, s).is_dir()]
