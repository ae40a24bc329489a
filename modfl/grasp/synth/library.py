"""The synthetic object library: watertight meshes in seen / similar / novel families, with resting poses.

Seen objects are primitives (box, cylinder, sphere, ellipsoid, capsule, cone); "similar" objects are new
random sizes of the same kinds; novel objects are shapes the seen set never shows (torus, convex hull of
Gaussian points, a low-frequency "blob"). Everything is drawn from a numpy Generator, so a library is a
pure function of (seed, counts). Sizes keep at least two extents under the 10 cm gripper opening.

Resting poses come from convex-hull facets clustered by normal; a facet is stable when the centre of mass
projects inside it, and it is chosen with probability proportional to its area (no physics).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SEEN_KINDS = ("box", "cylinder", "sphere", "ellipsoid", "capsule", "cone")
NOVEL_KINDS = ("torus", "hull", "blob")


@dataclass
class LibraryObject:
    obj_id: int
    kind: str
    family: str  # "seen" | "similar" | "novel"
    vertices: np.ndarray  # (V,3) float64, object frame, origin at the centre of mass
    triangles: np.ndarray  # (F,3) int32, counter-clockwise seen from outside
    rest_rotations: np.ndarray = field(default=None)  # (R,3,3) object -> table rotation, facet down
    rest_heights: np.ndarray = field(default=None)  # (R,) z of the origin when resting on z=0
    rest_weights: np.ndarray = field(default=None)  # (R,) probabilities

    def describe(self) -> dict:
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        return {"obj_id": self.obj_id, "kind": self.kind, "family": self.family,
                "extent_m": [round(float(v), 4) for v in hi - lo]}


# ---------------------------------------------------------------- meshes


def _o3d_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    return np.asarray(mesh.vertices, dtype=np.float64).copy(), np.asarray(mesh.triangles, dtype=np.int32).copy()


def _sphere(radius: float, resolution: int = 16):
    import open3d as o3d

    return _o3d_arrays(o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution))


def make_mesh(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    T = o3d.geometry.TriangleMesh
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    if kind == "box":
        dims = np.array([u(0.02, 0.08), u(0.02, 0.08), u(0.02, 0.09)])
        v, f = _o3d_arrays(T.create_box(*dims))
        v -= dims / 2
    elif kind == "cylinder":
        v, f = _o3d_arrays(T.create_cylinder(radius=u(0.012, 0.04), height=u(0.03, 0.09), resolution=32, split=2))
    elif kind == "sphere":
        v, f = _sphere(u(0.012, 0.04))
    elif kind == "ellipsoid":
        v, f = _sphere(1.0, 16)
        v = v * np.array([u(0.012, 0.04), u(0.012, 0.04), u(0.015, 0.045)])
    elif kind == "capsule":
        r, h = u(0.01, 0.03), u(0.02, 0.05)
        v, f = _sphere(r, 16)
        # stretch the two hemispheres apart: a capsule open3d has no constructor for
        v[:, 2] += np.where(v[:, 2] > 1e-9, h / 2, np.where(v[:, 2] < -1e-9, -h / 2, 0.0))
    elif kind == "cone":
        v, f = _o3d_arrays(T.create_cone(radius=u(0.015, 0.04), height=u(0.03, 0.08), resolution=32, split=2))
    elif kind == "torus":
        tube = u(0.007, 0.014)
        v, f = _o3d_arrays(T.create_torus(torus_radius=u(0.02, 0.045 - tube), tube_radius=tube,
                                          radial_resolution=32, tubular_resolution=12))
    elif kind == "hull":
        n = int(rng.integers(12, 41))
        pts = rng.normal(size=(n, 3)) * np.array([u(0.01, 0.022), u(0.01, 0.022), u(0.012, 0.03)])
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        hull, _ = pc.compute_convex_hull()
        v, f = _o3d_arrays(hull)
        f = _orient_convex(v, f)
    elif kind == "blob":
        v, f = _sphere(1.0, 20)
        r0 = u(0.02, 0.035)
        d = v / np.linalg.norm(v, axis=1, keepdims=True)
        bump = np.zeros(len(v))
        for _ in range(3):  # a few low-frequency lobes keep it star-shaped and non-convex
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            bump += u(0.08, 0.2) * np.sin(float(rng.integers(2, 4)) * np.arccos(np.clip(d @ axis, -1, 1)) + u(0, np.pi))
        v = d * (r0 * (1.0 + bump))[:, None]
    else:
        raise ValueError(f"unknown object kind {kind!r}")
    v = v - center_of_mass(v, f)
    return v, f


def _orient_convex(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    c = v.mean(0)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = np.einsum("ij,ij->i", n, v[f].mean(1) - c) < 0
    f = f.copy()
    f[flip] = f[flip][:, ::-1]
    return f


def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def center_of_mass(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return (vol[:, None] * (a + b + c) / 4.0).sum(0) / vol.sum()


def triangle_areas_normals(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = np.linalg.norm(n, axis=1) / 2
    return area, n / np.maximum(2 * area, 1e-18)[:, None]


def sample_surface(v: np.ndarray, f: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform surface samples and their face normals (seeded, unlike open3d's samplers)."""
    area, normals = triangle_areas_normals(v, f)
    tri = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    pts = np.einsum("nk,nkj->nj", w, v[f[tri]])
    return pts, normals[tri]


