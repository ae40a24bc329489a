"""GraspNet AP of one frame against hand-computed values.

Fixture: boxes 0.40 (x) × 0.04 (y) × 0.08 (z) in front of the camera (camera frame: z forward), the
front face at z = 0.46. A "perfect" grasp approaches along +z (closing axis +y, opening 6 cm, depth 2 cm,
fingertips 3 cm behind the front face): its jaws meet the two y faces head-on (cone angle 0 → min μ 0.2),
nothing lies in the fingers, and ~30 model points lie between them.

Closed forms use H(n) = Σ_{k=1..n} 1/k. With s_i the min-friction scores in confidence order and
P@k(μ) = #{i ≤ min(k, n): 0 < s_i ≤ μ}/k, AP = 100 · mean_{k ≤ 50, μ} P@k(μ).
"""

import numpy as np
import pytest

from modfl.errors import UserError
from modfl.grasp.eval import FrameResult, ObjectModel, SceneGeometry, evaluate_frame, precision_at_k
from modfl.grasp.eval.scene import sample_surface, table_grid_points, voxel_downsample
from modfl.grasp.geometry import make_grasp_array, viewpoint_params_to_matrix

o3d = pytest.importorskip("open3d")

BOX = (0.40, 0.04, 0.08)


def H(n):
    return sum(1.0 / k for k in range(1, n + 1))


def box_model(obj_id=0, size=BOX):
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    mesh.translate(-np.asarray(size) / 2)
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    points = voxel_downsample(sample_surface(v, t, 0.004, seed=obj_id))
    return ObjectModel(obj_id=obj_id, points=points, vertices=v, triangles=t)


def pose_at(x=0.0, y=0.0, z=0.5):
    p = np.eye(4)
    p[:3, 3] = [x, y, z]
    return p


def scene_with(offsets=((0.0, 0.0),), table=False):
    objects = [box_model(i) for i in range(len(offsets))]
    poses = np.stack([pose_at(x, y) for x, y in offsets])
    plane = points = None
    if table:
        # camera → table: table z = 0.54 − camera z (the boxes stand on the table)
        to_table = np.diag([1.0, -1.0, -1.0, 1.0])
        to_table[2, 3] = 0.54
        plane = to_table[2].copy()
        to_cam = np.linalg.inv(to_table)
        points = table_grid_points() @ to_cam[:3, :3].T + to_cam[:3, 3]
    return SceneGeometry(objects=objects, poses=poses, table_plane=plane, table_points=points)


def grasp(x=0.0, y=0.0, z=0.47, angle=0.0, width=0.06, depth=0.02, score=0.9, approach=(0.0, 0.0, 1.0)):
    rot = viewpoint_params_to_matrix(np.array([approach]), angle)
    return make_grasp_array(score, width, depth, rot, [[x, y, z]])


def stack(*rows):
    return np.concatenate(rows)


@pytest.fixture(scope="module")
def one_box():
    return scene_with()


def test_single_perfect_grasp(one_box):
    res = evaluate_frame(grasp(), one_box)
    assert isinstance(res, FrameResult) and res.precision.shape == (50, 6)
    assert res.min_friction.tolist() == [0.2] and not res.collision[0] and not res.empty[0]
    # one success at every μ: P@k = 1/k  →  AP = 100·H(50)/50 (the 1/k penalty for n < k)
    assert res.ap == pytest.approx(100 * H(50) / 50)
    np.testing.assert_allclose(res.ap_mu, 100 * H(50) / 50)
    assert evaluate_frame(grasp(), one_box, top_k=1).ap == pytest.approx(100.0)
    assert evaluate_frame(grasp(), one_box, top_k=10).ap == pytest.approx(100 * H(10) / 10)


def test_nms_translation_threshold(one_box):
    # 2.9 cm apart (< 3 cm, same rotation): the lower-scored one is suppressed → AP = 100·H(50)/50
    res = evaluate_frame(stack(grasp(score=0.9), grasp(x=0.029, score=0.8)), one_box)
    assert res.counts["after_nms"] == 1 and res.ap == pytest.approx(100 * H(50) / 50)
    # 3.1 cm apart: both stay, both succeed: P@1 = 1, P@k = 2/k  →  AP = 100·(2H(50) − 1)/50
    res = evaluate_frame(stack(grasp(score=0.9), grasp(x=0.031, score=0.8)), one_box)
    assert res.counts["after_nms"] == 2 and res.ap == pytest.approx(100 * (2 * H(50) - 1) / 50)


