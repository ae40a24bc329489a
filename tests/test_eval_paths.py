"""Paths of `modfl eval` / `modfl predict` / `modfl data check` (issue 28, item 8): output paths that cannot be
written are refused before any evaluation (a folder where a probe file cannot be created, such as /proc, passes
every permission test as root), and an input that is a file, a symlink loop or missing is called what it is, not
"folder does not exist"."""

import os

import pytest

from modfl.core.checks import check_output_file, check_writable_dir, describe_path
from modfl.errors import DataError, UserError


@pytest.fixture
def paths(tmp_path):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    os.symlink("loop", tmp_path / "loop")
    os.symlink("gone", tmp_path / "dangling")
    os.mkfifo(tmp_path / "fifo")
    return tmp_path


def test_describe_path_says_what_a_path_is(paths):
    assert describe_path(paths / "afile") == "is a file"
    assert describe_path(paths / "adir") == "is a folder"
    assert describe_path(paths / "loop") == "is a symlink loop"
    assert describe_path(paths / "dangling").startswith("is a broken symlink (to gone")
    assert describe_path(paths / "fifo") == "is a named pipe"
    assert describe_path(paths / "nothere") == "does not exist"
    assert describe_path(paths / "afile" / "x").startswith("does not exist (") and "is a file" in \
        describe_path(paths / "afile" / "x")


def test_output_checks_try_the_folder_instead_of_trusting_its_modes(paths):
    for bad, expect in ((paths / "loop" / "r.json", "loop is a symlink loop"),
                        (paths / "afile" / "r.json", "afile is a file"),
                        (paths / "fifo", "is a named pipe"),
                        (paths / "loop", "is a symlink loop"),
                        (paths / "adir", "is a directory"),
                        ("/proc/r.json", "cannot create files in /proc")):
        with pytest.raises(UserError) as exc:
            check_output_file(bad, "--json-out")
        assert expect in str(exc.value) and str(exc.value).startswith(f"--json-out {bad}:"), str(exc.value)
    with pytest.raises(UserError, match="cannot create files in /proc"):
        check_writable_dir("/proc/dump", "--save-dump")
    check_output_file(paths / "new" / "deeper" / "r.json", "--json-out")   # folders to be made are fine
    check_output_file(paths / "dangling", "--json-out")                    # replaced by the write
    assert not any(p.name.startswith(".modfl-probe-") for p in paths.rglob("*"))  # the probe leaves nothing


def test_eval_json_out_on_proc_fails_before_evaluating(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from modfl.grasp.eval import cli

    monkeypatch.setattr(cli, "run_checkpoint_eval", lambda *a, **k: pytest.fail("evaluated before checking outputs"))
    monkeypatch.setattr(cli, "run_dump_eval", lambda *a, **k: pytest.fail("evaluated before checking outputs"))
    r = CliRunner().invoke(cli.app, [str(tmp_path), "--json-out", "/proc/x.json"])
    assert isinstance(r.exception, UserError) and "--json-out /proc/x.json" in str(r.exception)
    r = CliRunner().invoke(cli.app, ["--dump", str(tmp_path), "--root", str(tmp_path), "--json-out", "/proc/x.json"])
    assert isinstance(r.exception, UserError) and "/proc" in str(r.exception)
    (tmp_path / "afile").write_text("")
    r = CliRunner().invoke(cli.app, [str(tmp_path), "--save-dump", str(tmp_path / "afile" / "dump")])
    assert isinstance(r.exception, UserError) and "--save-dump" in str(r.exception) and "is a file" in str(r.exception)


def test_inputs_that_are_not_folders_are_called_what_they_are(paths):
    from modfl.grasp.eval.checkpoint import resolve_checkpoint
    from modfl.grasp.eval.dump import evaluate_dump
    from modfl.grasp.observation import read_depth
    from modfl.grasp.rootcheck import check_root

    assert check_root(paths / "afile").problems == [f"{paths / 'afile'}: is a file, not a folder"]
    assert check_root(paths / "loop").problems == [f"{paths / 'loop'}: is a symlink loop, not a folder"]
    assert check_root(paths / "nothere").problems == [f"{paths / 'nothere'}: does not exist"]
    with pytest.raises(DataError, match="is a file, not a folder"):
        evaluate_dump(paths / "afile", paths, "all")
    with pytest.raises(DataError, match="is a symlink loop, not a folder"):
        evaluate_dump(paths / "adir", paths / "loop", "all")
    with pytest.raises(UserError, match="is a symlink loop; pass a run directory"):
        resolve_checkpoint(paths / "loop")
    with pytest.raises(UserError, match="no such run directory"):
        resolve_checkpoint(paths / "nothere")
    (paths / "depth.png").mkdir()
    with pytest.raises(UserError, match="is a folder, not a depth-image file"):
        read_depth(paths / "depth.png")


def test_data_check_names_a_file_root(paths, modfl_bin):
    import subprocess

    r = subprocess.run([modfl_bin, "data", "check", str(paths / "afile")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "is a file, not a folder" in r.stderr and "does not exist" not in r.stderr + r.stdout
