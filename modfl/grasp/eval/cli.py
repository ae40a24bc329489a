"""``modfl eval``: GraspNet AP of a trained model (``modfl eval CHECKPOINT``) or of a graspnetAPI dump (``--dump``).

``command`` is a single typer command (``modfl.cli`` mounts it as ``eval``); ``app`` wraps the same
function for direct use (``typer.testing.CliRunner().invoke(app, [...])``).
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from modfl.core.plugins import CommandSpec

from modfl.errors import UserError
from modfl.grasp import layout

app = typer.Typer(help="Score grasps with GraspNet AP (graspnetAPI's procedure).", no_args_is_help=False,
                  add_completion=False, pretty_exceptions_enable=False)


# choices from the one table of splits and cameras (modfl.grasp.layout)
Split = Enum("Split", {name: name for name in (*layout.EVAL_SPLITS, "all")}, type=str)
Camera = Enum("Camera", {name: name for name in layout.CAMERAS}, type=str)


class Table(str, Enum):
    points = "points"
    plane = "plane"
    none = "none"


class ContactBackend(str, Enum):
    sdf = "sdf"
    mesh = "mesh"


def report_table(report: dict):
    """A rich Table of a report dict (EvalReport.to_dict())."""
    from rich.table import Table as RichTable

    t = RichTable(title=f"GraspNet AP, percent ({report['camera']}, split {report['split']}, top-{report['top_k']})")
    for col in ("group", "scenes", "frames", "AP", "AP0.8", "AP0.4"):
        t.add_column(col, justify="left" if col == "group" else "right")
    for name, g in report["groups"].items():
        if g["frames"] == 0:
            continue
        t.add_row(name, str(g["scenes"]), str(g["frames"]), f"{g['ap']:.2f}", f"{g['ap_0.8']:.2f}", f"{g['ap_0.4']:.2f}")
    return t


def report_caption(report: dict) -> str:
    """One line saying what was scored and how (printed under the table)."""
    source = f"checkpoint {report['checkpoint']}" if report.get("checkpoint") else f"dump {report.get('dump', '?')}"
    return (
        f"scored {report['scenes_scored']} scenes, {report['frames_scored']} frames; top-{report['top_k']} grasps "
        f"per frame; table {report['table']}; contacts {report.get('contacts', 'sdf')}; {source}; root {report.get('root', '?')}"
    )


def check_writable(path: Path, flag: str = "--json-out") -> Path:
    """Refuse an output path that cannot be written, before minutes of evaluation are spent (one-line UserError):
    a directory, a path under a file or a symlink loop, a folder that refuses new files (read-only, /proc)."""
    from modfl.core.checks import check_output_file

    check_output_file(path, flag)
    return Path(path)


def _emit(report: dict, as_json: bool, json_out: Optional[Path], quiet: bool) -> dict:
    from rich.console import Console
    from rich.markup import escape

    # with --json stdout carries only the JSON (as for `modfl train --json`), so the table goes to stderr
    console = Console(quiet=quiet, stderr=as_json)
    console.print(report_table(report))
    console.print(escape(report_caption(report)), soft_wrap=True, highlight=False)
    if json_out is not None:
        from modfl.core.atomic import atomic_write_text

        atomic_write_text(json_out, json.dumps(report, indent=2) + "\n")
    if as_json:
        sys.stdout.write(json.dumps(report, indent=2) + "\n")
    return report


def _progress(console):
    status = console.status("evaluating…")

    def on_frame(scene_id, ann_id, res):
        status.update(f"scene {scene_id:04d} frame {ann_id:04d}: AP {res.ap:.1f}")

    return status, on_frame


def run_dump_eval(dump: Path, root: Path, split: str, camera: str, top_k: int, table: str, json_out: Optional[Path],
                  quiet: bool, contacts: str = "sdf", as_json: bool = False) -> dict:
    """Score a graspnetAPI dump folder, print the table, write the JSON report (stdout with `as_json`)."""
    from rich.console import Console

    from modfl.grasp.eval.dump import evaluate_dump

    status, on_frame = _progress(Console(stderr=True, quiet=quiet))
    with status:
        report = evaluate_dump(dump, root, split, camera, top_k, table, on_frame=on_frame, contacts=contacts).to_dict()
    return _emit(report, as_json, json_out, quiet)


def run_checkpoint_eval(checkpoint: Path, split: str, root: Optional[Path], top_k: int, save_dump: Optional[Path],
                        camera: Optional[str], table: str, contacts: str, batch_size: int, device: str,
                        max_frames: int, json_out: Optional[Path], quiet: bool, as_json: bool = False) -> dict:
    """Predict with a run's model on the split's frames, score them, print the table, write the JSON report."""
    from rich.console import Console

    from modfl.grasp.eval.checkpoint import evaluate_checkpoint

    status, on_frame = _progress(Console(stderr=True, quiet=quiet))
    with status:
        report = evaluate_checkpoint(checkpoint, split, root, top_k, save_dump, camera, table, contacts, batch_size,
                                     device, max_frames, on_frame).to_dict()
    return _emit(report, as_json, json_out, quiet)


def command(
    checkpoint: Optional[Path] = typer.Argument(
        None, help="run directory, or final.safetensors / checkpoints/round_NNNN.safetensors inside one"),
    dump: Optional[Path] = typer.Option(None, "--dump", help="score this dump folder instead: scene_%04d/<camera>/%04d.npy, (N,17) grasps"),
    root: Optional[Path] = typer.Option(None, "--root", help="GraspNet-format root (models/, scenes/); with CHECKPOINT default: the run's data root"),
    split: Split = typer.Option(Split.all, "--split", help="test split to score"),
    camera: Optional[Camera] = typer.Option(None, "--camera", help="camera (default: the run's, or kinect)"),
    top_k: int = typer.Option(50, "--top-k", help="grasps ranked per frame (GraspNet 50; the paper also reports 10)"),
    save_dump: Optional[Path] = typer.Option(None, "--save-dump", help="with CHECKPOINT: also write the predictions in graspnetAPI's dump layout"),
    contacts: ContactBackend = typer.Option(ContactBackend.sdf, "--contacts", help="force-closure contacts: sdf (graspnetAPI's Dex-Net march on textured.sdf) or mesh (exact raycasts)"),
    table: Table = typer.Option(Table.points, "--table", help="table model for collisions: graspnetAPI's point grid, an exact plane, or none"),
    batch_size: int = typer.Option(2, "--batch-size", help="with CHECKPOINT: clouds per forward pass"),
    device: str = typer.Option("cpu", "--device", help="with CHECKPOINT: torch device"),
    max_frames: int = typer.Option(0, "--max-frames", help="with CHECKPOINT: score only the first N frames of the split (0: all)"),
    as_json: bool = typer.Option(False, "--json", help="print the full report (per scene, per group, AP per μ) as JSON on stdout; the table goes to stderr"),
    json_out: Optional[Path] = typer.Option(None, "--json-out", help="also write the full JSON report to this file (checked for writability before evaluating)"),
    quiet: bool = typer.Option(False, "--quiet", help="no table"),
) -> None:
    """GraspNet AP (percent) of a trained model (CHECKPOINT) or of a graspnetAPI dump (--dump DUMP --root ROOT)."""
    if top_k < 1:
        raise UserError(f"--top-k is {top_k}; it must be ≥ 1 (GraspNet uses 50, the paper also reports 10)")
    if checkpoint is not None and str(checkpoint) == "-":
        raise UserError("`--json` is a flag and prints the report on stdout; drop the '-' (use --json-out FILE for a file)")
    if max_frames < 0:
        raise UserError(f"--max-frames is {max_frames}; it must be ≥ 0 (0: every frame of the split)")
    cam = camera.value if camera is not None else None
    if checkpoint is not None and dump is not None:
        raise UserError("give either CHECKPOINT (score a trained model) or --dump DUMP (score saved grasps), not both")
    if checkpoint is None and dump is None:
        raise UserError("nothing to score: pass CHECKPOINT (a run directory) or --dump DUMP --root ROOT")
    if json_out is not None:
        check_writable(json_out)
    if dump is not None:
        if root is None:
            raise UserError("--dump needs --root ROOT, the GraspNet-format root the grasps were predicted on")
        if save_dump is not None:
            raise UserError("--save-dump writes a model's predictions; it goes with CHECKPOINT, not --dump")
        run_dump_eval(dump, root, split.value, cam or layout.DEFAULT_CAMERA, top_k, table.value, json_out, quiet,
                      contacts.value, as_json)
        return
    if save_dump is not None:
        from modfl.core.checks import check_writable_dir

        check_writable_dir(save_dump, "--save-dump")
    run_checkpoint_eval(checkpoint, split.value, root, top_k, save_dump, cam, table.value, contacts.value,
                        batch_size, device, max_frames, json_out, quiet, as_json)


app.command(name="eval")(command)


PLUGIN = CommandSpec(name="eval", description="GraspNet AP evaluation", command=command)
