"""The real TensorBoard and MLflow servers on 127.0.0.1 (random free ports, stopped by process id) find a logged
suite's AP series through their own HTTP APIs: the runs of a suite side by side in TensorBoard, one MLflow experiment
with a run per (method, seed) tagged with both (issue 27, docs/tracking.md)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ci_root(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic
    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, data: dict | None = None):
    req = urllib.request.Request(url, data=json.dumps(data).encode() if data is not None else None,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def _poll(fn, what: str, timeout: float = 180.0):
    deadline, last = time.time() + timeout, None
    while time.time() < deadline:
        try:
            got = fn()
            if got:
                return got
        except (urllib.error.URLError, ConnectionError, OSError, ValueError) as e:
            last = e
        time.sleep(1.0)
    raise AssertionError(f"{what} not found within {timeout:.0f} s (last error: {last})")


class _Server:
    def __init__(self, args: list[str], log: Path):
        self.log = open(log, "w")
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)

    def stop(self):
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=20)
        except ProcessLookupError:
            pass
        self.log.close()


def test_tensorboard_and_mlflow_servers_show_a_suites_ap_series(tmp_path, ci_root):
    suite = tmp_path / "trk.toml"
    from modfl.core.rundir import dump_toml
    suite.write_text(dump_toml({
        "name": "trk", "seeds": [0], "methods": ["t1", "a2"],
        "run": {"clients": 2, "rounds": 1, "eval_every": 1, "log": ["tensorboard", "mlflow"]},
        "model": {"name": "economicgrasp", "preset": "tiny"},
        "task": {"data_root": str(ci_root), "scenes_per_client": 1, "eval_frames": 1}}))
    out = tmp_path / "out"
    r = subprocess.run([str(BIN / "modfl"), "experiment", str(suite), "--out", str(out), "--jobs", "2"],
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    for m in ("t1", "a2"):
        assert (out / m / "seed0" / "tensorboard").is_dir() and (out / m / "seed0" / "tracking" / "mlflow.json").exists()
    assert (out / "mlflow.db").exists(), "one store for the suite"

    tb_port, ml_port = _port(), _port()
    tb = _Server([str(BIN / "tensorboard"), "--logdir", str(out), "--host", "127.0.0.1", "--port", str(tb_port),
                  "--load_fast=false"], tmp_path / "tb.log")
    ml = _Server([str(BIN / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{out / 'mlflow.db'}",
                  "--host", "127.0.0.1", "--port", str(ml_port), "--workers", "1"], tmp_path / "ml.log")
    try:
        base = f"http://127.0.0.1:{tb_port}"
        runs = _poll(lambda: (lambda rs: rs if {"t1/seed0/tensorboard", "a2/seed0/tensorboard"} <= set(rs) else None)(
            _get(f"{base}/data/runs")), "TensorBoard's runs")
        assert {"t1/seed0/tensorboard", "a2/seed0/tensorboard"} <= set(runs)
        for run in ("t1/seed0/tensorboard", "a2/seed0/tensorboard"):
            for t, steps in (("eval/overall/AP", [0, 1]), ("comm/gb_cum", [1])):
                q = urllib.parse.urlencode({"run": run, "tag": t})
                pts = _poll(lambda: _get(f"{base}/data/plugin/scalars/scalars?{q}"), f"TensorBoard {run} {t}")
                assert [p[1] for p in pts] == steps, (run, t, pts)
            q = urllib.parse.urlencode({"run": run, "tag": "by_comm/overall/AP"})
            pts = _get(f"{base}/data/plugin/scalars/scalars?{q}")
            assert pts[0][1] == 0 and pts[1][1] > 0, "AP against kilobytes moved"

        api = f"http://127.0.0.1:{ml_port}/api/2.0/mlflow"
        exp = _poll(lambda: _get(f"{api}/experiments/get-by-name?experiment_name=trk"), "MLflow experiment trk")
        found = _get(f"{api}/runs/search", {"experiment_ids": [exp["experiment"]["experiment_id"]]})["runs"]
        by_method = {}
        for run in found:
            tags = {t["key"]: t["value"] for t in run["data"]["tags"]}
            assert tags["modfl.suite"] == "trk" and tags["modfl.seed"] == "0" and run["info"]["status"] == "FINISHED"
            by_method[tags["modfl.method"]] = run["info"]["run_id"]
        assert sorted(by_method) == ["a2", "t1"]
        for method, run_id in by_method.items():
            q = urllib.parse.urlencode({"run_id": run_id, "metric_key": "eval/overall/AP"})
            hist = _get(f"{api}/metrics/get-history?{q}")["metrics"]
            assert sorted(int(m["step"]) for m in hist) == [0, 1], (method, hist)
            summary = json.loads((out / method / "seed0" / "summary.json").read_text())
            final = max(hist, key=lambda m: int(m["step"]))["value"]
            assert final == pytest.approx(summary["final_eval"]["overall/AP"])
    finally:
        tb.stop()
        ml.stop()
    assert tb.proc.poll() is not None and ml.proc.poll() is not None
