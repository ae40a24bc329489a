"""Robot inputs of `GraspPredictor` / `modfl predict` (issue 28, item 9 and the predict parts of item 8), on a
synthetic tabletop frame the tests make (a plane at 0.7 m with a box on it) and an untrained EconomicGrasp `tiny`
saved as a minimal run directory:

- well-formed but implausible input (metres with scale 1000, millimetres with scale 1, a transposed K, a principal
  point outside the image, a NaN entry) is refused with its likely cause: `ImplausibleInputError` / one line, exit 2;
- a frame without valid depth is an empty result with a reason (API and CLI, exit 0), not an error;
- every output path is checked before anything is read or predicted;
- the ROS 2 example's image conversion (`depth_from_ros_image`) and the node itself, against stand-in ROS modules.
"""

import json
import os
import re
import subprocess
import sys
import types
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from modfl.errors import UserError
from modfl.grasp import GraspPredictor, Observation, PredictOptions, predict
from modfl.grasp.observation import ImplausibleInputError, as_intrinsics, depth_from_ros_image, parse_intrinsics
from predictutil import model, predictor  # noqa: E402,F401  (shared fixtures)

MODFL = str(Path(sys.executable).parent / "modfl")
DOC = Path(__file__).resolve().parents[1] / "docs" / "robot.md"
H, W = 90, 160
K = np.array([[100.0, 0.0, 80.0], [0.0, 100.0, 45.0], [0.0, 0.0, 1.0]])


def tabletop_mm() -> np.ndarray:
    d = np.full((H, W), 700, np.uint16)  # a table 0.7 m away
    d[30:60, 60:100] = 620               # a box 8 cm tall
    d[:5] = 0                            # a band without depth
    return d


@pytest.fixture(scope="module")
def run_dir(model, tmp_path_factory):
    """A run directory as `modfl predict` reads it: [model] in config.toml and final.safetensors."""
    from modfl.core.rundir import save_tensors

    d = tmp_path_factory.mktemp("run")
    (d / "config.toml").write_text('[model]\nname = "economicgrasp"\npreset = "tiny"\nnum_points = 1024\n'
                                   'num_seeds = 64\n')
    save_tensors(d / "final.safetensors", model.state_dict(), {"round": "0"})
    return d


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    mm = tabletop_mm()
    np.save(d / "mm.npy", mm)
    np.save(d / "metres.npy", mm.astype(np.float32) / 1000)
    np.save(d / "mm_float.npy", mm.astype(np.float32))
    np.save(d / "zeros.npy", np.zeros((H, W), np.uint16))
    np.save(d / "K.npy", K)
    np.save(d / "KT.npy", K.T.copy())
    (d / "afile").write_text("")
    os.symlink("loop", d / "loop")
    os.symlink("loop.npy", d / "loop.npy")
    return d


def run(*args, timeout=300):
    return subprocess.run([MODFL, *map(str, args)], capture_output=True, text=True, timeout=timeout)


def one_line_error(r) -> str:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:"), (r.returncode, r.stderr)
    return lines[0]


# ------------------------------------------------------------------ plausibility (item 9)


IMPLAUSIBLE = [
    # (depth, intrinsics, depth scale, expected text)
    ("metres", K, 1000.0, "depth looks like metres but --depth-scale is 1000"),
    ("mm_float", K, 1.0, "depth looks like millimetres with --depth-scale 1"),
    ("mm", K, 1.0, "integer (uint16) depth with --depth-scale 1 would be whole metres"),
    ("mm", K.T, 1000.0, "last row is (80, 45, 1), not (0, 0, 1): transposed?"),
    ("mm", [[100, 0, 80], [0, 100, 45], [0, 0, 2]], 1000.0, "last row is (0, 0, 2)"),
    ("mm", (100, 100, 400, 45), 1000.0, "principal point is (400, 45)"),
    ("mm", (100, 100, 80, -1), 1000.0, "principal point is (80, -1)"),
]


def depth_of(name: str) -> np.ndarray:
    mm = tabletop_mm()
    return {"mm": mm, "metres": mm.astype(np.float32) / 1000, "mm_float": mm.astype(np.float32)}[name]


@pytest.mark.parametrize("name,k,scale,expect", IMPLAUSIBLE)
def test_implausible_depth_and_intrinsics_are_refused_with_the_cause(name, k, scale, expect):
    with pytest.raises(ImplausibleInputError) as exc:
        Observation.from_depth(depth_of(name), k, depth_scale=scale)
    assert isinstance(exc.value, UserError) and expect in str(exc.value) and "\n" not in str(exc.value)


