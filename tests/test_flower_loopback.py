"""`bin/flower-loopback`: a real Flower deployment on 127.0.0.1 (SuperLink + 2 SuperNodes, TLS with a generated CA,
SuperNode authentication with registered keys, `flwr run`) finishes a short adaptive run whose final model and ledger
equal the in-memory engine's for the same config, and leaves no process behind."""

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
