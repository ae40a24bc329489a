"""Issue 12: every failure says what happened (one line, non-zero exit) and nothing is silently wrong.

One test (or parametrized case) per class: interrupts, exit codes, damaged run directories, resume refusals, paths
and values that used to end in a traceback, OS errors, resource bombs, validation before work, thread choice.
Most cases call `modfl.cli.main` in-process (the real entry point, exit code included) to keep the suite fast.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from modfl.core.rundir import RunDir
from cliutil import main  # noqa: E402

MODFL = str(Path(sys.executable).parent / "modfl")
TOY = ["train", "--model", "toy", "--strategy", "adaptive", "--zeta", "2", "--clients", "3",
       "--samples-per-client", "32", "--eval-every", "0"]


def one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    for n in needles:
        assert n in err, (n, err)


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """A finished 2-round toy run (copied per test before damaging it)."""
    base = tmp_path_factory.mktemp("toyrun")
    r = subprocess.run([MODFL, *TOY, "--rounds", "2", "--out", str(base), "--json"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return Path(json.loads(r.stdout)["run_dir"])


@pytest.fixture
def run_copy(toy_run, tmp_path):
    d = tmp_path / toy_run.name
    shutil.copytree(toy_run, d)
    return RunDir(d)


def _signal_after_first_checkpoint(args, out: Path, sig, poll_s: float = 0.05):
    """Start `modfl ARGS --out OUT`, send `sig` once its first checkpoint exists; (process, stderr) after it exits."""
    proc = subprocess.Popen([MODFL, *args, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not list(out.glob("*/checkpoints/latest.json")):
        time.sleep(poll_s)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    return proc, err


# -- 1. interrupts and exit codes ------------------------------------------------------------------------------------
def test_ctrl_c_exits_130_and_says_how_to_resume(tmp_path):
    proc, err = _signal_after_first_checkpoint([*TOY, "--rounds", "200"], tmp_path, signal.SIGINT)
    assert proc.returncode == 130, err
    run_dir = next(tmp_path.iterdir())
    assert f"modfl train --resume {run_dir}" in err.replace("\n", "")
    assert "Traceback" not in err


def test_sigterm_exits_143_says_how_to_resume_and_resumes_to_the_same_state(tmp_path):
    # what systemd, docker stop and job schedulers send: the Ctrl-C path, exit 143, nothing saved lost
    import torch
    from safetensors.torch import load_file
    args = [*TOY, "--rounds", "12", "--seed", "3"]
    ref = subprocess.run([MODFL, *args, "--out", str(tmp_path / "ref"), "--json"], capture_output=True, text=True,
                         timeout=300)
    assert ref.returncode == 0, ref.stderr
    ref_dir = Path(json.loads(ref.stdout)["run_dir"])
    proc, err = _signal_after_first_checkpoint(args, tmp_path / "term", signal.SIGTERM, poll_s=0.01)
    assert proc.returncode == 143, err
    run_dir = next((tmp_path / "term").iterdir())
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err and len(lines) == 1, err
    assert lines[0].startswith("terminated;") and f"modfl train --resume {run_dir}" in err.replace("\n", "")
    assert not (run_dir / "summary.json").exists(), "terminated before the end, so no summary"
    done = json.loads((run_dir / "checkpoints" / "latest.json").read_text())["next_round"]
    assert 1 <= done < 12
    res = subprocess.run([MODFL, "train", "--resume", str(run_dir), "--json"], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    a, b = load_file(str(ref_dir / "final.safetensors")), load_file(str(run_dir / "final.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), "resumed model differs"
    assert (ref_dir / "ledger.csv").read_text() == (run_dir / "ledger.csv").read_text()
    phases = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert len([p for p in phases if p["type"] == "phase"]) == 24


def test_interrupt_during_a_checkpoint_waits_for_the_whole_checkpoint(tmp_path, monkeypatch):
    # SIGTERM between the round files and latest.json: the checkpoint is finished, then the run stops
    from modfl.core import federation as federation_mod
    from modfl.core.interrupts import Terminated, received, signals_as_interrupts
    from modfl.session import resolve_config, start_run
    cfg = resolve_config({"model": "toy", "strategy": "fedavg", "rounds": 3, "clients": 2, "out": str(tmp_path),
                          "eval_every": 0}, {"samples_per_client": 16}, None)
    asm, run_dir = start_run(cfg)
    real_save = federation_mod.save_tensors

    def save_then_signal(path, tensors, meta):
        real_save(path, tensors, meta)
        os.kill(os.getpid(), signal.SIGTERM)    # delivered at once; held until the checkpoint is whole

    monkeypatch.setattr(federation_mod, "save_tensors", save_then_signal)
    before = signal.getsignal(signal.SIGTERM)
    with signals_as_interrupts():
        with pytest.raises(Terminated):
            asm.federation.run()
        assert received() == signal.SIGTERM
    info = json.loads(RunDir(run_dir).latest.read_text())
    assert info["round"] == 0 and info["next_round"] == 1
    assert (RunDir(run_dir).checkpoints / info["global"]).exists()
    assert signal.getsignal(signal.SIGTERM) == before, "the previous SIGTERM handler is back"


def test_exit_code_of_typer_exit_is_passed_on(capsys):
    code, out, err = main(capsys, "train", "--strategy", "nope", "--help")
    assert code == 2 and "unknown strategy 'nope'" in err


# -- 2. damaged run directories --------------------------------------------------------------------------------------
def _flip_last_tensor_byte(path: Path) -> None:
    b = bytearray(path.read_bytes())
    b[-1] ^= 0x01
    path.write_bytes(bytes(b))


def _damage(rd: RunDir, kind: str, other: RunDir | None = None) -> str:
    """Damage the run directory; returns the file name the error must name."""
    info = json.loads(rd.latest.read_text())
    g = rd.checkpoints / info["global"]
    if kind == "bitflip":
        _flip_last_tensor_byte(g)
        return g.name
    if kind == "bitflip_clients":
        _flip_last_tensor_byte(rd.checkpoints / info["clients"])
        return info["clients"]
    if kind == "foreign_checkpoint":
        shutil.copy(other.checkpoints / json.loads(other.latest.read_text())["global"], g)
        return g.name
    if kind == "ledger_truncated":
        lines = rd.ledger.read_text().splitlines(keepends=True)
        rd.ledger.write_text("".join(lines[: len(lines) * 4 // 10]))
        return "ledger.csv"
    if kind == "ledger_cut_mid_row":
        rd.ledger.write_text(rd.ledger.read_text()[:-7])
        return "ledger.csv"
    if kind == "ledger_missing":
        rd.ledger.unlink()
        return "ledger.csv"
    if kind == "latest_truncated":
        rd.latest.write_text(rd.latest.read_text()[:40])
        return "latest.json"
    if kind == "metrics_line_lost":
        lines = rd.metrics.read_text().splitlines(keepends=True)
        rd.metrics.write_text("".join(lines[:1] + lines[2:]))
        return "metrics.jsonl"
    if kind == "config_edited":
        rd.config.write_text(rd.config.read_text().replace("seed = 0", "seed = 5"))
        return "config.toml"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["bitflip", "bitflip_clients", "foreign_checkpoint", "ledger_truncated",
                                  "ledger_cut_mid_row", "ledger_missing", "latest_truncated", "metrics_line_lost",
                                  "config_edited"])
def test_damaged_run_directory_is_refused_on_resume(capsys, run_copy, kind, tmp_path):
    other = None
    if kind == "foreign_checkpoint":
        r = subprocess.run([MODFL, *TOY, "--rounds", "2", "--seed", "3", "--out", str(tmp_path / "o"), "--json"],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        other = RunDir(Path(json.loads(r.stdout)["run_dir"]))
    name = _damage(run_copy, kind, other)
    cfg_before = run_copy.config.read_text()
    code, _, err = main(capsys, "train", "--resume", str(run_copy.path), "--rounds", "3")
    one_line_error(code, err, name)
    assert "cannot change" not in err
    if kind != "config_edited":
        assert run_copy.config.read_text() == cfg_before, "a refused resume must not rewrite config.toml"


def test_metrics_cut_mid_line_is_dropped_on_resume(capsys, run_copy):
    # a kill mid-append leaves a partial last line: resume drops it and goes on
    with open(run_copy.metrics, "a") as f:
        f.write('{"type": "phase", "round": 2, "ph')
    code, out, err = main(capsys, "train", "--resume", str(run_copy.path), "--rounds", "3", "--json")
    assert code == 0, err
    assert json.loads(out)["rounds_completed"] == 3
    assert all(json.loads(ln) for ln in run_copy.metrics.read_text().splitlines())


def test_eval_verifies_the_checkpoint_digest(tmp_path):
    torch = pytest.importorskip("torch")
    from modfl.core.rundir import load_tensors, save_tensors
    from modfl.errors import UserError
    from modfl.grasp.eval.checkpoint import load_model
    cfg = {"model": {"name": "economicgrasp", "preset": "tiny", "num_points": 1024, "num_seeds": 64}}
    from modfl.core import plugins
    torch.manual_seed(0)
    _, model = plugins.build_model(cfg["model"])
    p = tmp_path / "final.safetensors"
    save_tensors(p, model.state_dict(), {"round": "0"})
    load_model(cfg, p)                       # intact: loads
    _flip_last_tensor_byte(p)
    with pytest.raises(UserError, match="final.safetensors: the tensors do not match the digest"):
        load_model(cfg, p)
    with pytest.raises(UserError, match="digest"):
        load_tensors(p)


# -- 3. resume with fewer rounds than done ---------------------------------------------------------------------------
def test_resume_with_rounds_below_completed_is_refused_without_touching_config(capsys, run_copy):
    before = run_copy.config.read_bytes()
    code, _, err = main(capsys, "train", "--resume", str(run_copy.path), "--rounds", "1")
    one_line_error(code, err, "--rounds 1 is below the 2 rounds already completed")
    assert run_copy.config.read_bytes() == before


# -- 4. evaluation that would score nothing ---------------------------------------------------------------------------
def test_eval_max_frames_negative_is_refused(capsys, tmp_path):
    code, _, err = main(capsys, "eval", str(tmp_path), "--max-frames", "-1")
    one_line_error(code, err, "--max-frames is -1")


def test_training_on_a_root_without_test_scenes_is_refused(capsys, tmp_path, gpd_root_no_test):
    code, _, err = main(capsys, "train", "--model", "economicgrasp", "--preset", "tiny", "--clients", "1",
                        "--data-root", str(gpd_root_no_test), "--out", str(tmp_path / "runs"))
    one_line_error(code, err, "holds no test scene")
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").iterdir())


@pytest.fixture(scope="module")
def gpd_root_no_test(tmp_path_factory):
    pytest.importorskip("open3d")
    from modfl.grasp.synth.generate import prepare_synthetic
    return prepare_synthetic(tmp_path_factory.mktemp("cache"), "ci", procs=1, progress=False, test_scenes=0)


# -- 6. reproducible bytes and file modes ------------------------------------------------------------------------------
def test_two_identical_runs_write_identical_final_model_with_umask_modes(tmp_path):
    finals = []
    for i in range(2):
        r = subprocess.run(["sh", "-c", f"umask 027 && exec {MODFL} " + " ".join(TOY) +
                            f" --rounds 1 --threads 1 --out {tmp_path / str(i)} --json"],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        finals.append(Path(json.loads(r.stdout)["run_dir"]) / "final.safetensors")
    assert finals[0].read_bytes() == finals[1].read_bytes()
    for f in finals[0].parent.rglob("*"):
        if f.is_file():
            assert f.stat().st_mode & 0o777 == 0o640, f


def test_safetensors_header_is_canonical(tmp_path):
    torch = pytest.importorskip("torch")
    from modfl.core.rundir import save_tensors
    t = {"b": torch.ones(3), "a": torch.zeros(2, dtype=torch.int64)}
    save_tensors(tmp_path / "x", t, {"z": "1", "a": "2", "m": "3"})
    save_tensors(tmp_path / "y", dict(reversed(t.items())), {"m": "3", "a": "2", "z": "1"})
    assert (tmp_path / "x").read_bytes() == (tmp_path / "y").read_bytes()


# -- tracebacks where a line is due ------------------------------------------------------------------------------------
def _bad_cases(tmp: Path) -> list[tuple[list[str], str]]:
    afile = tmp / "afile"
    afile.write_text("x")
    binary = tmp / "binary.toml"
    binary.write_bytes(bytes(range(256)))
    nanlr = tmp / "nan.toml"
    nanlr.write_text('[run]\nlr = nan\n[model]\nname = "toy"\n')
    toy = ["train", "--model", "toy", "--rounds", "1", "--clients", "2"]
    return [
        ([*toy, "--out", str(afile)], "--out"),
        ([*toy, "--out", str(afile / "sub")], "is a file"),
        ([*toy, "--budget-gb", "nan", "--out", str(tmp)], "finite"),
        ([*toy, "--budget-gb", "inf", "--out", str(tmp)], "finite"),
        ([*toy, "--budget-gb", "1e300", "--out", str(tmp)], "--budget-gb must be <= 1e+09"),
        (["train", "--config", str(nanlr), "--out", str(tmp)], "--lr must be a finite number"),
        ([*toy, "--name", "n" * 300, "--out", str(tmp)], "at most 100"),
        (["train", "--config", str(binary)], "not text"),
        (["train", "--config", str(tmp)], "is a directory"),
        ([*toy, "--device", "cuda", "--out", str(tmp)] if not _cuda() else [*toy, "--device", "cuda:99"], "CUDA"),
        (["eval", str(tmp), "--device", "cuda"] if not _cuda() else ["eval", str(tmp), "--device", "cuda:99"], "CUDA"),
        (["eval", str(tmp), "--json-out", str(tmp)], "is a directory"),
        (["eval", str(tmp), "--json-out", str(afile / "r.json")], "is a file"),
        (["data", "synth", "--out", str(afile)], "not a folder"),
        (["train", "--model", "toy", "--clients", "100000000", "--out", str(tmp)], "--clients must be <= 10000"),
    ]


def _cuda() -> bool:
    import torch
    return torch.cuda.is_available()


@pytest.mark.parametrize("case", range(15))
def test_bad_input_is_one_line_exit_2_and_leaves_no_run_dir(capsys, tmp_path, case):
    args, needle = _bad_cases(tmp_path)[case]
    before = sorted(p.name for p in tmp_path.iterdir())
    code, _, err = main(capsys, *args)
    one_line_error(code, err, needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == before, "a refused start must not leave files"


def test_unwritable_out_is_one_line(capsys, tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root may write anywhere")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    code, _, err = main(capsys, "train", "--model", "toy", "--rounds", "1", "--out", str(ro / "runs"))
    one_line_error(code, err, "not writable")


def test_full_disk_is_one_line_with_resume_hint_and_bugs_keep_their_traceback(capsys, tmp_path, monkeypatch):
    from modfl.core import federation

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "x.safetensors"))
    monkeypatch.setattr(federation, "save_tensors", full)
    code, _, err = main(capsys, *TOY, "--rounds", "1", "--out", str(tmp_path))
    one_line_error(code, err, "No space left on device", "x.safetensors", "--resume")

    def bug(*a, **k):
        raise OSError(errno.EBADF, "Bad file descriptor")
    monkeypatch.setattr(federation, "save_tensors", bug)
    with pytest.raises(OSError, match="Bad file descriptor"):
        main(capsys, *TOY, "--rounds", "1", "--out", str(tmp_path / "b"))


# -- resource bombs ----------------------------------------------------------------------------------------------------
def test_cost_with_absurd_client_count_stays_small(tmp_path):
    # under a 3 GB address-space limit (torch alone maps ~1 GB): it used to be killed at 23 GB
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30)); "
            "sys.argv = ['modfl', 'cost', '--clients', '99999999999999999999', '--json']; "
            "from modfl.cli import main; main()")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads(r.stdout)
    t1 = next(x for x in rows if x["method"] == "t1")
    assert t1["bytes_low"] > 99999999999999999999


# -- validate before working -------------------------------------------------------------------------------------------
def test_strategy_options_are_checked_before_the_synthetic_benchmark_is_generated(capsys, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("MODFL_CACHE", str(cache))
    for args, needle in ((["--zeta", "9"], "zeta must be in 1..5"), (["--strategy", "static", "--modules", "8"],
                                                                         "out of range")):
        code, _, err = main(capsys, "train", "--strategy", "adaptive", *args, "--out", str(tmp_path / "runs"))
        one_line_error(code, err, needle)
    assert not cache.exists() or not any(cache.rglob("*.npz")), "data was generated before the options were checked"
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").iterdir())


def test_data_root_missing_models_is_refused_before_training(capsys, tmp_path, gpd_root_no_test):
    root = tmp_path / "root"
    shutil.copytree(gpd_root_no_test, root)
    shutil.rmtree(root / "models")
    code, _, err = main(capsys, "train", "--model", "economicgrasp", "--preset", "tiny", "--clients", "1",
                        "--data-root", str(root), "--out", str(tmp_path / "runs"))
    one_line_error(code, err, "models")
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").iterdir())


def test_run_killed_during_round_0_resumes(capsys, tmp_path):
    from modfl.session import resolve_config, start_run
    cfg = resolve_config({"model": "toy", "strategy": "fedavg", "rounds": 2, "clients": 2, "out": str(tmp_path),
                          "eval_every": 1}, {}, None)
    asm, run_dir = start_run(cfg)
    asm.federation._evaluate(-1, initial=True)     # what a run does before round 0; then "killed"
    assert not RunDir(run_dir).latest.exists()
    code, out, err = main(capsys, "train", "--resume", str(run_dir), "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["rounds_completed"] == 2 and summary["initial_eval"] is not None
    evals = [json.loads(x) for x in RunDir(run_dir).metrics.read_text().splitlines()]
    assert sum(1 for ln in evals if ln["type"] == "eval" and ln["round"] == -1) == 1


# -- loaded machines ---------------------------------------------------------------------------------------------------
def test_auto_threads_use_the_free_cores():
    from modfl.core.threads import choose_threads, free_cores
    assert free_cores(cpus=2, running=0) == 2
    assert free_cores(cpus=2, running=1) == 1
    assert free_cores(cpus=2, running=5) == 1
    assert free_cores(cpus=16, running=3.4) == 13
    assert choose_threads(3) == 3


def test_auto_threads_ignore_a_momentary_process():
    # a short-lived process caught in 4 of 7 samples made the old median pick 1 thread on an idle 2-core box
    from modfl.core.threads import _running_now, free_cores, others_from_samples
    blip = [0, 1, 1, 0, 1, 1, 0]
    assert sorted(blip)[len(blip) // 2] == 1          # the old rule: one other process
    reads = iter(blip + [0] * 18)
    others = _running_now(read=lambda: next(reads), sleep=lambda s: None)
    assert others == 0.0 and free_cores(cpus=2, running=others) == 2
    # a busy process runs in (nearly) every sample and still counts
    assert others_from_samples([1] * 20 + [0] * 5) == 1.0
    assert others_from_samples([2, 1, 2, 2, 2, 2, 2, 1]) == 2.0
    # agreeing samples stop after 7 (start-up stays ~0.1 s); disagreeing ones go on to 25 (~0.5 s)
    for seq, taken in (([1] * 30, 7), (blip + [0] * 30, 25)):
        calls = []
        it = iter(seq)
        _running_now(read=lambda: calls.append(1) or next(it), sleep=lambda s: None)
        assert len(calls) == taken


def test_auto_threads_honour_an_explicit_omp_num_threads(monkeypatch):
    # a launcher's choice (Ray's per-worker reservation, a user's export) keeps comparable runs on one thread count
    from modfl.core.threads import choose_threads
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert choose_threads(0) == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert choose_threads(0) == 3 and choose_threads(2) == 2


def test_threads_option_and_config_key_reach_torch_and_the_checkpoint(capsys, tmp_path):
    import torch
    before = torch.get_num_threads()
    try:
        code, out, err = main(capsys, *TOY, "--rounds", "1", "--threads", "2", "--out", str(tmp_path), "--json")
        assert code == 0, err
        assert torch.get_num_threads() == 2
        run_dir = Path(json.loads(out)["run_dir"])
        assert "threads = 2" in (run_dir / "config.toml").read_text()
        assert json.loads((run_dir / "checkpoints" / "latest.json").read_text())["threads"] == 2
    finally:
        torch.set_num_threads(before)


def test_client_programs_get_the_run_thread_count_on_their_command_line(tmp_path, monkeypatch):
    # one channel: the run's resolved count goes to the drop clients it starts as --threads, not through the environment
    import subprocess
    from types import SimpleNamespace
    from modfl.transports.filedrop import plugin
    from modfl.transports.filedrop.layout import DropLayout
    seen = []
    monkeypatch.setattr(subprocess, "run", lambda cmd, **kw: seen.append((cmd, kw)) or SimpleNamespace(returncode=0))
    ctx = SimpleNamespace(run_dir=tmp_path, config={"run": {"device": "cpu"}}, threads=3)
    plugin._spawner(ctx, DropLayout(tmp_path / "drop"), ["c000", "c001"])(["c001"], 0, 0)
    (cmd, kw), = seen
    assert cmd[cmd.index("--threads") + 1] == "3" and cmd[cmd.index("--shard") + 1] == "1/2"
    assert not any(k.startswith("MODFL_THREADS") for k in kw["env"])


def test_cli_entry_leaves_the_openmp_wait_policy_alone():
    # PASSIVE made a 2-thread step 4x slower on a quiet machine (docs/BENCHMARKS.md, loaded machine): the CLI must not
    # set it, and a user's own choice passes through untouched
    code = ("import os, sys; sys.argv = ['modfl', 'plugins', '--json']; from modfl.cli import main\n"
            "try:\n main()\nexcept SystemExit: pass\n"
            "print(os.environ.get('OMP_WAIT_POLICY'), file=sys.stderr)")
    for given, expected in ((None, "None"), ("ACTIVE", "ACTIVE")):
        env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
        if given:
            env["OMP_WAIT_POLICY"] = given
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
        assert r.stderr.strip().splitlines()[-1] == expected, r.stderr
    assert "OMP_WAIT_POLICY" not in (Path(__file__).parents[1] / "bin" / "modfl").read_text()
