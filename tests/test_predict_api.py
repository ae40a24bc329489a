"""`modfl.grasp.predict` / `GraspPredictor` in-process, with an untrained EconomicGrasp `tiny` (1024 points, 64 seeds)
on frames of the `ci` synthetic root: the depth path reproduces the reader's cloud and sample, batching and input
forms do not change results, no global RNG is touched, post-processing options do what they say, bad input is a
one-line UserError."""

import numpy as np
import pytest
import torch

from modfl.errors import UserError
from modfl.grasp import GraspPredictor, Observation, PredictOptions, predict
from modfl.grasp.nms import grasp_nms
from predictutil import model, predictor  # noqa: E402,F401  (shared fixtures)

pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic

    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


def frame(root, scene_id, ann_id):
    """(depth, K, factor, workspace mask) of one frame, the mask built as the reader builds it."""
    from modfl.grasp import layout
    from modfl.grasp.fileio import load_npy, load_png
    from modfl.grasp.pointcloud import frame_cloud
    from modfl.grasp.reader import read_meta

    paths = layout.frame_paths(root, scene_id, "kinect", ann_id)
    depth = load_png(paths["depth"], np.uint16)
    seg = load_png(paths["label"], np.uint8)
    meta = read_meta(paths["meta"])
    cam = layout.camera_dir(root, scene_id, "kinect")
    T = load_npy(cam / "cam0_wrt_table.npy") @ load_npy(cam / "camera_poses.npy")[ann_id]
    _, keep = frame_cloud(depth, seg, meta["K"], meta["factor_depth"], T)
    return depth, meta["K"], meta["factor_depth"], keep


def test_depth_path_equals_the_reader(root, predictor, model):
    from modfl.grasp.reader import GraspNetFrames

    frames = GraspNetFrames(root, scene_ids=[130], num_points=1024, augment=False, labels=False)
    sample = frames[1]
    depth, K, factor, ws = frame(root, 130, 1)
    obs = Observation.from_depth(depth, K, ws, factor)
    np.testing.assert_array_equal(predictor.sample(obs, [0, 0, 130, 1]), sample["point_clouds"])
    # so the grasps are the evaluation's raw predictions after NMS, row for row
    raw = model.predict({"point_clouds": torch.as_tensor(sample["point_clouds"])[None]})[0]
    pred = predictor.predict(obs, seed=[0, 0, 130, 1])
    np.testing.assert_array_equal(pred.grasps, raw[grasp_nms(raw)])
    assert pred.counts["observed"] == int(ws.sum()) and pred.counts["raw"] == 64


@pytest.fixture
def one_thread():
    # a batch of two clouds and two single clouds reduce in another order when torch uses several threads (equal to
    # float32 rounding then); at one thread the comparison is bitwise
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_batch_equals_single_and_input_forms_agree(root, predictor, one_thread):
    (d0, K, f, m0), (d1, _, _, m1) = frame(root, 100, 0), frame(root, 160, 1)
    single = [predictor.predict(Observation.from_depth(d, K, m, f), seed=7).grasps for d, m in ((d0, m0), (d1, m1))]
    batch = predict(predictor, depth=[d0, d1], intrinsics=K, mask=[m0, m1], depth_scale=f, seed=7)
    assert isinstance(batch, list) and len(batch) == 2
    for s, b in zip(single, batch):
        np.testing.assert_array_equal(s, b.grasps)
    four = predict(predictor, depth=(d0, d1), intrinsics=[(K[0, 0], K[1, 1], K[0, 2], K[1, 2])] * 2,
                   mask=[m0, m1], depth_scale=f, seed=7)
    np.testing.assert_array_equal(four[1].grasps, single[1])
    pts = Observation.from_depth(d0, K, m0, f).points
    from_cloud = predict(predictor, pts.astype(np.float64), seed=7)
    np.testing.assert_array_equal(from_cloud.grasps, single[0])
    # float depth in metres with scale 1 is the same cloud
    metres = np.where(d0 > 0, d0.astype(np.float64) / f, np.nan)
    np.testing.assert_allclose(Observation.from_depth(metres, K, m0, 1.0).points, pts, atol=1e-6)


