"""GraspNet `models/%03d/` files for a synthetic object: nontextured.ply, textured.obj, textured.sdf.

- nontextured.ply: dense surface samples with normals (binary PLY, vertices only). graspnetAPI reads this
  file only as points (voxelised at 8 mm) for object assignment and collision checks, so a dense cloud
  serves it better than the primitive's few mesh vertices.
- textured.obj: the watertight triangle mesh (no texture; the name is GraspNet's).
- textured.sdf: SDFGen's text format: "nx ny nz", "ox oy oz", "dx", then nx*ny*nz values with x fastest,
  metres, negative inside. Values are printed with 6 decimals; the rounding keeps the three samples of
  a planar face from being exactly collinear, which Dex-Net's contact finder would reject.
"""

from __future__ import annotations

import io

import numpy as np


def ply_points_bytes(points: np.ndarray, normals: np.ndarray) -> bytes:
    n = len(points)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment modfl synthetic object surface samples\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\nend_header\n"
    ).encode("ascii")
    body = np.concatenate([points, normals], axis=1).astype("<f4").tobytes()
    return header + body


def obj_bytes(vertices: np.ndarray, triangles: np.ndarray) -> bytes:
    buf = io.StringIO()
    buf.write("# modfl synthetic object (watertight, metres, object frame)\n")
    np.savetxt(buf, vertices, fmt="v %.7f %.7f %.7f")
    np.savetxt(buf, triangles + 1, fmt="f %d %d %d")
    return buf.getvalue().encode("ascii")


def sdf_grid(vertices: np.ndarray, triangles: np.ndarray, cells: int = 32, pad_cells: int = 3):
    """Signed distance on a regular grid around the mesh: (values (nx,ny,nz), origin (3,), dx)."""
    import open3d as o3d

    lo, hi = vertices.min(0), vertices.max(0)
    dx = float((hi - lo).max() / cells)
    origin = lo - pad_cells * dx
    dims = np.ceil((hi - lo) / dx).astype(int) + 2 * pad_cells + 1
    ix, iy, iz = np.meshgrid(*[np.arange(d) for d in dims], indexing="ij")
    pts = origin + dx * np.stack([ix, iy, iz], -1).reshape(-1, 3)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    sd = rs.compute_signed_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    return sd.reshape(dims), origin, dx


def sdf_bytes(values: np.ndarray, origin: np.ndarray, dx: float) -> bytes:
    nx, ny, nz = values.shape
    buf = io.StringIO()
    buf.write(f"{nx} {ny} {nz}\n{origin[0]:.7f} {origin[1]:.7f} {origin[2]:.7f}\n{dx:.7f}\n")
    # SDFGen order: x fastest, then y, then z
    np.savetxt(buf, values.transpose(2, 1, 0).reshape(-1), fmt="%.6f")
    return buf.getvalue().encode("ascii")


def read_sdf(path) -> tuple[np.ndarray, np.ndarray, float]:
    """Parse an SDFGen text file into (values (nx,ny,nz), origin, dx)."""
    with open(path) as f:
        nx, ny, nz = (int(t) for t in f.readline().split())
        origin = np.array([float(t) for t in f.readline().split()])
        dx = float(f.readline())
        vals = np.loadtxt(f, dtype=np.float64)
    if vals.size != nx * ny * nz:
        raise ValueError(f"{path}: {vals.size} values, header says {nx}x{ny}x{nz}")
    return vals.reshape(nz, ny, nx).transpose(2, 1, 0), origin, dx
