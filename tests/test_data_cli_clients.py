"""`modfl data clients`: each client's objects under a partition, printed and plotted."""

import pytest
from typer.testing import CliRunner

pytest.importorskip("open3d")

from modfl.errors import UserError  # noqa: E402
from modfl.grasp.data_cli import app  # noqa: E402

runner = CliRunner()


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic
    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


@pytest.mark.parametrize("partition", ["iid", "objects", "family"])
def test_clients_prints_each_clients_objects_and_writes_the_plot(root, tmp_path, partition):
    png = tmp_path / "h.png"
    r = runner.invoke(app, ["clients", str(root), "--clients", "3", "--partition", partition, "--alpha", "0.3",
                            "--png", str(png)])
    assert r.exit_code == 0, r.output
    assert [ln.split(":")[0] for ln in r.output.splitlines() if ln.startswith("client")] == \
        ["client 0", "client 1", "client 2"]
    assert "object skew" in r.output and png.is_file() and png.read_bytes()[:4] == b"\x89PNG"


def test_clients_refuses_bad_alpha_and_unknown_partition_in_one_line(root, tmp_path):
    r = runner.invoke(app, ["clients", str(root), "--clients", "3", "--partition", "objects", "--alpha", "0", "--png",
                            str(tmp_path / "h.png")])
    assert isinstance(r.exception, UserError) and "must be > 0" in str(r.exception)
    r = runner.invoke(app, ["clients", str(root), "--clients", "3", "--partition", "dirichlet", "--png", str(tmp_path / "h.png")])
    assert isinstance(r.exception, UserError) and "iid, family, objects" in str(r.exception)
    assert not (tmp_path / "h.png").exists()
