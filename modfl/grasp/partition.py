"""Federated partitioning of train scenes: n clients x k disjoint scenes, IID or non-IID by object family.

Pure functions returning scene-id lists; the caller records the result in the run config. The paper's
setting is 20 clients x 5 scenes out of GraspNet's 100 train scenes.

Non-IID ("family") mode: every scene gets a family-mix vector (the share of its objects of each kind);
scenes are ordered by dominant kind (ties by that kind's share, then id) and dealt out in consecutive
blocks of k, so each client sees mostly one kind of object, as in the paper's heterogeneous-client setup.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from modfl.errors import ConfigError, DataError
from modfl.grasp import layout

MODES = ("iid", "family")


def partition_scenes(
    scene_ids: Sequence[int],
    n_clients: int,
    scenes_per_client: int,
    mode: str = "iid",
    seed: int = 0,
    family_mix: Mapping[int, Mapping[str, float]] | None = None,
) -> list[list[int]]:
    """Disjoint scene lists, one per client (each sorted). Unused scenes are left out.

    family_mix: scene id -> {family: share}; required for mode "family" (see `scene_family_mix`).
    """
    ids = sorted(int(s) for s in scene_ids)
    if len(set(ids)) != len(ids):
        raise ConfigError("scene ids for partitioning contain duplicates")
    if n_clients < 1 or scenes_per_client < 1:
        raise ConfigError(f"need n_clients >= 1 and scenes_per_client >= 1, got {n_clients} x {scenes_per_client}")
    need = n_clients * scenes_per_client
    if need > len(ids):
        raise ConfigError(f"{n_clients} clients x {scenes_per_client} scenes need {need} train scenes but only {len(ids)} exist; "
                          f"lower --clients or --scenes-per-client, or generate more scenes")
    rng = np.random.default_rng([seed, 31])
    if mode == "iid":
        order = [ids[i] for i in rng.permutation(len(ids))[:need]]
    elif mode == "family":
        if family_mix is None:
            raise ConfigError("non-IID partitioning by family needs each scene's family mix (scene_family_mix(root))")
        missing = [s for s in ids if s not in family_mix]
        if missing:
            raise ConfigError(f"no family mix for scenes {missing[:5]}")
        fams = sorted({f for s in ids for f in family_mix[s]})
        mix = np.array([[family_mix[s].get(f, 0.0) for f in fams] for s in ids])
        dom = mix.argmax(axis=1)
        share = mix.max(axis=1)
        # the random tie-break key keeps the choice of *which* scenes are left out seed-dependent
        jitter = rng.random(len(ids))
        order_idx = np.lexsort((jitter, -share, dom))
        # Spread the dropped scenes across families rather than cutting the last family off.
        if need < len(ids):
            keep = np.sort(np.linspace(0, len(ids) - 1, need).round().astype(int))
            order_idx = order_idx[keep]
        order = [ids[i] for i in order_idx]
    else:
        raise ConfigError(f"unknown partition mode {mode!r}; use one of {', '.join(MODES)}")
    blocks = [sorted(order[c * scenes_per_client:(c + 1) * scenes_per_client]) for c in range(n_clients)]
    if mode == "iid":
        return blocks
    # shuffle which client gets which block so client 0 is not always the first family
    perm = rng.permutation(n_clients)
    return [blocks[i] for i in perm]


def scene_family_mix(root: str | Path, scene_ids: Sequence[int] | None = None) -> dict[int, dict[str, float]]:
    """Scene id -> {object kind: share of the scene's objects}, from object_id_list.txt and the library file.

    Works for synthetic roots (their `modfl_objects.json` names each object's kind). For a real GraspNet
    root, write such a file (`{"objects": [{"obj_id": 0, "kind": "..."}, ...]}`) to define families.
    """
    root = Path(root)
    lib = root / layout.LIBRARY_JSON
    if not lib.is_file():
        raise DataError(f"{lib}: missing; non-IID partitioning needs object families (synthetic roots write this file)")
    try:
        kinds = {int(o["obj_id"]): str(o["kind"]) for o in json.loads(lib.read_text())["objects"]}
    except (KeyError, ValueError, TypeError) as exc:
        raise DataError(f"{lib}: malformed ({exc}); expected {{'objects': [{{'obj_id': int, 'kind': str}}, ...]}}") from None
    from modfl.grasp.reader import list_scenes

    ids = list_scenes(root) if scene_ids is None else list(scene_ids)
    out = {}
    for s in ids:
        path = layout.scene_dir(root, s) / "object_id_list.txt"
        if not path.is_file():
            raise DataError(f"{path}: missing")
        objs = [int(t) for t in path.read_text().split()]
        unknown = [o for o in objs if o not in kinds]
        if unknown:
            raise DataError(f"{path}: objects {unknown} have no kind in {lib}")
        mix: dict[str, float] = {}
        for o in objs:
            mix[kinds[o]] = mix.get(kinds[o], 0.0) + 1.0 / len(objs)
        out[s] = mix
    return out
