"""Scoring a graspnetAPI dump against a small GraspNet-format root written by the test itself.

Root: one box (models/000/nontextured.ply, 0.40 × 0.04 × 0.08 m) standing on the table;
scene 100 (seen) has two kinect frames, scene 160 (novel) one. H(n) = Σ_{k ≤ n} 1/k.
Frame APs: one perfect grasp → 100·H(50)/50; a colliding grasp ranked above a perfect one →
100·(H(50) − 1)/50; a single empty grasp → 0. Group AP = mean over the group's frames.
"""

import json
import os

import numpy as np
import pytest

from modfl.errors import DataError, UserError
from modfl.grasp.eval import SceneLoader, evaluate_dump
from modfl.grasp.geometry import make_grasp_array, viewpoint_params_to_matrix

o3d = pytest.importorskip("open3d")

BOX = (0.40, 0.04, 0.08)


def H(n):
    return sum(1.0 / k for k in range(1, n + 1))


def grasp(x=0.0, y=0.0, z=0.47, width=0.06, depth=0.02, score=0.9):
    rot = viewpoint_params_to_matrix(np.array([[0.0, 0.0, 1.0]]), 0.0)
    return make_grasp_array(score, width, depth, rot, [[x, y, z]], dtype=np.float32)


def write_annotation(path, objects):
    path.parent.mkdir(parents=True, exist_ok=True)
    body = "".join(
        f"<obj><obj_id>{i}</obj_id><obj_name>{i:03d}.ply</obj_name><obj_path>models/{i:03d}/nontextured.ply</obj_path>"
        f"<pos_in_world>{x} {y} {z}</pos_in_world><ori_in_world>1 0 0 0</ori_in_world></obj>"
        for i, (x, y, z) in objects
    )
    path.write_text(f'<?xml version="1.0"?><scene>{body}</scene>')


def write_scene(root, scene_id, object_positions, camera_poses):
    cam = root / "scenes" / f"scene_{scene_id:04d}" / "kinect"
    for ann, pos in enumerate(object_positions):
        write_annotation(cam / "annotations" / f"{ann:04d}.xml", [(0, pos)])
    to_table = np.diag([1.0, -1.0, -1.0, 1.0])
    to_table[2, 3] = 0.54  # table top 0.54 m in front of camera 0
    np.save(cam / "cam0_wrt_table.npy", to_table)
    np.save(cam / "camera_poses.npy", np.stack(camera_poses))


@pytest.fixture(scope="module")
def root_and_dump(tmp_path_factory):
    base = tmp_path_factory.mktemp("graspnet")
    root, dump = base / "root", base / "dump"
    mesh = o3d.geometry.TriangleMesh.create_box(*BOX)
    mesh.translate(-np.asarray(BOX) / 2)
    (root / "models" / "000").mkdir(parents=True)
    o3d.io.write_triangle_mesh(str(root / "models" / "000" / "nontextured.ply"), mesh)
    cam1 = np.eye(4)
    cam1[0, 3] = -0.05  # camera 1 is 5 cm to the −x of camera 0, so the box appears at x = +0.05
    write_scene(root, 100, [(0, 0, 0.5), (0.05, 0, 0.5)], [np.eye(4), cam1])
    write_scene(root, 160, [(0, 0, 0.5)], [np.eye(4)])
    (root / "scenes" / "scene_0005").mkdir(parents=True)  # a train scene: never evaluated
    frames = {
        (100, 0): grasp(),
        (100, 1): np.concatenate([grasp(x=0.05, width=0.03, score=0.9), grasp(x=0.15, score=0.8)]),
        (160, 0): grasp(z=0.37),
    }
    for (scene, ann), arr in frames.items():
        p = dump / f"scene_{scene:04d}" / "kinect" / f"{ann:04d}.npy"
        p.parent.mkdir(parents=True, exist_ok=True)
        np.save(p, arr)
    return root, dump


def test_evaluate_dump_groups(root_and_dump):
    root, dump = root_and_dump
    report = evaluate_dump(dump, root, split="all", camera="kinect").to_dict()
    f0, f1, f2 = 100 * H(50) / 50, 100 * (H(50) - 1) / 50, 0.0
    g = report["groups"]
    assert g["seen"]["scenes"] == 1 and g["seen"]["frames"] == 2
    assert g["seen"]["ap"] == pytest.approx((f0 + f1) / 2)
    assert g["novel"]["ap"] == pytest.approx(f2) and g["similar"]["frames"] == 0
    assert g["overall"]["ap"] == pytest.approx((f0 + f1 + f2) / 3)
    assert g["overall"]["frames"] == 3 and g["overall"]["scenes"] == 2
    # every success has μ = 0.2, so AP_0.8 = AP_0.4 = AP
    assert g["overall"]["ap_0.8"] == pytest.approx(g["overall"]["ap"])
    assert report["top_k"] == 50 and report["units"] == "percent"
    assert [s["scene_id"] for s in report["scenes"]] == [100, 160]
    seen_only = evaluate_dump(dump, root, split="seen").to_dict()
    assert seen_only["groups"]["overall"]["ap"] == pytest.approx((f0 + f1) / 2)


def test_top_k_10(root_and_dump):
    root, dump = root_and_dump
    report = evaluate_dump(dump, root, split="seen", top_k=10).to_dict()
    # frame APs with k ≤ 10: H(10)/10 and (H(10) − 1)/10
    assert report["groups"]["seen"]["ap"] == pytest.approx(100 * (2 * H(10) - 1) / 20)


