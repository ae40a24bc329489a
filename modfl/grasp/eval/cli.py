"""``modfl eval --dump DUMP --root ROOT``: score a graspnetAPI-style dump and print/write the AP table.

Mount with ``app.add_typer(eval_cli.app, name="eval")``: the options live on the sub-app's callback, so
``modfl eval --dump …`` works without a sub-command name.
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(help="Score grasps with GraspNet AP (graspnetAPI's procedure).", no_args_is_help=False)


class Split(str, Enum):
    seen = "seen"
    similar = "similar"
    novel = "novel"
    all = "all"


class Camera(str, Enum):
    kinect = "kinect"
    realsense = "realsense"


class Table(str, Enum):
    points = "points"
    plane = "plane"
    none = "none"


def report_table(report: dict):
    """A rich Table of a report dict (EvalReport.to_dict())."""
    from rich.table import Table as RichTable

    t = RichTable(
        title=f"GraspNet AP ({report['camera']}, split {report['split']}, top-{report['top_k']}, table {report['table']}; percent)"
    )
    for col in ("group", "scenes", "frames", "AP", "AP0.8", "AP0.4"):
        t.add_column(col, justify="left" if col == "group" else "right")
    for name, g in report["groups"].items():
        if g["frames"] == 0:
            continue
        t.add_row(name, str(g["scenes"]), str(g["frames"]), f"{g['ap']:.2f}", f"{g['ap_0.8']:.2f}", f"{g['ap_0.4']:.2f}")
    return t


def run_dump_eval(dump: Path, root: Path, split: str, camera: str, top_k: int, table: str, json_out: Optional[Path], quiet: bool) -> dict:
    """Library entry for the CLI (and for the lead's CHECKPOINT form): evaluate, print, write JSON."""
    from rich.console import Console

    from modfl.grasp.eval.dump import evaluate_dump

    console = Console(stderr=True, quiet=quiet)
    with console.status("evaluating…") as status:

        def progress(scene_id, ann_id, res):
            status.update(f"scene {scene_id:04d} frame {ann_id:04d}: AP {res.ap:.1f}")

        report = evaluate_dump(dump, root, split, camera, top_k, table, on_frame=progress).to_dict()
    Console(quiet=quiet).print(report_table(report))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report, indent=2) + "\n")
    return report


@app.callback(invoke_without_command=True)
def eval_dump(
    dump: Path = typer.Option(..., "--dump", help="dump folder: scene_%04d/<camera>/%04d.npy, (N,17) grasps each"),
    root: Path = typer.Option(..., "--root", help="GraspNet-format dataset root (models/, scenes/)"),
    split: Split = typer.Option(Split.all, "--split", help="test split to score"),
    camera: Camera = typer.Option(Camera.kinect, "--camera"),
    top_k: int = typer.Option(50, "--top-k", min=1, help="grasps ranked per frame (GraspNet 50; the paper also reports 10)"),
    table: Table = typer.Option(Table.points, "--table", help="table model for collisions: graspnetAPI's point grid, an exact plane, or none"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="write the full report (per scene, per group, AP per μ) as JSON"),
    quiet: bool = typer.Option(False, "--quiet", help="no table on stdout"),
) -> None:
    """Score a graspnetAPI dump on the scenes of SPLIT that ROOT holds; AP in percent."""
    run_dump_eval(dump, root, split.value, camera.value, top_k, table.value, json_out, quiet)
