"""The GPD task plugin end to end on a small synthetic root: client partition recorded in the run, AP per split with
the pooled overall, and `modfl train` with the default model (EconomicGrasp) writing AP metrics."""

import json
import subprocess

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("open3d")

from modfl.core import plugins  # noqa: E402


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic
    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


def _task(root, n=2, **knobs):
    spec = plugins.load("tasks", "gpd")
    return spec.factory(n, 0, data_root=str(root), **knobs)


def test_clients_hold_disjoint_train_scenes_and_describe_records_them(root):
    task = _task(root, n=3)
    scenes = [task.client_scenes[c] for c in range(3)]
    flat = [s for sc in scenes for s in sc]
    assert len(flat) == len(set(flat)) == 3                  # the ci root has 3 train scenes: one each
    assert all(0 <= s < 100 for s in flat)                   # train ids follow GraspNet's range
    desc = task.describe()
    assert desc["client_scenes"] == {str(c): scenes[c] for c in range(3)}
    assert desc["data_root"] == str(root) and desc["camera"] == "kinect" and desc["partition"] == "iid"
    assert sum(len(task.client_dataset(c)) for c in range(3)) == 3 * 2   # 2 views per scene


def test_evaluate_splits_reports_each_split_and_pools_overall_over_frames(root):
    from modfl.models.economicgrasp import build_model
    task = _task(root, n=1, eval_frames=0)
    torch.manual_seed(0)
    model = build_model("tiny").eval()
    with torch.no_grad():
        out = task.evaluate_splits(model, ("seen", "similar", "novel"))
    assert set(out) == {"seen", "similar", "novel", "overall"}
    for s in ("seen", "similar", "novel"):
        assert out[s]["frames"] == 2.0                       # one test scene per split, 2 views
        assert 0.0 <= out[s]["AP"] <= 100.0
    frames = np.array([out[s]["frames"] for s in ("seen", "similar", "novel")])
    aps = np.array([out[s]["AP"] for s in ("seen", "similar", "novel")])
    assert out["overall"]["frames"] == frames.sum()
    assert out["overall"]["AP"] == pytest.approx(float((frames * aps).sum() / frames.sum()), abs=1e-9)


def test_eval_frames_limits_the_frames_scored(root):
    from modfl.models.economicgrasp import build_model
    task = _task(root, n=1, eval_frames=1)
    model = build_model("tiny").eval()
    with torch.no_grad():
        out = task.evaluate(model, "seen")
    assert out["frames"] == 1.0


@pytest.mark.slow
def test_train_default_model_writes_ap_metrics_and_client_scenes(root, tmp_path, modfl_bin):
    r = subprocess.run([modfl_bin, "train", "--strategy", "adaptive", "--zeta", "2", "--clients", "2",
                        "--rounds", "1", "--data-root", str(root), "--out", str(tmp_path),
                        "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout)
    run = next(tmp_path.iterdir())
    cfg = (run / "config.toml").read_text()
    assert 'name = "economicgrasp"' in cfg                   # the default model
    evals = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()
             if json.loads(ln)["type"] == "eval"]
    assert [e["round"] for e in evals] == [-1, 0]            # the untrained model, then after round 0
    assert evals[0]["bytes_cum"] == 0
    for e in evals:
        assert {"seen/AP", "similar/AP", "novel/AP", "overall/AP"} <= set(e)
    assert summary["initial_eval"]["overall/AP"] == evals[0]["overall/AP"]
    assert summary["final_eval"]["overall/AP"] == evals[1]["overall/AP"]
    data = json.loads((run / "data.json").read_text())
    # 3 train scenes over 2 clients: floor(3 / 2) = 1 disjoint scene each (the paper's k scenes per client)
    held = [s for v in data["client_scenes"].values() for s in v]
    assert len(held) == len(set(held)) == 2
    # `modfl eval` of the saved model reproduces the training's final evaluation exactly (same clouds, same points)
    r = subprocess.run([modfl_bin, "eval", str(run), "--split", "all", "--json"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    groups = json.loads(r.stdout)["groups"]
    for s in ("seen", "similar", "novel", "overall"):
        assert groups[s]["ap"] == pytest.approx(evals[1][f"{s}/AP"], abs=1e-9), s
        assert groups[s]["frames"] == evals[1][f"{s}/frames"]


def test_training_task_uses_the_models_point_count(root):
    from modfl.session import Assembled, resolve_config

    cfg = resolve_config({"strategy": "fedavg", "clients": 2, "rounds": 0}, {"data_root": str(root)}, None)
    asm = Assembled(cfg, None)
    assert asm.task.num_points == asm.model.num_points == 10000     # the tiny preset's own count, not 20000


def test_a_frames_cloud_does_not_depend_on_which_scenes_the_dataset_holds(root):
    from modfl.grasp.reader import GraspNetFrames

    one = GraspNetFrames(root, scene_ids=[130], num_points=512, augment=False, labels=False, seed=0)
    many = GraspNetFrames(root, split="test", num_points=512, augment=False, labels=False, seed=0)
    j = [i for i, f in enumerate(many.frames) if f[0] == 130][0]
    assert j > 0                                                      # a different position in the bigger set
    np.testing.assert_array_equal(one[0]["point_clouds"], many[j]["point_clouds"])
