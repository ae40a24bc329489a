"""Jaw contacts on a voxel signed-distance field, the way graspnetAPI's Dex-Net code finds them.

graspnetAPI scores force closure on contacts found by marching ``textured.sdf`` (an SDFGen grid: signed
distances in metres, negative inside, ``x = origin + resolution · index``). Its rules, reproduced here
for all grasps at once:

* **Closing lines.** Each jaw starts at its endpoint ``c ∓ (w/2)·a`` and walks *to the centre* ``c``
  (half the opening, not the whole of it) in ``max(int(w / res), 3)`` evenly spaced samples, i.e.
  two samples per grid cell over the half-width. Sample points are rounded to float32 before they are
  mapped into the grid, as Dex-Net's point clouds are.
* **SDF lookups.** Inside the grid: trilinear interpolation of the 8 surrounding voxels, coordinates
  clamped to ``[0, dims − 1]``. Outside: distance to the nearest surface voxel plus that voxel's value
  (Dex-Net uses a random subset of 1000 surface voxels for this; here all of them, so the result is
  deterministic — it only matters far from the surface, where it never makes a contact).
* **Contact.** The first sample with ``|sdf| < res·√2/2`` whose quadratic zero-crossing refinement
  succeeds. The parabola goes through three consecutive samples — (i, i+1, i+2) for the first sample,
  (i−2, i−1, i) for the last, (i−1, i, i+1) otherwise — in grid units measured from the first of the
  three. Its root is the *last* real root (numpy ``roots`` order) in [0, 10], else the vertex; the
  refinement fails when the leading coefficient is below 1e-10 (three exactly collinear samples, as an
  exact planar SDF gives), when the root lies more than one grid unit from the first point, or — except
  for the last sample — when the next sample is closer to the surface (the march then goes on).
* **Normal.** Not the SDF gradient: the contact is re-checked on the surface, then a plane is fitted to
  the on-surface SDF samples among the contact and its 26 neighbours at 1.5 cells (directions of the
  3×3×3 stencil); the normal is the direction of least spread. Its sign never matters (Nguyen's test
  uses |n·d|).

Contacts and normals are returned in the object frame as :class:`modfl.grasp.contacts.Contacts`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from modfl.errors import DataError
from modfl.grasp.contacts import Contacts

SAMPLES_PER_CELL = 2
NORMAL_RADIUS = 1.5  # grid cells
ROOT_WINDOW = 1.0  # grid cells from the first of the three fitted samples
ROOT_SEARCH = 10.0
MIN_LEADING_COEF = 1e-10

_CORNERS = np.array(list(itertools.product((0, 1), repeat=3)))


def _stencil(radius: float) -> np.ndarray:
    """The 27 offsets of a 3×3×3 stencil, each non-zero one scaled to length ``radius``."""
    d = np.array(list(itertools.product((-radius, 0.0, radius), repeat=3)))
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return np.where(norm > 0, radius * d / np.where(norm > 0, norm, 1.0), 0.0)


_STENCIL = _stencil(NORMAL_RADIUS)


@dataclass
class SignedDistanceGrid:
    """A voxel SDF: ``data[i, j, k]`` at ``origin + resolution · (i, j, k)``, metres, negative inside."""

    data: np.ndarray
    origin: np.ndarray
    resolution: float
    _tree: cKDTree | None = field(default=None, repr=False)
    _surface: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        self.data = np.asarray(self.data, dtype=np.float64)
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        self.resolution = float(self.resolution)
        if self.data.ndim != 3 or min(self.data.shape) < 2:
            raise DataError(f"SDF grid has shape {self.data.shape}; it needs at least 2 voxels along each axis")
        if not (self.resolution > 0 and np.isfinite(self.resolution)):
            raise DataError(f"SDF resolution is {self.resolution}; it must be a positive number of metres")

    @property
    def surface_threshold(self) -> float:
        """|sdf| below this counts as on the surface (half a cell diagonal of a face: res·√2/2)."""
        return self.resolution * np.sqrt(2) / 2

    @property
    def dims(self) -> np.ndarray:
        return np.array(self.data.shape)

    def to_grid(self, points: np.ndarray) -> np.ndarray:
        """Object-frame points → grid coordinates (float32-rounded input, as Dex-Net's point clouds)."""
        p = np.asarray(points, dtype=np.float32).astype(np.float64)
        return (p - self.origin) / self.resolution

    def to_object(self, coords: np.ndarray) -> np.ndarray:
        """Grid coordinates → object-frame points (float32-rounded input, as Dex-Net's point clouds)."""
        g = np.asarray(coords, dtype=np.float32).astype(np.float64)
        return self.origin + self.resolution * g

    def _surface_lookup(self) -> tuple[cKDTree, np.ndarray]:
        if self._tree is None:
            idx = np.argwhere(np.abs(self.data) < self.surface_threshold)
            if len(idx) == 0:
                raise DataError("SDF grid has no voxel within half a cell of the surface; regenerate textured.sdf")
            self._surface, self._tree = idx, cKDTree(idx.astype(np.float64))
        return self._tree, self._surface

    def values(self, coords: np.ndarray) -> np.ndarray:
        """Signed distances at grid coordinates ``(..., 3)`` (trilinear inside; see the module docstring)."""
        coords = np.asarray(coords, dtype=np.float64)
        flat = coords.reshape(-1, 3)
        out = np.full(len(flat), np.inf)
        dims = self.dims
        finite = np.isfinite(flat).all(axis=1)
        inside = finite & np.all(flat >= 0, axis=1) & np.all(flat < dims, axis=1)
        if inside.any():
            c = np.clip(flat[inside], 0, dims - 1)
            lo = np.floor(c).astype(np.int64)
            acc = np.zeros(len(c))
            for corner in _CORNERS:
                p = lo + corner
                ok = np.all(p < dims, axis=1)
                pc = np.minimum(p, dims - 1)
                v = np.where(ok, self.data[pc[:, 0], pc[:, 1], pc[:, 2]], 0.0)
                acc += np.prod(1.0 - np.abs(p - c), axis=1) * v
            out[inside] = acc
        outside = finite & ~inside
        if outside.any():
            tree, surface = self._surface_lookup()
            dist, nearest = tree.query(flat[outside])
            s = surface[nearest]
            out[outside] = self.resolution * dist + self.data[s[:, 0], s[:, 1], s[:, 2]]
        return out.reshape(coords.shape[:-1])

    def surface_normals(self, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plane-fit unit normals at grid coordinates (K, 3), and whether the point is on the surface."""
        coords = np.asarray(coords, dtype=np.float64).reshape(-1, 3)
        pts = coords[:, None, :] + _STENCIL[None]
        vals = self.values(pts)
        on = np.abs(vals) < self.surface_threshold
        centre = np.flatnonzero(~_STENCIL.any(axis=1))[0]
        ok = on[:, centre]
        w = on.astype(np.float64)
        count = np.maximum(w.sum(axis=1), 1.0)
        mean = np.einsum("kn,kni->ki", w, pts) / count[:, None]
        a = pts - mean[:, None, :]
        scatter = np.einsum("kn,kni,knj->kij", w, a, a)
        _, vecs = np.linalg.eigh(scatter)
        return vecs[:, :, 0], ok

    @classmethod
    def from_file(cls, path: Path) -> "SignedDistanceGrid":
        """Read an SDFGen text file: "nx ny nz" / "ox oy oz" / "res" / nx·ny·nz values, x fastest."""
        path = Path(path)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise DataError(f"{path}: cannot read the SDF ({exc}); restore the file or regenerate it with SDFGen") from None
        lines = text.split("\n", 3)
        try:
            dims = [int(v) for v in lines[0].split()]
            origin = [float(v) for v in lines[1].split()]
            res = float(lines[2])
            values = np.array(lines[3].split(), dtype=np.float64) if len(lines) > 3 else np.zeros(0)
        except (IndexError, ValueError):
            raise DataError(
                f"{path}: not an SDFGen file; expected 'nx ny nz', 'ox oy oz', the resolution, then one value per line"
            ) from None
        if len(dims) != 3 or len(origin) != 3 or min(dims) < 2:
            raise DataError(f"{path}: header gives dims {dims} and origin {origin}; expected three of each (dims ≥ 2)")
        if values.size != np.prod(dims):
            raise DataError(f"{path}: {values.size} values for a {dims[0]}×{dims[1]}×{dims[2]} grid; the file is truncated")
        if not np.isfinite(values).all():
            raise DataError(f"{path}: SDF values must be finite")
        return cls(values.reshape(dims[::-1]).transpose(2, 1, 0), np.array(origin), res)

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, triangles: np.ndarray, cells: int = 32, padding: int = 4) -> "SignedDistanceGrid":
        """An SDF of a closed triangle mesh (open3d), ``cells`` voxels along its longest side plus padding.

        For objects built in memory without a ``textured.sdf``; SDFGen computes the same quantity.
        """
        import open3d as o3d

        v = np.asarray(vertices, dtype=np.float64)
        lo, hi = v.min(axis=0), v.max(axis=0)
        res = float((hi - lo).max()) / cells
        dims = np.ceil((hi - lo) / res).astype(int) + 1 + 2 * padding
        origin = lo - padding * res
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in dims], indexing="ij"), axis=-1).reshape(-1, 3)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
        )
        query = o3d.core.Tensor((origin + res * idx).astype(np.float32))
        sd = scene.compute_signed_distance(query).numpy().astype(np.float64)
        # An exact SDF is exactly linear across flat faces, where Dex-Net's refinement rejects every contact
        # (see the module docstring); scanned SDFs never are. 0.1 µm of fixed noise keeps flat faces graspable
        # without moving the surface measurably.
        sd += np.random.default_rng(0).normal(scale=1e-7, size=sd.shape)
        return cls(sd.reshape(tuple(dims)), origin, res)


def zero_crossings(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dex-Net's quadratic zero crossing through three collinear samples, batched.

    ``x`` (K, 3, 3) grid points, ``y`` (K, 3) SDF values. Returns the crossing points (K, 3) and
    whether each refinement succeeded (see the module docstring for the rule).
    """
    k = len(x)
    step = x[:, 1] - x[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        v = step / np.linalg.norm(step, axis=1, keepdims=True)
    axis = np.argmax(v != 0, axis=1)
    rows = np.arange(k)
    vk = v[rows, axis]
    with np.errstate(invalid="ignore", divide="ignore"):
        t2 = step[rows, axis] / vk
        t3 = (x[:, 2] - x[:, 0])[rows, axis] / vk
    t = np.stack([np.zeros(k), t2, t3], axis=1)
    design = np.stack([t**2, t, np.ones_like(t)], axis=2)
    solvable = np.isfinite(design).all(axis=(1, 2)) & (t2 != 0) & (t3 != 0) & (t2 != t3)
    coef = np.full((k, 3), np.nan)
    if solvable.any():
        coef[solvable] = np.linalg.solve(design[solvable], y[solvable][..., None])[..., 0]
    a, b, c = coef[:, 0], coef[:, 1], coef[:, 2]
    ok = solvable & (np.abs(a) >= MIN_LEADING_COEF)
    root = np.full(k, np.nan)
    if ok.any():
        aa, bb, cc = a[ok], b[ok], c[ok]
        # numpy.roots: eigenvalues of the companion matrix, a trailing zero coefficient becomes a root 0
        comp = np.zeros((len(aa), 2, 2))
        comp[:, 0, 0] = -bb / aa
        comp[:, 0, 1] = -cc / aa
        comp[:, 1, 0] = 1.0
        roots = np.linalg.eigvals(comp).astype(np.complex128)
        tz = cc == 0
        if tz.any():
            roots[tz, 0] = -bb[tz] / aa[tz]
            roots[tz, 1] = 0.0
        usable = (roots.imag == 0) & (roots.real >= 0) & (roots.real <= ROOT_SEARCH)
        last = np.where(usable[:, 1], roots[:, 1].real, np.where(usable[:, 0], roots[:, 0].real, np.nan))
        root[ok] = np.where(np.isnan(last), -bb / (2 * aa), last)
    ok &= (root >= -ROOT_WINDOW) & (root <= ROOT_WINDOW)
    return x[:, 0] + np.where(ok, root, 0.0)[:, None] * np.nan_to_num(v), ok


def sdf_contacts(sdf: SignedDistanceGrid, centers: np.ndarray, axes: np.ndarray, widths: np.ndarray):
    """Contacts of jaws closing from ``centers ± widths/2 · axes`` towards the centres (object frame)."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    axes = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    g = len(centers)
    widths = np.broadcast_to(np.asarray(widths, dtype=np.float64), (g,))
    found = np.zeros(g, bool)
    points = np.full((g, 2, 3), np.nan)
    normals = np.full((g, 2, 3), np.nan)
    usable = np.flatnonzero(widths > 0)
    if len(usable) == 0:
        return Contacts(found=found, points=points, normals=normals)

    c, a, w = centers[usable], axes[usable], widths[usable]
    half = w / 2.0
    n = np.maximum((SAMPLES_PER_CELL * (w * (1.0 / sdf.resolution)) / 2).astype(np.int64), 3)
    j = np.arange(n.max())
    t = j[None, :] * (half / (n - 1))[:, None]  # numpy.linspace(0, w/2, n), its last sample set exactly
    t[np.arange(len(n)), n - 1] = half
    valid = j[None, :] < n[:, None]
    starts = np.stack([c - half[:, None] * a, c + half[:, None] * a], axis=1)  # (G, 2, 3)
    dirs = np.stack([a, -a], axis=1)
    grid = sdf.to_grid(starts[:, :, None, :] + t[:, None, :, None] * dirs[:, :, None, :])  # (G, 2, S, 3)
    vals = np.where(valid[:, None, :], sdf.values(grid), np.nan)
    on = np.abs(vals) < sdf.surface_threshold

    gi, jaw, si = np.nonzero(on)
    last = si == n[gi] - 1
    first = si == 0
    lo = np.where(first, 0, np.where(last, si - 2, si - 1))
    triple = lo[:, None] + np.arange(3)[None, :]
    x = grid[gi[:, None], jaw[:, None], triple]
    y = vals[gi[:, None], jaw[:, None], triple]
    zc, ok = zero_crossings(x, y)
    nxt = np.minimum(si + 1, n[gi] - 1)
    ok &= last | ~(np.abs(vals[gi, jaw, nxt]) < np.abs(vals[gi, jaw, si]))

    accepted = np.zeros(on.shape, bool)
    accepted[gi[ok], jaw[ok], si[ok]] = True
    crossing = np.full(on.shape + (3,), np.nan)
    crossing[gi[ok], jaw[ok], si[ok]] = zc[ok]
    has = accepted.any(axis=2)
    pick = np.argmax(accepted, axis=2)
    zc_grid = np.take_along_axis(crossing, pick[:, :, None, None], axis=2)[:, :, 0]  # (G, 2, 3)

    world = sdf.to_object(np.where(has[..., None], zc_grid, 0.0))
    back = sdf.to_grid(world).reshape(-1, 3)
    nrm, on_surface = sdf.surface_normals(back)
    on_surface &= np.abs(sdf.values(back)) < sdf.surface_threshold
    jaw_ok = has & on_surface.reshape(has.shape)
    both = jaw_ok.all(axis=1)
    found[usable] = both
    points[usable] = np.where(both[:, None, None], world, np.nan)
    normals[usable] = np.where(both[:, None, None], nrm.reshape(-1, 2, 3), np.nan)
    return Contacts(found=found, points=points, normals=normals)
