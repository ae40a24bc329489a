"""`modfl predict` end to end: a model trained briefly (`modfl train`, EconomicGrasp `tiny` at 1024 points, 3 rounds)
on the `ci` synthetic benchmark predicts on one synthetic test frame given as a depth PNG (+ K.npy + workspace mask)
and as a .ply cloud; both give the same grasps, those are the evaluation's predictions after NMS, and they score the
same AP as `modfl eval` on that frame. Bad input is one line on stderr and exit 2. The docs/robot.md example runs.
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("open3d")

SCENE, ANN = 130, 0  # the first frame of the similar split: `modfl eval --split similar --max-frames 1` scores it
SEED = f"0,0,{SCENE},{ANN}"
MODFL = str(Path(sys.executable).parent / "modfl")
DOC = Path(__file__).resolve().parents[1] / "docs" / "robot.md"


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic

    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


@pytest.fixture(scope="module")
def run_dir(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("predict-runs")
    r = run("train", "--strategy", "fedavg", "--clients", "1", "--rounds", "3", "--local-epochs", "4",
            "--num-points", "1024", "--num-seeds", "64", "--data-root", root, "--out", out, "--eval-every", "0",
            "--name", "predict", "--json", timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    return Path(json.loads(r.stdout)["run_dir"])


@pytest.fixture(scope="module")
def frame_files(root, tmp_path_factory):
    """depth.png, K.npy, mask.png (the reader's workspace mask) and cloud.ply (the masked cloud) of the frame."""
    import open3d as o3d

    from modfl.grasp import layout
    from modfl.grasp.fileio import load_npy, load_png, save_png
    from modfl.grasp.pointcloud import frame_cloud
    from modfl.grasp.reader import read_meta

    d = tmp_path_factory.mktemp("frame")
    paths = layout.frame_paths(root, SCENE, "kinect", ANN)
    depth = load_png(paths["depth"], np.uint16)
    seg = load_png(paths["label"], np.uint8)
    meta = read_meta(paths["meta"])
    assert meta["factor_depth"] == 1000.0  # the CLI's default --depth-scale
    cam = layout.camera_dir(root, SCENE, "kinect")
    T = load_npy(cam / "cam0_wrt_table.npy") @ load_npy(cam / "camera_poses.npy")[ANN]
    cloud, keep = frame_cloud(depth, seg, meta["K"], meta["factor_depth"], T)
    save_png(d / "depth.png", depth)
    save_png(d / "mask.png", keep.astype(np.uint8) * 255)
    np.save(d / "K.npy", meta["K"], allow_pickle=False)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(cloud[keep].astype(np.float64))
    assert o3d.io.write_point_cloud(str(d / "cloud.ply"), pcd)
    return {"dir": d, "depth": depth, "K": meta["K"], "mask": keep, "points": cloud[keep]}


def run(*args, timeout=600):
    return subprocess.run([MODFL, *map(str, args)], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def round_trip(run_dir, frame_files):
    d = frame_files["dir"]
    common = ["--seed", SEED, "--collision-thresh", "0", "--top-k", "0", "--quiet"]
    a = run("predict", run_dir, "--depth", d / "depth.png", "--intrinsics", d / "K.npy", "--mask", d / "mask.png",
            "--out", d / "from_depth.npy", *common)
    assert a.returncode == 0, a.stderr
    b = run("predict", run_dir, "--cloud", d / "cloud.ply", "--out", d / "from_ply.npy", *common)
    assert b.returncode == 0, b.stderr
    return np.load(d / "from_depth.npy", allow_pickle=False), np.load(d / "from_ply.npy", allow_pickle=False)


def test_depth_png_and_ply_give_the_same_grasps(round_trip):
    from_depth, from_ply = round_trip
    assert from_depth.dtype == np.float32 and from_depth.ndim == 2 and from_depth.shape[1] == 17
    assert len(from_depth) > 0
    np.testing.assert_array_equal(from_depth, from_ply)


def test_grasps_are_the_evaluations_predictions_and_score_its_ap(round_trip, run_dir, root):
    import torch

    from modfl.grasp.eval.checkpoint import load_model, resolve_checkpoint, run_config
    from modfl.grasp.eval.frame import evaluate_frame
    from modfl.grasp.eval.scene import SceneLoader
    from modfl.grasp.nms import grasp_nms
    from modfl.grasp.reader import GraspNetFrames

    grasps, _ = round_trip
    # the evaluation's own sample of the frame and the model's raw grasps on it
    rd, weights = resolve_checkpoint(run_dir)
    _, model, _ = load_model(run_config(rd), weights)
    sample = GraspNetFrames(root, scene_ids=[SCENE], num_points=1024, augment=False, labels=False).load_frame(
        SCENE, ANN, np.random.default_rng([0, 0, SCENE, ANN]))
    raw = model.predict({"point_clouds": torch.as_tensor(sample["point_clouds"])[None]})[0]
    np.testing.assert_array_equal(grasps, raw[grasp_nms(raw)])

    ev = run("eval", run_dir, "--split", "similar", "--max-frames", "1", "--json", "--quiet")
    assert ev.returncode == 0, ev.stderr
    report = json.loads(ev.stdout)
    assert report["frames_scored"] == 1 and report["scenes"][0]["scene_id"] == SCENE
    mine = evaluate_frame(grasps, SceneLoader(root, "kinect").frame(SCENE, ANN), top_k=report["top_k"])
    assert mine.counts["evaluated"] > 0
    assert mine.ap == pytest.approx(report["groups"]["similar"]["ap"], abs=1e-9)
    assert mine.ap == pytest.approx(report["scenes"][0]["ap"], abs=1e-9)


def test_default_run_filters_ranks_and_writes_png_and_json(run_dir, frame_files, round_trip):
    from PIL import Image

    d = frame_files["dir"]
    r = run("predict", run_dir, "--depth", d / "depth.png", "--intrinsics", "{},{},{},{}".format(
        *(frame_files["K"][i, j] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))), "--mask", d / "mask.png",
        "--seed", SEED, "--top-k", "5", "--png", d / "view.png", "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)  # stdout is only the JSON; the table went to stderr
    assert "best grasps" in r.stderr
    c = report["counts"]
    assert c["raw"] == 64 and c["after_collision"] <= c["raw"] and c["returned"] == min(5, c["after_nms"])
    scores = [g["score"] for g in report["grasps"]]
    assert scores == sorted(scores, reverse=True) and len(scores) == c["returned"]
    # every returned grasp is one of the unfiltered run's (NMS'd) grasps and passes the collision filter
    from modfl.grasp.collision import CollisionConfig, filter_collisions

    everything, _ = round_trip
    kept, _ = filter_collisions(frame_files["points"], everything, CollisionConfig())
    for g in report["grasps"]:
        t = np.array(g["translation"], np.float32)
        assert np.isclose(kept[:, 13:16], t, atol=1e-6).all(axis=1).any()
    assert report["model"] == "economicgrasp" and report["preset"] == "tiny" and report["round"] == "2"
    with Image.open(d / "view.png") as im:
        assert im.format == "PNG"


@pytest.fixture(scope="module")
def bad_files(frame_files, tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    from modfl.grasp.fileio import save_png

    np.save(d / "empty.npy", np.zeros((0, 3), np.float32))
    pts = frame_files["points"].copy()
    pts[5] = np.nan
    np.save(d / "nan.npy", pts)
    np.save(d / "K23.npy", np.eye(3)[:2])
    (d / "cloud.xyz").write_text("0 0 0.5\n")
    save_png(d / "depth8.png", (frame_files["depth"] // 8).astype(np.uint8))
    save_png(d / "depth_rgb.png", np.zeros(frame_files["depth"].shape + (3,), np.uint8))
    save_png(d / "depth_small.png", frame_files["depth"][::2, ::2].copy())
    return d


BAD = [
    # (name, args after CHECKPOINT, expected text)
    ("empty cloud", ["--cloud", "{bad}/empty.npy"], "the cloud is empty"),
    ("NaN points", ["--cloud", "{bad}/nan.npy"], "NaN or infinite (first at row 5)"),
    ("intrinsics shape", ["--depth", "{frame}/depth.png", "--intrinsics", "{bad}/K23.npy"], "intrinsics have shape (2, 3)"),
    ("intrinsics count", ["--depth", "{frame}/depth.png", "--intrinsics", "1,2,3"], "hold 3 numbers"),
    ("unknown cloud type", ["--cloud", "{bad}/cloud.xyz"], "unknown point-cloud file type '.xyz'"),
    ("depth given as cloud", ["--cloud", "{frame}/depth.png"], "a depth image goes with --depth"),
    ("8-bit depth", ["--depth", "{bad}/depth8.png", "--intrinsics", "{frame}/K.npy"], "16-bit PNG"),
    ("rgb depth", ["--depth", "{bad}/depth_rgb.png", "--intrinsics", "{frame}/K.npy"], "PNG mode RGB"),
    ("depth size vs mask", ["--depth", "{bad}/depth_small.png", "--intrinsics", "80,80,40,22",
                            "--mask", "{frame}/mask.png"], "must match pixel for pixel"),
    ("depth size vs intrinsics", ["--depth", "{bad}/depth_small.png", "--intrinsics", "{frame}/K.npy"],
     "principal point"),
    ("no input", [], "give exactly one input"),
]


def test_bad_input_is_one_line_and_exit_2(run_dir, frame_files, bad_files):
    exe = MODFL
    procs = []
    for name, args, expect in BAD:
        argv = [exe, "predict", str(run_dir)] + [a.format(bad=bad_files, frame=frame_files["dir"]) for a in args]
        procs.append((name, expect, subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
        if len(procs) % 2 == 0:  # two at a time: the machine has two cores
            procs[-2][2].wait(timeout=300)
    for name, expect, p in procs:
        out, err = p.communicate(timeout=300)
        lines = err.strip().splitlines()
        assert p.returncode == 2, (name, err)
        assert len(lines) == 1 and lines[0].startswith("error:"), (name, err)
        assert expect in lines[0], (name, lines[0])


def test_checkpoint_errors_through_the_cli(run_dir, frame_files, tmp_path):
    import torch

    from modfl.core.rundir import save_tensors

    never = tmp_path / "never"
    (never / "checkpoints").mkdir(parents=True)
    (never / "config.toml").write_text((run_dir / "config.toml").read_text())
    other = tmp_path / "other"
    (other / "checkpoints").mkdir(parents=True)
    (other / "config.toml").write_text((run_dir / "config.toml").read_text())
    save_tensors(other / "final.safetensors", {"w": torch.zeros(2)},
                 {"round": "1", "partition": '[{"name":"w","prefixes":["w"]}]'})
    preset = tmp_path / "preset"  # the run's tensors under a config naming another preset
    (preset / "checkpoints").mkdir(parents=True)
    cfg = (run_dir / "config.toml").read_text()
    assert 'preset = "tiny"' in cfg
    (preset / "config.toml").write_text(cfg.replace('preset = "tiny"', 'preset = "paper"'))
    (preset / "final.safetensors").write_bytes((run_dir / "final.safetensors").read_bytes())
    cloud = frame_files["dir"] / "cloud.ply"
    for ckpt, expect in ((never, "finished at least one round"), (other, "belongs to another model"),
                         (preset, "preset 'paper'")):
        r = run("predict", ckpt, "--cloud", cloud)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and expect in lines[0], r.stderr


def test_robot_doc_example_runs(run_dir, frame_files):
    text = DOC.read_text()
    block = re.search(r"<!-- tested: tests/test_predict_cli.py -->\s*```python\n(.*?)```", text, re.S)
    assert block, "docs/robot.md lost its tested example"
    base_from_camera = np.eye(4)
    base_from_camera[:3, 3] = (0.4, 0.0, 0.6)
    ns = {"CHECKPOINT": str(run_dir), "depth": frame_files["depth"], "K": frame_files["K"],
          "workspace": frame_files["mask"], "base_from_camera": base_from_camera}
    exec(compile(block.group(1), str(DOC), "exec"), ns)
    pose, width = ns["result"]
    assert 0.0 <= width <= 0.1 and np.allclose(pose[3], (0, 0, 0, 1))
