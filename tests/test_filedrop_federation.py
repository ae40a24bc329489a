"""File-drop federations end to end, with real processes and real files (issue 13, "Must show"; docs/filedrop.md).

Every run here is the toy model, 2 clients, 2 rounds, 24 samples per client, so a client step is a couple of seconds.
Where a fault must not matter, the final model is compared bitwise with the in-memory run of the same config (and the
ledger, which shows that nothing was counted twice). Crash points are made deterministic with MODFL_DROP_KILL
(modfl/transports/filedrop/faults.py) instead of racing a timer.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import struct
import subprocess
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load as st_load, load_file

from modfl.core.accumulator import UpdateAccumulator
from modfl.transports.filedrop import (DropLayout, digest, generate_key, list_quarantine, pack,
                                       read_bundle)

from conftest import MODFL

TOY = ["--model", "toy", "--rounds", "2", "--clients", "2", "--samples-per-client", "24", "--eval-every", "0",
       "--seed", "3"]
STRATEGIES = {
    "fedavg": ["--strategy", "fedavg"],
    "static": ["--strategy", "static", "--modules", "35"],          # toy: fusion and reg_head in phase 2
    "adaptive": ["--strategy", "adaptive", "--zeta", "2"],
    "fedlama": ["--strategy", "fedlama", "--warmup-rounds", "0"],
    "iso": ["--strategy", "iso"],
}


def modfl(*args, env: dict | None = None, timeout: float = 900) -> subprocess.CompletedProcess:
    # 900 s: on the shared 2-core machine at load ~6 one `modfl train --transport filedrop` of the toy (4 client
    # processes, each importing torch from a contended disk) took over 300 s
    # wide columns: rich wraps tables at 80 in a pipe, which would split the cells the tests read
    e = {k: v for k, v in os.environ.items() if k not in ("MODFL_DROP_KILL", "MODFL_DROP_FAIL")}
    e.update(COLUMNS="250", **(env or {}))
    return subprocess.run([MODFL, *map(str, args)], capture_output=True, text=True, timeout=timeout, env=e)


def ok(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 0, f"exit {res.returncode}\n{res.stdout}\n{res.stderr}"
    return res.stdout


def killed(res: subprocess.CompletedProcess) -> None:
    assert res.returncode == -9, f"expected SIGKILL at the crash point, got exit {res.returncode}\n{res.stderr}"


def tensors(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path))


def assert_same_model(a: Path, b: Path) -> None:
    ta, tb = tensors(a), tensors(b)
    assert ta.keys() == tb.keys()
    diff = [k for k in ta if not torch.equal(ta[k], tb[k])]
    assert not diff, f"tensors differ bitwise: {diff[:5]}"


def assert_same_run(run: Path, ref: Path) -> None:
    assert_same_model(run / "final.safetensors", ref / "final.safetensors")
    assert (run / "ledger.csv").read_text() == (ref / "ledger.csv").read_text()


_REFS: dict[str, Path] = {}


@pytest.fixture(scope="module")
def memory_run(tmp_path_factory):
    """The in-memory run of a strategy (same config), run once per module and shared by the tests."""
    def get(strategy: str, *flags: str) -> Path:
        key = " ".join((strategy, *flags))
        if key not in _REFS:
            out = tmp_path_factory.mktemp(f"mem-{strategy}")
            res = modfl("train", *TOY, *STRATEGIES[strategy], *flags, "--transport", "memory", "--out", out, "--json")
            _REFS[key] = Path(json.loads(ok(res))["run_dir"])
        return _REFS[key]
    return get


class DropFed:
    """A `modfl drop` federation driven step by step through the CLI, as an operator and two robots would."""

    def __init__(self, root: Path, strategy: str = "fedavg", samples: dict[str, int] | None = None, flags=()):
        self.home = root / "home"
        self.drop = self.home / "drop"
        self.layout = DropLayout(self.drop)
        self.samples = samples or {"c0": 24, "c1": 24}
        self.names = sorted(self.samples)
        ok(modfl("drop", "init", self.home, *TOY, *STRATEGIES[strategy], *flags))
        for name, n in self.samples.items():
            ok(modfl("drop", "enroll", self.home, name, "--samples", n))

    def serve(self, *flags, kill: str | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
        return modfl("drop", "serve", self.home, "--once", *flags,
                     env=dict(env or {}, **({"MODFL_DROP_KILL": kill} if kill else {})))

    def client(self, name: str, kill: str | None = None, drop: Path | None = None,
               env: dict | None = None) -> subprocess.CompletedProcess:
        return modfl(*self.client_args(name, drop), env=dict(env or {}, **({"MODFL_DROP_KILL": kill} if kill else {})))

    def client_args(self, name: str, drop: Path | None = None) -> list:
        return ["drop", "client", self.home / "bundles" / name, "--drop", drop or self.drop,
                "--shard", f"{self.names.index(name)}/{len(self.names)}"]

    def status(self) -> str:
        return ok(modfl("drop", "status", self.home))

    def update(self, name: str, r: int, p: int = 0) -> Path:
        return self.layout.update_path(name, r, p)

    def quarantined(self) -> dict[str, str]:
        """found-at path (relative to the drop) -> reason."""
        return {e.file: e.reason for e in list_quarantine(self.layout)}

    @property
    def run(self) -> Path:
        return self.home / "run"


def start(*args, env: dict | None = None) -> subprocess.Popen:
    """A long-running `modfl` (serve without --once, client --watch), its output in text pipes."""
    e = {k: v for k, v in os.environ.items() if k not in ("MODFL_DROP_KILL", "MODFL_DROP_FAIL")}
    e.update(COLUMNS="250", **(env or {}))
    return subprocess.Popen([MODFL, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e)


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 300) -> None:
    """Until `path` exists; fails at once with the output when `proc` has ended instead."""
    end = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"exited {proc.returncode} before {path.name} appeared\n{out}\n{err}")
        assert time.monotonic() < end, f"{path} did not appear in {timeout} s"
        time.sleep(0.1)


def one_line_error(res: subprocess.CompletedProcess, *wanted: str) -> str:
    assert res.returncode == 2, f"exit {res.returncode}\n{res.stdout}\n{res.stderr}"
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    for w in wanted:
        assert w in lines[0], lines[0]
    return lines[0]


def temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# -- equivalence (issue 13, item 7) ------------------------------------------------------------------------------------

@pytest.mark.parametrize("strategy", ["fedavg", "static", "adaptive", "fedlama", "iso"])
def test_train_over_filedrop_equals_memory_bitwise(strategy, tmp_path, memory_run):
    res = modfl("train", *TOY, *STRATEGIES[strategy], "--transport", "filedrop", "--poll-s", "0.05",
                "--out", tmp_path, "--json")
    run = Path(json.loads(ok(res))["run_dir"])
    ref = memory_run(strategy)
    assert_same_run(run, ref)
    # the same phases, similarities and bytes in the metrics (wall times differ)
    strip = lambda d: [{k: v for k, v in json.loads(x).items() if k not in ("wall_s", "compute_s")}
                       for x in (d / "metrics.jsonl").read_text().splitlines() if json.loads(x)["type"] == "phase"]
    assert strip(run) == strip(ref)
    # and it really went through the drop: every phase has its signed work, broadcast and both updates
    layout = DropLayout(run / "drop")
    phases = [(ln["round"], ln["phase_index"]) for ln in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())
              if ln["type"] == "phase"]
    assert len(phases) >= 2
    for r, p in phases:
        assert layout.work_path(r, p).is_file() and layout.broadcast_path(r, p).is_file()
        for c in ("c000", "c001"):
            assert layout.update_path(c, r, p).is_file()
    assert list_quarantine(layout) == []
    if strategy == "iso":
        # iso is evaluated on every client's own model: the robots published them, signed, when the server asked
        # (after the last round only: --eval-every 0), and the evaluation and final client models are the memory run's
        assert_same_model(run / "final_clients.safetensors", ref / "final_clients.safetensors")
        evals = lambda d: [ln for ln in map(json.loads, (d / "metrics.jsonl").read_text().splitlines())
                           if ln["type"] == "eval"]
        assert evals(run) == evals(ref) and any(k.endswith("_std") for k in evals(run)[-1])
        last = phases[-1][0]
        assert layout.evaluate_path(last).is_file()
        assert [r for r in range(last + 1) if layout.evaluate_path(r).exists()] == [last]
        for c in ("c000", "c001"):
            assert layout.model_path(c, last).is_file()
        assert not (run / "drop-server" / "accepted").exists() or not any((run / "drop-server" / "accepted").iterdir())


# -- codecs (issue 24) -------------------------------------------------------------------------------------------------

CODECS = {"topk": ("--codec", "topk:0.05", "--down-codec", "int8:stochastic"), "int8": ("--codec", "int8",
                                                                                      "--down-codec", "int8")}


def _payload(path: Path) -> int:
    """The tensor bytes of a drop file (`modfl.core.codec.payload_bytes`: what the ledger counts)."""
    from modfl.core.codec import payload_bytes
    return payload_bytes(tensors(path))


def assert_ledger_is_the_files(run: Path, layout: DropLayout, names: list[str]) -> None:
    """Per round x phase x client x direction, the ledger's bytes are the tensor bytes of the drop's files: the work
    file's download and the broadcast to every participant, each participant's update."""
    from collections import Counter
    import csv
    ledger = Counter()
    for row in csv.DictReader((run / "ledger.csv").open()):
        ledger[(int(row["round"]), int(row["phase_index"]), int(row["client"]), row["direction"])] += int(row["bytes"])
    files = Counter()
    phases = [(ln["round"], ln["phase_index"]) for ln in map(json.loads, (run / "metrics.jsonl").read_text()
                                                              .splitlines()) if ln["type"] == "phase"]
    for r, p in phases:
        down = _payload(layout.work_path(r, p)) + _payload(layout.broadcast_path(r, p))
        for c, name in enumerate(names):
            files[(r, p, c, "down")] += down
            if layout.update_path(name, r, p).exists():
                files[(r, p, c, "up")] += _payload(layout.update_path(name, r, p))
    assert +files == +ledger


@pytest.mark.parametrize("strategy,codec", [("fedavg", "topk"), ("adaptive", "topk"), ("fedlama", "int8"),
                                            ("iso", "int8")])
def test_train_over_filedrop_with_codecs_equals_memory_and_bills_the_files(strategy, codec, tmp_path, memory_run):
    """Coded updates and downlinks through real files and processes (every client step a fresh process that
    restores its residuals and mirror from its state file): the memory run bitwise, and its ledger is the bytes of
    the drop's files."""
    flags = CODECS[codec]
    res = modfl("train", *TOY, *STRATEGIES[strategy], *flags, "--transport", "filedrop", "--poll-s", "0.05",
                "--out", tmp_path, "--json")
    run = Path(json.loads(ok(res))["run_dir"])
    ref = memory_run(strategy, *flags)
    assert_same_run(run, ref)
    layout = DropLayout(run / "drop")
    assert list_quarantine(layout) == []
    assert_ledger_is_the_files(run, layout, ["c000", "c001"])
    state = tensors(run / "drop-clients" / "c000" / "state" / "client_state.safetensors")
    assert any(k.startswith("codec/mirror/") for k in state)
    if strategy == "iso":
        # the robots publish their models only (no codec state) for iso's evaluation
        assert_same_model(run / "final_clients.safetensors", ref / "final_clients.safetensors")
        assert not any("codec/" in k for k in tensors(run / "final_clients.safetensors"))
        return
    coded = [n for f in sorted((run / "drop").rglob("*.safetensors")) if "outbox" in f.parts or "rounds" in f.parts
             for n in tensors(f) if n.startswith("@")]
    assert coded, "coded messages went through the drop"
    if codec == "topk":
        assert any(k.startswith("codec/residual/") for k in state)
        # the residuals the robot keeps are those of the memory run's client (its last checkpoint holds the clients'
        # states; the robot has not applied the last broadcast yet, so only the residuals compare)
        ck = sorted((ref / "checkpoints").glob("round_*.clients.safetensors"))[-1]
        mem = {k.split("/", 1)[1]: v for k, v in tensors(ck).items() if k.startswith("0/codec/residual/")}
        mine = {k: v for k, v in state.items() if k.startswith("codec/residual/")}
        assert mine.keys() == mem.keys() and all(torch.equal(mine[k], mem[k]) for k in mem)


