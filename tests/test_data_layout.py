"""One table of GraspNet's splits and cameras (modfl.grasp.layout): every other module derives its choices from it."""

import re
from pathlib import Path

from modfl.grasp import layout

GRASP = Path(__file__).resolve().parents[1] / "modfl" / "grasp"


def test_eval_splits_are_the_test_ranges():
    assert layout.EVAL_SPLITS == ("seen", "similar", "novel")
    for name, ids in layout.EVAL_SPLIT_RANGES.items():
        assert ids == layout.split_range(name) == layout.SPLIT_RANGES[f"test_{name}"]
        assert layout.eval_split_of(ids.start) == layout.eval_split_of(ids.stop - 1) == name
    assert layout.eval_split_of(0) is None and layout.eval_split_of(190) is None
    assert layout.eval_split_ranges_text() == "seen 100-129, similar 130-159, novel 160-189"


def test_consumers_take_their_choices_from_the_table():
    from modfl.grasp.eval.cli import Camera, Split
    from modfl.grasp.synth.generate import preset_params
    from modfl.grasp.task import PLUGIN, GPDTask

    assert [s.value for s in Split] == [*layout.EVAL_SPLITS, "all"]
    assert tuple(c.value for c in Camera) == layout.CAMERAS
    assert GPDTask.splits == layout.EVAL_SPLITS
    camera = next(p for p in PLUGIN.params if p.name == "camera")
    assert tuple(camera.choices) == layout.CAMERAS and camera.default == layout.DEFAULT_CAMERA
    for split, ids in preset_params("default").scene_ids().items():
        assert ids and all(s in layout.SPLIT_RANGES[split] for s in ids)


def test_no_second_copy_of_the_table_in_the_grasp_code():
    literal = re.compile(r"range\(1[036]0\b|\(\s*['\"]kinect['\"]\s*,\s*['\"]realsense['\"]\s*\)|"
                         r"['\"]seen['\"]\s*,\s*['\"]similar['\"]\s*,\s*['\"]novel['\"]")
    hits = [f"{p.relative_to(GRASP)}:{i}" for p in sorted(GRASP.rglob("*.py")) if p.name != "layout.py"
            for i, line in enumerate(p.read_text().splitlines(), 1) if literal.search(line)]
    assert hits == []
