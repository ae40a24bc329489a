"""Issue 28, run directories: one writer per run directory (a second one gets the holder's pid), and a checkpoint
record that binds config, ledger, metrics and checkpoint files of one run (edited values and mixed runs are refused,
naming the file)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cliutil import main  # noqa: E402

TOY = ["train", "--model", "toy", "--strategy", "adaptive", "--clients", "2", "--samples-per-client", "16",
       "--eval-every", "0", "--threads", "1", "--json"]


def _run(capsys, tmp_path, seed=0, rounds=2, name="run") -> Path:
    code, out, err = main(capsys, *TOY, "--rounds", str(rounds), "--seed", str(seed), "--out", str(tmp_path),
                          "--name", name)
    assert code == 0, err
    return Path(json.loads(out)["run_dir"])


def test_an_edited_ledger_value_is_refused_on_resume(capsys, tmp_path):
    d = _run(capsys, tmp_path)
    ledger = d / "ledger.csv"
    lines = ledger.read_text().splitlines()
    row = lines[1].split(",")
    row[-1] = str(int(row[-1]) * 1000)          # same row count, one byte count x1000
    ledger.write_text("\n".join([lines[0], ",".join(row), *lines[2:]]) + "\n")
    code, _, err = main(capsys, "train", "--resume", str(d), "--rounds", "3")
    assert code == 2 and "Traceback" not in err
    assert "ledger.csv" in err and "differ from what that checkpoint recorded" in err, err


def test_another_seeds_config_and_checkpoints_copied_over_a_run_are_refused(capsys, tmp_path):
    d = _run(capsys, tmp_path, seed=0, name="a")
    other = _run(capsys, tmp_path, seed=1, name="b")
    shutil.copy(other / "config.toml", d / "config.toml")
    shutil.rmtree(d / "checkpoints")
    shutil.copytree(other / "checkpoints", d / "checkpoints")
    code, _, err = main(capsys, "train", "--resume", str(d), "--rounds", "3")
    assert code == 2 and "Traceback" not in err and "ledger.csv" in err, err


def test_an_edited_latest_json_and_edited_metrics_are_refused(capsys, tmp_path):
    d = _run(capsys, tmp_path)
    latest = d / "checkpoints" / "latest.json"
    info = json.loads(latest.read_text())
    original = latest.read_text()
    info["compute_s"] = {k: v * 2 for k, v in info["compute_s"].items()}
    latest.write_text(json.dumps(info))
    code, _, err = main(capsys, "train", "--resume", str(d), "--rounds", "3")
    assert code == 2 and "latest.json" in err and "seal" in err, err
    latest.write_text(original)
    m = d / "metrics.jsonl"
    lines = m.read_text().splitlines()
    first = json.loads(lines[0])
    first["bytes_cum"] = first.get("bytes_cum", 0) + 1
    m.write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    code, _, err = main(capsys, "train", "--resume", str(d), "--rounds", "3")
    assert code == 2 and "metrics.jsonl" in err, err


def test_a_second_writer_of_a_run_directory_is_refused_with_the_holders_pid(capsys, tmp_path):
    d = _run(capsys, tmp_path)
    # another process holds the run (as a `modfl train --resume` still running would)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom modfl.core.locks import lock_dir\n"
                               f"lock_dir({str(d)!r}, 'run directory'); print('held', flush=True); time.sleep(120)"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = (d / "metrics.jsonl").read_text()
        code, _, err = main(capsys, "train", "--resume", str(d), "--rounds", "3")
        assert code == 2 and f"in use by process {holder.pid}" in err and "Traceback" not in err, err
        assert (d / "metrics.jsonl").read_text() == before, "the refused writer wrote nothing"
    finally:
        holder.kill()
        holder.wait()
    # the kernel released the holder's lock when it died: the run resumes, no record written twice
    code, out, err = main(capsys, "train", "--resume", str(d), "--rounds", "3")
    assert code == 0, err
    recs = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
    keys = [(r["type"], r["round"], r.get("phase_index", r.get("phase"))) for r in recs]
    assert len(keys) == len(set(keys))


@pytest.mark.slow
def test_two_resumes_at_once_one_runs_the_other_is_refused(tmp_path, modfl_bin):
    r = subprocess.run([modfl_bin, *TOY, "--rounds", "1", "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)["run_dir"]
    a = subprocess.Popen([modfl_bin, "train", "--resume", d, "--rounds", "400", "--json"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    lock = Path(d) / "run.lock"
    import time
    t0 = time.monotonic()
    while not (lock.exists() and lock.read_text().strip() == str(a.pid)):
        assert a.poll() is None and time.monotonic() - t0 < 120, "the first resume never took the lock"
        time.sleep(0.05)
    b = subprocess.run([modfl_bin, "train", "--resume", d, "--rounds", "400"], capture_output=True, text=True)
    a.wait(timeout=600)
    assert a.returncode == 0, a.stderr
    assert b.returncode == 2 and f"in use by process {a.pid}" in b.stderr, b.stderr
    recs = [json.loads(x) for x in (Path(d) / "metrics.jsonl").read_text().splitlines()]
    keys = [(r["type"], r["round"], r.get("phase_index", r.get("phase"))) for r in recs]
    assert len(keys) == len(set(keys))


# -- a run started before a parameter existed (an upgrade of modfl between stop and resume) -----------------------------
def _upgrade_toy_task(monkeypatch, neutral):
    """The toy task as a later modfl would ship it: one more knob, `shelves` (0 goes as before it existed)."""
    import dataclasses

    from modfl.core import plugins
    from modfl.core.params import NO_NEUTRAL, Param
    spec = plugins.load("tasks", "toy")
    knob = Param("shelves", int, 0, "a knob added after the run started", min=0,
                 neutral=NO_NEUTRAL if neutral is None else neutral)
    build = spec.factory

    def factory(num_clients, seed, hints=None, shelves=0, **knobs):
        return build(num_clients, seed, hints, **knobs)
    upgraded = dataclasses.replace(spec, config=None, factory=factory, params=spec.params + (knob,))
    monkeypatch.setitem(plugins._cache, ("tasks", "toy"), upgraded)


def _final(d: Path) -> dict:
    from safetensors.torch import load_file
    return load_file(str(d / "final.safetensors"))


def test_a_run_an_older_modfl_started_resumes_after_an_upgrade_and_ends_as_if_uninterrupted(capsys, tmp_path,
                                                                                             monkeypatch):
    d = _run(capsys, tmp_path, rounds=2, name="old")
    before = json.loads((d / "checkpoints" / "latest.json").read_text())["config_hash"]
    _upgrade_toy_task(monkeypatch, neutral=0)
    code, out, err = main(capsys, "train", "--resume", str(d), "--rounds", "3", "--json")
    assert code == 0, err
    # the run keeps the hash its files carry
    assert json.loads((d / "checkpoints" / "latest.json").read_text())["config_hash"] == before
    whole = _run(capsys, tmp_path, rounds=3, name="whole")
    a, b = _final(d), _final(whole)
    assert a.keys() == b.keys() and all(a[k].equal(b[k]) for k in a)


def test_after_an_upgrade_a_knob_without_a_neutral_value_or_an_edited_one_is_still_refused(capsys, tmp_path,
                                                                                          monkeypatch):
    d = _run(capsys, tmp_path, rounds=2, name="old")
    with monkeypatch.context() as m:
        _upgrade_toy_task(m, neutral=None)
        code, _, err = main(capsys, "train", "--resume", str(d), "--rounds", "3")
        assert code == 2 and "Traceback" not in err and "no longer matches" in err, err
    _upgrade_toy_task(monkeypatch, neutral=0)
    cfg = d / "config.toml"
    cfg.write_text(cfg.read_text().replace("[task]\n", "[task]\nshelves = 2\n"))
    code, _, err = main(capsys, "train", "--resume", str(d), "--rounds", "3")
    assert code == 2 and "Traceback" not in err and "no longer matches" in err, err