@pytest.mark.parametrize("strategy", ["fedavg", "adaptive"])
def test_client_sampling_over_filedrop_equals_memory_bitwise(strategy, tmp_path, memory_run):
    """--clients-per-round 1 of 2: each phase's work names its one sampled robot, the other sits it out, and the run
    is the memory run's (same cohorts, model and ledger)."""
    flags = ("--clients-per-round", "1")
    res = modfl("train", *TOY, *STRATEGIES[strategy], *flags, "--transport", "filedrop", "--poll-s", "0.05",
                "--out", tmp_path, "--json")
    run = Path(json.loads(ok(res))["run_dir"])
    assert_same_run(run, memory_run(strategy, *flags))
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    cohorts = [ln["participants"] for ln in lines if ln["type"] == "phase"]
    assert cohorts and all(len(c) == 1 for c in cohorts)
    assert list_quarantine(DropLayout(run / "drop")) == []


def test_a_quorum_larger_than_the_sampled_cohort_is_refused_in_one_line(tmp_path):
    fed = DropFed(tmp_path, flags=("--clients-per-round", "1"))
    res = fed.serve("--deadline", "600", "--quorum", "2")
    assert res.returncode != 0 and "Traceback" not in res.stderr, res.stderr
    assert "quorum 2 exceeds the phase's 1 participants" in res.stderr.strip().splitlines()[-1]


