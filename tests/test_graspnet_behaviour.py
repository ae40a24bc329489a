"""graspnet-baseline behaviour: labels against the dense upstream-style computation, the matmul MLPs against
Conv+BN, decoding, bad input, the synthetic root's graspnet labels, and overfitting one scene (loss falls, AP rises)."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from modfl.errors import UserError
from modfl.models.geometry import grasp_views, viewpoint_to_matrix
from modfl.models.graspnet import build_model, collate
from modfl.models.graspnet.labels import process_grasp_labels
from modfl.models.graspnet.pointnet2 import SharedMLP

V, A, D = 300, 12, 4


def small_model(**kw):
    torch.manual_seed(0)
    cfg = dict(num_points=1024, sa_npoints=(256, 64, 32, 16), crop_nsample=16)
    cfg.update(kw)
    return build_model("tiny", **cfg)


def random_rotation(g):
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    return (q * torch.sign(torch.det(q))).float()


def fake_sample(n=1024, n_obj=2, np_=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand((n, 3), generator=g) * 0.2 + torch.tensor([0.0, 0.0, 0.5])
    sample = {"point_clouds": pts.numpy(), "objectness_label": (torch.rand(n, generator=g) < 0.5).long().numpy(),
              "object_poses_list": [], "grasp_points_list": [], "grasp_labels_list": [], "grasp_offsets_list": [],
              "grasp_tolerance_list": []}
    for _ in range(n_obj):
        r = random_rotation(g)
        t = torch.tensor([0.1, 0.1, 0.6]) * torch.rand(3, generator=g)
        sample["object_poses_list"].append(torch.cat([r, t[:, None]], 1).numpy())
        sample["grasp_points_list"].append((torch.rand((np_, 3), generator=g) * 0.05).numpy())
        mu = torch.randint(1, 13, (np_, V, A, D), generator=g).float() / 10
        mu[torch.rand(mu.shape, generator=g) < 0.6] = -1.0
        mu[torch.rand(mu.shape, generator=g) < 0.1] = 0.0   # scene collision
        off = torch.zeros((np_, V, A, D, 3))
        off[..., 2] = torch.rand((np_, V, A, D), generator=g) * 0.12
        sample["grasp_labels_list"].append(mu.numpy())
        sample["grasp_offsets_list"].append(off.numpy())
        sample["grasp_tolerance_list"].append((torch.rand((np_, V, A, D), generator=g) * 0.05).numpy())
    return sample


def dense_reference(seed_xyz, top_view, batch):
    """Upstream's process_grasp_labels + match_grasp_view_and_label with the dense (B, Ns, V, A, D) tensors."""
    tv = grasp_views(V)
    base = viewpoint_to_matrix(-tv, torch.zeros(V))
    labels, offsets, tols, rots, points = [], [], [], [], []
    for i in range(seed_xyz.shape[0]):
        pl, ll, ol, tl, rl = [], [], [], [], []
        for o, pose in enumerate(batch["object_poses_list"][i]):
            r, t = pose[:, :3].float(), pose[:, 3].float()
            pl.append(batch["grasp_points_list"][i][o] @ r.T + t)
            rotated = tv @ r.T
            perm = torch.cdist(tv, rotated).argmin(dim=1)
            ll.append(batch["grasp_labels_list"][i][o][:, perm])
            ol.append(batch["grasp_offsets_list"][i][o][:, perm])
            tl.append(batch["grasp_tolerance_list"][i][o][:, perm])
            rl.append((r @ base)[perm].unsqueeze(0).expand(pl[-1].shape[0], -1, -1, -1))
        merged = torch.cat(pl)
        nn_idx = torch.cdist(seed_xyz[i], merged).argmin(dim=1)
        points.append(merged[nn_idx])
        labels.append(torch.cat(ll)[nn_idx])
        offsets.append(torch.cat(ol)[nn_idx])
        tols.append(torch.cat(tl)[nn_idx])
        rots.append(torch.cat(rl)[nn_idx])
    lab, off, tol, rot = torch.stack(labels), torch.stack(offsets), torch.stack(tols), torch.stack(rots)
    mask = (lab > 0) & (off[..., 2] <= 0.1)
    u_max = lab.max()
    score = torch.where(mask, torch.log(u_max / torch.where(mask, lab, torch.ones_like(lab))), torch.zeros_like(lab))
    view_label = score.flatten(3).max(dim=-1).values
    b_idx = torch.arange(seed_xyz.shape[0])[:, None]
    s_idx = torch.arange(seed_xyz.shape[1])[None, :]
    return (torch.stack(points), view_label, rot[b_idx, s_idx, top_view], score[b_idx, s_idx, top_view],
            off[b_idx, s_idx, top_view][..., 2], tol[b_idx, s_idx, top_view])


