"""modfl experiment: suite parsing, run-dir planning, skip/resume/extend logic, the shipped suites, a toy suite end to
end and the paper suite's one-round smoke test."""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import pytest

from modfl.errors import ConfigError
from modfl.experiments.runner import classify, execute, train_command, validate_configs, write_suite_files
from modfl.experiments.suite import load_suite

ROOT = Path(__file__).resolve().parents[1]


def write(p: Path, text: str) -> Path:
    p.write_text(text)
    return p


SUITE = """
name = "demo"
seeds = [0, 3]
methods = ["t1", "a2", "m35", "iso", "ns"]
[run]
clients = 2
rounds = 4
[model]
name = "toy"
[task]
[method.a2]
rounds = 2
[method.ns]
strategy = "normselect"
params = { zeta = 2 }
local_epochs = 2
"""


def test_suite_parsing_and_planning(tmp_path):
    s = load_suite(write(tmp_path / "demo.toml", SUITE))
    assert [m.label for m in s.methods] == ["t1", "a2", "m35", "iso", "ns"] and s.seeds == (0, 3)
    runs = s.plan(tmp_path / "out")
    assert [(r.method, r.seed) for r in runs][:3] == [("t1", 0), ("t1", 3), ("a2", 0)] and len(runs) == 10
    by = {(r.method, r.seed): r for r in runs}
    a2 = by[("a2", 3)]
    assert a2.run_dir == tmp_path / "out" / "a2" / "seed3" and a2.config_path == tmp_path / "out" / "a2" / "seed3.toml"
    assert a2.config["strategy"] == {"name": "adaptive", "zeta": 2}
    assert a2.config["run"] == {"clients": 2, "rounds": 2, "seed": 3, "name": "seed3"}
    assert by[("t1", 0)].config["strategy"] == {"name": "fedavg", "tau": 1}
    assert by[("m35", 0)].config["strategy"] == {"name": "static", "modules": "35"}
    assert by[("iso", 0)].config["strategy"] == {"name": "iso"}
    assert by[("ns", 0)].config["strategy"] == {"name": "normselect", "zeta": 2}
    assert by[("ns", 0)].config["run"]["local_epochs"] == 2 and by[("t1", 0)].config["run"]["rounds"] == 4
    assert [r.method for r in s.plan(tmp_path / "out", only=["a2"])] == ["a2", "a2"]
    forced = s.plan(tmp_path / "out", sets=["run.rounds=1", "task.synth_preset=ci", "model.num_points=64"])
    assert all(r.config["run"]["rounds"] == 1 for r in forced)          # --set wins over per-method tables
    assert forced[0].config["task"]["synth_preset"] == "ci" and forced[0].config["model"]["num_points"] == 64
    write_suite_files(s, tmp_path / "out", runs)
    validate_configs(runs)                                  # every generated config resolves as modfl train's would
    generated = tomllib.loads(a2.config_path.read_text())
    assert generated["strategy"] == {"name": "adaptive", "zeta": 2} and generated["run"]["seed"] == 3
    assert json.loads((tmp_path / "out" / "suite.json").read_text())["methods"] == [m.label for m in s.methods]


@pytest.mark.parametrize("text,msg", [
    ('seeds = [0, 0]\nmethods = ["t1"]', "repeat a seed"),
    ('methods = ["t1", "t1"]', "repeat a label"),
    ('methods = []', "non-empty list of labels"),
    ('methods = ["t1"]\n[method.a2]\nrounds = 3', "not in methods"),
    ('methods = ["t1"]\n[run]\nseed = 3', "set by the suite runner"),
    ('methods = ["t1"]\n[method.t1]\nname = "x"', "set by the suite runner"),
    ('methods = ["t1"]\n[method.t1]\nfoo = { a = 1 }', "unknown table"),
    ('methods = ["t/1"]', "method label"),
    ('methods = ["t1"]\nrounds = 3', "unknown key"),
    ('methods = ["t1"', "not valid TOML"),
])
def test_suite_errors_are_one_line(tmp_path, text, msg):
    with pytest.raises(ConfigError, match=msg):
        load_suite(write(tmp_path / "bad.toml", text))


