"""`modfl data check` / `modfl data synth` through typer's runner."""

import pytest
from typer.testing import CliRunner

pytest.importorskip("open3d")

from modfl.errors import DataError, UserError  # noqa: E402
from modfl.grasp.data_cli import app  # noqa: E402

runner = CliRunner()


@pytest.mark.slow
def test_synth_then_check_then_rerun_is_a_noop(tmp_path):
    out = tmp_path / "root"
    args = ["synth", "--out", str(out), "--scenes", "1", "--views", "1", "--seed", "3", "--preset", "ci",
            "--test-scenes", "0", "--procs", "1", "--quiet"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "synthetic root ready" in r.output
    r = runner.invoke(app, ["check", str(out), "--deep"])
    assert r.exit_code == 0, r.output
    assert "1 scenes" in r.output and "ok" in r.output
    mtime = (out / "modfl_synth.json").stat().st_mtime_ns
    r = runner.invoke(app, args)
    assert r.exit_code == 0 and (out / "modfl_synth.json").stat().st_mtime_ns == mtime


def test_check_reports_problems_as_user_error(tmp_path):
    r = runner.invoke(app, ["check", str(tmp_path)])
    assert r.exit_code != 0
    assert isinstance(r.exception, DataError) and "scenes" in str(r.exception)


def test_synth_refuses_bad_requests(tmp_path):
    (tmp_path / "junk.txt").write_text("x")
    r = runner.invoke(app, ["synth", "--out", str(tmp_path), "--preset", "ci", "--quiet"])
    assert isinstance(r.exception, DataError) and "not empty" in str(r.exception)
    r = runner.invoke(app, ["synth", "--out", str(tmp_path / "x"), "--preset", "huge"])
    assert isinstance(r.exception, UserError) and "unknown synthetic preset" in str(r.exception)
    r = runner.invoke(app, ["synth", "--out", str(tmp_path / "y"), "--scenes", "101", "--preset", "ci"])
    assert isinstance(r.exception, UserError) and "0..100" in str(r.exception)
