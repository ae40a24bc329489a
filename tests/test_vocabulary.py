"""The task owns its vocabulary (issue 23, item 3): a task declares its splits, headline metric and summary split;
the federation records them in summary.json; reports, the drop's status and `modfl cost`'s method list read them from
the run, the task's spec and the strategies' specs, never from names generic code knows."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest
import torch

from modfl.core import plugins
from modfl.core.plugins import StrategySpec, TaskSpec
from modfl.core.vocabulary import Vocabulary
from modfl.reporting.report import build_report, headers, per_run_csv, to_csv, to_markdown
from modfl.reporting.runload import find_runs, load_run

GB = 10**9
GPD = Vocabulary(("seen", "similar", "novel"), "AP", "overall")
# a made-up task: two environments, a mean over them that ranks methods, and a second metric reported first
ROBOT = Vocabulary(("kitchen", "garage"), "reward", "mean")


def test_order_headline_and_json_roundtrip():
    assert GPD.columns == ("seen", "similar", "novel", "overall")
    assert GPD.order(["overall", "novel", "extra", "seen"]) == ["seen", "novel", "overall", "extra"]
    assert GPD.headline_split(["seen", "overall"]) == "overall"
    assert GPD.headline_split(["novel", "seen"]) == "novel"          # no summary entry reported: the last split
    assert Vocabulary(("a", "b"), "acc", "a").columns == ("a", "b")   # a summary split may be one of the splits
    assert GPD.headline({"seen/AP": 1.0, "overall/AP": 2.5, "overall/AP_0.8": 9.0}) == ("overall AP", 2.5)
    assert GPD.headline({"seen/frames": 3.0}) is None and GPD.headline(None) is None
    assert Vocabulary.from_json(GPD.to_json()) == GPD
    assert Vocabulary.from_json(None) is None and Vocabulary.from_json({"splits": "x", "metric": "m"}) is None


def test_task_specs_declare_what_their_tasks_do():
    from modfl.grasp.task import GPDTask
    assert plugins.load("tasks", "gpd").vocabulary() == GPD == Vocabulary.of(GPDTask)
    assert plugins.load("tasks", "toy").vocabulary() == Vocabulary(("test",), "accuracy", None)
    task = plugins.load("tasks", "toy").factory(num_clients=2, seed=0, samples_per_client=4)
    assert Vocabulary.of(task) == plugins.load("tasks", "toy").vocabulary()
    # a factory function and no fields: nothing declared (reports then read the run's summary, or its metrics)
    bare = TaskSpec(name="bare", description="", factory=lambda num_clients, seed: None)
    assert bare.vocabulary() is None
    given = TaskSpec(name="given", description="", factory=lambda num_clients, seed: None, splits=("a", "b"),
                     primary_metric="reward", summary_split="mean")
    assert given.vocabulary() == Vocabulary(("a", "b"), "reward", "mean")


def test_the_federation_records_the_task_vocabulary_in_its_summary():
    from modfl.strategies.fedavg import FedAvg
    from modfl.testing import build_federation
    torch.manual_seed(0)
    task = plugins.load("tasks", "toy").factory(num_clients=2, seed=0, samples_per_client=8)
    model = plugins.load("models", "toy").factory("tiny")
    summary = build_federation(model, task, FedAvg(), rounds=1).run()
    assert summary["vocabulary"] == {"splits": ["test"], "metric": "accuracy", "summary_split": None}


def test_cost_default_methods_come_from_the_strategy_specs(monkeypatch):
    from modfl.reporting.cost import default_methods
    # the built-ins' labels and ranks give the paper's Table I order
    assert default_methods() == ["iso", "t1", "t2", "fedlama", "m1", "m14", "m35", "m45", "m135", "m235", "m245",
                                 "m2345", "a3", "a2"]
    specs = {"zz": StrategySpec(name="zz", description="", factory=object, labels=("zz",), rank=1),
             "aa": StrategySpec(name="aa", description="", factory=object, labels=("aa",), rank=5),
             "bb": StrategySpec(name="bb", description="", factory=object, labels=("b1", "b2"), rank=5,
                                parse_label=lambda lb: {} if lb in ("b1", "b2") else None),
             "none": StrategySpec(name="none", description="", factory=object)}
    monkeypatch.setattr(plugins, "names", lambda kind: sorted(specs))
    monkeypatch.setattr(plugins, "load", lambda kind, name: specs[name])
    assert default_methods() == ["zz", "aa", "b1", "b2"]               # by rank, ties by name, labels in order
    with pytest.raises(TypeError, match="labels t9 are neither its name nor read by its parse_label"):
        StrategySpec(name="x", description="", factory=object, labels=("t9",))


def make_run(d: Path, evals, *, vocabulary: Vocabulary | None, task: str = "", total: int = GB):
    """A run directory of the ROBOT task; `evals` are (round, bytes, kitchen, garage, mean) rewards."""
    d.mkdir(parents=True)
    (d / "config.toml").write_text("[run]\nclients = 2\nseed = 0\n\n[strategy]\nname = \"fedavg\"\n"
                                   + (f"\n[task]\nname = \"{task}\"\n" if task else ""))
    lines = [{"type": "eval", "round": r, "bytes_cum": b, "mean/steps": 3.0, "garage/reward": g, "mean/reward": m,
              "kitchen/reward": k, "kitchen/steps": 2.0} for r, b, k, g, m in evals]
    (d / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    if vocabulary is not None:
        (d / "summary.json").write_text(json.dumps({"strategy": "t1", "bytes_total": total, "compute_s_mean": 1.0,
                                                    "vocabulary": vocabulary.to_json()}))
    return d


def test_report_uses_the_recorded_vocabulary_of_any_task(tmp_path):
    make_run(tmp_path / "t1" / "seed0", [(-1, 0, 0, 0, 0), (0, GB, 4, 2, 3)], vocabulary=ROBOT)
    make_run(tmp_path / "a2" / "seed0", [(-1, 0, 0, 0, 0), (0, GB, 8, 6, 7)], vocabulary=ROBOT)
    # unfinished (no summary, so no bytes: it does not set the budget) and of a task this machine does not have; the
    # other runs' recorded vocabulary still applies
    make_run(tmp_path / "m35" / "seed0", [(-1, 0, 0, 0, 0), (0, GB // 2, 5, 1, 3)], vocabulary=None, task="nope")
    runs = find_runs([tmp_path])
    rep = build_report(runs, order=["t1", "a2", "m35"])
    assert rep.metric == "reward" and rep.splits == ["kitchen", "garage", "mean"] and rep.headline_split == "mean"
    assert headers(rep) == ["method", "seeds", "Kitchen reward", "Garage reward", "Mean reward", "comm. GB",
                            "comp. s", "mean reward @ 1 GB", "mean reward last-3 mean", "frontier"]
    assert "a2 leads with mean reward 7.00" in rep.verdict
    cols = next(csv.reader(io.StringIO(to_csv(rep))))
    assert cols[3:9] == ["kitchen_reward_mean", "kitchen_reward_std", "garage_reward_mean", "garage_reward_std",
                         "mean_reward_mean", "mean_reward_std"] and "mean_reward_at_budget_mean" in cols
    text = to_markdown(rep) + to_csv(rep) + per_run_csv(runs, rep)
    assert "AP" not in text and "overall" not in text.lower()
    assert build_report(runs, metric="steps").splits == ["kitchen", "mean"]     # --metric: another of its metrics


def test_unrecorded_runs_read_the_task_spec_then_their_metrics(tmp_path):
    # no summary: the config's task spec orders the splits (toy: test) and names the metric
    d = tmp_path / "toy"
    d.mkdir()
    (d / "config.toml").write_text('[run]\nseed = 0\n\n[task]\nname = "toy"\n')
    (d / "metrics.jsonl").write_text(json.dumps({"type": "eval", "round": 0, "bytes_cum": 0, "test/mse": 0.5,
                                                 "test/accuracy": 0.25}) + "\n")
    rec = load_run(d)
    assert rec.recorded_vocabulary is None and rec.vocabulary == plugins.load("tasks", "toy").vocabulary()
    assert rec.splits_and_metric() == (["test"], "accuracy")
    # no summary and no known task: the metrics file's order, its first metric
    other = make_run(tmp_path / "x", [(0, 0, 1, 2, 3)], vocabulary=None, task="nope")
    assert load_run(other).vocabulary is None
    assert load_run(other).splits_and_metric() == (["mean", "kitchen"], "steps")


def test_drop_status_and_serve_show_the_headline_in_the_tasks_words(tmp_path):
    from modfl.transports.filedrop.cli import _headline, _latest_score
    d = make_run(tmp_path / "run", [(-1, 0, 0, 0, 0), (1, GB, 4, 2, 3.25)], vocabulary=ROBOT)
    assert _latest_score(d) == "latest score (after round 1): mean reward 3.25"
    summary = json.loads((d / "summary.json").read_text())
    assert _headline(summary, {"kitchen/reward": 1.0, "mean/reward": 2.0}) == ("mean reward", 2.0)
    assert _headline({}, {"overall/AP": 1.0}) is None               # a summary without a vocabulary names nothing
    assert _latest_score(tmp_path / "none") is None
