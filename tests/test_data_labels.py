"""Analytic grasp-label cases: a box and a cylinder with closed-form antipodal grasps and minimum μ,
table collisions, grasps into empty space, and agreement with the eval engineer's gripper model."""

import numpy as np
import pytest

o3d = pytest.importorskip("open3d")

from modfl.grasp.forceclosure import make_raycasting_scene  # noqa: E402
from modfl.grasp.geometry import ANGLE_BINS, DEPTH_BINS, viewpoint_params_to_matrix  # noqa: E402
from modfl.grasp.gripper import check_plane, check_points  # noqa: E402
from modfl.grasp.synth.labels import antipodal_labels, grasp_rotations, gripper_collisions, quantize_mu  # noqa: E402
from modfl.grasp.synth.library import farthest_points, sample_surface, voxel_downsample  # noqa: E402

BOX = np.array([0.04, 0.06, 0.08])


def _box():
    m = o3d.geometry.TriangleMesh.create_box(*BOX)
    v = np.asarray(m.vertices) - BOX / 2
    return v, np.asarray(m.triangles)


def _rotations_for(approach):
    a = np.broadcast_to(np.asarray(approach, float), (1, 12, 3))
    return viewpoint_params_to_matrix(a, ANGLE_BINS[None, :])


def test_box_top_grasp_matches_closed_form():
    v, f = _box()
    scene = make_raycasting_scene((v, f))
    p = np.array([[0.0, 0.0, BOX[2] / 2]])  # centre of the top face, approach straight down
    mu_exact, mu, width = antipodal_labels(scene, p, rotations=_rotations_for([0, 0, -1]))
    # closing axis for angle t is (sin t, cos t, 0): y faces (6 cm apart) until the line exits through x
    for a, t in enumerate(ANGLE_BINS):
        s, c = abs(np.sin(t)), abs(np.cos(t))
        if s * BOX[1] / 2 <= c * BOX[0] / 2 + 1e-12:  # hits the y faces, cone angle = t
            alpha, half = np.arctan2(s, c), BOX[1] / 2 / c
        else:  # hits the x faces, cone angle = 90deg - t
            alpha, half = np.arctan2(c, s), BOX[0] / 2 / s
        want_mu = np.tan(alpha)
        for d in range(4):
            if want_mu <= 1.2 + 1e-9 and 2 * half + 0.01 <= 0.1:
                assert mu_exact[0, 0, a, d] == pytest.approx(want_mu, abs=1e-4), (a, d)
                assert width[0, 0, a, d] == pytest.approx(2 * half + 0.01, abs=1e-5)
                assert mu[0, 0, a, d] == pytest.approx(max(0.1, np.ceil(round(want_mu / 0.1, 6)) * 0.1), abs=1e-6)
            else:
                assert mu[0, 0, a, d] == -1 and width[0, 0, a, d] == 0
    # spot values: angle 0 -> μ 0 (stored as the lowest step 0.1), width 7 cm; 15deg -> tan 15deg
    assert mu[0, 0, 0, 0] == pytest.approx(0.1) and width[0, 0, 0, 0] == pytest.approx(0.07, abs=1e-6)
    assert mu_exact[0, 0, 1, 0] == pytest.approx(np.tan(np.pi / 12), abs=1e-5) and mu[0, 0, 1, 0] == pytest.approx(0.3)
    assert mu[0, 0, 6, 0] == pytest.approx(0.1) and width[0, 0, 6, 0] == pytest.approx(0.05, abs=1e-6)


def test_cylinder_off_axis_chord_has_known_min_friction():
    r, h = 0.03, 0.08
    m = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=h, resolution=720, split=1)
    scene = make_raycasting_scene((np.asarray(m.vertices), np.asarray(m.triangles)))
    offsets = np.array([0.0, 0.01, 0.015, 0.02])
    pts = np.stack([offsets, np.zeros(4), np.full(4, h / 2)], 1)  # on the top cap
    mu_exact, mu, width = antipodal_labels(scene, pts, rotations=_rotations_for([0, 0, -1]))
    # angle 0 closes along y: chord at distance e from the axis, cone angle asin(e/r)
    want = offsets / np.sqrt(r * r - offsets**2)
    np.testing.assert_allclose(mu_exact[:, 0, 0, 0], want, atol=6e-3)
    np.testing.assert_allclose(width[:, 0, 0, 0], 2 * np.sqrt(r * r - offsets**2) + 0.01, atol=2e-4)
    # through the axis every in-plane angle is a perfect antipodal grasp of the same width
    np.testing.assert_allclose(mu_exact[0, 0, :, :], 0.0, atol=6e-3)
    np.testing.assert_allclose(width[0, 0, :, :], 2 * r + 0.01, atol=2e-4)