def test_no_global_rng_is_touched(root, predictor, model):
    depth, K, f, ws = frame(root, 100, 1)
    torch_state, np_state = torch.get_rng_state(), np.random.get_state()[1].copy()
    a = predict(predictor, depth=depth, intrinsics=K, mask=ws, depth_scale=f, seed=3)
    b = predict(predictor, depth=depth, intrinsics=K, mask=ws, depth_scale=f, seed=3)
    assert torch.equal(torch.get_rng_state(), torch_state) and (np.random.get_state()[1] == np_state).all()
    np.testing.assert_array_equal(a.grasps, b.grasps)
    other = predictor.with_options(top_k=3)
    assert other.model is model and predictor.options.top_k == 0  # options live in the predictor, not globally
    assert len(predict(other, depth=depth, intrinsics=K, mask=ws, depth_scale=f, seed=3)) == 3
    assert len(predict(predictor, depth=depth, intrinsics=K, mask=ws, depth_scale=f, seed=3)) == len(a)


def test_post_processing_options(root, model):
    depth, K, f, ws = frame(root, 130, 0)
    obs = Observation.from_depth(depth, K, ws, f)
    base = GraspPredictor(model, options=PredictOptions(collision_thresh=0, nms=False, top_k=0))
    raw = base.predict(obs).grasps
    assert len(raw) == 64 and (np.diff(raw[:, 0]) <= 0).all()  # every seed's grasp, best first
    nms = base.with_options(nms=True).predict(obs).grasps
    assert len(nms) <= len(raw) and set(map(bytes, nms)) <= set(map(bytes, raw))
    top = base.with_options(nms=True, top_k=5).predict(obs)
    np.testing.assert_array_equal(top.grasps, nms[:5])
    filt = base.with_options(collision_thresh=0.01).predict(obs)
    from modfl.grasp.collision import CollisionConfig, filter_collisions

    kept, res = filter_collisions(obs.points, raw, CollisionConfig())
    assert filt.counts["after_collision"] == len(kept) == int((~res.rejected).sum())
    assert set(map(bytes, filt.grasps)) == set(map(bytes, kept))
    assert set(filt.timings) == {"pre_s", "net_s", "post_s"} and all(v >= 0 for v in filt.timings.values())
    poses = top.poses()
    np.testing.assert_allclose(poses[:, :3, 3], top.translations)
    shift = np.eye(4)
    shift[:3, 3] = (1.0, 2.0, 3.0)
    np.testing.assert_allclose(top.poses(shift)[:, :3, 3], top.translations + (1.0, 2.0, 3.0), rtol=1e-6)


@pytest.mark.parametrize("kwargs,match", [
    (dict(cloud=np.zeros((0, 3))), "empty"),
    (dict(cloud=np.array([[0, 0, 0.5], [np.nan, 0, 0.5]])), "NaN or infinite"),
    (dict(cloud=np.zeros((10, 2))), r"shape \(10, 2\)"),
    (dict(depth=np.ones((90, 160), np.uint16), intrinsics=np.eye(2)), "intrinsics have shape"),
    (dict(depth=np.ones((90, 160), np.uint8), intrinsics=(100, 100, 80, 45)), "dtype uint8"),
    (dict(depth=np.ones((90, 160, 3), np.uint16), intrinsics=(100, 100, 80, 45)), "single-channel"),
    (dict(depth=np.ones((45, 80), np.uint16), intrinsics=(100, 100, 159.5, 89.5)), "principal point"),
    (dict(depth=np.ones((90, 160), np.uint16), intrinsics=(100, 100, 80, 45), mask=np.ones((90, 80))), "must match"),
    (dict(depth=np.ones((90, 160), np.uint16)), "needs intrinsics"),
    (dict(cloud=np.ones((10, 3)), top_n=3), "unknown predict option"),
])
def test_bad_input_is_one_line(predictor, kwargs, match):
    # (a frame without valid depth is an empty result, not an error: tests/test_predict_inputs.py)
    with pytest.raises(UserError, match=match) as exc:
        predict(predictor, **kwargs)
    assert "\n" not in str(exc.value)


def test_render_writes_a_png(root, predictor, tmp_path):
    from PIL import Image

    from modfl.grasp.render import gripper_outline, render_grasps

    depth, K, f, ws = frame(root, 130, 0)
    obs = Observation.from_depth(depth, K, ws, f)
    pred = predictor.predict(obs)
    out = render_grasps(tmp_path / "v.png", obs.points, pred.grasps, K)
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size == (800, 600)
    outline = gripper_outline(pred.grasps[:1])[0]
    # fingertips sit at t + depth·approach ± width/2·closing
    g = pred.grasps[0]
    R, t = g[4:13].reshape(3, 3), g[13:16]
    np.testing.assert_allclose(outline[0], t + g[3] * R[:, 0] - g[1] / 2 * R[:, 1], atol=1e-6)
    np.testing.assert_allclose(outline[3], t + g[3] * R[:, 0] + g[1] / 2 * R[:, 1], atol=1e-6)