def test_plausible_depth_is_accepted_whatever_its_form():
    mm = tabletop_mm()
    ref = Observation.from_depth(mm, K, depth_scale=1000.0).points
    assert len(ref) == int((mm > 0).sum()) and np.median(ref[:, 2]) == pytest.approx(0.7)
    np.testing.assert_allclose(Observation.from_depth(mm.astype(np.float32) / 1000, K, depth_scale=1.0).points, ref,
                               atol=1e-6)
    # float millimetres with scale 1000 are right, not refused
    np.testing.assert_allclose(Observation.from_depth(mm.astype(np.float32), K, depth_scale=1000.0).points, ref)
    # an unusual camera can switch the range check off; the unit checks on dtype and K stay
    far = Observation.from_depth(mm.astype(np.float32), K, depth_scale=1.0, depth_range_m=None)
    assert np.median(far.points[:, 2]) == pytest.approx(700.0)
    with pytest.raises(ImplausibleInputError, match="transposed"):
        Observation.from_depth(mm, K.T, depth_range_m=None)


@pytest.mark.parametrize("k,expect", [
    ((1, 2, np.nan, 4), "intrinsics' cx is nan"),
    ((np.nan, 2, 3, 4), "intrinsics' fx is nan"),
    ((1, 2, 3, np.inf), "intrinsics' cy is inf"),
    ([[1, 0, 3], [0, np.nan, 4], [0, 0, 1]], "K[1][1] (fy) is nan"),
    ([[1, 0, 3], [0, 2, 4], [np.nan, 0, 1]], "K[2][0] is nan"),
    ((0, 2, 3, 4), "fx is 0"),
    ((1, -2, 3, 4), "fy is -2"),
    ([[1, 0, 3], [5, 2, 4], [0, 0, 1]], "K[1][0] is 5"),
])
def test_bad_intrinsics_name_the_right_entry(k, expect):
    with pytest.raises(UserError) as exc:
        as_intrinsics(k, "intrinsics")
    assert expect in str(exc.value)


def test_cli_intrinsics_parsing_names_the_nan_entry():
    # `1,2,nan,4` used to say "need finite fx > 0 and fy > 0 (got fx=1.0, fy=2.0)"
    with pytest.raises(UserError, match="cx is nan"):
        parse_intrinsics("1,2,nan,4")


# ------------------------------------------------------------------ empty frames (item 9)


def test_a_frame_without_depth_is_an_empty_result(predictor):
    mm = tabletop_mm()
    empty = Observation.from_depth(np.zeros((H, W), np.uint16), K)
    assert empty.empty and empty.reason == "no pixel has depth > 0" and empty.points.shape == (0, 3)
    pred = predictor.predict(empty)
    assert len(pred) == 0 and pred.grasps.shape == (0, 17) and pred.grasps.dtype == np.float32
    assert pred.reason == "no pixel has depth > 0" and set(pred.counts.values()) == {0}
    assert pred.to_dict()["reason"] == pred.reason and pred.to_dict()["grasps"] == []
    assert pred.poses(np.eye(4)).shape == (0, 4, 4)
    # outside the workspace mask, and float depth that is all NaN
    outside = np.zeros((H, W), bool)
    outside[:5] = True
    assert predict(predictor, depth=mm, intrinsics=K, mask=outside).reason == \
        "no pixel has depth > 0 inside the workspace mask"
    assert len(predict(predictor, depth=np.full((H, W), np.nan, np.float32), intrinsics=K, depth_scale=1.0)) == 0


def test_an_empty_frame_in_a_batch_leaves_the_others_unchanged(predictor):
    mm = tabletop_mm()
    full = Observation.from_depth(mm, K)
    empty = Observation.from_depth(np.zeros((H, W), np.uint16), K)
    alone = predictor.predict(full, seed=3)
    batch = predictor.predict([empty, full, empty], seed=3)
    assert [len(p) for p in batch] == [0, len(alone), 0] and len(alone) > 0
    np.testing.assert_array_equal(batch[1].grasps, alone.grasps)
    assert batch[1].reason == "" and batch[0].reason and batch[2].reason
    assert predictor.predict([]) == []