def _drive(fed: DropFed, before_client=None, rounds: int = 12) -> str:
    """Serve and step every robot until the federation finishes; `before_client(name)` runs before each robot step
    (returns False to skip the ordinary step). Returns the server's last output."""
    for _ in range(rounds * 3):
        out = ok(fed.serve())
        if "federation finished" in out:
            return out
        for name in fed.names:
            if before_client is None or before_client(name) is not False:
                ok(fed.client(name))
    pytest.fail("the federation did not finish")


@pytest.mark.slow
def test_a_robot_restarted_mid_run_keeps_its_residuals_and_equals_memory(tmp_path, memory_run):
    """`modfl drop init --codec topk:0.05 --down-codec int8:stochastic`: every robot step is a fresh process that
    restores the model, the mirror and the error-feedback residuals from its state file; c0 is killed right after
    publishing its round-1 update (before recording it) and redoes the step from what it saved. The run is the memory
    one bitwise, ledger included."""
    flags = CODECS["topk"]
    fed = DropFed(tmp_path, "adaptive", flags=flags)
    up = fed.update("c0", 1)
    kills = []

    def maybe_kill(name):
        if name == "c0" and not kills and fed.layout.work_path(1, 0).exists():
            killed(fed.client("c0", kill=f"wrote:*/{up.relative_to(fed.home)}"))
            kills.append(up.read_bytes())
            state = tensors(fed.home / "bundles" / "c0" / "state" / "client_state.safetensors")
            assert any(k.startswith("codec/residual/") for k in state), "the residuals are in the robot's state file"

    _drive(fed, maybe_kill)
    assert kills and up.read_bytes() == kills[0], "the restarted robot sent the same update"
    assert_same_run(fed.run, memory_run("adaptive", *flags))
    assert_ledger_is_the_files(fed.run, fed.layout, fed.names)
    assert list_quarantine(fed.layout) == []


def _malformed(real: dict[str, torch.Tensor]) -> list[tuple[dict, str]]:
    """Coded updates that are wrong in ways a layout check, a key-header check or the codec's own check finds, each
    with (a piece of) the reason the server must give."""
    mod = next(n.split("/")[0] for n in real if n.endswith("/idx"))
    idx, val, keys = real[f"{mod}/idx"], real[f"{mod}/val"], real[f"{mod}/keys"]
    out_of_range = idx.clone()
    out_of_range[-1] = 1 << 30
    return [({**real, f"{mod}/idx": idx[:-1], f"{mod}/val": val[:-1]}, f"tensor '{mod}/idx' is I32"),
            ({**real, f"{mod}/keys": keys + 1}, "lists other keys than the phase's"),
            ({k: v for k, v in real.items() if k != f"{mod}/keys"}, f"missing ['{mod}/keys']"),
            ({**real, f"{mod}/idx": out_of_range}, "topk: indices must be strictly increasing and inside the module")]


@pytest.mark.slow
def test_malformed_coded_updates_are_quarantined_with_reasons_and_change_nothing(tmp_path, memory_run):
    flags = CODECS["topk"]
    fed = DropFed(tmp_path, "fedavg", flags=flags)
    ok(fed.serve())
    for name in fed.names:
        ok(fed.client(name))
    path = fed.update("c0", 0)
    real = {k: v.clone() for k, v in tensors(path).items()}      # not views of the file rewritten below
    for bad, reason in _malformed(real):
        # signed with c0's own key: authenticated, but not an update the server can decode
        path.write_bytes(_signed_update(fed, "c0", 0, bad))
        out = ok(fed.serve())
        assert "waiting for c0" in out and "Traceback" not in out
        reasons = [e.reason for e in list_quarantine(fed.layout)]
        assert any(reason in r for r in reasons), (reason, reasons)
    assert len(list_quarantine(fed.layout)) == 4
    # c0's next step sends its kept update again; the phase closes on the real ones and the run is the memory one
    assert "again" in ok(fed.client("c0"))
    _drive(fed)
    assert_same_run(fed.run, memory_run("fedavg", *flags))


# -- modfl drop, step by step ------------------------------------------------------------------------------------------

