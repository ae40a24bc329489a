"""EconomicGrasp behaviour: labels vs a brute-force reference, losses, decoding, bad input, overfitting."""

import numpy as np
import pytest
import torch

from modfl.errors import UserError
from modfl.models.economicgrasp import build_model, collate
from modfl.models.geometry import grasp_views, viewpoint_to_matrix
from modfl.models.economicgrasp.labels import process_grasp_labels
from modfl.models.economicgrasp.loss import score_class
from modfl.models.economicgrasp.synthetic import synthetic_sample
from modfl.models.ops import furthest_point_sample


def numpy_views_and_rot():
    geo = pytest.importorskip("modfl.grasp.geometry")
    return geo.generate_views, geo.viewpoint_params_to_matrix


def test_geometry_matches_the_grasp_package():
    gen, vp = numpy_views_and_rot()
    views = gen(300)
    assert np.allclose(grasp_views(300, dtype=torch.float64).numpy(), views, atol=1e-12)
    ang = np.linspace(0, np.pi, 300)
    towards = -views
    towards[0] = [0.0, 0.0, -1.0]  # the degenerate (parallel to z) case
    ours = viewpoint_to_matrix(torch.from_numpy(towards), torch.from_numpy(ang)).numpy()
    assert np.allclose(ours, vp(towards, ang), atol=1e-12)


def reference_targets(seed_xyz, view_idx, sample, num_view=300):
    """Per-seed loops over the label semantics of labels.py (independent of its vectorisation)."""
    templates = grasp_views(num_view, dtype=torch.float64).numpy()
    tmpl_rot = viewpoint_to_matrix(-torch.from_numpy(templates), 0.0).numpy()
    pts, owner, row = [], [], []
    for o, pose in enumerate(sample["object_poses_list"]):
        r, t = pose[:, :3].astype(np.float64), pose[:, 3].astype(np.float64)
        for p, q in enumerate(sample["grasp_points_list"][o]):
            pts.append(r @ q + t)
            owner.append(o)
            row.append(p)
    pts = np.array(pts)
    res = []
    for s, v in zip(seed_xyz, view_idx):
        d = np.linalg.norm(pts - s, axis=1)
        j = int(np.argmin(d))
        o, p = owner[j], row[j]
        r = sample["object_poses_list"][o][:, :3].astype(np.float64)
        rotated = templates @ r.T
        match = np.array([int(np.argmin(np.linalg.norm(rotated - templates[q], axis=1))) for q in range(num_view)])
        ov = match[v]
        ks = np.nonzero(sample["top_view_index_list"][o][p] == ov)[0]
        found = len(ks) > 0
        k = ks[0] if found else None
        res.append(dict(
            angle=sample["grasp_rotations_list"][o][p, k] if found else 12,
            depth=sample["grasp_depth_list"][o][p, k] if found else 4,
            score=sample["grasp_scores_list"][o][p, k] if found else 0.0,
            width=sample["grasp_widths_list"][o][p, k] if found else 0.1,
            vg=sample["view_graspness_list"][o][p, match],
            valid=bool(d[j] < 0.005 and found),
            rot=r @ tmpl_rot[ov]))
    return res


def test_process_grasp_labels_matches_reference():
    sample = synthetic_sample(1024, num_objects=2, label_points=20, seed=3)
    # truncate the ranked list to 60 views so that "view not found" happens, as with upstream's top-60 labels
    for key in ("grasp_rotations_list", "grasp_depth_list", "grasp_scores_list", "grasp_widths_list",
                "top_view_index_list"):
        sample[key] = [a[:, :60] for a in sample[key]]
    batch = collate([sample])
    g = torch.Generator().manual_seed(0)
    obj_rows = np.nonzero(sample["objectness_label"])[0][:24]
    seeds = torch.from_numpy(sample["point_clouds"][np.concatenate([obj_rows, [0, 1]])]).double()
    views = torch.randint(0, 300, (seeds.shape[0],), generator=g)
    t = process_grasp_labels(seeds[None], views[None], batch)
    ref = reference_targets(seeds.numpy(), views.numpy(), sample)
    assert t.angle[0].tolist() == [int(r["angle"]) for r in ref]
    assert t.depth[0].tolist() == [int(r["depth"]) for r in ref]
    assert np.allclose(t.score[0].numpy(), [r["score"] for r in ref])
    assert np.allclose(t.width[0].numpy(), [r["width"] for r in ref])
    assert t.valid[0].tolist() == [r["valid"] for r in ref]
    assert np.allclose(t.view_graspness[0].numpy(), np.stack([r["vg"] for r in ref]))
    assert np.allclose(t.view_rot[0].numpy(), np.stack([r["rot"] for r in ref]), atol=1e-6)
    assert 0 < int(t.valid.sum()) < seeds.shape[0]  # both valid and invalid seeds occur


def test_score_class_bins():
    s = torch.tensor([0.0, 0.1, 0.2, 0.3, 0.5, 0.6, 0.7, 0.9, 1.0])
    assert score_class(s).tolist() == [0, 0, 1, 1, 2, 3, 3, 4, 5]


@pytest.fixture(scope="module")
def tiny_batch():
    return collate([synthetic_sample(2048, seed=i) for i in range(2)])


def tiny_model(**knobs):
    torch.manual_seed(0)
    return build_model("tiny", num_points=2048, **knobs)