def test_cli_writes_an_empty_result_for_a_frame_without_depth(run_dir, files, tmp_path):
    out, png = tmp_path / "g.npy", tmp_path / "v.png"
    r = run("predict", run_dir, "--depth", files / "zeros.npy", "--intrinsics", files / "K.npy", "--out", out,
            "--png", png, "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["grasps"] == [] and report["reason"] == "no pixel has depth > 0"
    assert report["counts"]["returned"] == 0 and report["model"] == "economicgrasp"
    grasps = np.load(out, allow_pickle=False)
    assert grasps.shape == (0, 17) and grasps.dtype == np.float32 and png.is_file()
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("0 grasps:") and "no pixel has depth > 0" in lines[0], r.stderr


# ------------------------------------------------------------------ the CLI's refusals (items 8 and 9)


def test_cli_refuses_implausible_input_in_one_line(run_dir, files):
    cases = [
        (["--depth", files / "metres.npy", "--intrinsics", files / "K.npy"], "depth looks like metres"),
        (["--depth", files / "mm.npy", "--intrinsics", files / "K.npy", "--depth-scale", "1"], "whole metres"),
        (["--depth", files / "mm_float.npy", "--intrinsics", files / "K.npy", "--depth-scale", "1"],
         "looks like millimetres"),
        (["--depth", files / "mm.npy", "--intrinsics", files / "KT.npy"], "transposed?"),
        (["--depth", files / "mm.npy", "--intrinsics", "1,2,nan,4"], "cx is nan"),
        (["--depth", files / "loop.npy", "--intrinsics", files / "K.npy"], "is a symlink loop"),
    ]
    for args, expect in cases:
        assert expect in one_line_error(run("predict", run_dir, *args)), args


def test_cli_checks_every_output_before_reading_or_predicting(files, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from modfl.grasp import predict_cli

    monkeypatch.setattr(predict_cli, "read_observation", lambda *a, **k: pytest.fail("read input before checking"))
    base = ["nothere", "--depth", str(files / "mm.npy"), "--intrinsics", str(files / "K.npy")]
    (tmp_path / "dir.npy").mkdir()
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    cases = [
        (["--out", "/proc/grasps.npy"], "--out /proc/grasps.npy: cannot create files in /proc"),
        (["--png", "/proc/view.png"], "--png /proc/view.png: cannot create files in /proc"),
        (["--out", str(files / "afile" / "g.npy")], "afile is a file"),
        (["--out", str(files / "loop" / "g.npy")], "loop is a symlink loop"),
        (["--out", str(tmp_path / "dir.npy")], "is a directory"),
    ]
    if not os.access(locked, os.W_OK):  # root ignores modes; /proc above covers the unwritable case then
        cases.append((["--out", str(locked / "g.npy")], "not writable"))
    try:
        for extra, expect in cases:
            r = CliRunner().invoke(predict_cli.app, [*base, *extra])
            assert isinstance(r.exception, UserError) and expect in str(r.exception), (extra, r.exception)
    finally:
        locked.chmod(0o700)


def test_cli_unwritable_out_is_one_line_exit_2(run_dir, files):
    line = one_line_error(run("predict", run_dir, "--depth", files / "mm.npy", "--intrinsics", files / "K.npy",
                              "--out", "/proc/grasps.npy"))
    assert "--out /proc/grasps.npy" in line


# ------------------------------------------------------------------ ROS images and the ROS 2 node (item 9)


def image_msg(depth: np.ndarray, encoding: str, pad: int = 0, bigendian: bool = False, as_list: bool = False):
    h, w = depth.shape
    rows = np.zeros((h, w * depth.itemsize + pad), np.uint8)
    be = depth.astype(depth.dtype.newbyteorder(">" if bigendian else "<"))
    rows[:, :w * depth.itemsize] = np.frombuffer(be.tobytes(), np.uint8).reshape(h, -1)
    data = rows.tobytes()
    return SimpleNamespace(data=list(data) if as_list else data, height=h, width=w, step=rows.shape[1],
                           encoding=encoding, is_bigendian=int(bigendian), header=None)


def test_ros_image_conversion_respects_step_byte_order_and_encoding():
    import array

    mm = tabletop_mm()
    for pad, big, as_list in ((0, False, False), (6, False, False), (4, True, False), (2, True, True)):
        msg = image_msg(mm, "16UC1", pad, big, as_list)
        depth, scale = depth_from_ros_image(msg)
        assert scale == 1000.0 and depth.dtype == np.uint16 and depth.dtype.isnative
        np.testing.assert_array_equal(depth, mm)
    msg = image_msg(mm, "16UC1", 8)
    msg.data = array.array("B", msg.data)  # what rclpy hands over
    np.testing.assert_array_equal(depth_from_ros_image(msg)[0], mm)
    metres = np.where(mm > 0, mm / 1000, np.nan).astype(np.float32)
    depth, scale = depth_from_ros_image(image_msg(metres, "32FC1", 12, True))
    assert scale == 1.0 and depth.dtype == np.float32
    np.testing.assert_array_equal(depth, metres)
    np.testing.assert_allclose(Observation.from_depth(depth, K, depth_scale=scale).points,
                               Observation.from_depth(mm, K).points, atol=1e-6)
    for bad, expect in ((image_msg(mm.astype(np.uint8), "mono8"), "encoding 'mono8'"),
                        (image_msg(mm, "rgb8"), "encoding 'rgb8'"),
                        (SimpleNamespace(**{**vars(image_msg(mm, "16UC1")), "step": W}), "a row needs at least"),
                        (SimpleNamespace(**{**vars(image_msg(mm, "16UC1")), "height": H + 1}), "bytes of data")):
        with pytest.raises(UserError, match=re.escape(expect)):
            depth_from_ros_image(bad)


def fake_ros(params: dict, published: list, logged: list) -> dict:
    """Stand-ins for rclpy, sensor_msgs, geometry_msgs: enough to build the docs' node and call its callbacks."""
    class Node:
        def __init__(self, name):
            self.subscriptions = []

        def declare_parameter(self, name, default):
            return SimpleNamespace(value=params.get(name, default))

        def create_subscription(self, kind, topic, callback, qos):
            self.subscriptions.append((kind, topic, callback, qos))

        def create_publisher(self, kind, topic, qos):
            return SimpleNamespace(publish=published.append)

        def get_logger(self):
            return SimpleNamespace(error=lambda m, **k: logged.append(("error", m)),
                                   warn=lambda m, **k: logged.append(("warn", m)))

    class Pose:
        def __init__(self):
            self.position, self.orientation = SimpleNamespace(), SimpleNamespace()

    class PoseArray:
        def __init__(self, header=None):
            self.header, self.poses = header, []

    rclpy = types.ModuleType("rclpy")
    rclpy.init, rclpy.spin = (lambda: None), (lambda node: None)
    mods = {"rclpy": rclpy, "rclpy.node": types.ModuleType("rclpy.node"), "rclpy.qos": types.ModuleType("rclpy.qos"),
            "sensor_msgs": types.ModuleType("sensor_msgs"), "sensor_msgs.msg": types.ModuleType("sensor_msgs.msg"),
            "geometry_msgs": types.ModuleType("geometry_msgs"),
            "geometry_msgs.msg": types.ModuleType("geometry_msgs.msg")}
    mods["rclpy.node"].Node = Node
    mods["rclpy.qos"].qos_profile_sensor_data = "sensor-data"
    mods["sensor_msgs.msg"].CameraInfo, mods["sensor_msgs.msg"].Image = "CameraInfo", "Image"
    mods["geometry_msgs.msg"].Pose, mods["geometry_msgs.msg"].PoseArray = Pose, PoseArray
    return mods


def test_ros2_node_of_the_docs_handles_encodings_empty_frames_and_qos(run_dir, monkeypatch):
    pytest.importorskip("scipy")
    text = DOC.read_text()
    section = text[text.index("### In a ROS 2 node"):text.index("## Coordinate frames")]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert 'device="cuda"' not in code
    published, logged = [], []
    for name, mod in fake_ros({"checkpoint": str(run_dir)}, published, logged).items():
        monkeypatch.setitem(sys.modules, name, mod)
    ns = {}
    exec(compile(code, str(DOC), "exec"), ns)
    node = ns["GraspNode"]()
    assert {q for *_, q in node.subscriptions} == {"sensor-data"}  # best-effort camera drivers match it
    assert str(node.predictor.device) == ("cuda" if torch.cuda.is_available() else "cpu")
    on_info, on_depth = (cb for _, _, cb, _ in node.subscriptions)
    on_info(SimpleNamespace(k=K.ravel().tolist()))
    mm = tabletop_mm()
    on_depth(image_msg(mm, "16UC1", pad=10))
    on_depth(image_msg(np.where(mm > 0, mm / 1000, np.nan).astype(np.float32), "32FC1", bigendian=True))
    on_depth(image_msg(np.zeros((H, W), np.uint16), "16UC1"))
    on_depth(image_msg(mm.astype(np.uint8), "mono8"))
    assert len(published) == 3 and len(published[0].poses) > 0 and len(published[2].poses) == 0
    assert len(published[1].poses) == len(published[0].poses)
    assert [kind for kind, _ in logged] == ["warn", "error"]
    assert "no pixel has depth" in logged[0][1] and "mono8" in logged[1][1]
