"""Synthetic shelves: train scene s draws its objects only from shelf s % G of the seen objects, so scenes differ in
their objects (robots with their own objects); roots generated before the field keep their keys."""

import dataclasses
import hashlib
import json

import numpy as np
import pytest

from modfl.errors import UserError
from modfl.grasp.synth.generate import GENERATOR_VERSION, SynthParams, preset_params


def test_presets_without_shelves_keep_their_cache_key():
    for name in ("ci", "default", "benchmark"):
        p = preset_params(name)
        old = {k: v for k, v in dataclasses.asdict(p).items() if k != "shelves"}    # the fields before shelves
        blob = json.dumps({"v": GENERATOR_VERSION, **old}, sort_keys=True)
        assert p.key() == hashlib.sha256(blob.encode()).hexdigest()[:12]
        assert "shelves" not in p.recorded()
    assert preset_params("regime").recorded()["shelves"] == 4
    assert preset_params("default", shelves=3).key() != preset_params("default").key()


def test_bad_shelves_are_refused():
    with pytest.raises(UserError, match="shelves = 19"):
        preset_params("default", shelves=19)          # 18 seen objects
    with pytest.raises(UserError, match="shelves = -1"):
        SynthParams(shelves=-1).validate()


def test_train_scenes_draw_from_their_shelf_only():
    pytest.importorskip("open3d")
    from modfl.grasp.synth.generate import _scene_objects
    p = preset_params("regime")
    for s in range(12):
        objs = _scene_objects(p, "train", np.random.default_rng([p.seed, 17, s]), s)
        assert objs and all(o % 4 == s % 4 and o < p.n_seen for o in objs)
    seen = _scene_objects(p, "test_seen", np.random.default_rng([p.seed, 17, 100]), 100)
    assert all(o < p.n_seen for o in seen)


@pytest.mark.slow
def test_a_shelved_root_on_disk(tmp_path):
    pytest.importorskip("open3d")
    from modfl.grasp import layout
    from modfl.grasp.partition import read_scene_objects
    from modfl.grasp.synth.generate import prepare_synthetic
    root = prepare_synthetic(tmp_path, "ci", procs=1, progress=False, shelves=2, train_scenes=4, test_scenes=1)
    objs = read_scene_objects(root, [0, 1, 2, 3])
    assert all(o % 2 == s % 2 for s, os_ in objs.items() for o in os_)
    assert json.loads((root / layout.MANIFEST_NAME).read_text())["params"]["shelves"] == 2
