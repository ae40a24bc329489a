"""Robot inputs of `GraspPredictor` / `modfl predict` (issue 28, item 9 and the predict parts of item 8), on a
synthetic tabletop frame the tests make (a plane at 0.7 m with a box on it) and an untrained EconomicGrasp `tiny`
saved as a minimal run directory:

- well-formed but implausible input (metres with scale 1000, millimetres with scale 1, a transposed K, a principal
  point outside the image, a NaN entry) is refused with its likely cause: `ImplausibleInputError` / one line, exit 2;
- a frame without valid depth is an empty result with a reason (API and CLI, exit 0), not an error;
- every output path is checked before anything is read or predicted.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from modfl.errors import UserError
from modfl.grasp import GraspPredictor, Observation, PredictOptions, predict
from modfl.grasp.observation import ImplausibleInputError, as_intrinsics, parse_intrinsics

MODFL = str(Path(sys.executable).parent / "modfl")
H, W = 90, 160
K = np.array([[100.0, 0.0, 80.0], [0.0, 100.0, 45.0], [0.0, 0.0, 1.0]])


def tabletop_mm() -> np.ndarray:
    d = np.full((H, W), 700, np.uint16)  # a table 0.7 m away
    d[30:60, 60:100] = 620               # a box 8 cm tall
    d[:5] = 0                            # a band without depth
    return d


@pytest.fixture(scope="module")
def model():
    from modfl.models.economicgrasp import build_model

    torch.manual_seed(0)
    return build_model("tiny", num_points=1024, num_seeds=64).eval()


@pytest.fixture(scope="module")
def predictor(model):
    return GraspPredictor(model, options=PredictOptions(collision_thresh=0, top_k=0))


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
