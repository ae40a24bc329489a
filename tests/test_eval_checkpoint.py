"""`modfl eval CHECKPOINT`: a run directory written by the test (config.toml + an untrained model's tensors)
scored on a tiny synthetic root (preset `ci`, no train scenes: 1 seen, 1 similar, 1 novel scene × 2 frames).

The strong check: the AP of the checkpoint equals the AP of the dump it saved (`--save-dump`) scored by
the dump path, frame for frame, so prediction, dump layout and scoring agree with each other.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from modfl.core import plugins
from modfl.core.rundir import dump_toml, save_tensors
from modfl.errors import UserError
from modfl.grasp.eval.checkpoint import evaluate_checkpoint, resolve_checkpoint
from modfl.grasp.eval.dump import evaluate_dump

pytest.importorskip("open3d")

MODFL = str(Path(sys.executable).parent / "modfl")
MODEL = {"name": "economicgrasp", "preset": "tiny", "num_points": 1024, "num_seeds": 64}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic

    return prepare_synthetic(tmp_path_factory.mktemp("cache"), "ci", procs=1, progress=False, train_scenes=0)


def write_run(run_dir, root, task_root=True, round_files=()):
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    task = {"name": "gpd", "camera": "kinect", "num_points": 0, "top_k": 50}
    if task_root:
        task["data_root"] = str(root)
    cfg = {"run": {"seed": 0, "rounds": 1, "clients": 2}, "model": dict(MODEL), "strategy": {"name": "fedavg"},
           "task": task}
    (run_dir / "config.toml").write_text(dump_toml(cfg))
    torch.manual_seed(0)
    model = plugins.load("models", "economicgrasp").factory("tiny", num_points=1024, num_seeds=64)
    state = model.state_dict()
    for r in round_files:
        save_tensors(run_dir / "checkpoints" / f"round_{r:04d}.safetensors", state, {"round": str(r)})
    if not round_files:
        save_tensors(run_dir / "final.safetensors", state, {"round": "1"})
    return run_dir


@pytest.fixture(scope="module")
def run_dir(root, tmp_path_factory):
    return write_run(tmp_path_factory.mktemp("runs") / "20250101-000000-fedavg", root)


@pytest.fixture(scope="module")
def cli_report(run_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli")
    proc = subprocess.run(
        [MODFL, "eval", str(run_dir), "--split", "all", "--top-k", "10", "--save-dump", str(out / "dump"),
         "--json-out", str(out / "report.json")],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout, json.loads((out / "report.json").read_text()), out / "dump"


@pytest.mark.slow
def test_checkpoint_report_states_what_was_scored(cli_report, run_dir):
    stdout, report, _ = cli_report
    assert report["top_k"] == 10 and report["contacts"] == "sdf"
    assert report["checkpoint"].endswith("final.safetensors") and report["run_dir"] == str(run_dir)
    assert report["scenes_scored"] == 3 and report["frames_scored"] == 6
    assert {g: report["groups"][g]["frames"] for g in ("seen", "similar", "novel", "overall")} == {
        "seen": 2, "similar": 2, "novel": 2, "overall": 6}
    for g in report["groups"].values():
        assert 0.0 <= g["ap"] <= 100.0
    assert "top-10" in stdout and "scored 3 scenes, 6 frames; top-10 grasps per frame" in stdout and "overall" in stdout


@pytest.mark.slow
def test_saved_dump_is_graspnet_layout_and_rescores_identically(cli_report, root):
    _, report, dump = cli_report
    files = sorted(dump.glob("scene_*/kinect/*.npy"))
    assert [f.relative_to(dump).as_posix() for f in files] == [
        f"scene_{s:04d}/kinect/{a:04d}.npy" for s in (100, 130, 160) for a in (0, 1)]
    for f in files:
        arr = np.load(f, allow_pickle=False)
        assert arr.dtype == np.float32 and arr.ndim == 2 and arr.shape[1] == 17
    again = evaluate_dump(dump, root, "all", "kinect", top_k=10).to_dict()
    for name in ("seen", "similar", "novel", "overall"):
        assert again["groups"][name]["ap"] == pytest.approx(report["groups"][name]["ap"], abs=1e-12)


def test_checkpoint_file_forms_and_data_json_root(root, tmp_path):
    run = write_run(tmp_path / "run", root, task_root=False, round_files=(1, 2))
    (run / "data.json").write_text(json.dumps({"synthetic": "ci", "root": str(root)}))
    assert resolve_checkpoint(run) == (run, run / "checkpoints" / "round_0002.safetensors")
    assert resolve_checkpoint(run / "checkpoints" / "round_0001.safetensors") == (
        run, run / "checkpoints" / "round_0001.safetensors")
    rep = evaluate_checkpoint(run / "checkpoints" / "round_0001.safetensors", split="novel", max_frames=1).to_dict()
    assert rep["root"] == str(root) and rep["round"] == "1"
    assert rep["scenes_scored"] == 1 and rep["frames_scored"] == 1 and rep["groups"]["novel"]["frames"] == 1


def test_checkpoint_errors(root, tmp_path, modfl_bin):
    with pytest.raises(UserError, match="no config.toml"):
        (tmp_path / "empty").mkdir()
        (tmp_path / "empty" / "final.safetensors").write_bytes(b"")
        evaluate_checkpoint(tmp_path / "empty")
    run = write_run(tmp_path / "run", root, task_root=False)
    with pytest.raises(UserError, match="names no data root"):
        evaluate_checkpoint(run)
    with pytest.raises(UserError, match="not a model checkpoint"):
        resolve_checkpoint(run / "config.toml")
    # tensors of another preset do not fit
    other = plugins.load("models", "economicgrasp").factory("tiny", num_points=1024, num_seeds=64)
    state = {k: v for k, v in other.state_dict().items()}
    key = next(k for k, v in state.items() if v.ndim >= 2)
    state[key] = torch.zeros(*[d + 1 for d in state[key].shape])
    save_tensors(run / "final.safetensors", state, {"round": "1"})
    with pytest.raises(UserError, match="has shape"):
        evaluate_checkpoint(run, root=root)
    proc = subprocess.run([modfl_bin, "eval", str(run), "--dump", str(tmp_path)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2 and "not both" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
