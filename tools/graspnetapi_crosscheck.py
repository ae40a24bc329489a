"""Cross-check modfl's GraspNet AP against graspnetAPI 1.2.11's ``eval_scene`` on the same root and dumps.

graspnetAPI does not install on Python 3.11 as published; put it in its own virtualenv OUTSIDE the project:

    python3 -m venv /work/gapi-venv
    /work/gapi-venv/bin/pip install --no-deps graspnetapi==1.2.11
    /work/gapi-venv/bin/pip install numpy scipy transforms3d trimesh tqdm Pillow opencv-python-headless \
        matplotlib scikit-image autolab_core cvxopt scikit-learn ipython grasp_nms open3d-cpu==0.20.0

Then, with the project's venv (the root needs textured.obj + textured.sdf per object, as the synthetic
generator writes):

    .venv/bin/python tools/graspnetapi_crosscheck.py --root ROOT --scenes 100,130,160 --out /tmp/xcheck

For each prediction set (ground-truth grasps from the labels, the same perturbed 5 mm / 10°, random
poses; see ``modfl.grasp.eval.sanity``) it writes a dump, scores it with modfl (project venv; each
contact backend of ``--contacts``, on the same root graspnetAPI reads) and with graspnetAPI (a
subprocess in the other venv), and prints per-scene AP / AP_0.8 / AP_0.4 side by side.

Two shims are applied to graspnetAPI inside that subprocess, nothing else:
* ``np.int = int`` (and ``np.float``) before importing it: its Dex-Net SDF code uses aliases numpy removed;
* ``eval_scene`` loops over ``range(256)`` frames; synthetic roots have fewer, so ``range`` inside
  ``graspnetAPI.graspnet_eval`` is redirected to the frames the scene has (0..F-1). Its own code then
  runs unchanged on those frames.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

GAPI_SCRIPT = r"""
import builtins, json, sys, time
import numpy as np
np.int = int
np.float = float
import graspnetAPI.graspnet_eval as ge
root, dump, camera, top_k = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
scenes = json.loads(sys.argv[5])
ev = ge.GraspNetEval(root, camera, split="custom")
out = {}
for scene_id, n_frames in scenes:
    ge.range = lambda n, *rest, _f=n_frames: builtins.range(_f) if (n == 256 and not rest) else builtins.range(n, *rest)
    t0 = time.time()
    acc = np.asarray(ev.eval_scene(scene_id, dump, TOP_K=top_k, return_list=False))
    out[str(scene_id)] = {"acc": acc.tolist(), "seconds": time.time() - t0}
