"""`bin/flower-loopback`: a real Flower deployment on 127.0.0.1 (SuperLink + 2 SuperNodes, TLS with a generated CA,
SuperNode authentication with registered keys, `flwr run`) finishes a short adaptive run whose final model and ledger
equal the in-memory engine's for the same config, and leaves no process behind."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

pytest.importorskip("flwr")

import modfl  # noqa: E402
from modfl.core.rundir import load_toml  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def test_loopback_deployment_with_tls_and_node_auth_equals_memory_engine(tmp_path):
    work = tmp_path / "lb"
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "flower_loopback.py"), "--workdir", str(work)],
                       capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    run_dir = Path(out["run_dir"])
    assert out["summary"]["rounds_completed"] == 1 and out["summary"]["clients"] == 2
    # TLS: the handshake verified against the generated CA, and plain HTTP got no answer
    assert out["tls"]["tls_version"].startswith("TLS") and not out["tls"]["plain_http_answered"]
    for i in range(2):
        assert (work / "nodes" / f"node{i}" / "flower_client_state.safetensors").exists()
    cfg = load_toml(run_dir / "config.toml")
    # the same run on the memory engine: the deployment's [transport] options (wait_nodes_s, ...) are its own
    cfg["run"].update(out=str(tmp_path / "mem"), transport="memory")
    cfg["transport"] = {}
    mem = Path(modfl.train(cfg)["run_dir"])
    a, b = load_file(str(run_dir / "final.safetensors")), load_file(str(mem / "final.safetensors"))
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    assert (run_dir / "ledger.csv").read_text() == (mem / "ledger.csv").read_text()
    left = subprocess.run(["pgrep", "-f", str(work)], capture_output=True, text=True).stdout.split()
    assert not left, f"processes still running: {left}"


def test_deployment_fails_in_one_line_without_enough_nodes_and_finishes_without_a_node_that_left(tmp_path):
    """One SuperLink, 3 SuperNodes: a run that needs 4 fails with modfl's one line and `finished:failed` in `flwr ls`;
    then a 3-client run with deadline-s and quorum=2 whose SuperNode 2 is SIGKILLed once greeted finishes with the other
    two, the closures recorded in the run directory."""
    work = tmp_path / "lb"
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "flower_loopback.py"), "--workdir", str(work),
                        "--clients", "3", "--strategy", "fedavg", "--check-too-few", "--kill-node", "2",
                        "--run-config", "deadline-s=10", "--run-config", "quorum=2"],
                       capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    log = out["too_few"]["log"]
    assert "modfl run failed: only 3 of 4 Flower nodes connected" in log and "Traceback" not in log, log[-3000:]
    failed = [x for x in out["too_few"]["runs"] if x["status"] == "finished:failed"]
    assert failed and "only 3 of 4" in failed[0]["details"]
    assert not (work / "runs-too-many").exists() or not any((work / "runs-too-many").iterdir())
    run_dir = Path(out["run_dir"])
    assert out["summary"]["rounds_completed"] == 1
    closure = json.loads((run_dir / "flower_closures" / "r0000-p0.json").read_text())
    assert closure["participants"] == [0, 1] and closure["absent"] == [2]
    with (run_dir / "ledger.csv").open() as f:
        ups = {row["client"] for row in csv.DictReader(f) if row["direction"] == "up"}
    assert ups == {"0", "1"}
    left = subprocess.run(["pgrep", "-f", str(work)], capture_output=True, text=True).stdout.split()
    assert not left, f"processes still running: {left}"
