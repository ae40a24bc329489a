"""Antipodal force closure of parallel-jaw grasps (GraspNet's min-friction score).

graspnetAPI scores a grasp with Dex-Net: the two jaws start at ``c ± (w/2)·a`` — ``c = t + depth·R[:, 0]``
is the fingertip-level centre and ``a = R[:, 1]`` the closing axis — and each marches towards the
centre ``c`` (half the opening); its first surface crossing is its contact. With contacts p1, p2 and
surface normals n1, n2, Nguyen's two-contact test holds for friction μ iff both cone angles
``α_i = arccos(|n_i·(p_j − p_i)| / |n_i| / |p_j − p_i|)`` are ≤ arctan(μ). The score is the smallest μ
in ``FRICTION_COEFS`` that passes, or −1 when none does or a contact is missing.

Two contact backends, chosen by the surface object passed in:

* a :class:`modfl.grasp.sdf.SignedDistanceGrid` — Dex-Net's march on the voxel SDF (``textured.sdf``),
  plane-fit normals; this is what graspnetAPI computes (see :mod:`modfl.grasp.sdf`);
* an open3d ``RaycastingScene`` — exact raycasts against the mesh with exact face normals, one batched
  call per object (same half-width closing lines).
"""

from __future__ import annotations

import numpy as np

from modfl.grasp.contacts import Contacts
from modfl.grasp.sdf import SignedDistanceGrid, sdf_contacts

FRICTION_COEFS = np.array([0.2, 0.4, 0.6, 0.8, 1.0, 1.2])


def make_raycasting_scene(mesh):
    """An open3d RaycastingScene over one mesh (legacy TriangleMesh or (vertices, triangles) arrays)."""
    import open3d as o3d

    if isinstance(mesh, tuple):
        vertices, triangles = mesh
    else:
        vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
    )
    return scene


def find_contacts(scene, centers: np.ndarray, axes: np.ndarray, widths: np.ndarray) -> Contacts:
    """Contacts of jaws closing from ``centers ± widths/2 · axes`` towards the centres, on a mesh or an SDF."""
    if isinstance(scene, SignedDistanceGrid):
        return sdf_contacts(scene, centers, axes, widths)
    import open3d as o3d

    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    axes = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    g = centers.shape[0]
    widths = np.broadcast_to(np.asarray(widths, dtype=np.float64), (g,))
    half = (widths / 2)[:, None]
    # jaw 0 starts on the −axis side and closes along +axis up to the centre; jaw 1 mirrors it.
    origins = np.stack([centers - half * axes, centers + half * axes], axis=1)
    directions = np.stack([axes, -axes], axis=1)
    rays = np.concatenate([origins, directions], axis=2).reshape(-1, 6).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy().astype(np.float64).reshape(g, 2)
    normals = hit["primitive_normals"].numpy().astype(np.float64).reshape(g, 2, 3)
    jaw_found = np.isfinite(t_hit) & (t_hit <= half)
    found = jaw_found.all(axis=1) & (widths > 0)
    points = origins + np.where(jaw_found, t_hit, 0.0)[..., None] * directions
    points = np.where(found[:, None, None], points, np.nan)
    normals = np.where(found[:, None, None], normals, np.nan)
    return Contacts(found=found, points=points, normals=normals)


def cone_angles(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(G, 2) angles between each contact's normal line and the line to the other contact (radians).

    Coincident contacts give NaN (no closing line, so no closure).
    """
    d = points[:, 1] - points[:, 0]
    d_norm = np.linalg.norm(d, axis=1)
    n_norm = np.linalg.norm(normals, axis=2)
    # Dex-Net's order of operations (|n·d| / |n|, then / |d|) so boundary cases round the same way
    with np.errstate(invalid="ignore", divide="ignore"):
        cos0 = np.abs(np.einsum("gi,gi->g", normals[:, 0], d)) / n_norm[:, 0] / d_norm
        cos1 = np.abs(np.einsum("gi,gi->g", normals[:, 1], -d)) / n_norm[:, 1] / d_norm
    cos = np.stack([cos0, cos1], axis=1)
    cos = np.where(d_norm[:, None] > 0, cos, np.nan)
    return np.arccos(np.clip(cos, 0.0, 1.0))


def min_friction_from_angles(max_angle: np.ndarray, coefs: np.ndarray = FRICTION_COEFS) -> np.ndarray:
    """Smallest μ in ``coefs`` with max_angle ≤ arctan(μ), else −1 (NaN angles give −1)."""
    coefs = np.sort(np.asarray(coefs, dtype=np.float64))
    max_angle = np.asarray(max_angle, dtype=np.float64)
    passes = max_angle[..., None] <= np.arctan(coefs)  # NaN compares False
    first = np.argmax(passes, axis=-1)
    return np.where(passes.any(axis=-1), coefs[first], -1.0)


def grasp_centers_and_axes(rotations: np.ndarray, translations: np.ndarray, depths: np.ndarray):
    """Fingertip-level centres ``t + depth·R[:, 0]`` and closing axes ``R[:, 1]`` (Dex-Net convention)."""
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    depths = np.broadcast_to(np.asarray(depths, dtype=np.float64), rotations.shape[:1])
    centers = np.asarray(translations, dtype=np.float64).reshape(-1, 3) + depths[:, None] * rotations[:, :, 0]
    return centers, rotations[:, :, 1]


def grasp_min_friction(
    scene,
    rotations: np.ndarray,
    translations: np.ndarray,
    widths: np.ndarray,
    depths: np.ndarray,
    coefs: np.ndarray = FRICTION_COEFS,
) -> tuple[np.ndarray, np.ndarray, Contacts]:
    """Min-friction score (G,) in ``coefs`` or −1, the max cone angle (G,), and the contacts.

    Grasps must be in the surface's frame (transform camera-frame grasps by the inverse object pose).
    """
    centers, axes = grasp_centers_and_axes(rotations, translations, depths)
    return min_friction_at(scene, centers, axes, widths, coefs)


def min_friction_at(
    scene, centers: np.ndarray, axes: np.ndarray, widths: np.ndarray, coefs: np.ndarray = FRICTION_COEFS
) -> tuple[np.ndarray, np.ndarray, Contacts]:
    """:func:`grasp_min_friction` from fingertip-level centres and closing axes (surface frame)."""
    contacts = find_contacts(scene, centers, axes, widths)
    max_angle = cone_angles(contacts.points, contacts.normals).max(axis=1)
    max_angle = np.where(contacts.found, max_angle, np.nan)
    return min_friction_from_angles(max_angle, coefs), max_angle, contacts
