"""Bad roots: missing or truncated files, wrong shapes, unknown cameras -> one-line DataError naming the file."""

import shutil

import numpy as np
import pytest

pytest.importorskip("open3d")

from modfl.errors import DataError, UserError  # noqa: E402
from modfl.grasp import layout  # noqa: E402
from modfl.grasp.reader import GraspNetFrames  # noqa: E402
from modfl.grasp.rootcheck import check_root  # noqa: E402


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic

    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


@pytest.fixture
def root(pristine, tmp_path):
    dst = tmp_path / "root"
    shutil.copytree(pristine, dst)
    return dst


def _one_line(exc):
    msg = str(exc.value)
    assert "\n" not in msg
    assert issubclass(exc.type, UserError)
    return msg


def test_missing_meta_file(root):
    path = layout.frame_paths(root, 0, "kinect", 1)["meta"]
    path.unlink()
    rep = check_root(root)
    assert any(str(path) in p and "missing" in p for p in rep.problems)
    ds = GraspNetFrames(root, scene_ids=[0], num_points=256)
    with pytest.raises(DataError) as e:
        ds.load_frame(0, 1)
    assert str(path) in _one_line(e)


def test_truncated_label_archives(root):
    eco = layout.economic_label_path(root, 1)
    eco.write_bytes(eco.read_bytes()[:200])
    obj = int((layout.scene_dir(root, 2) / "object_id_list.txt").read_text().split()[0])
    lab = layout.object_label_path(root, obj)
    lab.write_bytes(lab.read_bytes()[: len(lab.read_bytes()) // 2])
    rep = check_root(root)
    assert any(str(eco) in p and "truncated" in p for p in rep.problems)
    assert any(str(lab) in p for p in rep.problems)
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, scene_ids=[1], num_points=256)[0]
    assert str(eco) in _one_line(e)
    with pytest.raises(DataError):
        rep.raise_if_bad()


def test_truncated_png(root):
    path = layout.frame_paths(root, 0, "kinect", 0)["depth"]
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, scene_ids=[0], num_points=256)[0]
    assert str(path) in _one_line(e)
    assert any(str(path) in p for p in check_root(root).problems)


def test_wrong_shapes(root):
    cdir = layout.camera_dir(root, 0, "kinect")
    np.save(cdir / "camera_poses.npy", np.zeros((2, 3, 3)))
    rep = check_root(root)
    assert any("camera_poses.npy" in p and "shape" in p for p in rep.problems)
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, scene_ids=[0], num_points=256)[0]
    assert "camera_poses.npy" in _one_line(e)
    # a label image of the wrong size
    from modfl.grasp.fileio import save_png

    lbl = layout.frame_paths(root, 1, "kinect", 0)["label"]
    save_png(lbl, np.zeros((10, 10), np.uint8))
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, scene_ids=[1], num_points=256)[0]
    assert str(lbl) in _one_line(e) and "expected" in str(e.value)


def test_graspness_rows_must_match_the_mask(root):
    path = layout.frame_paths(root, 0, "kinect", 0)["graspness"]
    np.save(path, np.zeros((7, 1), np.float32))
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, scene_ids=[0], num_points=256)[0]
    assert str(path) in _one_line(e)


def test_unknown_or_absent_camera(root):
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, split="train", camera="zed")
    assert "zed" in _one_line(e)
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, split="train", camera="realsense")
    assert "realsense" in _one_line(e)
    (layout.scene_dir(root, 0) / "zed").mkdir()
    assert any("unknown camera folder 'zed'" in p for p in check_root(root).problems)


def test_never_a_silent_empty_dataset(root, tmp_path):
    with pytest.raises(DataError):
        GraspNetFrames(tmp_path, split="train")  # not a root at all
    shutil.rmtree(layout.scene_dir(root, 160))
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, split="novel")
    assert "160..189" in _one_line(e)
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, scene_ids=[5])
    assert "[5]" in _one_line(e)
    for f in (layout.camera_dir(root, 0, "kinect") / "depth").glob("*.png"):
        f.unlink()
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, scene_ids=[0])
    assert "no frames" in _one_line(e)


def test_unknown_split_and_bad_object_list(root):
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, split="val")
    assert "val" in _one_line(e)
    (layout.scene_dir(root, 1) / "object_id_list.txt").write_text("a b\n")
    assert any("object_id_list.txt" in p for p in check_root(root).problems)


def test_missing_training_labels_point_to_the_labels_command(root):
    import shutil as sh

    sh.rmtree(root / layout.ECONOMIC_DIR)
    with pytest.raises(DataError) as e:
        GraspNetFrames(root, scene_ids=[0], num_points=256)[0]
    assert "modfl data labels" in _one_line(e)
    assert len(GraspNetFrames(root, scene_ids=[0], num_points=256, labels=False)[0]["point_clouds"]) == 256


def test_check_reports_graspness_rows_that_do_not_match_the_mask(root):
    path = layout.frame_paths(root, 0, "kinect", 0)["graspness"]
    assert not any("graspness" in p for p in check_root(root, deep=True).problems)
    np.save(path, np.zeros((7, 1), np.float32))
    problems = [p for p in check_root(root, deep=True).problems if str(path) in p]
    assert problems and "7 rows" in problems[0]
