"""Federated partitioning of train scenes: n clients x k disjoint scenes, IID, non-IID by object family, or non-IID
by object with a Dirichlet concentration.

Pure functions returning scene-id lists; the caller records the result in the run config. The paper's
setting is 20 clients x 5 scenes out of GraspNet's 100 train scenes.

Non-IID ("family") mode: every scene gets a family-mix vector (the share of its objects of each kind);
scenes are ordered by dominant kind (ties by that kind's share, then id) and dealt out in consecutive
blocks of k, so each client sees mostly one kind of object, as in the paper's heterogeneous-client setup.

Non-IID ("objects") mode, robots with their own objects: p0 is the pooled object frequency over the train scenes
(K objects). Each client c draws an object preference q_c ~ Dirichlet(alpha * K * p0) (alpha per object on average;
Dirichlet(alpha, ..., alpha) when every object is equally common), so E[q_c] = p0. A scene's affinity for a client is
the likelihood ratio of its object list under the client's preference against the pool,
a_cs = prod_o (q_co / p0_o) ** n_so (n_so: how often scene s lists object o). The clients then draft scenes in a snake order (0..n-1, n-1..0, ...), k each; each pick
is a weighted draw without replacement among the scenes left (Efraimidis-Spirakis keys u^(1/a_cs)) whose uniforms u
come from the IID split's seeded permutation, rotated per client so that its own IID block ranks first. As
alpha -> inf, q_c -> p0 and every a_cs -> 1, the keys order like u and each client drafts exactly its IID block:
alpha = inf is today's IID split exactly, and so is any alpha large enough that no key pair swaps (the tests check
1e13). Small alpha makes each client draw mostly scenes holding its preferred objects; because picks are weighted
draws, not a maximisation, alpha stays the knob of how concentrated clients are even when the root holds many more
scenes than the clients use.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from modfl.errors import ConfigError, DataError
from modfl.grasp import layout

MODES = ("iid", "family", "objects")


def partition_scenes(
    scene_ids: Sequence[int],
    n_clients: int,
    scenes_per_client: int,
    mode: str = "iid",
    seed: int = 0,
    family_mix: Mapping[int, Mapping[str, float]] | None = None,
    alpha: float | None = None,
    scene_objects: Mapping[int, Sequence[int]] | None = None,
) -> list[list[int]]:
    """Disjoint scene lists, one per client (each sorted). Unused scenes are left out.

    family_mix: scene id -> {family: share}; required for mode "family" (see `scene_family_mix`).
    alpha, scene_objects: the Dirichlet concentration (> 0; math.inf is the IID split) and scene id -> its object
    ids; required for mode "objects" (see `read_scene_objects`).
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
    if mode not in MODES:
        raise ConfigError(f"unknown partition mode {mode!r}; use one of {', '.join(MODES)}")
    rng = np.random.default_rng([seed, 31])
    if mode == "family":
        return _family_blocks(ids, n_clients, scenes_per_client, rng, family_mix)
    perm = rng.permutation(len(ids))
    order = [ids[i] for i in perm[:need]]
    blocks = [sorted(order[c * scenes_per_client:(c + 1) * scenes_per_client]) for c in range(n_clients)]
    if mode == "iid":
        return blocks
    check_alpha(alpha)
    if scene_objects is None:
        raise ConfigError("partitioning by objects needs each scene's object ids (read_scene_objects(root))")
    if math.isinf(alpha):
        return blocks
    return _object_blocks(ids, perm, n_clients, scenes_per_client, float(alpha), scene_objects, rng)


def check_alpha(alpha: float | None, flag: str = "alpha") -> None:
    """alpha must be a number > 0 (inf allowed): one line naming the fix otherwise."""
    if alpha is None or isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or math.isnan(alpha) \
            or alpha <= 0:
        raise ConfigError(f"{flag} = {alpha!r}: the Dirichlet concentration must be > 0 (e.g. 0.3 for robots with "
                          "mostly their own objects, larger for more alike ones); for the IID split use --partition iid")


def _family_blocks(ids: list[int], n_clients: int, k: int, rng: np.random.Generator,
                   family_mix: Mapping[int, Mapping[str, float]] | None) -> list[list[int]]:
    """Mode "family" (module docstring)."""
    need = n_clients * k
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
    blocks = [sorted(order[c * k:(c + 1) * k]) for c in range(n_clients)]
    # shuffle which client gets which block so client 0 is not always the first family
    perm = rng.permutation(n_clients)
    return [blocks[i] for i in perm]


def object_matrix(ids: Sequence[int], scene_objects: Mapping[int, Sequence[int]]) -> tuple[list[int], np.ndarray]:
    """(object ids, X) with X[i, j] the share of scene ids[i]'s objects that are object j (rows sum to 1)."""
    missing = [s for s in ids if not scene_objects.get(s)]
    if missing:
        raise ConfigError(f"no object ids for scenes {missing[:5]}; each scene's object_id_list.txt must list its objects")
    objs = sorted({int(o) for s in ids for o in scene_objects[s]})
    col = {o: j for j, o in enumerate(objs)}
    x = np.zeros((len(ids), len(objs)))
    for i, s in enumerate(ids):
        for o in scene_objects[s]:
            x[i, col[int(o)]] += 1.0 / len(scene_objects[s])
    return objs, x