def farthest_points(points: np.ndarray, m: int) -> np.ndarray:
    """Indices of a greedy farthest-point subset starting at index 0 (the loop is over m, not points)."""
    m = min(m, len(points))
    idx = np.zeros(m, dtype=np.int64)
    dist = np.full(len(points), np.inf)
    for i in range(1, m):
        dist = np.minimum(dist, np.sum((points - points[idx[i - 1]]) ** 2, axis=1))
        idx[i] = int(np.argmax(dist))
    return idx


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Mean point per occupied voxel, in a deterministic (sorted-key) order."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    counts = np.bincount(inv)
    out = np.zeros((counts.size, 3))
    np.add.at(out, inv, points)
    return out / counts[:, None]


# ---------------------------------------------------------------- resting poses


def _rotation_to_down(n: np.ndarray) -> np.ndarray:
    """Rotation taking unit vector n to (0,0,-1)."""
    target = np.array([0.0, 0.0, -1.0])
    c = float(n @ target)
    if c > 1 - 1e-12:
        return np.eye(3)
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    axis = np.cross(n, target)
    s = np.linalg.norm(axis)
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def resting_poses(v: np.ndarray, f: np.ndarray, max_poses: int = 12, cos_tol: float = 0.9995):
    """Stable facets of the convex hull: (rotations (R,3,3), heights (R,), weights (R,)).

    The mesh origin is its centre of mass, so a facet (normal n, offset d = n.x) is stable when the
    origin's projection -d n lies inside the facet polygon.
    """
    import open3d as o3d
    from scipy.spatial import Delaunay

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(v))
    hull, _ = pc.compute_convex_hull()
    hv, hf = np.asarray(hull.vertices), np.asarray(hull.triangles)
    hf = _orient_convex(hv, hf)
    area, normals = triangle_areas_normals(hv, hf)
    order = np.argsort(-area, kind="stable")
    cluster = np.full(len(hf), -1)
    centers: list[np.ndarray] = []
    for t in order:
        if cluster[t] >= 0:
            continue
        k = len(centers)
        centers.append(normals[t])
        free = cluster < 0
        cluster[free & (normals @ normals[t] > cos_tol)] = k
    rots, heights, weights = [], [], []
    for k, n in enumerate(centers):
        tris = hf[cluster == k]
        pts = hv[np.unique(tris)]
        R = _rotation_to_down(n)
        p2 = (pts @ R.T)[:, :2]
        com2 = np.zeros(2)  # R maps n to -z, so the origin (centre of mass) projects to (0,0) on the facet
        stable = False
        if len(p2) >= 3:
            try:
                stable = Delaunay(p2).find_simplex(com2[None])[0] >= 0
            except RuntimeError:  # QhullError: a degenerate (collinear) facet is never stable
                stable = False
        if stable:
            rots.append(R)
            # clustered facets are only nearly coplanar: rest on the support plane so nothing dips below z = 0
            heights.append(float(np.max(v @ n)))
            weights.append(float(area[cluster == k].sum()))
    if not rots:  # fall back to the largest facet; a primitive always has one that is stable in practice
        n = centers[0]
        rots, heights, weights = [_rotation_to_down(n)], [float(np.max(hv @ n))], [1.0]
    keep = np.argsort(-np.asarray(weights), kind="stable")[:max_poses]
    w = np.asarray(weights)[keep]
    return np.asarray(rots)[keep], np.asarray(heights)[keep], w / w.sum()


# ---------------------------------------------------------------- the library


@dataclass(frozen=True)
class LibrarySpec:
    n_seen: int = 36
    n_similar: int = 12
    n_novel: int = 12
    seed: int = 0

    @property
    def n_objects(self) -> int:
        return self.n_seen + self.n_similar + self.n_novel


def object_plan(spec: LibrarySpec, obj_id: int) -> tuple[str, str]:
    """(family, kind) of object `obj_id`: seen ids first, then similar, then novel; kinds cycle per family."""
    if not 0 <= obj_id < spec.n_objects:
        raise ValueError(f"object id {obj_id} outside the library (0..{spec.n_objects - 1})")
    if obj_id < spec.n_seen:
        return "seen", SEEN_KINDS[obj_id % len(SEEN_KINDS)]
    if obj_id < spec.n_seen + spec.n_similar:
        return "similar", SEEN_KINDS[(obj_id - spec.n_seen) % len(SEEN_KINDS)]
    return "novel", NOVEL_KINDS[(obj_id - spec.n_seen - spec.n_similar) % len(NOVEL_KINDS)]


def build_object(spec: LibrarySpec, obj_id: int) -> LibraryObject:
    """One library object; each id has its own RNG stream, so objects can be built in any order or process."""
    family, kind = object_plan(spec, obj_id)
    v, f = make_mesh(kind, np.random.default_rng([spec.seed, 7, obj_id]))
    if signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    R, h, w = resting_poses(v, f)
    return LibraryObject(obj_id, kind, family, v, f, R, h, w)


def build_library(spec: LibrarySpec) -> list[LibraryObject]:
    return [build_object(spec, i) for i in range(spec.n_objects)]
