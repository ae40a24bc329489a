"""`modfl data ...`: check a GraspNet-1B root, generate the synthetic benchmark.

The lead mounts `app` on the main CLI (`app.add_typer(data_app, name="data")`). User errors raise
`modfl.errors.UserError`; the main CLI prints them as one line and exits 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from modfl.core.plugins import CommandSpec

from modfl.errors import DataError

app = typer.Typer(help="GraspNet-1B data: check a root, generate the synthetic benchmark.", no_args_is_help=True)


@app.command("check")
def check(
    root: Path = typer.Argument(..., help="dataset root (holds scenes/, models/, grasp_label/ ...)"),
    deep: bool = typer.Option(False, "--deep", help="check the contents of every frame, not just the first and last"),
    camera: Optional[str] = typer.Option(None, "--camera", help="check one camera only (kinect or realsense)"),
) -> None:
    """Validate ROOT and list exactly what is missing or malformed."""
    from rich.console import Console
    from rich.markup import escape

    from modfl.grasp import layout
    from modfl.grasp.rootcheck import check_root

    cams = (layout.check_camera(camera),) if camera else None
    rep = check_root(root, deep=deep, cameras=cams)
    con = Console()
    con.print(rep.summary())
    for w in rep.warnings:
        con.print(f"[yellow]warning[/]: {escape(w)}", highlight=False, soft_wrap=True)
    for p in rep.problems:
        # one line per problem, never wrapped inside a path; file text escaped so "[...]" is not read as markup
        con.print(f"[red]problem[/]: {escape(p)}", highlight=False, soft_wrap=True)
    if not rep.ok:
        raise DataError(f"{root}: {len(rep.problems)} problem(s) found; first: {rep.problems[0]}")
    con.print("[green]ok[/]")


@app.command("synth")
def synth(
    out: Path = typer.Option(..., "--out", help="empty folder to write the root into"),
    scenes: Optional[int] = typer.Option(None, "--scenes", help="train scenes (ids 0..N-1, at most 100)"),
    views: Optional[int] = typer.Option(None, "--views", help="camera views (frames) per scene"),
    seed: int = typer.Option(0, "--seed", help="generator seed; same seed, same bytes"),
    preset: str = typer.Option("default", "--preset", help="ci, default, benchmark or regime"),
    test_scenes: Optional[int] = typer.Option(None, "--test-scenes", help="scenes per test split (seen/similar/novel)"),
    procs: int = typer.Option(2, "--procs", help="worker processes"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
) -> None:
    """Generate a synthetic GraspNet-1B-format root (object library, scenes, labels)."""
    import time

    from modfl.grasp.synth.generate import preset_params, synth_into

    if out.exists() and not out.is_dir():
        raise DataError(f"--out {out}: exists and is not a folder; give an empty or new folder")
    # refused before anything is written: 0 scenes or views would spend a minute on the object library for nothing
    for flag, value in (("--scenes", scenes), ("--views", views)):
        if value is not None and value < 1:
            raise DataError(f"{flag} {value}: a root needs at least one (train scenes 1..100, views >= 1)")
    if not 1 <= procs <= 256:
        raise DataError(f"--procs {procs}: give 1..256 worker processes")
    from modfl.core.checks import check_writable_dir
    check_writable_dir(out, "--out")
    p = preset_params(preset, train_scenes=scenes, views=views, seed=seed, test_scenes=test_scenes)
    t0 = time.perf_counter()
    root = synth_into(out, p, procs=procs, progress=not quiet)
    typer.echo(f"{root}: synthetic root ready ({p.train_scenes} train + 3x{p.test_scenes} test scenes x {p.views} views, "
               f"{p.n_objects} objects, key {p.key()}, {time.perf_counter() - t0:.1f} s)")


@app.command("labels")
def labels(
    root: Path = typer.Argument(..., help="dataset root with grasp_label/ and collision_label/"),
    camera: str = typer.Option("kinect", "--camera", help="kinect or realsense"),
    overwrite: bool = typer.Option(False, "--overwrite", help="rebuild files that already exist"),
) -> None:
    """Build EconomicGrasp's economic labels and GSNet graspness that a downloaded GraspNet-1B root lacks."""
    from modfl.grasp.labelgen import build_training_labels

    n = build_training_labels(root, camera=camera, overwrite=overwrite)
    typer.echo(f"{root}: wrote {n} label file(s)")


@app.command("clients")
def clients(
    root: Optional[Path] = typer.Argument(None, help="dataset root (default: the synthetic benchmark of --preset)"),
    n_clients: int = typer.Option(4, "--clients", help="number of clients (robots)"),
    scenes_per_client: int = typer.Option(0, "--scenes-per-client", help="train scenes per client (0: all, evenly)"),
    partition: str = typer.Option("iid", "--partition", help="iid, family or objects"),
    alpha: float = typer.Option(0.3, "--alpha", help="Dirichlet concentration for --partition objects (> 0)"),
    seed: int = typer.Option(0, "--seed", help="the run's seed (the partition follows it)"),
    preset: str = typer.Option("default", "--preset", help="synthetic preset when no ROOT is given"),
    png: Path = typer.Option(Path("client_objects.png"), "--png", help="where the histogram plot goes"),
) -> None:
    """Show which objects each client's scenes hold under a partition, as `modfl train` deals them, and plot it."""
    from modfl.grasp import layout
    from modfl.grasp.partition import object_histograms, object_skew, partition_scenes, read_scene_objects, \
        scene_family_mix
    from modfl.grasp.partition_plot import plot_client_objects
    from modfl.grasp.reader import list_scenes

    if root is None:
        from modfl.grasp.synth.generate import prepare_synthetic
        from modfl.grasp.task import cache_dir
        root = prepare_synthetic(cache_dir() / "synth", preset, progress=True)
    train = [s for s in list_scenes(root) if s in layout.split_range("train")]
    if not train:
        raise DataError(f"{root}: no train scenes (ids 0..99)")
    k = scenes_per_client or max(1, len(train) // max(1, n_clients))
    objs = read_scene_objects(root, train)
    mix = scene_family_mix(root, train) if partition == "family" else None
    parts = partition_scenes(train, n_clients, k, mode=partition, seed=seed, family_mix=mix, alpha=alpha,
                             scene_objects=objs)
    ids, h = object_histograms(parts, objs)
    for c, sc in enumerate(parts):
        top = sorted(range(len(ids)), key=lambda j: (-h[c, j], ids[j]))[:5]
        typer.echo(f"client {c}: scenes {sc}; {int((h[c] > 0).sum())} of {len(ids)} objects; most held: "
                   + ", ".join(f"{ids[j]} ({h[c, j]})" for j in top))
    label = f"{partition}" + (f" alpha={alpha:g}" if partition == "objects" else "")
    out = plot_client_objects(parts, objs, png, title=f"{root.name}: {n_clients} x {k} scenes, {label}, seed {seed}")
    typer.echo(f"object skew {object_skew(parts, objs):.3f} (mean total variation from the pooled objects; "
               f"0 = alike, {1 - 1 / n_clients:.2f} = disjoint); plot: {out}")


PLUGIN = CommandSpec(name="data", description="GraspNet-format data: check a root, synthesise one", typer_app=app)