def test_only_set_and_validation_errors(tmp_path):
    s = load_suite(write(tmp_path / "demo.toml", SUITE))
    with pytest.raises(ConfigError, match="not a method of suite demo"):
        s.plan(tmp_path / "o", only=["a3"])
    with pytest.raises(ConfigError, match="SECTION.KEY=VALUE"):
        s.plan(tmp_path / "o", sets=["rounds=1"])
    bad = load_suite(write(tmp_path / "typo.toml", 'methods = ["t1"]\n[model]\nname = "toy"\n[task]\nnoise_lvl = 1'))
    runs = bad.plan(tmp_path / "o2")
    write_suite_files(bad, tmp_path / "o2", runs)
    with pytest.raises(ConfigError, match="method t1 seed 0: .*noise_lvl"):
        validate_configs(runs)


def _fake_run(d: Path, config: dict, *, summary: dict | None, checkpoint: bool = True, rounds: int = 2):
    from modfl.core.rundir import dump_toml
    d.mkdir(parents=True)
    full = {sec: dict(v) for sec, v in config.items()}
    full["run"].update(out="x", lr=0.001)          # config.toml is fully resolved: more keys than the suite sets
    (d / "config.toml").write_text(dump_toml(full))
    (d / "metrics.jsonl").write_text("".join(json.dumps({"type": "phase", "round": r, "phase": "full",
                                                         "bytes_cum": r}) + "\n" for r in range(rounds)))
    if checkpoint:
        (d / "checkpoints").mkdir()
        (d / "checkpoints" / "latest.json").write_text("{}")
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))


def test_classify_skip_resume_extend_restart_mismatch(tmp_path):
    s = load_suite(write(tmp_path / "demo.toml", SUITE))
    runs = {(r.method, r.seed): r for r in s.plan(tmp_path / "out")}
    t1 = runs[("t1", 0)]
    assert classify(t1).state == "new"
    done = {"rounds_completed": 4, "rounds_planned": 4, "stopped": None, "wall_s": 8.0}
    _fake_run(t1.run_dir, t1.config, summary=done, rounds=4)
    assert classify(t1).state == "done"
    # the suite now asks for 6 rounds: resume the finished run with --rounds 6
    more = s.plan(tmp_path / "out", sets=["run.rounds=6"])[0]
    st = classify(more)
    assert st.state == "extend" and st.changes == {"rounds": 6} and st.rounds_before == 4
    assert train_command(st)[-4:] == ["--resume", str(t1.run_dir), "--rounds", "6", "--json"][-4:]
    # another model knob: refused, never overwritten
    other = s.plan(tmp_path / "out", sets=["model.hidden=7"])[0]
    st = classify(other)
    assert st.state == "mismatch" and "[model] hidden" in st.detail
    # crashed after a checkpoint: resumed; before one: started again
    a2 = runs[("a2", 0)]
    _fake_run(a2.run_dir, a2.config, summary=None)
    st = classify(a2)
    assert st.state == "resume" and train_command(st)[-3:] == ["--resume", str(a2.run_dir), "--json"]
    a23 = runs[("a2", 3)]
    _fake_run(a23.run_dir, a23.config, summary=None, checkpoint=False)
    assert classify(a23).state == "restart"
    # stopped at its budget: done although fewer rounds than planned
    m35 = runs[("m35", 0)]
    _fake_run(m35.run_dir, m35.config, summary={"rounds_completed": 1, "rounds_planned": 4, "stopped": "budget"})
    assert classify(m35).state == "done"
    # the runner was killed while modfl train ran: the staged run is moved into place first
    iso = runs[("iso", 0)]
    staged = iso.staging / "20260101-000000-seed0"
    _fake_run(staged, iso.config, summary={"rounds_completed": 4, "rounds_planned": 4, "stopped": None,
                                           "run_dir": str(staged)})
    assert classify(iso).state == "done" and not iso.staging.exists()
    assert json.loads((iso.run_dir / "summary.json").read_text())["run_dir"] == str(iso.run_dir)
    new = train_command(classify(runs[("iso", 3)]))
    assert new[-7:] == ["--config", str(runs[("iso", 3)].config_path), "--out", str(runs[("iso", 3)].staging),
                        "--name", "seed3", "--json"]


