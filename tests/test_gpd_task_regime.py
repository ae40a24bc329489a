"""The GPD task's regime knobs: `partition = "objects"` with `alpha`, and the synthetic benchmark's views and train
scenes per run (more local steps per epoch), each recorded in the run's data description."""

import pytest

pytest.importorskip("torch")
pytest.importorskip("open3d")

from modfl.core import plugins  # noqa: E402
from modfl.errors import ConfigError  # noqa: E402


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic
    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


def _task(n=2, **knobs):
    return plugins.load("tasks", "gpd").factory(n, 0, **knobs)


def test_objects_partition_on_a_root_records_alpha(root):
    task = _task(3, data_root=str(root), partition="objects", alpha=0.3)
    flat = sorted(s for c in range(3) for s in task.client_scenes[c])
    assert flat == [0, 1, 2]
    desc = task.describe()
    assert desc["partition"] == "objects" and desc["alpha"] == 0.3
    assert "alpha" not in _task(3, data_root=str(root)).describe()          # iid runs describe as before


@pytest.mark.parametrize("alpha", [0.0, -0.5])
def test_alpha_not_above_zero_is_refused_in_one_line_before_any_data(alpha, tmp_path, monkeypatch):
    monkeypatch.setenv("MODFL_CACHE", str(tmp_path / "cache"))
    spec = plugins.load("tasks", "gpd")
    with pytest.raises(ConfigError, match="must be > 0") as e:
        spec.precheck(partition="objects", alpha=alpha)
    assert "\n" not in str(e.value) and "--partition iid" in str(e.value)
    with pytest.raises(ConfigError, match="must be > 0"):
        _task(2, partition="objects", alpha=alpha, synth_preset="ci")
    assert not (tmp_path / "cache").exists()                                # refused before generating anything
    spec.precheck(partition="iid", alpha=alpha)                             # alpha means nothing to iid


@pytest.mark.slow
def test_synth_views_and_scenes_render_a_bigger_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MODFL_CACHE", str(tmp_path / "cache"))
    task = _task(2, synth_preset="ci", synth_views=3, synth_scenes=4, scenes_per_client=2)
    assert [len(task.client_dataset(c)) for c in range(2)] == [2 * 3, 2 * 3]   # 2 scenes x 3 views each
    desc = task.describe()
    assert desc["synthetic"] == "ci" and desc["views"] == 3 and desc["train_scenes"] == 4
