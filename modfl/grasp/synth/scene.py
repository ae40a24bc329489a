"""Cluttered tabletop scenes: rejection-sampled placement, camera views, raycast depth with Kinect-like noise.

Frames: the table frame has z up and the table top at z = 0; cameras follow OpenCV (x right, y down,
z forward). Object poses are object -> table 4x4 matrices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modfl.grasp.synth.library import LibraryObject, sample_surface

TABLE_HALF = 0.6
TABLE_THICK = 0.05


@dataclass
class SceneLayout:
    obj_ids: list[int]
    poses: np.ndarray  # (n,4,4) object -> table


def _mesh_in(o3d_scene, v: np.ndarray, f: np.ndarray) -> int:
    import open3d as o3d

    return o3d_scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def place_objects(objs: list[LibraryObject], rng: np.random.Generator, region=(0.30, 0.24),
                  clearance: float = 0.001, tries: int = 40, n_check: int = 600) -> SceneLayout:
    """Drop objects one by one at random resting poses; reject candidates closer than `clearance` to placed ones.

    The test runs both ways (candidate samples against placed meshes, placed samples against the
    candidate), which rules out interpenetration while allowing touching clutter.
    """
    import open3d as o3d

    placed_ids, poses = [], []
    placed_v: list[np.ndarray] = []
    placed_f: list[np.ndarray] = []
    placed_s: list[np.ndarray] = []
    for obj in objs:
        samples, _ = sample_surface(obj.vertices, obj.triangles, n_check, rng)
        for _ in range(tries):
            r = rng.choice(len(obj.rest_weights), p=obj.rest_weights)
            T = np.eye(4)
            T[:3, :3] = _yaw(rng.uniform(0, 2 * np.pi)) @ obj.rest_rotations[r]
            T[:3, 3] = [rng.uniform(-region[0] / 2, region[0] / 2), rng.uniform(-region[1] / 2, region[1] / 2), obj.rest_heights[r]]
            v = obj.vertices @ T[:3, :3].T + T[:3, 3]
            s = samples @ T[:3, :3].T + T[:3, 3]
            if placed_v:
                others = o3d.t.geometry.RaycastingScene()
                for pv, pf in zip(placed_v, placed_f):
                    _mesh_in(others, pv, pf)
                d1 = others.compute_signed_distance(o3d.core.Tensor(s.astype(np.float32))).numpy()
                if d1.min() < clearance:
                    continue
                mine = o3d.t.geometry.RaycastingScene()
                _mesh_in(mine, v, obj.triangles)
                d2 = mine.compute_signed_distance(o3d.core.Tensor(np.concatenate(placed_s).astype(np.float32))).numpy()
                if d2.min() < clearance:
                    continue
            placed_ids.append(obj.obj_id)
            poses.append(T)
            placed_v.append(v)
            placed_f.append(obj.triangles)
            placed_s.append(s)
            break
    return SceneLayout(placed_ids, np.asarray(poses).reshape(-1, 4, 4))


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera -> table 4x4 for an OpenCV camera at `eye` looking at `target`, image 'down' towards -z of the table."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    if np.linalg.norm(x) < 1e-8:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def sample_cameras(n_views: int, rng: np.random.Generator, dist=(0.45, 0.65), elev_deg=(45.0, 85.0)) -> np.ndarray:
    """(n,4,4) camera -> table poses around the table centre."""
    out = []
    for _ in range(n_views):
        d = rng.uniform(*dist)
        el = np.deg2rad(rng.uniform(*elev_deg))
        az = rng.uniform(0, 2 * np.pi)
        eye = d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        target = np.array([rng.normal(0, 0.01), rng.normal(0, 0.01), 0.0])
        out.append(look_at(eye, target))
    return np.asarray(out)


@dataclass
class Render:
    depth_m: np.ndarray  # (H,W) float32 noiseless z-depth, inf where nothing is hit
    seg: np.ndarray  # (H,W) uint8: 0 table/background, obj_id+1
    normals_cam: np.ndarray  # (H,W,3) float32 surface normals in the camera frame
    rgb: np.ndarray  # (H,W,3) uint8


def object_color(obj_id: int) -> np.ndarray:
    rng = np.random.default_rng([99, obj_id])
    return 0.25 + 0.7 * rng.random(3)


def render(objs_v: list[np.ndarray], objs_f: list[np.ndarray], obj_ids: list[int], cam_to_table: np.ndarray,
           K: np.ndarray, width: int, height: int) -> Render:
    """Raycast the table and the posed objects (table-frame vertices) from one pinhole camera."""
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    box = o3d.geometry.TriangleMesh.create_box(2 * TABLE_HALF, 2 * TABLE_HALF, TABLE_THICK)
    bv = np.asarray(box.vertices) + np.array([-TABLE_HALF, -TABLE_HALF, -TABLE_THICK])
    table_id = _mesh_in(rs, bv, np.asarray(box.triangles))
    id_map = {table_id: 0}
    for v, f, oid in zip(objs_v, objs_f, obj_ids):
        id_map[_mesh_in(rs, v, f)] = oid + 1
    world_to_cam = np.linalg.inv(cam_to_table)
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K.astype(np.float64)), o3d.core.Tensor(world_to_cam.astype(np.float64)), width, height)
    hit = rs.cast_rays(rays)
    t = hit["t_hit"].numpy()
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    nrm = hit["primitive_normals"].numpy()
    lut = np.zeros(max(id_map) + 2, dtype=np.uint8)
    for g, s in id_map.items():
        lut[g] = s
    valid = np.isfinite(t)
    seg = np.where(valid, lut[np.clip(gid, 0, len(lut) - 1)], 0).astype(np.uint8)
    normals_cam = (nrm @ world_to_cam[:3, :3].T).astype(np.float32)
    # Lambertian shading under a head light; colour per object, grey table
    d = rays.numpy()[..., 3:]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    shade = np.clip(-np.einsum("hwk,hwk->hw", nrm, d), 0.0, 1.0)
    palette = np.zeros((256, 3))
    palette[0] = 0.55
    for oid in obj_ids:
        palette[oid + 1] = object_color(oid)
    rgb = palette[seg] * (0.35 + 0.65 * shade[..., None])
    rgb = np.where(valid[..., None], rgb, 0.0)
    # rays have unit z in the camera frame, so t_hit is the z-depth
    return Render(t.astype(np.float32), seg, normals_cam, (rgb * 255).astype(np.uint8))


def kinect_noise(depth_m: np.ndarray, normals_cam: np.ndarray, K: np.ndarray, rng: np.random.Generator,
                 edge_jump: float = 0.02, edge_drop: float = 0.5, grazing_deg: float = 80.0,
                 random_drop: float = 0.01) -> np.ndarray:
    """Noisy uint16 millimetre depth (0 = no reading).

    Axial noise after Nguyen et al. 2012: sigma = 1.2 mm + 1.9 mm (z-0.4)^2 + 0.1 mm theta^2 / (pi/2-theta)^2 / sqrt(z);
    drops at depth discontinuities (> edge_jump, with probability edge_drop), at grazing incidence, and at random.
    """
    h, w = depth_m.shape
    z = depth_m.astype(np.float64)
    valid = np.isfinite(z)
    z0 = np.where(valid, z, 0.0)
    u = (np.arange(w) - K[0, 2]) / K[0, 0]
    v = (np.arange(h) - K[1, 2]) / K[1, 1]
    ray = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((h, w))), axis=-1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    cos_t = np.abs(np.einsum("hwk,hwk->hw", normals_cam.astype(np.float64), ray))
    theta = np.arccos(np.clip(cos_t, 0.0, 1.0))
    theta_c = np.minimum(theta, np.deg2rad(89.0))
    sigma = 0.0012 + 0.0019 * (z0 - 0.4) ** 2 + 0.0001 * theta_c ** 2 / (np.pi / 2 - theta_c) ** 2 / np.sqrt(np.maximum(z0, 0.1))
    noisy = z0 + rng.normal(size=z.shape) * sigma
    jump = np.zeros((h, w), dtype=bool)
    zp = np.where(valid, z0, 10.0)
    dx = np.abs(np.diff(zp, axis=1)) > edge_jump
    dy = np.abs(np.diff(zp, axis=0)) > edge_jump
    jump[:, 1:] |= dx
    jump[:, :-1] |= dx
    jump[1:, :] |= dy
    jump[:-1, :] |= dy
    drop = (jump & (rng.random((h, w)) < edge_drop)) | (theta > np.deg2rad(grazing_deg)) | (rng.random((h, w)) < random_drop)
    keep = valid & ~drop & (noisy > 0)
    mm = np.rint(np.where(keep, noisy, 0.0) * 1000.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)