def test_grasp_into_empty_space_is_not_a_grasp():
    v, f = _box()
    scene = make_raycasting_scene((v, f))
    far = np.array([[0.5, 0.5, 0.5]])  # nowhere near the box
    _, mu, width = antipodal_labels(scene, far)
    assert (mu == -1).all() and (width == 0).all()
    # approaching *away* from the top face puts the closing line above the box: nothing between the jaws
    top = np.array([[0.0, 0.0, BOX[2] / 2]])
    _, mu_up, _ = antipodal_labels(scene, top, rotations=_rotations_for([0, 0, 1]))
    assert (mu_up == -1).all()


def test_jaw_starting_inside_the_object_is_rejected():
    # a 20 cm long bar: along its length the jaws (opening 10 cm) start inside, so no valid grasp
    m = o3d.geometry.TriangleMesh.create_box(0.2, 0.03, 0.03)
    v = np.asarray(m.vertices) - np.array([0.1, 0.015, 0.015])
    scene = make_raycasting_scene((v, np.asarray(m.triangles)))
    p = np.array([[0.0, 0.0, 0.015]])
    _, mu, _ = antipodal_labels(scene, p, rotations=_rotations_for([0, 0, -1]))
    assert mu[0, 0, 6, 0] == -1  # angle 90deg: closing along x, the bar's length
    assert mu[0, 0, 0, 0] > 0  # angle 0: across the 3 cm width


def test_table_collision_is_exact_for_a_downward_grasp():
    R = _rotations_for([0, 0, -1])[:, :1]  # (1,1,3,3)
    for pz in (0.015, 0.025, 0.035):
        cand = np.ones((1, 1, 1, 4), dtype=bool)
        w = np.full((1, 1, 1, 4), 0.05)
        col = gripper_collisions(np.array([[0.0, 0.0, pz]]), R, cand, w, np.zeros((0, 3)), table_height=0.0)
        # fingertips reach z = pz - depth; the finger height axis is horizontal
        np.testing.assert_array_equal(col[0, 0, 0], pz - DEPTH_BINS < 0)


def test_grasp_through_the_table_is_colliding_and_matches_plane_check():
    rng = np.random.default_rng(3)
    R = grasp_rotations()  # (300,12,3,3)
    pts = np.stack([rng.uniform(-0.05, 0.05, 40), rng.uniform(-0.05, 0.05, 40), rng.uniform(0.0, 0.06, 40)], 1)
    cand = rng.random((40, 300, 12, 4)) < 0.05
    w = rng.uniform(0.02, 0.1, (40, 300, 12, 4))
    col = gripper_collisions(pts, R, cand, w, np.zeros((0, 3)), table_height=0.0)
    P, V, A, D = np.nonzero(cand)
    ref = check_plane(np.array([0, 0, 1.0, 0]), R[V, A], pts[P], w[P, V, A, D], DEPTH_BINS[D])
    np.testing.assert_array_equal(col[P, V, A, D], ref)
    assert ref.any() and not ref.all()
    assert not col[~cand].any()


def test_object_collisions_match_the_gripper_reference():
    m = o3d.geometry.TriangleMesh.create_cylinder(radius=0.025, height=0.07, resolution=32, split=2)
    v, f = np.asarray(m.vertices), np.asarray(m.triangles)
    rng = np.random.default_rng(0)
    dense, _ = sample_surface(v, f, 3000, rng)
    pts = dense[farthest_points(dense, 12)]
    _, mu, w = antipodal_labels(make_raycasting_scene((v, f)), pts)
    cloud = voxel_downsample(dense, 0.008)
    R = grasp_rotations()
    col = gripper_collisions(pts, R, mu > 0, w, cloud)
    P, V, A, D = np.nonzero(mu > 0)
    pick = rng.choice(len(P), 2000, replace=False)
    P, V, A, D = P[pick], V[pick], A[pick], D[pick]
    ref = check_points(cloud, R[V, A], pts[P], w[P, V, A, D], DEPTH_BINS[D])
    np.testing.assert_array_equal(col[P, V, A, D], ref.collision)
    assert ref.collision.any() and not ref.collision.all()


def test_quantize_mu_rounds_up_to_graspnet_steps():
    np.testing.assert_allclose(quantize_mu(np.array([0.0, 0.05, 0.1, 0.1000001, 0.26, 1.2, 1.21, np.inf])),
                               [0.1, 0.1, 0.1, 0.2, 0.3, 1.2, -1, -1])
