"""graspnet-baseline tolerance labels: the vectorised builder against a brute-force reference, files and checks."""

import numpy as np
import pytest

from modfl.grasp import layout
from modfl.grasp.rootcheck import check_root
from modfl.grasp.tolerance import MU_THRESH, POS_RATIO_THRESH, RADII, object_tolerance


@pytest.fixture(scope="module")
def ci_root(tmp_path_factory):
    from modfl.grasp.synth.generate import prepare_synthetic

    return prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)


def tolerance_reference(points, scores):
    n = len(points)
    flat = scores.reshape(n, -1)
    out = np.zeros_like(flat, dtype=np.float32)
    for i in range(n):
        d = np.linalg.norm(points - points[i], axis=1)
        for g in range(flat.shape[1]):
            if not 0 < flat[i, g] <= MU_THRESH:
                continue
            tol = 0.0
            for r in RADII:
                nb = flat[d <= r + 1e-12, g]
                if np.mean((nb > 0) & (nb <= MU_THRESH)) < POS_RATIO_THRESH:
                    break
                tol = r
            out[i, g] = tol
    return out.reshape(scores.shape)


def test_object_tolerance_matches_reference():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.03, 0.03, (25, 3)).astype(np.float32)
    scores = rng.choice([-1.0, 0.2, 0.4, 0.6, 0.9], size=(25, 3, 2, 2), p=[0.2, 0.3, 0.3, 0.1, 0.1]).astype(np.float32)
    scores[:, 0] = 0.3  # one cell positive everywhere: tolerance saturates at 5 cm
    got = object_tolerance(pts, scores)
    assert np.allclose(got, tolerance_reference(pts, scores))
    assert np.allclose(got[:, 0], 0.05)
    assert (got[(scores <= 0) | (scores > MU_THRESH)] == 0).all()
    assert got.dtype == np.float32


def test_synthetic_root_has_tolerance_in_graspnet_layout(ci_root):
    ids = sorted(int(p.stem[:3]) for p in (ci_root / "grasp_label").glob("*_labels.npz"))
    assert ids
    for oid in ids[:2]:
        tol = np.load(layout.tolerance_label_path(ci_root, oid))
        lab = np.load(layout.object_label_path(ci_root, oid))
        assert tol.shape == lab["scores"].shape and tol.dtype == np.float32
        assert np.allclose(tol, object_tolerance(lab["points"], lab["scores"]))
        assert tol.max() <= 0.05 + 1e-7


def test_data_check_reports_missing_and_malformed_tolerance(ci_root, tmp_path):
    import shutil

    root = tmp_path / "root"
    shutil.copytree(ci_root, root)
    assert check_root(root).ok
    oid = sorted(int(p.stem[:3]) for p in (root / "tolerance").glob("*.npy"))[0]
    path = layout.tolerance_label_path(root, oid)
    np.save(path, np.zeros((3, 300, 12, 4), np.float32))
    rep = check_root(root)
    assert any("tolerance" in p and "expected" in p for p in rep.problems)
    path.unlink()
    rep = check_root(root)
    assert rep.ok and any("tolerance" in w and "modfl data labels" in w for w in rep.warnings)
    from modfl.grasp.labelgen import build_tolerance_labels

    assert build_tolerance_labels(root, [s for s in range(200) if (layout.scene_dir(root, s)).is_dir()]) == 1
    assert check_root(root).ok and not any("tolerance" in w for w in check_root(root).warnings)