def _object_blocks(ids: list[int], perm: np.ndarray, n: int, k: int, alpha: float,
                   scene_objects: Mapping[int, Sequence[int]], rng: np.random.Generator) -> list[list[int]]:
    """Mode "objects" (module docstring): preferences, scene weights, then a snake draft of weighted draws."""
    _, x = object_matrix(ids, scene_objects)
    p0 = x.mean(axis=0)
    # gamma draws normalised per client: Dirichlet(alpha * K * p0); the floor keeps tiny-alpha draws finite
    g = np.maximum(rng.standard_gamma(np.broadcast_to(alpha * len(p0) * p0, (n, len(p0)))), 1e-300)
    q = g / g.sum(axis=1, keepdims=True)
    counts = np.array([len(scene_objects[s]) for s in ids], dtype=float)
    log_w = (x * counts[:, None]) @ np.log(q / p0).T         # (scenes, clients): log a_cs
    big_n = len(ids)
    rank = np.empty(big_n, dtype=np.int64)
    rank[perm] = np.arange(big_n)
    # client c's uniforms: the IID ranks rotated so that its own IID block comes first (stratified, in (0, 1))
    rot = (rank[None, :] - k * np.arange(n)[:, None]) % big_n
    u = 1.0 - (rot + 0.5) / big_n
    # Efraimidis-Spirakis keys u ** (1 / a), compared as log(-log u) - log a (smaller wins; no under- or overflow)
    key = np.log(-np.log(u)) - log_w.T
    free = np.ones(big_n, dtype=bool)
    out: list[list[int]] = [[] for _ in range(n)]
    for turn in range(k):
        for c in (range(n) if turn % 2 == 0 else reversed(range(n))):     # a snake draft: no client always first
            pick = int(np.argmin(np.where(free, key[c], np.inf)))
            free[pick] = False
            out[c].append(ids[pick])
    return [sorted(b) for b in out]


def object_histograms(clients: Sequence[Sequence[int]], scene_objects: Mapping[int, Sequence[int]],
                      objects: Sequence[int] | None = None) -> tuple[list[int], np.ndarray]:
    """(object ids, H) with H[c, j] the number of client c's scenes that hold object j."""
    objs = sorted({int(o) for sc in clients for s in sc for o in scene_objects[s]}) if objects is None else list(objects)
    col = {o: j for j, o in enumerate(objs)}
    h = np.zeros((len(clients), len(objs)), dtype=np.int64)
    for c, sc in enumerate(clients):
        for s in sc:
            for o in scene_objects[s]:
                h[c, col[int(o)]] += 1
    return objs, h


def object_skew(clients: Sequence[Sequence[int]], scene_objects: Mapping[int, Sequence[int]]) -> float:
    """Mean over clients of the total-variation distance between the client's object distribution and the pooled one
    of all assigned scenes: 0 when every client sees the objects in the same proportions, 1 - 1/n at most."""
    _, h = object_histograms(clients, scene_objects)
    pooled = h.sum(axis=0) / h.sum()
    per = h / np.maximum(h.sum(axis=1, keepdims=True), 1)
    return float(0.5 * np.abs(per - pooled).sum(axis=1).mean())


def read_scene_objects(root: str | Path, scene_ids: Sequence[int] | None = None) -> dict[int, list[int]]:
    """Scene id -> its object ids, from each scene's `object_id_list.txt` (GraspNet-1B's own file, so a downloaded
    root needs nothing else)."""
    from modfl.grasp.reader import list_scenes

    root = Path(root)
    ids = list_scenes(root) if scene_ids is None else list(scene_ids)
    out = {}
    for s in ids:
        path = layout.scene_dir(root, s) / "object_id_list.txt"
        if not path.is_file():
            raise DataError(f"{path}: missing")
        try:
            out[int(s)] = [int(t) for t in path.read_text().split()]
        except ValueError:
            raise DataError(f"{path}: malformed (expected one integer object id per line)") from None
        if not out[int(s)]:
            raise DataError(f"{path}: lists no object")
    return out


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
    out = {}
    for s, objs in read_scene_objects(root, scene_ids).items():
        unknown = [o for o in objs if o not in kinds]
        if unknown:
            raise DataError(f"{layout.scene_dir(root, s) / 'object_id_list.txt'}: objects {unknown} have no kind in {lib}")
        mix: dict[str, float] = {}
        for o in objs:
            mix[kinds[o]] = mix.get(kinds[o], 0.0) + 1.0 / len(objs)
        out[s] = mix
    return out