def test_labels_equal_the_dense_upstream_computation():
    batch = collate([fake_sample(seed=1), fake_sample(n_obj=3, np_=15, seed=2)])
    g = torch.Generator().manual_seed(3)
    seeds = torch.rand((2, 40, 3), generator=g) * 0.2 + torch.tensor([0.0, 0.0, 0.5])
    top = torch.randint(0, V, (2, 40), generator=g)
    got = process_grasp_labels(seeds, top, batch, grasp_views(V), A, D)
    want = dense_reference(seeds, top, batch)
    for name, a, b in zip(("point", "view_label", "rot", "score", "width", "tolerance"),
                          (got.grasp_point, got.view_label, got.view_rot, got.score, got.width, got.tolerance), want):
        assert torch.allclose(a, b, atol=1e-5), name
    assert (got.score > 0).any() and (got.view_label > 0).any()


def test_shared_mlp_equals_conv_bn_relu():
    torch.manual_seed(0)
    mlp = SharedMLP([5, 8, 6])
    x = torch.randn(2, 5, 7, 3)
    for training in (True, False):
        mlp.train(training)
        ref = x
        for layer in mlp.children():
            bn = layer.bn.bn
            mean, var = bn.running_mean.clone(), bn.running_var.clone()
            ref = torch.relu(F.batch_norm(F.conv2d(ref, layer.conv.weight), mean, var, bn.weight, bn.bias,
                                          training, bn.momentum, bn.eps))
        got = mlp(x.transpose(0, 1)).transpose(0, 1)   # channel-major in, channel-major out
        assert torch.allclose(got, ref, atol=1e-5)


def test_predict_outputs_graspnet_rows():
    model = small_model()
    x = torch.as_tensor(fake_sample(seed=4)["point_clouds"]).unsqueeze(0)
    model.eval()
    out = model.forward({"point_clouds": x}, with_labels=False)
    rows = model.predict({"point_clouds": x})
    keep = out["objectness_score"][0].argmax(0) == 1
    assert rows[0].shape == (int(keep.sum()), 17) and rows[0].dtype == np.float32
    r = rows[0]
    assert np.allclose(r[:, 2], 0.02) and np.all(r[:, 16] == -1)
    assert np.all((r[:, 1] >= 0) & (r[:, 1] <= 0.1))
    assert np.allclose(np.round(r[:, 3] * 100), r[:, 3] * 100, atol=1e-4) and set(np.round(r[:, 3] * 100).astype(int)) <= {1, 2, 3, 4}
    rot = r[:, 4:13].reshape(-1, 3, 3)
    assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-5)
    assert np.allclose(r[:, 13:16], out["fp2_xyz"][0][keep].numpy())


def test_bad_input_raises_user_errors():
    model = small_model()
    with pytest.raises(UserError, match="point_clouds"):
        model.predict({"point_clouds": torch.full((1, 1024, 3), float("nan"))})
    sample = fake_sample(seed=5)
    del sample["grasp_tolerance_list"]
    with pytest.raises(UserError, match="grasp_tolerance_list"):
        model.training_loss(collate([sample]))
    sample = fake_sample(seed=5)
    sample["grasp_labels_list"][0] = sample["grasp_labels_list"][0][:, :10]
    with pytest.raises(UserError, match="grasp_labels_list has shape"):
        model.training_loss(collate([sample]))