def test_cli_table_and_json(root_and_dump, tmp_path):
    from typer.testing import CliRunner

    from modfl.grasp.eval.cli import app

    root, dump = root_and_dump
    out = tmp_path / "ap.json"
    result = CliRunner().invoke(
        app, ["--dump", str(dump), "--root", str(root), "--split", "novel", "--camera", "kinect", "--top-k", "10", "--json-out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "novel" in result.output and "top-10" in result.output
    data = json.loads(out.read_text())
    assert data["groups"]["novel"]["frames"] == 1 and data["groups"]["novel"]["ap"] == 0.0


def test_table_and_meta_loading(root_and_dump):
    root, _ = root_and_dump
    loader = SceneLoader(root, "kinect")
    assert loader.frame_ids(100) == [0, 1]
    frame = loader.frame(100, 1)
    np.testing.assert_allclose(frame.poses[0][:3, 3], [0.05, 0, 0.5])
    # the table plane: camera-1 point (0.05, 0, 0.54) lies on it, the box centre is 4 cm above it
    assert frame.table_plane @ [0.05, 0, 0.54, 1] == pytest.approx(0.0)
    assert frame.table_plane @ [0.05, 0, 0.50, 1] == pytest.approx(0.04)
    assert frame.table_points.shape == (125 * 125 * 6, 3)
    # coarse box mesh: model points come from its surface, ~8 mm apart
    assert len(frame.objects[0].points) > 500


def test_meta_mat_fallback(tmp_path, root_and_dump):
    from scipy.io import savemat

    root, _ = root_and_dump
    cam = tmp_path / "scenes" / "scene_0130" / "kinect"
    (cam / "meta").mkdir(parents=True)
    pose = np.zeros((3, 4, 1), dtype=np.float32)
    pose[:3, :3, 0] = np.eye(3)
    pose[:, 3, 0] = [0, 0, 0.5]
    savemat(cam / "meta" / "0000.mat", {"poses": pose, "cls_indexes": np.array([[1]]), "factor_depth": np.array([[1000.0]])})
    (tmp_path / "models").symlink_to(root / "models")
    loader = SceneLoader(tmp_path, "kinect")
    frame = loader.frame(130, 0)
    assert frame.objects[0].obj_id == 0 and frame.table_plane is None


def test_dump_errors(root_and_dump, tmp_path):
    root, dump = root_and_dump
    with pytest.raises(DataError, match="dump missing"):
        evaluate_dump(tmp_path, root, split="seen")
    with pytest.raises(DataError, match="dump folder not found"):
        evaluate_dump(tmp_path / "nope", root)
    with pytest.raises(DataError, match="no test scene"):
        evaluate_dump(dump, root, split="similar")
    with pytest.raises(UserError, match="unknown split"):
        evaluate_dump(dump, root, split="train")
    bad = tmp_path / "bad"
    p = bad / "scene_0160" / "kinect" / "0000.npy"
    p.parent.mkdir(parents=True)
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DataError, match="plain numeric"):
        evaluate_dump(bad, root, split="novel")
    np.save(p, np.zeros((2, 9)))
    with pytest.raises(UserError, match=r"0000\.npy.*expected \(N, 17\)"):
        evaluate_dump(bad, root, split="novel")


def test_cli_json_flag_prints_only_json_on_stdout(root_and_dump, modfl_bin, tmp_path):
    import subprocess

    root, dump = root_and_dump
    out = tmp_path / "sub" / "ap.json"
    r = subprocess.run([modfl_bin, "eval", "--dump", str(dump), "--root", str(root), "--split", "novel",
                        "--top-k", "10", "--json", "--json-out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)                       # nothing but the report on stdout, as `modfl train --json`
    assert data["top_k"] == 10 and data["groups"]["novel"]["frames"] == 1
    assert "novel" in r.stderr                        # the table went to stderr
    assert json.loads(out.read_text()) == data        # and the same report to the file


def test_cli_json_out_is_checked_before_evaluating(root_and_dump, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from modfl.grasp.eval import cli

    root, dump = root_and_dump
    monkeypatch.setattr(cli, "run_dump_eval", lambda *a, **k: pytest.fail("evaluated before checking --json-out"))
    args = ["--dump", str(dump), "--root", str(root)]
    r = CliRunner().invoke(cli.app, [*args, "--json-out", str(tmp_path)])
    assert isinstance(r.exception, UserError) and "is a directory" in str(r.exception)
    (tmp_path / "file").write_text("")
    r = CliRunner().invoke(cli.app, [*args, "--json-out", str(tmp_path / "file" / "ap.json")])
    assert isinstance(r.exception, UserError) and "is not a directory" in str(r.exception)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if not os.access(locked, os.W_OK):  # root ignores permissions; the check is then moot
            r = CliRunner().invoke(cli.app, [*args, "--json-out", str(locked / "ap.json")])
            assert isinstance(r.exception, UserError) and "not writable" in str(r.exception)
    finally:
        locked.chmod(0o700)
    # the old spelling `--json -` gets a one-line hint instead of "CHECKPOINT and --dump"
    r = CliRunner().invoke(cli.app, [*args, "--json", "-"])
    assert isinstance(r.exception, UserError) and "--json-out FILE" in str(r.exception)