def test_drop_cli_federation_equals_memory_and_status_shows_it(tmp_path, memory_run):
    # c1 enrols with a cap above what it holds: its weight is what it claims (24), so the run is still the memory one
    fed = DropFed(tmp_path, samples={"c0": 24, "c1": 30}, flags=("--log", "tensorboard"))
    assert "no phase published yet" in fed.status()
    assert "waiting for c0, c1" in ok(fed.serve())
    assert "trained 1 phase" in ok(fed.client("c0"))
    status = fed.status()
    assert "0 of 2 round(s) complete" in status
    row = next(ln for ln in status.splitlines() if "│ 0 " in ln and "full" in ln)
    assert "open" in row and "submitted" in row and "waiting" in row
    ok(fed.client("c1"))
    assert "waiting for c0, c1" in ok(fed.serve())          # round 0 closed, round 1 published
    status = fed.status()
    assert "1 of 2 round(s) complete" in status
    rows = [ln for ln in status.splitlines() if "full" in ln]
    assert len(rows) == 2 and "closed" in rows[0] and rows[0].count("accepted") == 2
    assert "open" in rows[1] and rows[1].count("waiting") == 2
    assert "quarantine: empty" in status
    for name in fed.names:
        out = ok(fed.client(name))
        assert "trained 1 phase(s), applied 1 broadcast(s)" in out
    finished = ok(fed.serve())
    assert "federation finished: 2 rounds" in finished
    assert "; test accuracy " in finished and " AP " not in finished       # the toy task's headline, in its words
    assert_same_run(fed.run, memory_run("fedavg"))
    for f in ("config.toml", "metrics.jsonl", "summary.json", "checkpoints/latest.json"):
        assert (fed.run / f).is_file(), f
    status = fed.status()
    assert "2 of 2 round(s) complete, finished" in status
    assert "latest score (after round 1): test accuracy " in status
    # every server step is its own process, logging to TensorBoard: each point once, none missing (docs/tracking.md)
    from modfl.tracking.tensorboard import read_scalars
    tb = read_scalars(fed.run / "tensorboard")
    assert [s for s, _ in tb["eval/test/accuracy"]] == [2] and [s for s, _ in tb["loss/full"]] == [1, 2]   # eval: the end
    assert sum(ln.count("accepted") for ln in status.splitlines()) == 4
    # a finished federation is finished: another server step changes nothing, a client step has nothing to do
    shutil.copyfile(fed.run / "final.safetensors", tmp_path / "before.safetensors")
    assert "federation finished" in ok(fed.serve())
    assert_same_model(fed.run / "final.safetensors", tmp_path / "before.safetensors")
    out = ok(fed.client("c0"))
    assert "trained 0 phase(s), applied 1 broadcast(s)" in out


# -- crashes -------------------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_server_and_clients_killed_at_every_step_lose_nothing(tmp_path, memory_run):
    fed = DropFed(tmp_path)
    work0 = fed.layout.work_path(0, 0)
    bc0 = fed.layout.broadcast_path(0, 0)
    # the server dies mid-publish of the first work file: only its temporary exists, which every reader skips
    killed(fed.serve(kill=f"write:*/{work0.relative_to(fed.home)}"))
    assert not work0.exists() and temporaries(work0.parent)
    assert "waiting for c0, c1" in ok(fed.serve())
    # c0 dies mid-upload: no update under the final name, and the next step publishes the same (deterministic) update
    up0 = fed.update("c0", 0)
    killed(fed.client("c0", kill=f"write:*/{up0.relative_to(fed.home)}"))
    assert not up0.exists() and temporaries(up0.parent)
    ok(fed.client("c0"))
    kept = (fed.home / "bundles" / "c0" / "state" / "sent" / "r0000-p0.update.safetensors").read_bytes()
    assert up0.read_bytes() == kept
    ok(fed.client("c1"))
    # mid-aggregation: c0's update is in the accumulator, c1's not yet read
    killed(fed.serve(kill="accepted:c0:r0000-p0"))
    assert not bc0.exists()
    # mid-publish of the broadcast, then just after it (published, round not yet checkpointed)
    killed(fed.serve(kill=f"write:*/{bc0.relative_to(fed.home)}"))
    assert not bc0.exists()
    killed(fed.serve(kill=f"wrote:*/{bc0.relative_to(fed.home)}"))
    published = bc0.read_bytes()
    assert not (fed.run / "checkpoints" / "latest.json").exists()
    # a robot applies that broadcast before the server comes back; the replay must publish exactly the same one
    assert "applied 1 broadcast" in ok(fed.client("c0"))
    killed(fed.serve(kill=f"write:*/{fed.layout.work_path(1, 0).relative_to(fed.home)}"))
    assert json.loads((fed.run / "checkpoints" / "latest.json").read_text())["next_round"] == 1
    assert "waiting for c0, c1" in ok(fed.serve())
    assert bc0.read_bytes() == published
    ok(fed.client("c0"))
    # c1 dies right after its upload, before recording it: the rerun trains again and finds the same bytes there
    up1 = fed.update("c1", 1)
    killed(fed.client("c1", kill=f"wrote:*/{up1.relative_to(fed.home)}"))
    first, mtime = up1.read_bytes(), up1.stat().st_mtime_ns
    assert "trained 1 phase" in ok(fed.client("c1"))
    assert up1.read_bytes() == first and up1.stat().st_mtime_ns == mtime, "same update, not written again"
    killed(fed.serve(kill="accepted:c1:r0001-p0"))
    assert "federation finished" in ok(fed.serve())
    assert_same_run(fed.run, memory_run("fedavg"))
    assert list_quarantine(fed.layout) == [], "crashes leave only temporaries, never a file to quarantine"


