"""Object library resting poses, non-penetrating placement, raycast depth and the Kinect-like noise model."""

import numpy as np
import pytest

o3d = pytest.importorskip("open3d")

from modfl.grasp.synth.library import LibrarySpec, build_library, center_of_mass, sample_surface  # noqa: E402
from modfl.grasp.synth.scene import kinect_noise, look_at, place_objects, render  # noqa: E402


@pytest.fixture(scope="module")
def lib():
    return build_library(LibrarySpec(n_seen=6, n_similar=1, n_novel=3, seed=0))


def test_library_families_and_watertight_meshes(lib):
    assert [o.family for o in lib] == ["seen"] * 6 + ["similar"] + ["novel"] * 3
    assert [o.kind for o in lib[6:]] == ["box", "torus", "hull", "blob"]
    for o in lib:
        np.testing.assert_allclose(center_of_mass(o.vertices, o.triangles), 0, atol=1e-9)
        ext = o.vertices.max(0) - o.vertices.min(0)
        assert np.sort(ext)[1] <= 0.1  # graspable by the 10 cm gripper across its two smaller extents
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(o3d.core.Tensor(o.vertices.astype(np.float32)), o3d.core.Tensor(o.triangles.astype(np.uint32)))
        occ = rs.compute_occupancy(o3d.core.Tensor(np.zeros((1, 3), np.float32))).numpy()
        if o.kind != "torus":  # the torus's centre of mass is in its hole
            assert occ[0] == 1


def test_resting_poses_put_the_object_on_the_table(lib):
    for o in lib:
        assert np.isclose(o.rest_weights.sum(), 1) and (o.rest_weights > 0).all()
        for R, h in zip(o.rest_rotations, o.rest_heights):
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            z = o.vertices @ R.T[:, 2] + h
            assert abs(z.min()) < 1e-9  # touches z = 0 ...
            assert h > 0  # ... with the centre of mass above it
    box = lib[0]
    assert box.kind == "box" and len(box.rest_weights) == 6  # a box rests on each of its faces


def test_placement_has_no_interpenetration(lib):
    rng = np.random.default_rng(4)
    lay = place_objects(lib[:6], rng)
    assert len(lay.obj_ids) >= 4
    posed = {}
    for oid, T in zip(lay.obj_ids, lay.poses):
        o = lib[oid]
        posed[oid] = (o.vertices @ T[:3, :3].T + T[:3, 3], o.triangles)
        assert (posed[oid][0][:, 2] > -1e-9).all()
    for a in lay.obj_ids:
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(o3d.core.Tensor(posed[a][0].astype(np.float32)), o3d.core.Tensor(posed[a][1].astype(np.uint32)))
        for b in lay.obj_ids:
            if b == a:
                continue
            pts, _ = sample_surface(*posed[b], 2000, np.random.default_rng(b))
            assert rs.compute_signed_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy().min() > 0


def test_render_depth_is_z_depth_and_noise_follows_the_model():
    K = np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]])
    cam = look_at(np.array([0.0, 0.0, 0.6]), np.zeros(3))  # straight down onto the empty table
    r = render([], [], [], cam, K, 160, 120)
    assert (r.seg == 0).all()
    np.testing.assert_allclose(r.depth_m, 0.6, atol=1e-5)  # z-depth, not ray length, even at the corners
    d = kinect_noise(r.depth_m, r.normals_cam, K, np.random.default_rng(0), random_drop=0.0)
    assert d.dtype == np.uint16
    err = d[d > 0] / 1000.0 - 0.6
    sigma = 0.0012 + 0.0019 * 0.2**2  # axial model at z = 0.6, head-on
    assert abs(err.mean()) < 3e-4 and 0.8 * sigma < err.std() < 1.3 * sigma
    assert (d > 0).mean() > 0.999  # a flat, head-on plane loses nothing
    # a depth edge loses about half of its boundary pixels
    depth = np.full((40, 40), 0.6, dtype=np.float32)
    depth[:, 20:] = 0.5
    nrm = np.zeros((40, 40, 3), np.float32)
    nrm[..., 2] = -1
    d = kinect_noise(depth, nrm, K, np.random.default_rng(1), random_drop=0.0)
    edge = (d[:, 19:21] == 0).mean()
    assert 0.3 < edge < 0.7 and (d[:, :15] > 0).all()
