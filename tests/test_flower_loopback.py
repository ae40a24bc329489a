"""`bin/flower-loopback`: a real Flower deployment on 127.0.0.1 (SuperLink + 2 SuperNodes, TLS with a generated CA,
SuperNode authentication with registered keys, `flwr run`) finishes a short adaptive run whose final model and ledger
equal the in-memory engine's for the same config, and leaves no process behind; so does a run whose SuperNode is
SIGKILLed mid-phase and restarted by a supervisor, and one whose ServerApp is SIGKILLed after a checkpoint and
submitted again."""

import csv
import json
import os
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


def _loopback(work: Path, *args: str) -> dict:
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "flower_loopback.py"), "--workdir", str(work), *args],
                       capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _left_behind(work: Path) -> list[str]:
    """Processes of this deployment still running: those naming the work directory, and those whose environment has
    its FLWR_HOME (the SuperLink's SuperExec and ServerApps run detached and name no path of ours)."""
    left = set(subprocess.run(["pgrep", "-f", str(work)], capture_output=True, text=True).stdout.split())
    mark = f"FLWR_HOME={work / 'flwr-home'}".encode()
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                if mark in (d / "environ").read_bytes().split(b"\0"):
                    left.add(d.name)
            except OSError:
                pass
    return sorted(left)


def _equals_memory_engine(run_dir: Path, mem_out: Path) -> Path:
    """The run's final model and ledger are bitwise those of its config.toml on the memory transport."""
    cfg = load_toml(run_dir / "config.toml")
    # the same run on the memory engine: the deployment's [transport] options (wait_nodes_s, ...) are its own
    cfg["run"].update(out=str(mem_out), transport="memory")
    cfg["transport"] = {}
    mem = Path(modfl.train(cfg)["run_dir"])
    a, b = load_file(str(run_dir / "final.safetensors")), load_file(str(mem / "final.safetensors"))
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    assert (run_dir / "ledger.csv").read_text() == (mem / "ledger.csv").read_text()
    return mem


def _rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_loopback_deployment_with_tls_and_node_auth_equals_memory_engine(tmp_path):
    work = tmp_path / "lb"
    out = _loopback(work)
    run_dir = Path(out["run_dir"])
    assert out["summary"]["rounds_completed"] == 1 and out["summary"]["clients"] == 2
    # TLS: the handshake verified against the generated CA, and plain HTTP got no answer
    assert out["tls"]["tls_version"].startswith("TLS") and not out["tls"]["plain_http_answered"]
    for i in range(2):
        assert (work / "nodes" / f"node{i}" / "flower_client_state.safetensors").exists()
    _equals_memory_engine(run_dir, tmp_path / "mem")
    assert not _left_behind(work), f"processes still running: {_left_behind(work)}"


def test_deployment_fails_in_one_line_without_enough_nodes_and_finishes_without_a_node_that_left(tmp_path):
    """One SuperLink, 3 SuperNodes: a run that needs 4 fails with modfl's one line and `finished:failed` in `flwr ls`;
    then a 3-client run with deadline-s and quorum=2 whose SuperNode 2 is SIGKILLed once greeted finishes with the other
    two, the closures recorded in the run directory."""
    work = tmp_path / "lb"
    out = _loopback(work, "--clients", "3", "--strategy", "fedavg", "--check-too-few", "--kill-node", "2",
                    "--run-config", "deadline-s=10", "--run-config", "quorum=2")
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
    assert not _left_behind(work), f"processes still running: {_left_behind(work)}"