@pytest.mark.slow
def test_accepted_updates_survive_a_kill_before_the_checkpoint_even_when_the_drop_loses_them(tmp_path, memory_run):
    fed = DropFed(tmp_path)
    ok(fed.serve())
    for name in fed.names:
        ok(fed.client(name))
    kept = fed.home / "state" / "accepted" / "r0000"
    # killed mid-aggregation: c0's update is accepted (and kept by the server), c1's not read yet
    killed(fed.serve(kill="accepted:c0:r0000-p0"))
    assert (kept / "c0.r0000-p0.update.safetensors").read_bytes() == fed.update("c0", 0).read_bytes()
    # the drop loses c0's update; the restarted server aggregates the copy it kept, publishes the broadcast and is
    # killed before the round's checkpoint
    fed.update("c0", 0).unlink()
    bc0 = fed.layout.broadcast_path(0, 0)
    killed(fed.serve(kill=f"wrote:*/{bc0.relative_to(fed.home)}"))
    published = bc0.read_bytes()
    assert not (fed.run / "checkpoints" / "latest.json").exists()
    # the robots apply the broadcast and forget their own copies; the drop then loses every update of the phase
    for name in fed.names:
        assert "applied 1 broadcast" in ok(fed.client(name))
        assert not (fed.home / "bundles" / name / "state" / "sent" / "r0000-p0.update.safetensors").exists()
    fed.update("c1", 0).unlink()
    # the replay takes both updates from the server's state directory: round 0 closes as before, once
    assert "round 1 phase 0: waiting for c0, c1" in ok(fed.serve())
    assert bc0.read_bytes() == published
    assert not kept.exists(), "kept files are dropped once their round is checkpointed"
    for name in fed.names:
        ok(fed.client(name))
    assert "federation finished" in ok(fed.serve())
    assert_same_run(fed.run, memory_run("fedavg"))       # the ledger too: nothing lost, nothing counted twice
    assert not (fed.home / "state" / "accepted").exists() or not any((fed.home / "state" / "accepted").iterdir())
    assert list_quarantine(fed.layout) == []


# -- a hostile drop ------------------------------------------------------------------------------------------------------

