"""``modfl predict CHECKPOINT``: ranked grasps of a trained model for one depth image or point cloud.

``command`` is a single typer command (``modfl.cli`` mounts it as ``predict``); ``app`` wraps it for direct use.
Inputs are read and checked before the model is loaded, so a bad file fails in a second with one line.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from modfl.core.plugins import CommandSpec

from modfl.errors import UserError

app = typer.Typer(help="Grasps of a trained model for a depth image or a point cloud.", add_completion=False,
                  pretty_exceptions_enable=False)


def grasp_table(pred, rows: int, title: str):
    from rich.table import Table

    t = Table(title=title)
    for col in ("rank", "score", "width mm", "depth mm", "x m", "y m", "z m", "approach"):
        t.add_column(col, justify="right" if col != "approach" else "left")
    for i, g in enumerate(pred.grasps[:rows]):
        a = g[4:13].reshape(3, 3)[:, 0]
        t.add_row(str(i + 1), f"{g[0]:.3f}", f"{1000 * g[1]:.1f}", f"{1000 * g[3]:.0f}", f"{g[13]:+.3f}",
                  f"{g[14]:+.3f}", f"{g[15]:+.3f}", f"{a[0]:+.2f} {a[1]:+.2f} {a[2]:+.2f}")
    return t


def parse_seed(text: str):
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise UserError(f"--seed {text!r}: pass an integer or comma-separated integers (e.g. 0,0,130,0)") from None
    if not values or min(values) < 0:
        raise UserError(f"--seed {text!r}: pass non-negative integers")
    return values[0] if len(values) == 1 else values


def read_observation(cloud: Optional[Path], depth: Optional[Path], intrinsics: Optional[str], depth_scale: float,
                     mask: Optional[Path]):
    from modfl.grasp.observation import Observation, parse_intrinsics, read_cloud, read_depth, read_mask

    if (cloud is None) == (depth is None):
        raise UserError("give exactly one input: --cloud FILE (.ply, .pcd, .npy) or --depth FILE.png --intrinsics K")
    if cloud is not None:
        if intrinsics is not None or mask is not None:
            raise UserError("--intrinsics and --mask go with --depth; a --cloud is already in the camera frame")
        return Observation.from_cloud(read_cloud(cloud), str(cloud))
    if intrinsics is None:
        raise UserError("--depth needs --intrinsics K.npy (3x3) or fx,fy,cx,cy")
    K = parse_intrinsics(intrinsics)
    d = read_depth(depth)
    m = read_mask(mask) if mask is not None else None
    return Observation.from_depth(d, K, m, depth_scale, str(depth))


def command(
    checkpoint: Path = typer.Argument(..., help="run directory, or final.safetensors / checkpoints/round_NNNN.safetensors inside one"),
    cloud: Optional[Path] = typer.Option(None, "--cloud", help="camera-frame point cloud: .ply, .pcd or .npy (N,3), metres"),
    depth: Optional[Path] = typer.Option(None, "--depth", help="depth image: 16-bit PNG (or .npy), with --intrinsics"),
    intrinsics: Optional[str] = typer.Option(None, "--intrinsics", help="K.npy (3x3) or fx,fy,cx,cy (pixels)"),
    depth_scale: float = typer.Option(1000.0, "--depth-scale", help="raw depth units per metre (1000: millimetres)"),
    mask: Optional[Path] = typer.Option(None, "--mask", help="workspace mask PNG/.npy of the depth's size; nonzero = keep"),
    top_k: int = typer.Option(50, "--top-k", help="grasps returned, best first (0: all)"),
    collision_thresh: float = typer.Option(0.01, "--collision-thresh", help="model-free collision filter threshold (0: off; graspnet-baseline 0.01)"),
    collision_voxel: float = typer.Option(0.01, "--collision-voxel", help="voxel size (m) of the cloud the filter checks"),
    approach_dist: float = typer.Option(0.05, "--approach-dist", help="approach path (m) behind the gripper checked for collisions"),
    nms: bool = typer.Option(True, "--nms/--no-nms", help="grasp NMS (3 cm, 30 degrees)"),
    seed: str = typer.Option("0", "--seed", help="point-sampling seed: an int, or ints like 0,0,S,A (modfl eval's sample of scene S frame A)"),
    device: str = typer.Option("cpu", "--device", help="torch device (cpu, cuda, cuda:1)"),
    out: Optional[Path] = typer.Option(None, "--out", help="write the grasps as graspnetAPI's (K,17) float32 .npy"),
    png: Optional[Path] = typer.Option(None, "--png", help="write a picture of the cloud with gripper outlines"),
    rows: int = typer.Option(10, "--rows", help="table rows shown"),
    json_flag: bool = typer.Option(False, "--json", help="print the grasps and counts as JSON on stdout (the table goes to stderr)"),
    quiet: bool = typer.Option(False, "--quiet", help="no table"),
) -> None:
    """Ranked 6-DoF grasps (camera frame) of a trained model for a depth image or a point cloud."""
    from modfl.grasp.inference import GraspPredictor, PredictOptions

    check_outputs(out, png)
    options = PredictOptions(top_k=top_k, nms=nms, collision_thresh=collision_thresh, collision_voxel=collision_voxel,
                             approach_dist=approach_dist).validate()
    sampling_seed = parse_seed(seed)
    obs = read_observation(cloud, depth, intrinsics, depth_scale, mask)
    predictor = GraspPredictor.from_checkpoint(checkpoint, device, options)
    pred = predictor.predict(obs, sampling_seed)

    _write_outputs(out, png, obs, pred, predictor)
    _show(pred, predictor, options, sampling_seed, rows, quiet, json_flag, out, png)


def check_outputs(out: Optional[Path], png: Optional[Path]) -> None:
    """Every output path is refused before anything is read or predicted if it cannot be written (a read-only or
    virtual file system, a directory, a file where a folder should be, a symlink loop)."""
    from modfl.core.checks import check_output_file

    if out is not None and out.suffix != ".npy":
        raise UserError(f"--out {out}: grasps are written as .npy (graspnetAPI's format); use a .npy name")
    if png is not None and png.suffix.lower() != ".png":
        raise UserError(f"--png {png}: use a .png name")
    for path, flag in ((out, "--out"), (png, "--png")):
        if path is not None:
            check_output_file(path, flag)


def _write_outputs(out: Optional[Path], png: Optional[Path], obs, pred, predictor) -> None:
    if out is not None:
        from modfl.grasp.fileio import save_npy

        save_npy(out, pred.grasps)
    if png is not None:
        from modfl.grasp.render import render_grasps

        render_grasps(png, obs.points, pred.grasps, obs.intrinsics,
                      title=f"{predictor.info.get('model')} {predictor.info.get('preset')}: {len(pred)} grasps")


def _show(pred, predictor, options, sampling_seed, rows: int, quiet: bool, json_flag: bool, out: Optional[Path],
          png: Optional[Path]) -> None:
    """The table and counts (on stderr with --json), and the JSON report on stdout."""
    from rich.console import Console
    from rich.markup import escape

    c, t = pred.counts, pred.timings
    if pred.reason:  # an empty frame: one line, even with --quiet (the JSON carries the same reason)
        written = [f"an empty (0, 17) {out}"] * (out is not None) + [f"{png}"] * (png is not None)
        Console(stderr=True).print(escape(f"0 grasps: {pred.source}: {pred.reason}"
                                          + (f"; wrote {' and '.join(written)}" if written else "")),
                                   soft_wrap=True, highlight=False)
    console = Console(quiet=quiet or bool(pred.reason), stderr=json_flag)
    console.print(grasp_table(pred, rows, f"best grasps ({len(pred)} returned, camera frame)"))
    console.print(escape(
        f"{c['observed']} points observed, {c['sampled']} sampled; {c['raw']} grasps, {c['after_collision']} after "
        f"collision filtering, {c['after_nms']} after NMS; pre {1000 * t['pre_s']:.0f} ms, network "
        f"{1000 * t['net_s']:.0f} ms, post {1000 * t['post_s']:.0f} ms; {predictor.info.get('checkpoint')}"),
        soft_wrap=True, highlight=False)
    if json_flag:
        report = {**predictor.info, "options": {k: getattr(options, k) for k in options.__dataclass_fields__},
                  "seed": sampling_seed, **pred.to_dict()}
        if out is not None:
            report["out"] = str(out)
        if png is not None:
            report["png"] = str(png)
        print(json.dumps(report, indent=2))


app.command(name="predict")(command)


PLUGIN = CommandSpec(name="predict", description="Grasps of a trained model for a depth image or cloud",
                     command=command)
