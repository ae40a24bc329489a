"""Synthetic generator: determinism (byte-identical roots), caching, splits, families, a valid root."""

import json

import numpy as np
import pytest

pytest.importorskip("open3d")

from modfl.grasp import layout  # noqa: E402
from modfl.grasp.fileio import load_npz  # noqa: E402
from modfl.grasp.rootcheck import check_root  # noqa: E402
from modfl.grasp.synth.generate import generate_root, prepare_synthetic, preset_params, read_manifest  # noqa: E402
from modfl.grasp.synth.modelfiles import read_sdf  # noqa: E402

# one train scene from a three-object library: for tests that need extra generations
TINY = dict(train_scenes=1, test_scenes=0, n_seen=3, n_similar=0, n_novel=0)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


def _tree_bytes(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_same_seed_gives_byte_identical_files_with_two_processes(root, tmp_path):
    other = generate_root(tmp_path / "again", preset_params("ci"), procs=2, progress=False)
    a, b = _tree_bytes(root), _tree_bytes(other)
    assert a.keys() == b.keys()
    diff = [k for k in a if a[k] != b[k]]
    assert diff == []


@pytest.mark.slow
def test_another_seed_gives_other_scenes(tmp_path):
    p0 = preset_params("ci", **TINY)
    p1 = preset_params("ci", **TINY, seed=1)
    r0 = generate_root(tmp_path / "s0", p0, procs=1, progress=False)
    r1 = generate_root(tmp_path / "s1", p1, procs=1, progress=False)
    d = "scenes/scene_0000/kinect/depth/0000.png"
    assert (r0 / d).read_bytes() != (r1 / d).read_bytes()


def test_prepare_is_cached_and_manifest_lists_digests(root, tmp_path_factory):
    m = read_manifest(root)
    before = (root / layout.MANIFEST_NAME).stat().st_mtime_ns
    again = prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)
    assert again == root and (root / layout.MANIFEST_NAME).stat().st_mtime_ns == before
    files = [p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p.name != layout.MANIFEST_NAME]
    assert sorted(files) == sorted(m["files"])
    assert m["params"]["label_points"] == 16 and m["key"] == preset_params("ci").key()


@pytest.mark.slow
def test_incomplete_root_is_regenerated(tmp_path):
    cache = tmp_path / "cache"
    r = prepare_synthetic(cache, "ci", procs=1, progress=False, **TINY)
    (r / layout.MANIFEST_NAME).unlink()  # as if the run had crashed before finishing
    (r / "scenes" / "scene_0000" / "object_id_list.txt").write_text("garbage")
    r2 = prepare_synthetic(cache, "ci", procs=1, progress=False, **TINY)
    assert r2 == r and read_manifest(r) is not None
    assert (r / "scenes" / "scene_0000" / "object_id_list.txt").read_text() != "garbage"


def test_root_is_valid_graspnet_format(root):
    rep = check_root(root, deep=True)
    assert rep.ok, rep.problems
    assert rep.scenes == [0, 1, 2, 100, 130, 160]
    assert rep.frames == {"kinect": 12}


def test_splits_use_their_object_families(root):
    lib = {o["obj_id"]: o for o in json.loads((root / layout.LIBRARY_JSON).read_text())["objects"]}
    fam = {0: "seen", 1: "seen", 2: "seen", 100: "seen", 130: "similar", 160: "novel"}
    for s, f in fam.items():
        ids = [int(t) for t in (layout.scene_dir(root, s) / "object_id_list.txt").read_text().split()]
        assert ids and all(lib[i]["family"] == f for i in ids), s
    seen_kinds = {o["kind"] for o in lib.values() if o["family"] == "seen"}
    assert {o["kind"] for o in lib.values() if o["family"] == "similar"} <= seen_kinds
    assert not {o["kind"] for o in lib.values() if o["family"] == "novel"} & seen_kinds


def test_object_labels_use_graspnet_grid_and_conventions(root):
    z = load_npz(layout.object_label_path(root, 0))
    n = z["points"].shape[0]
    assert n == 16
    assert z["offsets"].shape == (n, 300, 12, 4, 3) and z["scores"].shape == (n, 300, 12, 4)
    assert z["collision"].dtype == bool
    np.testing.assert_allclose(z["offsets"][0, 0, :, 0, 0], np.arange(12) * np.pi / 12, atol=1e-6)
    np.testing.assert_allclose(z["offsets"][0, 0, 0, :, 1], [0.01, 0.02, 0.03, 0.04], atol=1e-7)
    mu = z["scores"]
    valid = mu > 0
    assert valid.any() and (mu[~valid] == -1).all()
    assert np.allclose(np.round(mu[valid] * 10), mu[valid] * 10, atol=1e-4) and mu.max() <= 1.2 + 1e-6
    assert (z["offsets"][..., 2][valid] <= 0.1 + 1e-6).all()


def test_scene_collisions_contain_self_collisions_and_economic_labels_follow(root):
    ids = [int(t) for t in (layout.scene_dir(root, 0) / "object_id_list.txt").read_text().split()]
    col = load_npz(layout.collision_label_path(root, 0))
    eco = load_npz(layout.economic_label_path(root, 0))
    assert sorted(col) == [f"arr_{i}" for i in range(len(ids))]
    free_total = 0
    for i, oid in enumerate(ids):
        lab = load_npz(layout.object_label_path(root, oid))
        c = col[f"arr_{i}"]
        assert c.shape == lab["scores"].shape
        assert (c | ~lab["collision"]).all()  # self-collision implies scene collision
        assert c[lab["scores"] <= 0].all()  # unchecked, non-antipodal grasps count as colliding
        free_total += int((~c).sum())
        # the economic file keeps exactly the label points with a collision-free grasp of 0 < mu <= 0.4
        good = ((lab["scores"] > 0) & (lab["scores"] <= 0.4) & ~c).reshape(len(c), -1).any(axis=1)
        np.testing.assert_array_equal(eco["points"][eco["pointid"] == i], lab["points"][good])
    assert free_total > 0  # some antipodal grasps survive the clutter and the table
    assert eco["points"].shape[0] == eco["pointid"].shape[0] > 0
    assert eco["scores"].max() <= 10 and eco["widths"].max() <= 100
    assert eco["topview"].dtype == np.uint16 and eco["rotations"].dtype == np.uint8


def test_sdf_file_is_negative_inside(root):
    vals, origin, dx = read_sdf(layout.model_dir(root, 0) / "textured.sdf")
    assert vals.ndim == 3 and dx > 0
    centre = np.round(-origin / dx).astype(int)  # the object frame's origin is the centre of mass
    assert vals[tuple(centre)] < 0 and vals[0, 0, 0] > 0


def test_figures_render_headless(root, tmp_path):
    from PIL import Image

    from modfl.grasp.synth.figures import render_figures

    out = render_figures(root, tmp_path, scene_id=0, n_grasps=3)
    assert [p.name for p in out] == ["data_scene_depth.png", "data_scene_cloud.png", "data_scene_grasps.png"]
    for p in out:
        with Image.open(p) as im:
            assert im.size[0] > 100 and im.size[1] > 100
