"""The SDF contact backend (graspnetAPI's Dex-Net march) on fields whose answers are known in closed form.

Sphere of radius r = 3 cm, SDF(p) = |p| − r sampled on a 2 mm grid. A jaw line at height h above the
centre meets the sphere where the radial normal makes α = asin(h / r) with the closing line, so the
min-friction score is the smallest μ ∈ {0.2, …, 1.2} with tan α ≤ μ.
"""

import numpy as np
import pytest

from modfl.errors import DataError
from modfl.grasp.forceclosure import find_contacts, grasp_min_friction
from modfl.grasp.sdf import SignedDistanceGrid, sdf_contacts, zero_crossings

R_SPHERE = 0.03
RES = 0.002


def sphere_sdf(radius=R_SPHERE, res=RES, half=0.04):
    n = int(round(2 * half / res)) + 1
    origin = np.full(3, -half)
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), axis=-1)
    return SignedDistanceGrid(np.linalg.norm(origin + res * idx, axis=-1) - radius, origin, res)


def box_sdf(half_extent=(0.02, 0.02, 0.02), res=RES, pad=0.01):
    lo = -np.asarray(half_extent) - pad
    dims = np.round(2 * (np.asarray(half_extent) + pad) / res).astype(int) + 1
    idx = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), axis=-1)
    q = np.abs(lo + res * idx) - np.asarray(half_extent)
    outside = np.linalg.norm(np.maximum(q, 0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0)
    return SignedDistanceGrid(outside + inside, lo, res)


def test_sdfgen_file_round_trip(tmp_path):
    data = np.arange(2 * 3 * 4, dtype=float).reshape(2, 3, 4) / 1000
    body = "\n".join(f"{data[i, j, k]:.6f}" for k in range(4) for j in range(3) for i in range(2))  # x fastest
    path = tmp_path / "textured.sdf"
    path.write_text(f"2 3 4\n0.1 -0.2 0.3\n0.004\n{body}\n")
    sdf = SignedDistanceGrid.from_file(path)
    np.testing.assert_allclose(sdf.data, data)
    np.testing.assert_allclose(sdf.to_object(np.array([1.0, 2.0, 3.0])), [0.104, -0.192, 0.312], atol=1e-7)
    path.write_text("2 3 4\n0.1 -0.2 0.3\n0.004\n0.0\n0.0\n")
    with pytest.raises(DataError, match="2 values for a 2×3×4 grid"):
        SignedDistanceGrid.from_file(path)
    path.write_text("not an sdf\n")
    with pytest.raises(DataError, match="not an SDFGen file"):
        SignedDistanceGrid.from_file(path)


def test_trilinear_values_and_outside_lookup():
    # trilinear interpolation reproduces a linear field exactly
    dims = (5, 6, 7)
    idx = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), axis=-1).astype(float)
    coef = np.array([0.003, -0.002, 0.001])
    sdf = SignedDistanceGrid(idx @ coef - 0.004, np.zeros(3), 0.01)
    pts = np.random.default_rng(0).uniform(0, np.array(dims) - 1, size=(50, 3))
    np.testing.assert_allclose(sdf.values(pts), pts @ coef - 0.004, atol=1e-12)
    # outside the grid: distance (metres) to the nearest surface voxel plus that voxel's value
    s = sphere_sdf()
    far = np.array([[-5.0, 20.0, 20.0]])  # 5 cells before the grid, level with the sphere's −x pole (index 5)
    assert s.values(far)[0] == pytest.approx(10 * RES + s.data[5, 20, 20])