class _Bomb:
    """Unpickling this creates the file named: proof that something was unpickled."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _new_entries(fed: DropFed, before: list) -> list[tuple[str, str]]:
    now = [(e.name, e.file, e.reason) for e in list_quarantine(fed.layout)]
    return sorted((f, reason) for name, f, reason in now if name not in {b[0] for b in before})


def _snapshot(fed: DropFed) -> list:
    return [(e.name, e.file, e.reason) for e in list_quarantine(fed.layout)]


@pytest.mark.slow
def test_hostile_files_are_quarantined_with_reasons_and_change_nothing(tmp_path, memory_run):
    fed = DropFed(tmp_path)
    marker = tmp_path / "unpickled"
    bundle = {n: read_bundle(fed.home / "bundles" / n) for n in fed.names}
    ok(fed.serve())
    work0 = fed.layout.work_path(0, 0).read_bytes()
    ok(fed.client("c0"))
    up0, up1 = fed.update("c0", 0), fed.update("c1", 0)
    u0 = up0.read_bytes()
    outbox0 = up0.parent

    # 1. a bit flip in c0's data, c0's update in c1's outbox (impersonation), a copy under another name, an unenrolled
    #    client's signed update, a pickle .pt file
    flipped = bytearray(u0)
    flipped[-5] ^= 0x10
    up0.write_bytes(bytes(flipped))
    up1.write_bytes(u0)
    (outbox0 / "r0000-p0.update.copy.safetensors").write_bytes(u0)
    mallory = fed.layout.update_path("mallory", 0, 0)
    mallory.parent.mkdir(parents=True)
    mallory.write_bytes(pack("update", st_load(u0), {"federation": bundle["c0"].federation, "round": 0, "phase": 0,
                                                      "phase_name": "full", "sender": "mallory",
                                                      "base": digest(work0), "body": {"samples": 1}},
                             generate_key()))
    torch.save({"w": _Bomb(marker)}, outbox0 / "model.pt")
    before = _snapshot(fed)
    assert "waiting for c0, c1" in ok(fed.serve())
    got = dict(_new_entries(fed, before))
    assert len(_new_entries(fed, before)) == 5, _new_entries(fed, before)
    assert "payload digest mismatch" in got["clients/c0/outbox/r0000-p0.update.safetensors"]
    assert "signature does not verify with the key of 'c1'" in got["clients/c1/outbox/r0000-p0.update.safetensors"]
    assert "not an update file" in got["clients/c0/outbox/r0000-p0.update.copy.safetensors"]
    assert "not an update file" in got["clients/c0/outbox/model.pt"]
    assert "'mallory' is not enrolled" in got["clients/mallory/outbox/r0000-p0.update.safetensors"]

    # 2. c0 publishes its kept copy again; c1's name now holds a raw pickle, c0's next-round name a header bomb
    assert "published round 0 phase 0's update again" in ok(fed.client("c0"))
    assert up0.read_bytes() == u0
    up1.write_bytes(pickle.dumps({"w": _Bomb(marker)}, protocol=2))
    fed.update("c0", 1).write_bytes(struct.pack("<Q", 1 << 40) + b'{"__metadata__":{}}')
    before = _snapshot(fed)
    assert "waiting for c1" in ok(fed.serve())
    got = _new_entries(fed, before)
    assert len(got) == 1 and got[0][0] == "clients/c1/outbox/r0000-p0.update.safetensors" and "pickle" in got[0][1]
    assert fed.update("c0", 1).exists(), "a next-round name is not read before that round"

    # 3. c1 signs an honest-looking update that claims more samples than it enrolled with
    over = pack("update", st_load(u0), {"federation": bundle["c1"].federation, "round": 0, "phase": 0,
                                         "phase_name": "full", "sender": "c1", "base": digest(work0),
                                         "body": {"samples": 25, "seconds": 0.0, "metrics": {}}}, bundle["c1"].key)
    up1.write_bytes(over)
    before = _snapshot(fed)
    assert "waiting for c1" in ok(fed.serve())
    got = _new_entries(fed, before)
    assert len(got) == 1 and "claims 25 samples, more than the 24" in got[0][1]

    # 4. c1's real update arrives truncated (still syncing): the server waits, quarantines nothing
    ok(fed.client("c1"))
    u1 = up1.read_bytes()
    os.truncate(up1, len(u1) // 2)
    before = _snapshot(fed)
    assert "waiting for c1" in ok(fed.serve())
    assert _new_entries(fed, before) == [] and up1.stat().st_size == len(u1) // 2
    # 5. the sync completes; meanwhile c1's round-0 update was copied under its round-1 name (a replay)
    with open(up1, "ab") as f:
        f.write(u1[len(u1) // 2:])
    shutil.copyfile(up1, fed.update("c1", 1))
    before = _snapshot(fed)
    assert "round 1 phase 0: waiting for c0, c1" in ok(fed.serve())
    got = dict(_new_entries(fed, before))
    assert len(got) == 2, got
    assert "header claims 1099511627776 bytes" in got["clients/c0/outbox/r0001-p0.update.safetensors"]
    assert "round is '0', expected '1' (stale or replayed)" in got["clients/c1/outbox/r0001-p0.update.safetensors"]

    # 6. round 1: c0's update is read by one server step, then published again with the same bytes: counted once
    ok(fed.client("c0"))
    assert "waiting for c1" in ok(fed.serve())
    v0 = fed.update("c0", 1).read_bytes()
    fed.update("c0", 1).unlink()
    fed.update("c0", 1).write_bytes(v0)
    ok(fed.client("c1"))
    assert "federation finished" in ok(fed.serve())

    assert not marker.exists(), "something was unpickled"
    assert_same_run(fed.run, memory_run("fedavg"))        # the ledger too: nothing counted twice
    status = fed.status()
    for reason in ("payload digest mismatch", "is not enrolled", "pickle", "claims 25 samples", "stale or replayed",
                   "header claims"):
        assert reason in status, reason
    assert len(list_quarantine(fed.layout)) == 9


# -- deadline and quorum -------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_deadline_closes_with_the_quorum_replays_the_same_and_ignores_late_updates(tmp_path):
    fed = DropFed(tmp_path)
    ok(fed.serve())
    work0 = fed.layout.work_path(0, 0)
    ok(fed.client("c0"))
    # c1 works from an old copy of the drop (its sync is behind): its update reaches the real drop only later
    lagging = tmp_path / "lagging-drop"
    shutil.copytree(fed.drop, lagging)
    ok(fed.client("c1", drop=lagging))
    # an hour "passes" (the work file's age is what the deadline measures); the server closes with c0 alone, and is
    # killed before publishing the broadcast
    old = work0.stat().st_mtime - 3600
    os.utime(work0, (old, old))
    killed(fed.serve("--deadline", "600", "--quorum", "1",
                     kill=f"write:*/{fed.layout.broadcast_path(0, 0).relative_to(fed.home)}"))
    closure = json.loads((fed.home / "state" / "closures" / "r0000-p0.json").read_text())
    assert closure["participants"] == ["c0"] and closure["absent"] == ["c1"]
    # c1's update arrives late; a restarted server without any deadline closes the phase exactly as recorded
    late = fed.update("c1", 0)
    shutil.copyfile(DropLayout(lagging).update_path("c1", 0, 0), late)
    assert "round 1 phase 0: waiting for c0, c1" in ok(fed.serve())
    assert late.exists() and list_quarantine(fed.layout) == [], "a late update is ignored, not quarantined"
    # weights renormalised over the participants: the new model is w0 + the mean of c0's update alone
    w0 = st_load(work0.read_bytes())
    u0 = st_load(fed.update("c0", 0).read_bytes())
    acc = UpdateAccumulator({"all": sorted(u0)}, w0)
    acc.add(0, 24, u0)
    mean = acc.finalize().update
    bc = st_load(fed.layout.broadcast_path(0, 0).read_bytes())
    assert sorted(bc) == sorted(u0)
    for k in bc:
        assert torch.equal(bc[k], w0[k] + mean[k]), k
    status = fed.status()
    row0 = next(ln for ln in status.splitlines() if "closed at deadline" in ln)
    assert "accepted" in row0 and "late, ignored" in row0
    # round 1: c0 answers, c1 stays away; the phase closes at its deadline again and the federation finishes
    ok(fed.client("c0"))
    work1 = fed.layout.work_path(1, 0)
    os.utime(work1, (old, old))
    assert "federation finished" in ok(fed.serve("--deadline", "600", "--quorum", "1"))
    ledger = (fed.run / "ledger.csv").read_text().splitlines()
    head = ledger[0].split(",")
    ups = {(row[head.index("round")], row[head.index("client")]) for row in map(lambda x: x.split(","), ledger[1:])
           if row[head.index("direction")] == "up"}
    assert ups == {("0", "0"), ("1", "0")}, "only the participant's bytes are counted"
    # c1 comes back: it applies round 0's broadcast, skips round 1 (closed without it: no training, no late file) and
    # ends holding the federation's final model
    out = ok(fed.client("c1"))
    assert "caught up on 1 phase(s) closed without it" in out and "applied 2 broadcast(s)" in out
    assert not fed.update("c1", 1).exists()
    from modfl.core.rundir import load_tensors
    state, _ = load_tensors(fed.home / "bundles" / "c1" / "state" / "client_state.safetensors")
    final = tensors(fed.run / "final.safetensors")
    floats = [k for k, v in final.items() if v.is_floating_point()]
    assert floats and all(torch.equal(state[k], final[k]) for k in floats)
    status = fed.status()
    assert status.count("closed at deadline") == 2 and "absent" in status


def test_deadline_closures_with_codecs_both_ways_a_robot_that_comes_back_holds_the_final_model_and_mirror(tmp_path):
    """Top-k with error feedback up and a stochastic int8 downlink: c1 misses both rounds (each closes at its deadline
    with c0 alone); when it comes back it catches up on the coded broadcasts and ends with the federation's final
    model and a mirror equal to it, bitwise (the coded downlink's promise, core/coding.py)."""
    fed = DropFed(tmp_path, flags=("--codec", "topk:0.1", "--down-codec", "int8:stochastic"))
    old = time.time() - 3600
    for r in range(2):
        ok(fed.serve())
        ok(fed.client("c0"))
        os.utime(fed.layout.work_path(r, 0), (old, old))      # an hour "passes" since the work went out
        out = ok(fed.serve("--deadline", "600", "--quorum", "1"))
    assert "federation finished" in out
    for r in range(2):
        closure = json.loads((fed.home / "state" / "closures" / f"r{r:04d}-p0.json").read_text())
        assert closure["participants"] == ["c0"] and closure["absent"] == ["c1"]
    out = ok(fed.client("c1"))
    assert "caught up on 2 phase(s) closed without it" in out, out
    from modfl.core.rundir import load_tensors
    state, _ = load_tensors(fed.home / "bundles" / "c1" / "state" / "client_state.safetensors")
    final = tensors(fed.run / "final.safetensors")
    floats = [k for k, v in final.items() if v.is_floating_point()]
    assert floats and all(torch.equal(state[k], final[k]) for k in floats)
    assert all(torch.equal(state[f"codec/mirror/{k}"], final[k]) for k in floats)
    assert list_quarantine(fed.layout) == []


def test_iso_over_modfl_drop_asks_for_the_models_and_equals_memory(tmp_path, memory_run):
    fed = DropFed(tmp_path, strategy="iso")
    for r in range(2):
        assert f"round {r} phase 0: waiting for c0, c1" in ok(fed.serve())
        for name in fed.names:
            ok(fed.client(name))
    # after the last round the server asks for every client's own model (iso's evaluation) and waits for them
    assert "round 1 evaluation: waiting for c0, c1" in ok(fed.serve())
    row = next(ln for ln in fed.status().splitlines() if "evaluate" in ln)     # status lists the request too
    assert "│ 1 " in row and "open" in row and row.count("waiting") == 2, row
    assert "sent its model for evaluation (r0001)" in ok(fed.client("c0"))
    row = next(ln for ln in fed.status().splitlines() if "evaluate" in ln)
    assert "model sent" in row and row.count("waiting") == 1, row
    # the model lost by the sync is sent again, byte-identical; one that is there is not rewritten
    model0 = fed.layout.model_path("c0", 1)
    first = model0.read_bytes()
    model0.unlink()
    assert "sent its model for evaluation (r0001)" in ok(fed.client("c0"))
    assert model0.read_bytes() == first
    assert "sent its model" not in ok(fed.client("c0"))
    assert "round 1 evaluation: waiting for c1" in ok(fed.serve())
    ok(fed.client("c1"))
    assert "federation finished: 2 rounds, 0.0000 GB" in ok(fed.serve())
    row = next(ln for ln in fed.status().splitlines() if "evaluate" in ln)
    assert "complete" in row and row.count("model received") == 2, row
    ref = memory_run("iso")
    assert_same_run(fed.run, ref)
    assert_same_model(fed.run / "final_clients.safetensors", ref / "final_clients.safetensors")
    assert list_quarantine(fed.layout) == []


def test_a_stray_file_is_reported_and_a_client_at_another_federations_drop_is_told_so(tmp_path):
    a, b = DropFed(tmp_path / "a"), DropFed(tmp_path / "b")
    (a.layout.outbox("c0") / "notes.txt").write_text("not an update")
    res = a.serve()
    ok(res)
    # every file the server moves aside is said as it happens, not only listed by status
    assert "quarantined clients/c0/outbox/notes.txt: not an update file" in res.stderr, res.stderr
    ok(b.serve())
    res = a.client("c0", drop=b.drop)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    fed_a, fed_b = read_bundle(a.home / "bundles" / "c0").federation, read_bundle(b.home / "bundles" / "c0").federation
    assert f"this drop belongs to federation '{fed_b}', the bundle to '{fed_a}'" in res.stderr
    assert not (a.home / "bundles" / "c0" / "state" / "client_state.safetensors").exists()


# -- availability: nothing a drop writer or an enrolled robot does stops the server (issue 28, items 1-3) ----------------

def _bomb() -> bytes:
    """Issue 28 item 1, exactly: a 2 KB file whose safetensors header is `{"__metadata__":` + 1,100 nested `[` ... `]`
    + `}`."""
    raw = b'{"__metadata__":' + b"[" * 1100 + b"]" * 1100 + b"}"
    raw += b" " * (-(8 + len(raw)) % 8)
    return len(raw).to_bytes(8, "little") + raw


def test_a_nested_header_is_quarantined_never_kept_and_robots_refuse_it_in_one_line(tmp_path):
    """It killed `modfl drop serve` with a RecursionError traceback, after the file had been hard-linked into
    state/accepted, so every restart died again; as a configuration or work file it gave robots a traceback."""
    fed = DropFed(tmp_path)
    ok(fed.serve())
    fed.update("c0", 0).write_bytes(_bomb())
    # what the earlier server left behind: the file kept under the name a restart reads first, and a trial copy
    accepted = fed.home / "state" / "accepted" / "r0000"
    accepted.mkdir(parents=True)
    (accepted / "c1.r0000-p0.update.safetensors").write_bytes(_bomb())
    (accepted / "c0.r0000-p0.update.safetensors.0123456789ab.trial").write_bytes(_bomb())
    res = fed.serve()
    assert "round 0 phase 0: waiting for c0, c1" in ok(res) and "Traceback" not in res.stderr, res.stderr
    reason = fed.quarantined()["clients/c0/outbox/r0000-p0.update.safetensors"]
    assert "nests deeper than 3 levels" in reason and "refused before parsing it" in reason
    assert f"quarantined r0000-p0.update.safetensors of c0: {reason}" in res.stderr
    assert [f for f in accepted.iterdir()] == [], "nothing unverified is kept in the server's state"
    assert "waiting for c0, c1" in ok(fed.serve()) and len(list_quarantine(fed.layout)) == 1      # a restart: fine
    # robots: the same header as the federation's configuration, then as the work file
    for path, wanted in ((fed.drop / "config.safetensors", "not the configuration of this bundle's server"),
                         (fed.layout.work_path(0, 0), "not training on it")):
        good = path.read_bytes()
        path.write_bytes(_bomb())
        one_line_error(fed.client("c0"), "nests deeper than 3 levels", wanted)
        path.write_bytes(good)
    # and the federation goes on: the robots' real updates, at the place the bomb was, are accepted
    ok(fed.client("c0"))
    ok(fed.client("c1"))
    assert "round 1 phase 0: waiting for c0, c1" in ok(fed.serve())


def _signed_update(fed: DropFed, name: str, r: int, tensors: dict) -> bytes:
    return pack("update", tensors, {"federation": read_bundle(fed.home / "bundles" / name).federation, "round": r,
                                    "phase": 0, "phase_name": "full", "sender": name,
                                    "base": digest(fed.layout.work_path(r, 0).read_bytes()),
                                    "body": {"samples": 24, "seconds": 0.0, "metrics": {}}},
                read_bundle(fed.home / "bundles" / name).key)


@pytest.mark.slow
def test_a_poisoned_model_stops_robots_from_publishing_and_the_quarantine_stays_bounded(tmp_path):
    """One finite update, scaled up and signed with a robot's own key, is accepted (authentication is not validation);
    the honest robots' next updates were then non-finite, quarantined, and re-published from the kept copy at every
    poll (13 copies in 35 s): the phase never closed and the quarantine grew without bound."""
    fed = DropFed(tmp_path)
    ok(fed.serve())
    ok(fed.client("c0"))
    ok(fed.client("c1"))
    # x1e6 was enough for the EconomicGrasp; the toy needs x1e15 to diverge (and stays averageable)
    up = fed.update("c0", 0)
    scaled = {k: v * 1e15 if v.is_floating_point() else v for k, v in st_load(up.read_bytes()).items()}
    up.write_bytes(_signed_update(fed, "c0", 0, scaled))
    assert "round 1 phase 0: waiting for c0, c1" in ok(fed.serve())
    # a single step: one line, exit 2, nothing published, signed or kept
    one_line_error(fed.client("c0"), "c0: round 1 phase 0: the trained update is not finite", "not publishing it")
    assert not fed.update("c0", 1).exists()
    assert not (fed.home / "bundles" / "c0" / "state" / "sent" / "r0001-p0.update.safetensors").exists()
    # a watching robot stops the same way instead of re-publishing at every poll
    one_line_error(modfl(*fed.client_args("c1"), "--watch", "--poll", "0.2", timeout=600), "not publishing it")
    assert not fed.update("c1", 1).exists() and list_quarantine(fed.layout) == []
    # a robot of an older modfl publishes such an update anyway, and its kept copy again once it is quarantined: the
    # server quarantines it once, then leaves the same bytes where they are; other files keep arriving (junk)
    nan = _signed_update(fed, "c1", 1, {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
                                         for k, v in scaled.items()})
    fed.update("c1", 1).write_bytes(nan)
    for i in range(2):
        (fed.layout.outbox("c0") / f"junk{i}.txt").write_text(f"junk {i}")
    res = fed.serve("--quarantine-files", "3")
    assert "waiting for c0, c1" in ok(res) and len(list_quarantine(fed.layout)) == 3, res.stderr
    assert "non-finite values" in fed.quarantined()["clients/c1/outbox/r0001-p0.update.safetensors"]
    fed.update("c1", 1).write_bytes(nan)
    for i in range(2, 4):
        (fed.layout.outbox("c0") / f"junk{i}.txt").write_text(f"junk {i}")
    res = fed.serve("--quarantine-files", "3")
    ok(res)
    assert ("clients/c1/outbox/r0001-p0.update.safetensors: the same bytes as "
            "quarantine/clients__c1__outbox__r0001-p0.update.safetensors") in res.stderr, res.stderr
    assert "left in place, not quarantined again" in res.stderr and fed.update("c1", 1).read_bytes() == nan
    assert res.stderr.count("quarantine over its limits (3 files, 1000 MB): removed the 1 oldest") == 2, res.stderr
    assert "(c1.r0001" not in res.stderr, "reasons name the drop's file, not the server's trial copy"
    assert sorted(fed.quarantined()) == [f"clients/c0/outbox/junk{i}.txt" for i in (1, 2, 3)]
    status = fed.status()
    row = next(ln for ln in status.splitlines() if "│ 1 " in ln and "full" in ln)
    assert "refused (quarantined before)" in row, row
    assert ("quarantine: 3 file(s), 0.0 MB; limits 3 files, 1000 MB (modfl drop serve --quarantine-files / "
            "--quarantine-mb); 2 oldest removed to stay within them") in status, status
    assert "1 repeat(s) of quarantined bytes left in place, not quarantined again" in status


@pytest.mark.slow
def test_serve_waits_out_a_transient_write_error_and_loses_nothing(tmp_path, memory_run):
    """`modfl drop serve` exited on a transient write error (an immutable folder for a moment)."""
    fed = DropFed(tmp_path)
    # --once: the one-line error and exit 2, as before
    one_line_error(fed.serve(env={"MODFL_DROP_FAIL": "EROFS:1:write:*/work.safetensors"}), "Read-only file system")
    # the service: round 0's broadcast cannot be written, twice; it waits, says so once per retry, and goes on
    proc = start("drop", "serve", fed.home, "--poll", "0.2",
                 env={"MODFL_DROP_FAIL": "EPERM:2:write:*/rounds/r0000/p0/broadcast.safetensors"})
    try:
        for r in range(2):
            wait_for(fed.layout.work_path(r, 0), proc)
            ok(fed.client("c0"))
            ok(fed.client("c1"))
        out, err = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 0 and "federation finished: 2 rounds" in out, f"{out}\n{err}"
    retries = [ln for ln in err.splitlines() if "retrying" in ln]
    assert len(retries) == 2, err
    assert retries[0].startswith("the server could not write: ") and "broadcast.safetensors: Operation not permitted; " \
        "retrying in 1 s (retry 1; nothing saved is lost)" in retries[0], retries[0]
    assert "retrying in 2 s (retry 2;" in retries[1]
    assert_same_run(fed.run, memory_run("fedavg"))        # nothing lost, nothing counted twice


def test_a_watching_robot_waits_out_a_full_disk_and_a_single_step_exits_in_one_line(tmp_path):
    """Robots exited on a full disk, where `client --watch` should wait and retry."""
    fed = DropFed(tmp_path)
    ok(fed.serve())
    full = {"MODFL_DROP_FAIL": "ENOSPC:2:write:*/outbox/*"}
    one_line_error(fed.client("c0", env=full), "No space left on device")
    assert not fed.update("c0", 0).exists()
    proc = start(*fed.client_args("c1"), "--watch", "--poll", "0.2", env=full)
    try:
        wait_for(fed.update("c1", 0), proc)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    retries = [ln for ln in out.splitlines() if "retrying" in ln]
    assert len(retries) == 2 and "No space left on device; retrying in 1 s (retry 1;" in retries[0], out
    assert "retrying in 2 s (retry 2;" in retries[1] and "update published" in out
    ok(fed.client("c0"))                                 # the step again, the disk freed: its kept update goes out
    assert "round 1 phase 0: waiting for c0, c1" in ok(fed.serve())