print("@@JSON@@" + json.dumps(out))
"""


def summarize(acc: np.ndarray) -> dict:
    per_mu = 100.0 * acc.reshape(-1, acc.shape[-1]).mean(axis=0)
    return {"ap": float(per_mu.mean()), "ap_0.8": float(per_mu[3]), "ap_0.4": float(per_mu[1])}


def jittered_root(root: Path, out: Path, sigma: float, seed: int) -> Path:
    """A view of ``root`` whose textured.sdf values carry N(0, sigma²) noise (everything else symlinked).

    Dex-Net rejects a contact whose three SDF samples are exactly linear, which happens on the planar
    faces of an exact (synthetic) SDF; a sub-micron jitter avoids that without moving the surface.
    """
    dst = out / f"root_sdf_jitter_{sigma:g}"
    if dst.exists():
        return dst
    dst.mkdir(parents=True)
    for entry in root.iterdir():
        if entry.name != "models":
            (dst / entry.name).symlink_to(entry.resolve())
    rng = np.random.default_rng(seed)
    for mdir in sorted((root / "models").iterdir()):
        (dst / "models" / mdir.name).mkdir(parents=True)
        for f in mdir.iterdir():
            if f.name != "textured.sdf":
                (dst / "models" / mdir.name / f.name).symlink_to(f.resolve())
        lines = (mdir / "textured.sdf").read_text().split("\n", 3)
        vals = np.array(lines[3].split(), dtype=np.float64)
        vals += rng.normal(scale=sigma, size=vals.shape)
        body = "\n".join(f"{v:.9f}" for v in vals)
        (dst / "models" / mdir.name / "textured.sdf").write_text("\n".join(lines[:3]) + "\n" + body + "\n")
    return dst


def write_dumps(root: Path, scenes: list[int], camera: str, n: int, out: Path, seed: int) -> dict[str, Path]:
    from modfl.grasp.eval.sanity import ground_truth_grasps, perturb_grasps, random_grasps
    from modfl.grasp.eval.scene import SceneLoader

    loader = SceneLoader(root, camera)
    rng = np.random.default_rng(seed)
    dirs = {name: out / f"dump_{name}" for name in ("gt", "perturbed", "random")}
    for scene_id in scenes:
        for ann in loader.frame_ids(scene_id):
            gt = ground_truth_grasps(root, scene_id, ann, loader)
            gt = gt[rng.permutation(len(gt))[:n]]
            sets = {"gt": gt, "perturbed": perturb_grasps(gt, rng), "random": random_grasps(loader.frame(scene_id, ann), n, rng)}
            for name, arr in sets.items():
                # GT scores 1.1 − μ tie heavily; the two evaluators break ties in different orders
                # (stable vs reversed argsort), so tiny distinct offsets make the ranking unambiguous.
                arr = arr.copy()
                arr[:, 0] += 1e-4 * rng.random(len(arr))
                p = dirs[name] / f"scene_{scene_id:04d}" / camera / f"{ann:04d}.npy"
                p.parent.mkdir(parents=True, exist_ok=True)
                np.save(p, arr.astype(np.float64))
    return dirs


def main() -> None:
    ap = argparse.ArgumentParser(description="modfl vs graspnetAPI 1.2.11 eval_scene")
    ap.add_argument("--root", type=Path, required=True)
    ap.add_argument("--scenes", default="100,130,160")
    ap.add_argument("--camera", default="kinect")
    ap.add_argument("--n", type=int, default=200, help="grasps per frame in each dump")
    ap.add_argument("--top-k", type=int, default=50)
    ap.add_argument("--sets", default="gt,perturbed,random")
    ap.add_argument("--gapi-python", default="/work/gapi-venv/bin/python")
    ap.add_argument("--out", type=Path, default=Path("/tmp/modfl_gapi_crosscheck"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sdf-jitter", type=float, default=0.0,
                    help="metres of noise added to textured.sdf (a jittered copy of the root both evaluators read; 0: as is)")
    ap.add_argument("--contacts", default="sdf,mesh", help="modfl contact backends to compare")
    args = ap.parse_args()

    from modfl.grasp.eval.dump import evaluate_scene
    from modfl.grasp.eval.scene import SceneLoader

    scenes = [int(s) for s in args.scenes.split(",")]
    dirs = write_dumps(args.root, scenes, args.camera, args.n, args.out, args.seed)
    gapi_root = jittered_root(args.root, args.out, args.sdf_jitter, args.seed) if args.sdf_jitter > 0 else args.root
    loader = SceneLoader(gapi_root, args.camera)
    backends = args.contacts.split(",")
    frames = {s: len(loader.frame_ids(s)) for s in scenes}
    rows, report = [], {}
    for name in args.sets.split(","):
        ours, t_ours = {}, {}
        for mode in backends:
            t0 = time.perf_counter()
            ours[mode] = {s: evaluate_scene(loader, dirs[name], s, args.top_k, contacts=mode) for s in scenes}
            t_ours[mode] = time.perf_counter() - t0
        proc = subprocess.run(
            [args.gapi_python, "-c", GAPI_SCRIPT, str(gapi_root), str(dirs[name]), args.camera, str(args.top_k),
             json.dumps([[s, frames[s]] for s in scenes])],
            capture_output=True, text=True,
        )
        # graspnetAPI prints its per-frame lines without newlines, so find the marker anywhere
        marker = proc.stdout.rfind("@@JSON@@")
        if proc.returncode != 0 or marker < 0:
            sys.exit(f"graspnetAPI run failed for {name}:\n{proc.stderr[-4000:]}")
        theirs = json.loads(proc.stdout[marker + len("@@JSON@@"):].splitlines()[0])
        t_theirs = sum(v["seconds"] for v in theirs.values())
        report[name] = {"modfl_seconds": t_ours, "graspnetapi_seconds": t_theirs, "scenes": {}}
        for s in scenes:
            b = summarize(np.asarray(theirs[str(s)]["acc"]))
            entry = {"graspnetapi": b, "frames": frames[s]}
            for mode in backends:
                a = summarize(ours[mode][s].precision)
                entry[f"modfl_{mode}"] = a
                rows.append((name, mode, s, frames[s], a, b))
            report[name]["scenes"][s] = entry
        times = ", ".join(f"modfl/{m} {t:.1f} s" for m, t in t_ours.items())
        print(f"[{name}] {times}, graspnetAPI {t_theirs:.1f} s", flush=True)
    print(f"{'set':10} {'contacts':8} {'scene':>5} {'frames':>6} | {'AP':>13} {'AP0.8':>13} {'AP0.4':>13} | max|Δ|")
    worst = {m: 0.0 for m in backends}
    for name, mode, s, f, a, b in rows:
        d = max(abs(a[k] - b[k]) for k in a)
        worst[mode] = max(worst[mode], d)
        cells = " ".join(f"{a[k]:6.2f}/{b[k]:6.2f}" for k in ("ap", "ap_0.8", "ap_0.4"))
        print(f"{name:10} {mode:8} {s:5d} {f:6d} | {cells} | {d:5.2f}")
    for mode, w in worst.items():
        print(f"(modfl {mode}/graspnetAPI) worst |ΔAP| over scenes and metrics: {w:.2f}")
    report["worst_abs_delta"] = worst
    (args.out / "crosscheck.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