def test_a_supernode_killed_mid_phase_and_restarted_by_a_supervisor_rejoins_and_the_run_equals_memory(tmp_path):
    """SuperNode 1 is SIGKILLed once it holds round 0's train message, and restarted (same key, state dir and
    partition) every time it exits, as systemd's Restart=on-failure would: the SuperLink refuses it until the dead
    node's heartbeat expired, then takes it back under its node id; the ServerApp sends it the lost message again and
    uses it in round 1. Nobody's reply was lost for good and no deadline closed a phase, so the run is the memory
    engine's bitwise."""
    work = tmp_path / "lb"
    # reply-timeout-s: a server that never takes the rejoined node's reply fails the run rather than the test's
    # timeout (the node is back ~60 s after the kill)
    out = _loopback(work, "--clients", "2", "--rounds", "2", "--strategy", "fedavg", "--restart-node", "1",
                    "--run-config", "reply-timeout-s=300")
    run_dir = Path(out["run_dir"])
    assert out["summary"]["rounds_completed"] == 2
    assert [x["status"] for x in out["runs"]] == ["finished:completed"]
    restarts = out["restarted"]["attempts"]
    assert out["restarted"]["killed_at"] is not None and restarts and restarts[-1]["accepted"]
    for refused in restarts[:-1]:      # Flower 1.42 while the dead node's heartbeat has not expired
        assert not refused["accepted"] and "Failed to activate SuperNode" in refused["refusal"], refused
    msgs = _rows(run_dir / "flower_messages.csv")
    # the kill hit the phase: client 1's round-0 work went out twice (lost with the node, then sent again), once to
    # client 0, and the phase took one update from each
    sent = [(m["round"], m["client"]) for m in msgs if m["kind"] == "train" and m["record"] == "download"]
    assert sorted(sent) == [("0", "0"), ("0", "1"), ("0", "1"), ("1", "0"), ("1", "1")]
    ups = {(r["round"], r["client"]) for r in _rows(run_dir / "ledger.csv") if r["direction"] == "up"}
    assert ups == {("0", "0"), ("0", "1"), ("1", "0"), ("1", "1")}     # the restarted node trained round 1 too
    assert not (run_dir / "flower_closures").exists()
    _equals_memory_engine(run_dir, tmp_path / "mem")
    assert not _left_behind(work), f"processes still running: {_left_behind(work)}"


def _same_lines(lines: list[dict], mem: list[dict]) -> bool:
    """metrics.jsonl lines equal but for the timings (wall and compute seconds differ between any two runs)."""
    def strip(ln: dict) -> dict:
        return {k: v for k, v in ln.items() if k not in ("wall_s", "compute_s")}
    return [strip(ln) for ln in lines] == [strip(ln) for ln in mem]


def test_a_serverapp_killed_after_a_checkpoint_and_submitted_again_ends_as_the_uninterrupted_run(tmp_path):
    """A 3-round run whose flwr-serverapp process is SIGKILLed once round 0's checkpoint is written (the SuperLink
    and SuperNodes keep running); the same `flwr run` command then starts a new Flower run, whose ServerApp finds the
    unfinished run directory, restores its checkpoint and the nodes' states and finishes it: the final model and the
    ledger are the memory engine's bitwise, metrics.jsonl has each round once, and flower_messages.csv each round's
    messages once."""
    work = tmp_path / "lb"
    out = _loopback(work, "--clients", "2", "--rounds", "3", "--strategy", "fedavg", "--kill-serverapp-after-round",
                    "0")
    killed = out["serverapp_killed"]
    assert killed["pids"] and killed["checkpoint_round"] == 0
    # two Flower runs: the killed one (failed once its ServerApp's heartbeat expired), and the one that finished
    assert sorted(x["status"] for x in out["runs"]).count("finished:completed") == 1 and len(out["runs"]) == 2
    run_dir = Path(out["run_dir"])
    assert [p.name for p in (work / "runs").iterdir()] == [run_dir.name]      # the same run directory, continued
    assert "[modfl] resuming" in (work / "logs" / "flwr-run.log").read_text()
    assert out["summary"]["rounds_completed"] == 3
    lines = [json.loads(ln) for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [ln["round"] for ln in lines if ln["type"] == "phase"] == [0, 1, 2]
    mem = _equals_memory_engine(run_dir, tmp_path / "mem")
    assert _same_lines(lines, [json.loads(ln) for ln in (mem / "metrics.jsonl").read_text().splitlines()])
    msgs = [m for m in _rows(run_dir / "flower_messages.csv") if m["round"] != "-1"]   # -1: each session's hellos
    keys = [tuple(m[k] for k in ("round", "phase_index", "client", "kind", "record", "direction")) for m in msgs]
    assert len(keys) == len(set(keys))
    replayed = run_dir / "flower_messages.replayed.csv"
    # what the killed ServerApp sent after its checkpoint, if anything: round 1, the one the resume ran again
    assert not replayed.exists() or {m["round"] for m in _rows(replayed)} <= {"1"}
    assert not _left_behind(work), f"processes still running: {_left_behind(work)}"