def test_nms_rotation_threshold(one_box):
    # same point, closing axis turned 29° (< 30°): suppressed → AP = 100·H(50)/50
    res = evaluate_frame(stack(grasp(score=0.9), grasp(angle=np.radians(29), score=0.8)), one_box)
    assert res.counts["after_nms"] == 1 and res.ap == pytest.approx(100 * H(50) / 50)
    # turned 31°: kept; its jaws meet the faces at 31°, tan 31° = 0.601 → min μ 0.8.
    # μ ∈ {0.2, 0.4, 0.6}: P@k = 1/k; μ ∈ {0.8, 1.0, 1.2}: P@1 = 1, P@k = 2/k
    # AP = 100·(3·H(50) + 3·(2H(50) − 1)) / (6·50)
    res = evaluate_frame(stack(grasp(score=0.9), grasp(angle=np.radians(31), score=0.8)), one_box)
    assert res.min_friction.tolist() == [0.2, 0.8]
    assert res.ap == pytest.approx(100 * (3 * H(50) + 3 * (2 * H(50) - 1)) / 300)
    assert res.ap_mu[3] == pytest.approx(100 * (2 * H(50) - 1) / 50)


def test_colliding_grasp_ranks_but_scores_minus_one(one_box):
    # a 3 cm opening on a 4 cm box puts both fingers inside it. Ranked first, it fails:
    # P@1 = 0, P@k = 1/k for k ≥ 2  →  AP = 100·(H(50) − 1)/50
    res = evaluate_frame(stack(grasp(width=0.03, score=0.9), grasp(x=0.1, score=0.8)), one_box)
    assert res.collision.tolist() == [True, False] and res.min_friction.tolist() == [-1.0, 0.2]
    assert res.ap == pytest.approx(100 * (H(50) - 1) / 50)


def test_empty_grasp(one_box):
    # 10 cm in front of the box: nothing between the fingers (< 10 points) → −1, same closed form
    res = evaluate_frame(stack(grasp(z=0.37, score=0.9), grasp(x=0.1, score=0.8)), one_box)
    assert res.empty.tolist() == [True, False] and not res.collision.any()
    assert res.ap == pytest.approx(100 * (H(50) - 1) / 50)
    assert evaluate_frame(grasp(z=0.37), one_box).ap == 0.0


def test_per_object_cap_and_top_k_threshold():
    scene = scene_with(offsets=((0.0, 0.0), (0.0, 0.15)))
    xs = -0.176 + 0.032 * np.arange(12)
    on_a = stack(*[grasp(x=x, score=0.99 - 0.01 * i) for i, x in enumerate(xs)])
    on_b = stack(*[grasp(x=x, y=0.15, score=0.5 - 0.01 * i) for i, x in enumerate(xs[:3])])
    res = evaluate_frame(stack(on_a, on_b), scene)
    # 12 on A are capped to 10; 10 + 3 = 13 successes: P@k = min(k, 13)/k
    # AP = 100·(13 + 13·(H(50) − H(13)))/50
    assert res.counts["after_nms"] == 15 and res.counts["evaluated"] == 13
    assert np.bincount(res.object_index).tolist() == [10, 3]
    assert (res.min_friction == 0.2).all()
    assert res.ap == pytest.approx(100 * (13 + 13 * (H(50) - H(13))) / 50)
    # top_k = 5: only grasps at or above the 5th best score stay; all succeed → AP = 100
    res5 = evaluate_frame(stack(on_a, on_b), scene, top_k=5)
    assert res5.counts["evaluated"] == 5 and res5.ap == pytest.approx(100.0)