def test_quadratic_zero_crossing_rules():
    line = lambda t: np.stack([np.array([2.0, 3.0, 4.0]) + ti * np.array([1.0, 0.0, 0.0]) for ti in t])
    t = np.array([0.0, 0.5, 1.0])
    x = np.stack([line(t)] * 4)
    y = np.stack([
        (t - 0.3) * (t + 5),  # roots 0.3 and −5: the one in [0, 10] is taken
        0.002 * t - 0.001,  # exactly linear: Dex-Net rejects it (leading coefficient < 1e-10)
        (t - 1.5) * (t + 5),  # the only root is 1.5 grid units away: outside the ±1 window
        (t - 0.4) ** 2 + 1e-3,  # no real root: the vertex 0.4
    ])
    pts, ok = zero_crossings(x, y)
    np.testing.assert_array_equal(ok, [True, False, False, True])
    np.testing.assert_allclose(pts[0], [2.3, 3.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(pts[3], [2.4, 3.0, 4.0], atol=1e-12)


@pytest.mark.parametrize("alpha_deg,expected", [(2.0, 0.2), (30.0, 0.6), (40.0, 1.0), (60.0, -1.0)])
def test_sphere_cone_angle(alpha_deg, expected):
    # closing axis along x, approach −z, fingertip-level centre at height h = r sin α above the centre
    s = sphere_sdf()
    h = R_SPHERE * np.sin(np.radians(alpha_deg))
    c = sdf_contacts(s, [[0.0, 0.0, h]], [[1.0, 0.0, 0.0]], 0.08)
    assert c.found[0]
    x = np.sqrt(R_SPHERE**2 - h**2)
    np.testing.assert_allclose(c.points[0], [[-x, 0, h], [x, 0, h]], atol=2e-4)
    radial = c.points[0] / np.linalg.norm(c.points[0], axis=1, keepdims=True)
    assert np.abs(np.einsum("ji,ji->j", c.normals[0], radial)).min() > np.cos(np.radians(5))
    # the same grasp as a 17-float pose: columns approach −z, closing axis +x, approach × axis;
    # grasp point 2 cm (the depth) above the fingertip-level centre
    rot = np.stack([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], axis=1)[None]
    score, max_angle, _ = grasp_min_friction(s, rot, [[0.0, 0.0, h + 0.02]], 0.08, 0.02)
    # plane-fit normals come from a 27-point stencil, so they are quantised: a few degrees off the true ones
    assert max_angle[0] == pytest.approx(np.radians(alpha_deg), abs=np.radians(5))
    assert score[0] == expected


def test_jaws_march_only_to_the_centre():
    # centre 5 cm from the sphere centre, 9 cm opening: the +x jaw walks 9.5 → 5 cm and never meets the
    # sphere (it lies wholly on the −x side of the centre), so there is no grasp even though a line
    # through the whole opening would cross it
    s = sphere_sdf(half=0.1)
    c = sdf_contacts(s, [[0.05, 0.0, 0.001]], [[1.0, 0.0, 0.0]], 0.09)
    assert not c.found[0]
    assert np.isnan(c.points[0]).all()


def test_exactly_planar_faces_give_no_contact():
    # graspnetAPI artefact, reproduced: on an exact box SDF the samples along an axis-aligned jaw line are
    # exactly linear, the quadratic refinement is rejected and the grasp scores −1
    box = box_sdf()
    c = sdf_contacts(box, [[0.0, 0.0013, 0.0007]], [[1.0, 0.0, 0.0]], 0.07)
    assert not c.found[0]
    # the same happens on a sphere along a line through grid nodes: |x| − r is linear along it
    assert not sdf_contacts(sphere_sdf(), [[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], 0.08).found[0]
    # a little noise (as real, scanned SDFs have) restores the contacts on the faces x = ±2 cm
    noisy = SignedDistanceGrid(box.data + np.random.default_rng(1).normal(scale=1e-6, size=box.data.shape),
                               box.origin, box.resolution)
    c = sdf_contacts(noisy, [[0.0, 0.0013, 0.0007]], [[1.0, 0.0, 0.0]], 0.07)
    assert c.found[0]
    np.testing.assert_allclose(c.points[0][:, 0], [-0.02, 0.02], atol=2e-4)
    np.testing.assert_allclose(np.abs(c.normals[0][:, 0]), 1.0, atol=1e-3)


def test_sdf_and_mesh_backends_agree_on_a_sphere():
    o3d = pytest.importorskip("open3d")
    from modfl.grasp.forceclosure import make_raycasting_scene

    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=R_SPHERE, resolution=60)
    scene = make_raycasting_scene(mesh)
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    centers = rng.normal(scale=0.008, size=(40, 3))
    a = sdf_contacts(sphere_sdf(), centers, axes, 0.09)
    b = find_contacts(scene, centers, axes, 0.09)
    both = a.found & b.found
    assert both.sum() >= 30
    np.testing.assert_allclose(a.points[both], b.points[both], atol=1e-3)


def test_from_mesh_and_bad_grids():
    o3d = pytest.importorskip("open3d")
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=R_SPHERE, resolution=40)
    s = SignedDistanceGrid.from_mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), cells=24)
    centre = s.to_grid(np.zeros((1, 3)))
    assert s.values(centre)[0] == pytest.approx(-R_SPHERE, abs=1e-3)
    with pytest.raises(DataError, match="resolution"):
        SignedDistanceGrid(np.zeros((3, 3, 3)), np.zeros(3), 0.0)
    with pytest.raises(DataError, match="at least 2 voxels"):
        SignedDistanceGrid(np.zeros((3, 3)), np.zeros(3), 0.01)


def test_sdf_does_not_import_forceclosure_back():
    # the contact type lives in modfl.grasp.contacts, so the SDF backend and force closure import one way only
    import subprocess
    import sys

    code = "import sys, modfl.grasp.sdf; sys.exit('modfl.grasp.forceclosure' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
    from modfl.grasp.contacts import Contacts
    from modfl.grasp import forceclosure

    assert forceclosure.Contacts is Contacts
    assert isinstance(sdf_contacts(sphere_sdf(), np.zeros((1, 3)), np.array([[1.0, 0, 0]]), [0.08]), Contacts)
