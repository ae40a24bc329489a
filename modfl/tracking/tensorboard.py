"""`--log tensorboard`: the run's scalars as TensorBoard event files, by default in `<run dir>/tensorboard`, so
`tensorboard --logdir runs/suite-cpu` shows every method and seed of a suite side by side (docs/tracking.md).

Written with torch's own `SummaryWriter`; the config goes in as hyper-parameters (the HParams tab) once the first
evaluation names the metrics. A resumed run appends a new event file to the same directory and writes only the
(name, step) pairs the directory lacks (modfl.tracking.base)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

from modfl.core.observer import RunStart
from modfl.core.params import Param
from modfl.core.plugins import ObserverSpec
from modfl.errors import UserError
from modfl.tracking.base import ScalarLogger, flat_config
from modfl.tracking import scalars as S

HPARAMS_TAG = "_hparams_/experiment"


def _load(logdir: Path):
    """A directory's event files, read with TensorBoard's own reader (the same one its server uses)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def _scalars(acc) -> dict[str, list[tuple[int, float]]]:
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags().get("scalars", [])}


def read_scalars(logdir: Path) -> dict[str, list[tuple[int, float]]]:
    """{name: [(step, value), ...]} of every scalar in a directory's event files."""
    return _scalars(_load(logdir))


def _has_hparams(acc) -> bool:
    try:
        return bool(acc.PluginTagToContent("hparams"))
    except KeyError:            # no event of that plugin yet
        return False


class TensorBoardLogger(ScalarLogger):
    name = "tensorboard"

    def __init__(self, tensorboard_dir: str = ""):
        super().__init__()
        self.dir = tensorboard_dir
        self.writer = None
        self._hparams = False

    def open(self, run: RunStart) -> set[tuple[str, int]]:
        if self.dir:
            logdir = Path(self.dir)
        elif run.run_dir is not None:
            logdir = Path(run.run_dir) / "tensorboard"
        else:
            raise UserError("--log tensorboard: this run has no run directory; give --tensorboard-dir DIR")
        try:
            logdir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"--tensorboard-dir {logdir}: cannot create it ({e.strerror}); give a writable "
                            "directory") from None
        self.logdir = logdir
        acc = _load(logdir) if any(logdir.glob("events.out.tfevents.*")) else None
        existing = _scalars(acc) if acc is not None else {}
        self._hparams = acc is not None and _has_hparams(acc)
        from torch.utils.tensorboard import SummaryWriter
        self.writer = SummaryWriter(log_dir=str(logdir))
        return {(name, step) for name, pts in existing.items() for step, _ in pts}

    def write(self, batch: Mapping[int, Mapping[str, float]]) -> None:
        for step, values in batch.items():
            for name, v in values.items():
                self.writer.add_scalar(name, v, global_step=step)
        self.writer.flush()

    def first_eval(self, line: dict) -> None:
        if self._hparams or self.run is None:
            return
        from torch.utils.tensorboard.summary import hparams
        metrics = {name: 0.0 for name in S.eval_scalars(line)
                   if not self.metric or name.rsplit("/", 1)[-1] == self.metric}
        hp = {k: v if isinstance(v, (int, float, str, bool)) else str(v)
              for k, v in flat_config(self.run.config).items()}
        fw = self.writer._get_file_writer()
        for summary in hparams(hp, metrics):
            fw.add_summary(summary)
        self._hparams = True

    def close(self) -> None:
        if self.writer is not None:
            self.flush()
            self.writer.close()
            self.writer = None


PLUGIN = ObserverSpec(
    name="tensorboard",
    description="TensorBoard event files of every round's scalars (default <run dir>/tensorboard)",
    factory=TensorBoardLogger,
    params=(Param("tensorboard_dir", str, "", "where --log tensorboard writes its event files (default: "
                  "<run dir>/tensorboard)"),),
    requires=("tensorboard",),
    install="pip install 'modfl[tracking]' (or run bin/bootstrap)",
)
