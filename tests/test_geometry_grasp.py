"""Grasp geometry, gripper model and force closure: checked against closed forms and brute force."""

import numpy as np
import pytest

from modfl.errors import UserError
from modfl.grasp.forceclosure import (
    FRICTION_COEFS,
    cone_angles,
    grasp_min_friction,
    make_raycasting_scene,
    min_friction_from_angles,
)
from modfl.grasp.geometry import (
    GRASP_ARRAY_WIDTH,
    GraspArrayError,
    generate_views,
    make_grasp_array,
    matrix_to_viewpoint_params,
    rotation_about_x,
    rotation_angle_between,
    split_grasp_array,
    transform_grasp_array,
    validate_grasp_array,
    viewpoint_params_to_matrix,
    viewpoint_params_to_matrix_torch,
)
from modfl.grasp.gripper import (
    GRASPNET_GRIPPER,
    check_plane,
    check_points,
    classify_local_points,
    min_plane_height,
    table_plane_in_camera,
)


def random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def test_views_follow_fibonacci_formula():
    v = generate_views(300)
    assert v.shape == (300, 3)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    phi = (np.sqrt(5) - 1) / 2
    i = 7
    z = (2 * i + 1) / 300 - 1
    expected = [np.sqrt(1 - z * z) * np.cos(2 * np.pi * i * phi), np.sqrt(1 - z * z) * np.sin(2 * np.pi * i * phi), z]
    np.testing.assert_allclose(v[i], expected, atol=1e-12)
    # the sphere is covered evenly: the mean of the views is close to the origin
    assert np.linalg.norm(v.mean(axis=0)) < 0.01


