"""The regime suites (suites/regime-*.toml, issue 30): they parse and resolve as `modfl train` configs, every method
of a cell gets the same local compute, evaluations sit at matching compute, and the cells differ where they say."""

from pathlib import Path

import pytest

from modfl.experiments.runner import validate_configs, write_suite_files
from modfl.experiments.suite import load_suite

ROOT = Path(__file__).resolve().parents[1]
CELLS = ("s5-iid", "s5-obj", "s50-iid", "s50-obj", "n20")


def _epochs_per_round(cfg: dict) -> int:
    """Local epochs a client trains per round: FedAvg's tau, or the two phases' tau1 + tau2 (default: local_epochs)."""
    e = cfg["run"].get("local_epochs", 1)
    st = cfg["strategy"]
    if st["name"] == "fedavg":
        return st.get("tau", e)
    return st.get("tau1", e) + st.get("tau2", e)


@pytest.mark.parametrize("cell", CELLS)
def test_regime_cell_parses_resolves_and_is_at_equal_local_compute(cell, tmp_path):
    s = load_suite(ROOT / "suites" / f"regime-{cell}.toml")
    runs = s.plan(tmp_path / cell)
    write_suite_files(s, tmp_path / cell, runs)
    validate_configs(runs)
    assert s.name == f"regime-{cell}" and list(s.seeds) == [0, 1, 2]
    assert [m.label for m in s.methods] == ["t1", "t2", "m35", "a2", "a3"]
    cfg = {r.method: r.config for r in runs if r.seed == 0}
    compute = {m: c["run"]["rounds"] * _epochs_per_round(c) for m, c in cfg.items()}
    assert len(set(compute.values())) == 1, compute
    # evaluations at matching local compute: epochs between two evaluations are the same for every method
    between = {m: c["run"]["eval_every"] * _epochs_per_round(c) for m, c in cfg.items()}
    assert len(set(between.values())) == 1, between
    assert cfg["t1"]["strategy"]["name"] == "fedavg" and cfg["a2"]["strategy"] == {"name": "adaptive", "zeta": 2}
    task = cfg["t1"]["task"]
    assert task["synth_preset"] == "regime" and task["scenes_per_client"] == 5
    assert task["partition"] == ("objects" if cell.endswith("obj") else "iid")
    if cell.endswith("obj"):
        assert task["alpha"] == 0.3
    assert task.get("synth_views", 0) == (8 if cell.startswith("s50") else 0)
    assert cfg["t1"]["run"]["clients"] == (20 if cell == "n20" else 4)


def test_the_cells_differ_only_where_they_say():
    s = {c: load_suite(ROOT / "suites" / f"regime-{c}.toml") for c in CELLS}
    for a, b in (("s5-iid", "s5-obj"), ("s50-iid", "s50-obj")):
        ta, tb = dict(s[a].shared["task"]), dict(s[b].shared["task"])
        assert (tb.pop("partition"), tb.pop("alpha"), ta.pop("partition")) == ("objects", 0.3, "iid")
        assert ta == tb and s[a].shared["run"] == s[b].shared["run"] and s[a].methods == s[b].methods
    # the 4-client cells: 1200 local steps per client (5 steps x 240 t1 rounds; 60 steps x 20)
    assert s["s5-iid"].shared["run"]["rounds"] * 5 == s["s50-iid"].shared["run"]["rounds"] * 60 == 1200