@pytest.mark.parametrize(
    "mu_edge, above, expected_score",
    [(0.4, False, 0.4), (0.4, True, 0.6), (1.2, False, 1.2), (1.2, True, -1.0)],
)
def test_friction_thresholds_at_the_boundaries(one_box, mu_edge, above, expected_score):
    # closing axis turned by θ = arctan(μ_edge) ∓ 1e-4: the cone angle is θ, so min μ is μ_edge just
    # below the edge and the next coefficient just above it. A success counted for μ ≥ s only:
    # AP = 100·H(50)/50 · #{μ ≥ s}/6
    theta = np.arctan(mu_edge) + (1e-4 if above else -1e-4)
    res = evaluate_frame(grasp(angle=theta, width=0.09), one_box)
    assert res.min_friction.tolist() == [expected_score]
    coefs = np.array([0.2, 0.4, 0.6, 0.8, 1.0, 1.2])
    n_mu = int((coefs >= expected_score).sum()) if expected_score > 0 else 0
    assert res.ap == pytest.approx(100 * H(50) / 50 * n_mu / 6)


@pytest.mark.parametrize("mode", ["points", "plane"])
def test_table_collision(mode):
    scene = scene_with(table=True)
    # beside the box (fingers at y ∈ (0.025, 0.035) and (0.095, 0.105), clear of its face at y = 0.02),
    # fingertips 2 cm into the table: grasp point z 0.52 + depth 0.04 = 0.56 > table top 0.54
    deep = grasp(y=0.065, z=0.52, depth=0.04, score=0.9)
    res = evaluate_frame(stack(deep, grasp(x=0.1, score=0.8)), scene, table=mode)
    assert res.collision.tolist() == [True, False]
    # ranked first and failed: AP = 100·(H(50) − 1)/50
    assert res.ap == pytest.approx(100 * (H(50) - 1) / 50)
    # without a table the same grasp does not collide (it is empty instead: nothing between the jaws)
    none = evaluate_frame(deep, scene, table="none")
    assert not none.collision[0] and none.empty[0]
    # a perfect grasp clears the table in both models
    assert evaluate_frame(grasp(), scene, table=mode).min_friction.tolist() == [0.2]


def test_precision_at_k_formula():
    s = np.array([0.2, -1, 0.6, 1.2, 0.4])
    p = precision_at_k(s, 10)
    assert p.shape == (10, 6)
    assert p[0].tolist() == [1, 1, 1, 1, 1, 1]
    # k = 5: μ 0.2 → 1/5; 0.4 → 2/5; 0.6 → 3/5; 0.8, 1.0 → 3/5; 1.2 → 4/5
    np.testing.assert_allclose(p[4], [0.2, 0.4, 0.6, 0.6, 0.6, 0.8])
    np.testing.assert_allclose(p[9], p[4] / 2)
    assert precision_at_k(np.zeros(0), 3).tolist() == [[0.0] * 6] * 3


def test_no_grasps_and_bad_input(one_box):
    assert evaluate_frame(np.zeros((0, 17)), one_box).ap == 0.0
    with pytest.raises(UserError, match=r"expected \(N, 17\)"):
        evaluate_frame(np.zeros((3, 16)), one_box)
    bad = grasp()
    bad[0, 6] = np.nan
    with pytest.raises(UserError, match="finite"):
        evaluate_frame(bad, one_box)
    bad = grasp()
    bad[0, 4:13] *= 1.5
    with pytest.raises(UserError, match="orthonormal"):
        evaluate_frame(bad, one_box)
    with pytest.raises(UserError, match="top_k"):
        evaluate_frame(grasp(), one_box, top_k=0)
    # negative widths are clipped to 0 (graspnetAPI): a closed gripper finds no contacts → −1
    res = evaluate_frame(grasp(width=-0.02), one_box)
    assert res.grasps[0, 1] == 0.0 and res.min_friction[0] == -1.0
    # widths above 0.1 are clipped to 0.1 and still succeed here
    res = evaluate_frame(grasp(width=0.3), one_box)
    assert res.grasps[0, 1] == pytest.approx(0.1) and res.min_friction[0] == 0.2


def test_contact_backends(one_box):
    # the perfect grasp closes on two parallel faces with both backends (the in-memory box gets an SDF
    # computed from its mesh); an unknown backend is a user error
    g = grasp()
    for mode in ("sdf", "mesh"):
        res = evaluate_frame(g, one_box, contacts=mode)
        assert res.min_friction[0] == 0.2, mode
    with pytest.raises(UserError, match="contact backend"):
        evaluate_frame(g, one_box, contacts="voxels")