def test_shipped_suites_parse_and_resolve(tmp_path):
    shipped = sorted((ROOT / "suites").glob("*.toml"))
    assert {"paper.toml", "cpu.toml", "codecs.toml"} <= {p.name for p in shipped}
    for path in shipped:
        s = load_suite(path)
        runs = s.plan(tmp_path / path.stem)
        write_suite_files(s, tmp_path / path.stem, runs)
        validate_configs(runs)
        # three seeds for a reported table; a selection suite picks on its own fresh seeds (2 are enough to pick)
        assert len(s.seeds) >= (2 if path.stem.endswith("-select") else 3), path.name
    paper = load_suite(ROOT / "suites" / "paper.toml")
    assert paper.shared["run"]["clients"] == 20 and paper.shared["task"]["scenes_per_client"] == 5
    assert paper.shared["model"]["preset"] == "paper" and paper.shared["run"]["local_epochs"] == 1
    cpu = load_suite(ROOT / "suites" / "cpu.toml")
    rounds = {r.method: r.config["run"]["rounds"] for r in cpu.plan(tmp_path / "c")}
    # equal local compute: a two-phase round trains twice (tau1 = tau2 = 1), so it gets half of t1's rounds
    for m, r in rounds.items():
        if m[0] in "am":
            assert 2 * r == rounds["t1"], m


# the paper's Table I communication column (GB)
PAPER_GB = {"t1": 10.48, "t2": 7.417, "m1": 10.41, "m14": 9.683, "m35": 7.947, "m45": 7.714, "m135": 10.44,
            "m235": 7.358, "m245": 7.717, "m2345": 7.828}


def test_paper_suite_rounds_match_table_one_communication(tmp_path):
    from modfl.reporting.cost import estimate_methods
    s = load_suite(ROOT / "suites" / "paper.toml")
    cfg = {r.method: r.config for r in s.plan(tmp_path) if r.seed == 0}
    methods = list(PAPER_GB) + ["a2", "a3"]
    # every formula is affine in R: C(R) = C(0) + R (C(1) - C(0)), so two estimates give every method's cost
    c0 = {r["method"]: r for r in estimate_methods("economicgrasp", "paper", 20, 0, methods)}
    c1 = {r["method"]: r for r in estimate_methods("economicgrasp", "paper", 20, 1, methods)}
    for m, gb in PAPER_GB.items():
        R = cfg[m]["run"]["rounds"]
        got = (c0[m]["bytes_low"] + R * (c1[m]["bytes_low"] - c0[m]["bytes_low"])) / 1e9
        assert got == pytest.approx(gb, rel=1e-3), (m, R, got)   # within 0.1 %
    for m, gb in (("a2", 6.206), ("a3", 7.358)):
        R, budget = cfg[m]["run"]["rounds"], cfg[m]["run"]["budget_gb"]
        assert budget == gb
        cheapest = (c0[m]["bytes_low"] + R * (c1[m]["bytes_low"] - c0[m]["bytes_low"])) / 1e9
        assert cheapest > budget, m        # the rounds cap never binds before the budget
    assert cfg["fedlama"]["run"]["budget_gb"] == 7.765 and "budget_gb" not in cfg["t1"]["run"]


def _cli(args, cwd=ROOT):
    import subprocess
    import sys
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "modfl.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=900)


@pytest.mark.slow
def test_toy_suite_end_to_end_skip_resume_extend(tmp_path):
    """Real `modfl train` subprocesses: train, skip when finished, resume a crashed run, extend to more rounds."""
    suite = write(tmp_path / "toy.toml", 'seeds = [0]\nmethods = ["a2"]\n[run]\nclients = 2\nrounds = 2\n'
                                         '[model]\nname = "toy"\n')
    s = load_suite(suite)
    out = tmp_path / "out"
    runs = s.plan(out)
    write_suite_files(s, out, runs)
    res = execute([classify(r) for r in runs], poll_s=0.2)
    assert [o.state for o in res] == ["finished"], (out / "a2" / "seed0.log").read_text()[-2000:]
    d = out / "a2" / "seed0"
    summary = json.loads((d / "summary.json").read_text())
    assert summary["rounds_completed"] == 2 and summary["run_dir"] == str(d)
    assert not (out / "a2" / ".staging-seed0").exists()
    assert [o.state for o in execute([classify(r) for r in runs])] == ["done"]   # skipped: nothing is spawned
    # a crash after round 1's checkpoint looks like this: no summary.json; the runner resumes it in place
    (d / "summary.json").unlink()
    st = classify(runs[0])
    assert st.state == "resume"
    assert [o.state for o in execute([st], poll_s=0.2)] == ["finished"]
    lines = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
    assert [x["round"] for x in lines if x["type"] == "phase"] == [0, 0, 1, 1]   # two phases per round, no repeats
    # the suite asks for a third round: the finished run is extended, not retrained
    more = s.plan(out, sets=["run.rounds=3"])
    st = classify(more[0])
    assert st.state == "extend"
    assert [o.state for o in execute([st], poll_s=0.2)] == ["finished"]
    assert json.loads((d / "summary.json").read_text())["rounds_completed"] == 3
    r = _cli(["report", str(out), "--no-plots", "--json"])
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["rows"][0]["method"] == "a2" and rep["rows"][0]["seeds"] == [0]


