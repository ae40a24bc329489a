"""Experiment tracking (issue 27): observers, and the TensorBoard and MLflow loggers read back with each tool's own
reader — every round's scalars present once, also after a run killed mid-way and resumed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cliutil import main
from modfl.core.observer import Observer, Observers
from modfl.tracking import scalars as S

TOY = {"run": {"rounds": 4, "clients": 2, "eval_every": 1, "seed": 1}, "model": {"name": "toy"},
       "strategy": {"name": "adaptive", "zeta": 2}, "task": {"samples_per_client": 24}}
SPLIT_METRIC = "eval/test/accuracy"


def _cfg(tmp_path: Path, log=(), **log_opts) -> dict:
    cfg = json.loads(json.dumps(TOY))
    cfg["run"].update(out=str(tmp_path), log=list(log))
    if log_opts:
        cfg["log"] = dict(log_opts)
    return cfg


def _unlock():
    from modfl.core import locks
    for d in list(locks._HELD):
        locks.unlock_dir(Path(d))


# -- names and steps ----------------------------------------------------------------------------------------------------
def test_a_phase_line_becomes_these_scalars():
    line = {"type": "phase", "round": 2, "phase_index": 1, "phase": "partial", "trained": ["view"],
            "uploaded": ["view"], "similarity": {"backbone": 0.5, "view": None}, "bytes_up": 10, "bytes_down": 30,
            "bytes_cum": 400, "loss": 1.25}
    got = S.phase_scalars(line, {"up": {"view": 10}, "down": {"view": 20, "backbone": 10}}, ("backbone", "view"))
    assert got == {"loss/partial": 1.25, "bytes/partial/up": 10.0, "bytes/partial/down": 30.0,
                   "bytes_module/partial/down/view": 20.0, "bytes_module/partial/down/backbone": 10.0,
                   "bytes_module/partial/up/view": 10.0, "similarity/partial/backbone": 0.5,
                   "trained/partial/backbone": 0.0, "trained/partial/view": 1.0}
    assert S.step_of(-1) == 0 and S.step_of(2) == 3          # steps count completed rounds
    ev = {"type": "eval", "round": 2, "bytes_cum": 123_456, "seen/AP": 3.0, "overall/AP": 2.0, "seen/AP_0.8": 1.0}
    assert S.eval_scalars(ev) == {"eval/seen/AP": 3.0, "eval/overall/AP": 2.0, "eval/seen/AP_0.8": 1.0}
    assert S.comm_scalars(ev, "AP") == {"by_comm/seen/AP": 3.0, "by_comm/overall/AP": 2.0}
    assert S.comm_step(123_456) == 123                        # kilobytes moved
    assert S.tag("a:b", "c d") == "a_b/c d"


class _Recording(Observer):
    name = "recording"

    def __init__(self):
        self.events, self.lines = [], []

    def run_start(self, run):
        self.events.append(("run_start", run.start_round, len(run.history)))

    def phase_end(self, line, moved):
        self.events.append(("phase_end", line["round"], line["phase"]))
        self.lines.append((line, moved))
        line["loss"] = -1.0          # its own copy: the next observer and the run's own line are unchanged

    def round_end(self, r, totals):
        self.events.append(("round_end", r))

    def evaluated(self, line):
        self.events.append(("evaluated", line["round"]))

    def checkpoint(self, r, path):
        self.events.append(("checkpoint", r))

    def run_end(self, end):
        self.events.append(("run_end", len(end.lines)))

    def close(self):
        self.events.append(("close",))


def test_observers_hear_every_event_in_order_and_the_history_replays_as_live(tmp_path):
    from modfl.session import train
    from modfl.tracking.base import ScalarLogger
    rec = _Recording()

    class Live(ScalarLogger):
        def __init__(self):
            super().__init__()
            self.writes = {}

        def open(self, run):
            return set()

        def write(self, batch):
            for step, values in batch.items():
                for k, v in values.items():
                    self.writes[(k, step)] = v
    live = Live()
    summary = train(_cfg(tmp_path), observers=[rec, live])
    ev = rec.events
    assert ev[0] == ("run_start", 0, 0) and ev[1] == ("evaluated", -1) and ev[-2:] == [("run_end", 13), ("close",)]
    assert ev[2:8] == [("phase_end", 0, "full"), ("phase_end", 0, "partial"), ("round_end", 0), ("evaluated", 0),
                       ("checkpoint", 0), ("phase_end", 1, "full")]
    lines = [json.loads(x) for x in (Path(summary["run_dir"]) / "metrics.jsonl").read_text().splitlines()]
    assert all(ln.get("loss") != -1.0 for ln in lines)
    assert rec.lines[1][1] == {"up": {m: b for m, b in rec.lines[1][1]["up"].items()},
                               "down": rec.lines[1][1]["down"]}
    # what a resumed logger replays from metrics.jsonl and ledger.csv is exactly what it heard live
    from modfl.core.ledger import CommLedger
    rd = Path(summary["run_dir"])
    ledger = CommLedger.from_csv((rd / "ledger.csv").read_text(), {})
    replay = {}
    for step, values in S.history(lines, ledger, live.modules, live.metric):
        for k, v in values.items():
            assert (k, step) not in replay
            replay[(k, step)] = v
    assert replay == live.writes and len(replay) > 100


def test_a_failing_observer_is_switched_off_with_one_warning_and_the_run_is_unchanged(tmp_path, capsys):
    from modfl.session import train

    class Broken(Observer):
        name = "broken"

        def evaluated(self, line):
            if line["round"] == 1:
                raise ValueError("disk full")
    a = train(_cfg(tmp_path / "a"))
    b = train(_cfg(tmp_path / "b"), observers=[Broken()])
    err = capsys.readouterr().err
    assert err.count("warning: observer broken failed in evaluated (ValueError: disk full)") == 1
    assert a["final_eval"] == b["final_eval"] and a["bytes_total"] == b["bytes_total"]

    class Refuses(Observer):
        def run_start(self, run):
            raise RuntimeError("no store")
    with pytest.raises(RuntimeError, match="no store"):
        train(_cfg(tmp_path / "c"), observers=[Refuses()])
    _unlock()


def test_the_contract_check_passes_the_builtins_and_catches_a_raising_observer(tmp_path):
    from modfl.core import plugins
    from modfl.testing import ContractViolation, check_observer, check_observer_plugin
    check_observer_plugin(plugins.load("observers", "plots"))
    check_observer_plugin(plugins.load("observers", "tensorboard"), {"tensorboard_dir": str(tmp_path / "tb")})
    check_observer_plugin(plugins.load("observers", "mlflow"), {"mlflow_uri": f"sqlite:///{tmp_path}/m.db"})

    class Raises(Observer):
        def phase_end(self, line, moved):
            raise KeyError("x")
    with pytest.raises(ContractViolation, match="an event raised KeyError"):
        check_observer(Raises)
    with pytest.raises(ContractViolation, match="must return a modfl.core.observer.Observer"):
        check_observer(lambda: object())


# -- the loggers, read back --------------------------------------------------------------------------------------------
def _tb(run_dir: Path) -> dict:
    from modfl.tracking.tensorboard import read_scalars
    return read_scalars(run_dir / "tensorboard")


def _mlflow(uri: str, run_id: str) -> tuple[dict, object]:
    from mlflow.tracking import MlflowClient
    c = MlflowClient(tracking_uri=uri)
    run = c.get_run(run_id)
    return {k: [(m.step, m.value) for m in sorted(c.get_metric_history(run_id, k), key=lambda m: m.step)]
            for k in run.data.metrics}, run


class _KillAt(Observer):
    """Ctrl-C after round `r`'s phases were logged, before its evaluation and checkpoint: the resumed run recomputes
    round r, whose phase scalars the loggers already hold."""

    def __init__(self, r):
        self.r = r

    def evaluated(self, line):
        if line["round"] == self.r:
            raise KeyboardInterrupt


def test_tensorboard_and_mlflow_hold_every_round_once_also_after_a_kill_and_resume(tmp_path):
    from modfl.session import train
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    ref = train(_cfg(tmp_path / "ref", ["tensorboard", "mlflow"], mlflow_uri=uri))
    ref_dir = Path(ref["run_dir"])
    tb_ref = _tb(ref_dir)
    steps = [s for s, _ in tb_ref[SPLIT_METRIC]]
    assert steps == [0, 1, 2, 3, 4], "one point per evaluation, the untrained model at step 0"
    assert [s for s, _ in tb_ref["loss/partial"]] == [1, 2, 3, 4]
    assert [s for s, _ in tb_ref["comm/gb_cum"]] == [1, 2, 3, 4]
    assert [v for _, v in tb_ref[SPLIT_METRIC]] == pytest.approx(
        [ln["test/accuracy"] for ln in map(json.loads, (ref_dir / "metrics.jsonl").read_text().splitlines())
         if ln["type"] == "eval"])
    assert tb_ref["comm/gb_cum"][-1][1] == pytest.approx(ref["gb_total"])
    ref_id = json.loads((ref_dir / "tracking" / "mlflow.json").read_text())["run_id"]
    ml_ref, run = _mlflow(uri, ref_id)
    assert run.info.status == "FINISHED" and run.data.params["strategy.zeta"] == "2"
    assert run.data.tags["modfl.strategy"] == ref["strategy"]
    assert {k: [s for s, _ in v] for k, v in ml_ref.items()} == {k: [s for s, _ in v] for k, v in tb_ref.items()}

    # killed in round 2 (its phases logged, not its checkpoint), resumed: the same series, every point once
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(tmp_path / "cut", ["tensorboard", "mlflow"], mlflow_uri=uri), observers=[_KillAt(2)])
    _unlock()
    cut_dir = next((tmp_path / "cut").iterdir())
    cut_id = json.loads((cut_dir / "tracking" / "mlflow.json").read_text())["run_id"]
    _, killed = _mlflow(uri, cut_id)
    assert killed.info.status == "KILLED"
    assert [s for s, _ in _tb(cut_dir)["loss/full"]] == [1, 2, 3], "round 2's phases were logged before the kill"
    done = train(None, resume=cut_dir)
    assert json.loads((cut_dir / "tracking" / "mlflow.json").read_text())["run_id"] == cut_id
    tb_cut = _tb(cut_dir)
    assert len(list((cut_dir / "tensorboard").glob("events.out.tfevents.*"))) == 2    # one file per process
    assert tb_cut.keys() == tb_ref.keys()
    for k in tb_ref:
        assert [s for s, _ in tb_cut[k]] == [s for s, _ in tb_ref[k]], k      # each step once, none missing
        assert [v for _, v in tb_cut[k]] == pytest.approx([v for _, v in tb_ref[k]]), k
    ml_cut, run = _mlflow(uri, cut_id)
    assert run.info.status == "FINISHED" and ml_cut.keys() == ml_ref.keys()
    for k in ml_ref:
        assert [s for s, _ in ml_cut[k]] == [s for s, _ in ml_ref[k]], k
        assert [v for _, v in ml_cut[k]] == pytest.approx([v for _, v in ml_ref[k]]), k
    from mlflow.tracking import MlflowClient
    arts = {a.path for a in MlflowClient(tracking_uri=uri).list_artifacts(cut_id)}
    assert {"plots", "summary.json", "config.toml"} <= arts
    assert done["final_eval"] == ref["final_eval"]


def test_tensorboard_reader_would_see_a_duplicate(tmp_path):
    # the exactly-once assertions above can fail: a point written twice is read back twice
    from torch.utils.tensorboard import SummaryWriter
    from modfl.tracking.tensorboard import read_scalars
    for _ in range(2):
        w = SummaryWriter(str(tmp_path))
        w.add_scalar("x", 1.0, 3)
        w.close()
    assert [s for s, _ in read_scalars(tmp_path)["x"]] == [3, 3]


def test_log_flags_and_their_refusals(capsys, tmp_path, monkeypatch):
    code, out, err = main(capsys, "train", "--model", "toy", "--log", "nosuch", "--out", str(tmp_path))
    assert code == 2 and "unknown observer 'nosuch'" in err and "tensorboard" in err
    code, out, err = main(capsys, "train", "--model", "toy", "--log", "plots", "--out", str(tmp_path))
    assert code == 2 and "always on" in err
    code, out, err = main(capsys, "train", "--model", "toy", "--mlflow-uri", "x", "--out", str(tmp_path))
    assert code == 2 and "unknown option --mlflow-uri" in err, "an option of a logger the run does not use"
    import importlib.util
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "mlflow" else real(n, *a))
    code, out, err = main(capsys, "train", "--model", "toy", "--log", "mlflow", "--out", str(tmp_path))
    assert code == 2 and "--log mlflow needs the mlflow package" in err and "modfl[tracking]" in err
    assert len(err.strip().splitlines()) == 1 and not list(tmp_path.iterdir()), "refused before any run directory"


def test_a_cli_run_logs_and_a_resume_may_add_a_logger(capsys, tmp_path):
    code, out, err = main(capsys, "train", "--model", "toy", "--rounds", "2", "--clients", "2", "--out",
                          str(tmp_path), "--log", "tensorboard", "--json")
    assert code == 0, err
    rd = Path(json.loads(out)["run_dir"])
    assert [s for s, _ in _tb(rd)[SPLIT_METRIC]] == [0, 1, 2]
    cfg = (rd / "config.toml").read_text()
    assert 'log = ["tensorboard"]' in cfg
    uri = f"sqlite:///{tmp_path}/other.db"
    code, out, err = main(capsys, "train", "--resume", str(rd), "--rounds", "3", "--log", "tensorboard,mlflow",
                          "--mlflow-uri", uri, "--json")
    assert code == 0, err
    ml, run = _mlflow(uri, json.loads((rd / "tracking" / "mlflow.json").read_text())["run_id"])
    assert [s for s, _ in ml[SPLIT_METRIC]] == [0, 1, 2, 3], "a logger added on resume gets the history too"
    assert [s for s, _ in _tb(rd)[SPLIT_METRIC]] == [0, 1, 2, 3]


def test_a_visuomotor_run_logs_its_own_metric_names(tmp_path):
    pytest.importorskip("modfl_visuomotor")
    from modfl.session import train
    cfg = {"run": {"rounds": 1, "clients": 2, "out": str(tmp_path), "log": ["tensorboard"]},
           "model": {"name": "visuomotor"}, "strategy": {"name": "fedavg"}}
    s = train(cfg)
    tb = _tb(Path(s["run_dir"]))
    evals = sorted(k for k in tb if k.startswith("eval/"))
    assert any(k.endswith("/success") for k in evals), evals
    assert any(k.startswith("by_comm/") and k.endswith("/success") for k in tb)
    assert not any("AP" in k for k in tb)


def test_logging_is_not_identity_and_a_suite_passes_its_loggers_on(tmp_path):
    from modfl.core.rundir import config_hash
    from modfl.experiments.runner import RunStatus, config_differences, train_command
    from modfl.experiments.suite import load_suite
    from modfl.session import identity, resolve_config
    plain = resolve_config({}, {}, None, data=_cfg(tmp_path))
    logged = resolve_config({}, {"mlflow_uri": "sqlite:///x.db"}, None, data=_cfg(tmp_path, ["mlflow"]))
    assert logged["log"]["mlflow_uri"] == "sqlite:///x.db" and logged["run"]["log"] == ["mlflow"]
    assert config_hash(identity(plain)) == config_hash(identity(logged))
    suite = tmp_path / "s.toml"
    suite.write_text('name = "s"\nseeds = [0]\nmethods = ["t1", "a2"]\n[run]\nlog = ["tensorboard", "mlflow"]\n'
                     '[model]\nname = "toy"\n')
    runs = load_suite(suite).plan(tmp_path / "out")
    a2 = next(r for r in runs if r.method == "a2")
    assert a2.config["log"] == {"suite": "s", "method": "a2",
                                "mlflow_uri": f"sqlite:///{(tmp_path / 'out').resolve() / 'mlflow.db'}"}
    stored = {k: dict(v) for k, v in a2.config.items() if k != "log"}
    assert config_differences(a2.config, stored) == {}, "a run made before the suite logged is not a mismatch"
    cmd = train_command(RunStatus(a2, "resume"))
    i = cmd.index("--log")
    assert cmd[i + 1] == "tensorboard,mlflow" and "--mlflow-uri" in cmd and cmd[cmd.index("--method") + 1] == "a2"