def test_seed_sampling_equals_fps_on_the_masked_subset():
    model = tiny_model(num_seeds=16)
    g = torch.Generator().manual_seed(4)
    xyz = torch.rand((2, 200, 3), generator=g) + 0.1
    mask = torch.rand((2, 200), generator=g) < 0.3
    mask[1] = False
    mask[1, [7, 50, 51]] = True  # fewer graspable points than seeds: picks repeat
    idx = model._sample_seeds(xyz, mask)
    for b in range(2):
        sub = mask[b].nonzero().squeeze(1)
        expect = sub[furthest_point_sample(xyz[b:b + 1, sub], 16)[0]]
        assert idx[b].tolist() == expect.tolist()
    assert set(idx[1].tolist()) == {7, 50, 51}


def test_predict_outputs_graspnet_rows(tiny_batch):
    model = tiny_model()
    model.train()
    grasps = model.predict(tiny_batch)
    assert model.training  # restored
    assert len(grasps) == 2
    for g in grasps:
        assert g.shape == (model.num_seeds, 17) and g.dtype == np.float32
        assert np.all(np.isfinite(g))
        assert np.all((g[:, 1] >= 0) & (g[:, 1] <= 0.1))
        assert np.all(g[:, 2] == np.float32(0.02)) and np.all(g[:, 16] == -1)
        assert np.allclose(g[:, 3] * 100, np.round(g[:, 3] * 100), atol=1e-4) and set(np.round(g[:, 3] * 100).astype(int)) <= {1, 2, 3, 4, 5}
        rot = g[:, 4:13].reshape(-1, 3, 3)
        assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-5)
        assert np.all((g[:, 0] >= 0) & (g[:, 0] <= 1))  # softmax expectation of bins in [0, 1]
    again = model.predict(tiny_batch)
    assert all(np.array_equal(a, b) for a, b in zip(grasps, again))  # eval path is deterministic


def test_raw_score_decode_is_logit_weighted(tiny_batch):
    model = tiny_model(score_decode="raw")
    model.eval()
    with torch.no_grad():
        out = model(tiny_batch, with_labels=False)
    rows = model.predict(tiny_batch)
    bins = torch.tensor([0, 0.2, 0.4, 0.6, 0.8, 1.0]).view(1, -1, 1)
    expect = (out["grasp_score_pred"] * bins).sum(1)
    assert np.allclose(rows[0][:, 0], expect[0].numpy(), atol=1e-5)
    approach = rows[0][:, 4:13].reshape(-1, 3, 3)[:, :, 0]
    assert np.allclose(approach, -out["grasp_top_view_xyz"][0].numpy(), atol=1e-5)


@pytest.mark.parametrize("make,match", [
    (lambda s: np.zeros((0, 3), np.float32), "empty"),
    (lambda s: np.where(np.arange(len(s))[:, None] == 5, np.nan, s).astype(np.float32), "NaN"),
    (lambda s: s[:, :2], "expected"),
])
def test_bad_clouds_raise_user_errors(make, match):
    model = tiny_model()
    sample = synthetic_sample(512, seed=1)
    with pytest.raises(UserError, match=match):
        model.predict({"point_clouds": torch.from_numpy(make(sample["point_clouds"]))[None]})


def test_bad_labels_raise_user_errors():
    model = tiny_model()
    sample = synthetic_sample(2048, seed=1)
    sample["view_graspness_list"][0] = sample["view_graspness_list"][0][:, :10]
    with pytest.raises(UserError, match="view_graspness has shape"):
        model.training_loss(collate([sample]))
    sample = synthetic_sample(2048, seed=1)
    del sample["grasp_widths_list"]
    with pytest.raises(UserError, match="lacks grasp_widths_list"):
        model.training_loss(collate([sample]))
    with pytest.raises(UserError, match="disagree on the shape"):
        collate([synthetic_sample(512, seed=1), synthetic_sample(256, seed=2)])


def test_no_graspable_points_falls_back_to_all_points(tiny_batch):
    model = tiny_model()
    with torch.no_grad():
        model.graspable.conv_graspable.bias.copy_(torch.tensor([10.0, -10.0, -10.0]))  # nothing looks graspable
    loss, metrics = model.training_loss(tiny_batch)
    assert metrics["graspable_points"] == 0.0
    assert torch.isfinite(loss)
    assert all(np.isfinite(g).all() for g in model.predict(tiny_batch))


def test_scene_without_objects_trains():
    sample = synthetic_sample(2048, seed=2)
    for key in list(sample):
        if key.endswith("_list"):
            sample[key] = []
    loss, metrics = tiny_model().training_loss(collate([sample]))
    assert torch.isfinite(loss) and metrics["valid_seed_frac"] == 0.0


@pytest.mark.slow
def test_few_adam_steps_overfit_one_batch():
    sample = synthetic_sample(2048, seed=5)
    batch = collate([sample])
    model = tiny_model()
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(25):
        loss, _ = model.training_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(np.isfinite(losses))
    assert np.mean(losses[-3:]) < 0.6 * losses[0], losses


def test_collate_keeps_ragged_extras_as_lists():
    a, b = synthetic_sample(256, num_objects=2, seed=1), synthetic_sample(256, num_objects=3, seed=2)
    a["object_ids"], b["object_ids"] = np.arange(2), np.arange(3)
    a["scene_id"], b["scene_id"] = 4, 5
    batch = collate([a, b])
    assert batch["point_clouds"].shape == (2, 256, 3)
    assert [t.tolist() for t in batch["object_ids"]] == [[0, 1], [0, 1, 2]]
    assert batch["scene_id"] == [4, 5]
    assert len(batch["grasp_points_list"][1]) == 3