@pytest.fixture(scope="module")
def ci_root(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic
    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


def test_paper_suite_one_round_smoke(tmp_path, ci_root):
    """The shipped paper suite, every setting kept except size: the paper preset's real partition and bytes, the
    two-phase and FedAvg code paths, one round. It must still check what the suite promises: t1's ledger equals
    n|w|(2R+1) with the paper model's |w|, and a2 runs both phases and moves less than t1."""
    out = tmp_path / "paper"
    r = _cli(["experiment", str(ROOT / "suites" / "paper.toml"), "--out", str(out), "--only", "t1,a2", "--jobs", "2",
              "--seeds", "0", "--set", "run.rounds=1", "--set", "run.clients=2", "--set", f"task.data_root={ci_root}",
              "--set", "task.scenes_per_client=1", "--set", "task.eval_frames=1", "--set", "model.num_points=1024",
              "--set", "model.num_seeds=64", "--set", "run.eval_every=0"])
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    from modfl.reporting.runload import load_run
    t1 = load_run(out / "t1" / "seed0")
    a2 = load_run(out / "a2" / "seed0")
    assert t1.config["model"]["preset"] == "paper" and t1.config["task"]["top_k"] == 10
    from modfl.core import plugins
    model = plugins.load("models", "economicgrasp").factory("paper")
    sizes = {row["module"]: row["bytes"] for row in
             model.partition().sizes(model.state_dict(), [n for n, _ in model.named_parameters()])}
    w = sum(sizes.values())
    assert w == 12_789_128               # n|w|(2R+1) = 10.487 GB at n = R = 20: the paper's t1 column
    n, R = 2, 1
    assert t1.bytes_total == n * w * (2 * R + 1)
    assert [p.phase for p in a2.phases] == ["full", "partial"] and len(a2.phases[1].trained) == 2
    m = sum(sizes[x] for x in a2.phases[1].trained)
    assert a2.bytes_total == 2 * n * R * (w + m) + n * w       # C = 2nR(|w| + |w[M~]|) + n|w|
    assert t1.evals and a2.evals and t1.finished and a2.finished
    assert sorted(p.name for p in (out / "t1").iterdir()) == ["seed0", "seed0.log", "seed0.toml"]


@pytest.mark.slow
def test_sigterm_reaches_the_runs_and_the_suite_resumes(tmp_path):
    """A supervisor's SIGTERM to `modfl experiment` only (not its process group): the running `modfl train` child is
    terminated at once (it checkpoints and exits 143 rather than after the runner's 60 s wait), the suite exits 143
    with one line saying how to continue, and the same command finishes the run from its last round."""
    import signal
    import subprocess
    import sys
    import time
    suite = write(tmp_path / "toy.toml", 'seeds = [0]\nmethods = ["t1"]\n[run]\nclients = 2\nrounds = 60\n'
                                         'eval_every = 0\n[model]\nname = "toy"\n')
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "modfl.cli", "experiment", str(suite), "--out", str(out)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)       # as under a supervisor: no terminal group to share a Ctrl-C
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not list(out.glob("t1/*/*/checkpoints/latest.json")):
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    t0 = time.time()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert time.time() - t0 < 30, "the child was not passed the SIGTERM: the runner waited for it"
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "terminated; rerun the same command" in err.replace("\n", " "), err
    log = (out / "t1" / "seed0.log").read_text()
    assert "terminated;" in log, log[-2000:]                # the child took its own SIGTERM path
    staged = next(out.glob("t1/.staging-seed0/*/checkpoints/latest.json"))
    stopped_at = json.loads(staged.read_text())["next_round"]
    assert 1 <= stopped_at < 60, stopped_at
    # the same command: the staged run resumes from its checkpoint and finishes
    r = _cli(["experiment", str(suite), "--out", str(out)])
    assert r.returncode == 0, r.stderr
    d = out / "t1" / "seed0"
    assert json.loads((d / "summary.json").read_text())["rounds_completed"] == 60
    rounds = [json.loads(x)["round"] for x in (d / "metrics.jsonl").read_text().splitlines()
              if json.loads(x)["type"] == "phase"]
    assert rounds == list(range(60)), rounds              # t1: one phase a round, none repeated or lost