def test_viewpoint_matrix_convention():
    rng = np.random.default_rng(0)
    towards = rng.normal(size=(50, 3))
    angle = rng.uniform(-np.pi, np.pi, size=50)
    rot = viewpoint_params_to_matrix(towards, angle)
    np.testing.assert_allclose(np.swapaxes(rot, 1, 2) @ rot, np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    np.testing.assert_allclose(rot[:, :, 0], towards / np.linalg.norm(towards, axis=1, keepdims=True), atol=1e-12)
    base = viewpoint_params_to_matrix(towards, 0.0)
    # angle 0: closing axis is (-a_y, a_x, 0) normalised, i.e. horizontal in the camera frame
    np.testing.assert_allclose(base[:, 2, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(rot, base @ rotation_about_x(angle), atol=1e-12)
    # approach along camera z: the closing axis falls back to +y
    degenerate = viewpoint_params_to_matrix(np.array([[0.0, 0.0, 2.0]]), 0.0)[0]
    np.testing.assert_allclose(degenerate, [[0, 0, -1], [0, 1, 0], [1, 0, 0]], atol=1e-12)
    approach, back = matrix_to_viewpoint_params(rot)
    np.testing.assert_allclose(viewpoint_params_to_matrix(approach, back), rot, atol=1e-12)
    torch = pytest.importorskip("torch")
    rot_t = viewpoint_params_to_matrix_torch(torch.tensor(towards), torch.tensor(angle))
    np.testing.assert_allclose(rot_t.numpy(), rot, atol=1e-12)


def test_rotation_angle_and_transform():
    rot = rotation_about_x(np.array([0.0, 0.3]))
    assert rotation_angle_between(rot[0], rot[1]) == pytest.approx(0.3)
    g = make_grasp_array(0.9, 0.05, 0.02, rot[1:], [[0.1, 0.2, 0.3]], object_ids=4)
    assert g.shape == (1, GRASP_ARRAY_WIDTH)
    f = split_grasp_array(g)
    assert f.object_id[0] == 4 and f.depth[0] == 0.02 and f.height[0] == 0.02
    pose = np.eye(4)
    pose[:3, :3] = rotation_about_x(0.5)
    pose[:3, 3] = [1, 2, 3]
    back = transform_grasp_array(transform_grasp_array(g, pose), np.linalg.inv(pose))
    np.testing.assert_allclose(back, g, atol=1e-12)


@pytest.mark.parametrize(
    "mutate, fragment",
    [
        (lambda g: g[:, :16], r"expected \(N, 17\)"),
        (lambda g: np.where(np.arange(17) == 5, np.nan, g), "R01"),
        (lambda g: np.where(np.arange(17) == 4, 2.0, g), "not orthonormal"),
        (lambda g: np.where(np.isin(np.arange(17), [4, 5, 6]), -g, g), "reflection"),
        (lambda g: np.where(np.arange(17) == 3, -0.01, g), "negative depth"),
    ],
)
def test_validate_rejects_bad_arrays(mutate, fragment):
    g = make_grasp_array(0.9, 0.05, 0.02, np.eye(3)[None], [[0, 0, 0.5]])
    bad = mutate(g)
    with pytest.raises(GraspArrayError, match=fragment) as info:
        validate_grasp_array(bad, source="dump.npy")
    assert isinstance(info.value, UserError) and "dump.npy" in str(info.value)
    assert "\n" not in str(info.value)


def test_gripper_regions_on_hand_placed_points():
    # identity grasp: x approach, y closing, z height; width 0.04, depth 0.02
    local = np.array(
        [
            [0.0, 0.0, 0.0],  # inside the closing region
            [0.01, 0.025, 0.0],  # in the +y finger (0.02 < y < 0.03)
            [-0.025, 0.0, 0.0],  # in the bottom plate (-0.03 < x < -0.02)
            [0.03, 0.0, 0.0],  # beyond the fingertips (x > depth)
            [0.0, 0.0, 0.011],  # above the fingers (|z| > 0.01)
            [0.01, -0.035, 0.0],  # outside the outer finger face
            [0.0, 0.02, 0.0],  # exactly on the inner finger face: inside, not body (graspnetAPI's ≤)
        ]
    )
    body, inner = classify_local_points(local, 0.04, 0.02)
    assert body.tolist() == [False, True, True, False, False, False, False]
    assert inner.tolist() == [True, False, False, False, False, False, True]


def test_check_points_matches_dense_brute_force():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.1, 0.1, size=(300, 3))
    n = 200
    rot = random_rotations(rng, n)
    trans = rng.uniform(-0.08, 0.08, size=(n, 3))
    widths = rng.uniform(0.0, 0.1, size=n)
    depths = rng.choice([0.01, 0.02, 0.03, 0.04], size=n)
    res = check_points(points, rot, trans, widths, depths, chunk=37)
    local = np.einsum("gmi,gij->gmj", points[None] - trans[:, None], rot)
    body, inner = classify_local_points(local, widths[:, None], depths[:, None])
    np.testing.assert_array_equal(res.collision, body.any(axis=1))
    np.testing.assert_array_equal(res.inner_count, inner.sum(axis=1))
    np.testing.assert_array_equal(res.empty, inner.sum(axis=1) < 10)
    assert 0 < res.collision.sum() < n


def test_plane_check_matches_corner_brute_force():
    rng = np.random.default_rng(2)
    n = 500
    rot = random_rotations(rng, n)
    trans = rng.uniform(-0.05, 0.05, size=(n, 3))
    widths = rng.uniform(0.0, 0.1, size=n)
    depths = rng.uniform(0.0, 0.04, size=n)
    normal = np.array([0.2, -0.3, 0.9])
    plane = np.append(normal, 0.01) * 3.0  # unnormalised on purpose
    gr = GRASPNET_GRIPPER
    xs = np.stack([np.full(n, -gr.depth_base - gr.finger_width), depths], 1)
    ys = np.stack([-(widths / 2 + gr.finger_width), widths / 2 + gr.finger_width], 1)
    corners = np.stack(
        [np.stack([xs[:, a], ys[:, b], np.full(n, s * gr.height / 2)], 1) for a in (0, 1) for b in (0, 1) for s in (-1, 1)],
        1,
    )
    world = np.einsum("gij,gkj->gki", rot, corners) + trans[:, None]
    heights = (world @ normal + 0.01) / np.linalg.norm(normal)
    np.testing.assert_allclose(min_plane_height(plane, rot, trans, widths, depths), heights.min(axis=1), atol=1e-12)
    np.testing.assert_array_equal(check_plane(plane, rot, trans, widths, depths), heights.min(axis=1) < 0)


def test_table_plane_in_camera():
    cam0_wrt_table = np.eye(4)
    cam0_wrt_table[:3, 3] = [0, 0, 0.5]  # camera 0.5 m above the table, looking along table +z
    pose = np.eye(4)
    plane = table_plane_in_camera(cam0_wrt_table, pose)
    # a point 0.5 m in front of... (camera frame (0,0,-0.5)) is on the table top
    assert plane @ np.array([0, 0, -0.5, 1]) == pytest.approx(0.0)


@pytest.fixture(scope="module")
def cube_scene():
    o3d = pytest.importorskip("open3d")
    # long in x so that tilted closing lines still cross the two y faces
    box = o3d.geometry.TriangleMesh.create_box(0.2, 0.04, 0.04)
    box.translate([-0.1, -0.02, -0.02])
    return make_raycasting_scene(box)


def test_force_closure_on_cube_faces(cube_scene):
    # top-down grasps (approach −z) at fingertip height z = 0.01, closing axis tilted by θ about z.
    thetas = np.array([0.0, np.arctan(0.4) - 1e-3, np.arctan(0.4) + 1e-3, np.arctan(1.2) + 1e-3])
    base = viewpoint_params_to_matrix(np.array([0.0, 0.0, -1.0]), 0.0)
    rots = np.stack([np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]]) @ base for t in thetas])
    trans = np.tile([0.0, 0.0, 0.03], (4, 1))
    scores, max_angle, contacts = grasp_min_friction(cube_scene, rots, trans, 0.09, 0.02)
    assert contacts.found.all()
    # a straight line at angle θ to a face normal leaves the opposite parallel face at the same angle
    np.testing.assert_allclose(max_angle, thetas, atol=1e-5)
    np.testing.assert_allclose(scores, [0.2, 0.4, 0.6, -1.0])
    # a jaw opening too narrow to reach the cube finds no contact → −1
    narrow, _, c = grasp_min_friction(cube_scene, rots[:1], trans[:1], 0.0, 0.02)
    assert not c.found[0] and narrow[0] == -1
    missing, _, c = grasp_min_friction(cube_scene, rots[:1], [[0.5, 0.0, 0.03]], 0.09, 0.02)
    assert not c.found[0] and missing[0] == -1


def test_min_friction_at_the_boundaries():
    # α = arctan(μ) exactly passes μ (graspnetAPI's α ≤ arctan μ); the next float above does not
    a = np.arctan(FRICTION_COEFS)
    np.testing.assert_array_equal(min_friction_from_angles(a), FRICTION_COEFS)
    above = np.nextafter(a, np.inf)
    np.testing.assert_array_equal(min_friction_from_angles(above), [0.4, 0.6, 0.8, 1.0, 1.2, -1.0])
    assert min_friction_from_angles(np.array([np.nan]))[0] == -1
    pts = np.array([[[0, 0, 0], [0, 0, 0]]], dtype=float)
    assert np.isnan(cone_angles(pts, np.ones((1, 2, 3)))).all()