def test_scene_without_objects_trains():
    sample = fake_sample(n_obj=0, seed=6)
    sample["objectness_label"][:] = 0
    loss, metrics = small_model().training_loss(collate([sample]))
    assert torch.isfinite(loss) and metrics["grasp_target_frac"] == 0.0
    loss.backward()


@pytest.fixture(scope="module")
def ci_root(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic

    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


def test_reader_graspnet_labels_apply_scene_collisions(ci_root):
    from modfl.grasp import layout
    from modfl.grasp.reader import GraspNetFrames

    ds = GraspNetFrames(ci_root, split="train", num_points=2000, label_format="graspnet", augment=False)
    s = ds[0]
    assert {"grasp_labels_list", "grasp_offsets_list", "grasp_tolerance_list"} <= set(s)
    assert "graspness_label" not in s and "grasp_scores_list" not in s
    ids = [int(t) for t in (layout.scene_dir(ci_root, s["scene_id"]) / "object_id_list.txt").read_text().split()]
    col = np.load(layout.collision_label_path(ci_root, s["scene_id"]))
    for o, oid in enumerate(s["object_ids"]):
        lab = np.load(layout.object_label_path(ci_root, oid))
        tol = np.load(layout.tolerance_label_path(ci_root, oid))
        rows = [int(np.flatnonzero((lab["points"] == p).all(1))[0]) for p in s["grasp_points_list"][o]]
        c = col[f"arr_{ids.index(oid)}"][rows]
        assert np.array_equal(s["grasp_labels_list"][o], np.where(c, 0, lab["scores"][rows]))
        assert np.array_equal(s["grasp_tolerance_list"][o], np.where(c, 0, tol[rows]))
        assert np.array_equal(s["grasp_offsets_list"][o], lab["offsets"][rows])
    with pytest.raises(Exception, match="label_format"):
        GraspNetFrames(ci_root, split="train", label_format="nope")


def test_overfit_one_scene_loss_falls_and_ap_rises(ci_root):
    """20 Adam steps on one frame (the tiny preset at 4096 points, 16 points per crop cylinder): the loss halves and
    the frame's GraspNet AP rises from the untrained model's."""
    from modfl.grasp.eval import SceneLoader, evaluate_frame
    from modfl.grasp.reader import GraspNetFrames

    ds = GraspNetFrames(ci_root, split="train", num_points=4096, label_format="graspnet", augment=False)
    sample = ds[0]
    batch = collate([sample])
    frame = SceneLoader(ci_root, "kinect").frame(int(sample["scene_id"]), int(sample["ann_id"]))
    torch.manual_seed(0)
    model = build_model("tiny", num_points=4096, crop_nsample=16)

    def ap():
        # the weights move every step, so the BN running statistics lag them; refresh them on the frame (3 passes
        # at momentum 0.5 leave 1/8 of the old statistics) before scoring, for the untrained and the trained model
        model.train()
        with torch.no_grad():
            for _ in range(3):
                model.forward({"point_clouds": batch["point_clouds"]}, with_labels=False)
        return 100 * evaluate_frame(model.predict({"point_clouds": batch["point_clouds"]})[0], frame,
                                    top_k=50, contacts="sdf").precision.mean()

    before = ap()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(20):
        model.train()
        loss, _ = model.training_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    after = ap()
    assert all(np.isfinite(losses))
    assert np.mean(losses[-3:]) < 0.5 * losses[0], losses
    assert after > before, (before, after)


def test_model_contract_on_the_gpd_task(ci_root):
    """modfl.testing's model checks on a real gpd-task batch: gradients reach all five modules, frozen modules stay
    bitwise unchanged in a partial phase."""
    from modfl.grasp.task import GPDTask
    from modfl.testing.model_checks import check_frozen_modules_unchanged, check_model

    model = small_model(num_points=2048, sa_npoints=(512, 128, 64, 32))
    task = GPDTask(1, 0, data_root=str(ci_root), batch_size=1, augment=False,
                   hints={"num_points": 2048, "label_format": "graspnet", "collate": collate})
    check_model(model, task)
    check_frozen_modules_unchanged(model, task, modules=["crop", "tolerance"])
