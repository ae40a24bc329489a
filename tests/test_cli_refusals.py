"""Issue 28, CLI items: Ctrl-C during the imports, refusals checked before any work, and messages that say what is
true (a round-0 interrupt, a quoted number in a config, a suite that cannot run)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cliutil import main  # noqa: E402

MODFL = str(Path(sys.executable).parent / "modfl")


def test_ctrl_c_while_the_command_imports_is_one_line_exit_130():
    # the first seconds are imports (torch, typer, rich): an interrupt there is no traceback either
    p = subprocess.Popen([MODFL, "models", "toy"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    if p.returncode == 0:
        pytest.skip("the command finished before the signal (an unusually fast machine)")
    assert p.returncode == 130 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("args,msg", [
    (["--out", ""], "--out is empty"),
    (["--threads", "1000"], "--threads 1000 exceeds"),
])
def test_run_options_refused_before_any_work(capsys, tmp_path, monkeypatch, args, msg):
    monkeypatch.chdir(tmp_path)
    code, _, err = main(capsys, "train", "--model", "toy", "--rounds", "1", "--clients", "2", *args)
    assert code == 2 and msg in err and "Traceback" not in err, err
    assert not any(tmp_path.iterdir()), "nothing is written, not even into the current directory"


@pytest.mark.parametrize("args,msg", [(["--scenes", "0"], "--scenes"), (["--procs", "0"], "--procs")])
def test_data_synth_refuses_zero_scenes_or_workers_at_once(capsys, tmp_path, args, msg):
    t0 = time.monotonic()
    code, _, err = main(capsys, "data", "synth", "--out", str(tmp_path / "root"), *args)
    assert code == 2 and msg in err and "Traceback" not in err, err
    assert time.monotonic() - t0 < 10 and not (tmp_path / "root").exists()


def test_interrupt_in_round_0_does_not_claim_a_checkpoint(capsys, tmp_path, monkeypatch):
    from modfl.core.federation import Federation

    def interrupted(self):
        raise KeyboardInterrupt
    monkeypatch.setattr(Federation, "run", interrupted)
    code, _, err = main(capsys, "train", "--model", "toy", "--rounds", "1", "--clients", "2", "--out", str(tmp_path))
    assert code == 130 and "nothing is checkpointed yet" in err and "is checkpointed:" not in err, err


def test_a_quoted_number_in_a_config_file_is_refused(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[run]\nrounds = "3"\n[model]\nname = "toy"\n')
    code, _, err = main(capsys, "train", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert code == 2 and "rounds = '3' is a string" in err, err
    cfg.write_text('[run]\nrounds = 1\n[model]\nname = "toy"\n[strategy]\nname = "adaptive"\nzeta = "2"\n')
    code, _, err = main(capsys, "train", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert code == 2 and "zeta = '2' is a string" in err, err
    # on the command line every value is text, and is converted
    code, _, err = main(capsys, "train", "--model", "toy", "--clients", "2", "--rounds", "0", "--zeta", "2",
                        "--out", str(tmp_path / "o"))
    assert code == 0, err


def test_a_suite_with_an_unknown_method_leaves_no_folder(capsys, tmp_path):
    suite = tmp_path / "s.toml"
    suite.write_text('name = "s"\nseeds = [0]\nmethods = ["t1", "q7"]\n[run]\nclients = 2\nrounds = 1\n'
                     '[model]\nname = "toy"\n')
    code, _, err = main(capsys, "experiment", str(suite), "--out", str(tmp_path / "out"))
    assert code == 2 and "q7" in err and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()


def test_in_process_clients_beyond_the_memory_are_refused_before_any_is_built():
    import torch
    from modfl.errors import ConfigError
    from modfl.session import check_memory
    state = {"w": torch.zeros(1000, 1000)}           # 4 MB per client
    check_memory(10, state, available=10**9)
    with pytest.raises(ConfigError, match=r"10000 in-process clients need 40.0 GB"):
        check_memory(10_000, state, available=24 * 10**9)
