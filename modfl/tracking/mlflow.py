"""`--log mlflow`: the run as one MLflow run — params from the config, every scalar with `step` as in
modfl.tracking.scalars, tags for method / seed / suite, the plots, summary.json and config.toml as artifacts
(docs/tracking.md).

Where: `--mlflow-uri` (any tracking URI: `http://host:5000`, `sqlite:///path.db`), by default a local SQLite store
`mlflow.db` in the run directory's parent, so nothing needs a server; `modfl experiment` points every run of a suite at
`<suite dir>/mlflow.db` and one experiment named after the suite. The MLflow run's id is kept in
`<run dir>/tracking/mlflow.json`, so a resumed run continues the same MLflow run and never logs a (metric, step) twice.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import time
from pathlib import Path
from typing import Mapping

from modfl.core.atomic import atomic_write_text
from modfl.core.observer import RunEnd, RunPaused, RunStart
from modfl.core.params import Param
from modfl.core.plugins import ObserverSpec
from modfl.errors import UserError
from modfl.tracking.base import ScalarLogger, flat_config, run_label

STATE = Path("tracking") / "mlflow.json"
BATCH = 1000                 # MLflow's log_batch limit on metrics per call
MAX_PARAM = 6000             # and on a param value's length


def default_uri(run_dir: Path) -> str:
    return f"sqlite:///{(Path(run_dir).resolve().parent / 'mlflow.db')}"


def _local_path(uri: str) -> Path | None:
    """The SQLite file of a sqlite:/// URI (None for a server or another store)."""
    return Path(uri[len("sqlite:///"):]) if uri.startswith("sqlite:///") else None


@contextlib.contextmanager
def _store_lock(uri: str):
    """Creating a SQLite store's tables is not safe from two processes at once (a suite's parallel runs): serialise
    opening the store with a lock file beside it."""
    db = _local_path(uri)
    if db is None:
        yield
        return
    db.parent.mkdir(parents=True, exist_ok=True)
    with open(db.with_name(db.name + ".lock"), "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _quiet() -> None:
    # MLflow and alembic announce every table migration on stderr; a run's own display is enough
    for name in ("mlflow", "alembic"):
        logging.getLogger(name).setLevel(logging.WARNING)


class MLflowLogger(ScalarLogger):
    name = "mlflow"

    def __init__(self, mlflow_uri: str = "", mlflow_experiment: str = ""):
        super().__init__()
        self.uri, self.experiment = mlflow_uri, mlflow_experiment
        self.client = None
        self.run_id = ""

    def open(self, run: RunStart) -> set[tuple[str, int]]:
        if not self.uri and run.run_dir is None:
            raise UserError("--log mlflow: this run has no run directory; give --mlflow-uri URI")
        uri = self.uri or default_uri(run.run_dir)
        log = run.config.get("log") or {}
        experiment = self.experiment or log.get("suite") or "modfl"
        from mlflow.tracking import MlflowClient
        _quiet()            # after the import: importing mlflow configures its loggers
        try:
            with _store_lock(uri):
                self.client = MlflowClient(tracking_uri=uri)
                exp_id = self._experiment(experiment, uri)
            self.run_id = self._reopen(run, uri, exp_id) or self._create(run, exp_id, log)
        except UserError:
            raise
        except Exception as e:
            raise UserError(f"--log mlflow: cannot use the tracking store {uri} ({type(e).__name__}: "
                            f"{str(e).splitlines()[0] if str(e) else ''}); check --mlflow-uri") from None
        self.uri = uri
        return self._stored_steps()

    def _experiment(self, name: str, uri: str) -> str:
        exp = self.client.get_experiment_by_name(name)
        if exp is not None:
            return exp.experiment_id
        db = _local_path(uri)
        # artifacts beside the store (MLflow's default is ./mlruns of whatever directory the run was started from)
        where = (db.parent / "mlartifacts").resolve().as_uri() if db is not None else None
        return self.client.create_experiment(name, artifact_location=where)

    def _reopen(self, run: RunStart, uri: str, exp_id: str) -> str:
        """The MLflow run this run directory logged to before (a resume), if it is in this store."""
        if run.run_dir is None:
            return ""
        path = Path(run.run_dir) / STATE
        if not path.exists():
            return ""
        try:
            saved = json.loads(path.read_text())
            run_id = saved["run_id"] if saved.get("uri") == uri else ""
        except (ValueError, KeyError, TypeError):
            raise UserError(f"{path} is damaged; remove it to log this run to a new MLflow run") from None
        if not run_id:
            return ""
        try:
            self.client.get_run(run_id)
        except Exception:
            return ""          # the store was replaced: start a new MLflow run
        self.client.update_run(run_id, status="RUNNING")
        return run_id

    def _create(self, run: RunStart, exp_id: str, log: Mapping) -> str:
        tags = {"modfl.strategy": run.strategy, "modfl.seed": str(run.config["run"]["seed"]),
                "modfl.model": run.config["model"]["name"], "modfl.preset": str(run.config["model"].get("preset")),
                "modfl.run_dir": str(run.run_dir) if run.run_dir else ""}
        if log.get("method"):
            tags["modfl.method"] = log["method"]
        if log.get("suite"):
            tags["modfl.suite"] = log["suite"]
        made = self.client.create_run(exp_id, run_name=run_label(run), tags=tags)
        run_id = made.info.run_id
        from mlflow.entities import Param as MParam
        params = [MParam(k[:250], str(v)[:MAX_PARAM]) for k, v in flat_config(run.config).items()]
        for i in range(0, len(params), 100):
            self.client.log_batch(run_id, params=params[i:i + 100])
        if run.run_dir is not None:
            path = Path(run.run_dir) / STATE
            path.parent.mkdir(exist_ok=True)
            atomic_write_text(path, json.dumps({"uri": self.uri or default_uri(run.run_dir), "run_id": run_id,
                                                "experiment_id": exp_id}, indent=1))
        return run_id

    def _stored_steps(self) -> set[tuple[str, int]]:
        keys = self.client.get_run(self.run_id).data.metrics
        return {(k, m.step) for k in keys for m in self.client.get_metric_history(self.run_id, k)}

    def write(self, batch: Mapping[int, Mapping[str, float]]) -> None:
        from mlflow.entities import Metric
        now = int(time.time() * 1000)
        metrics = [Metric(k, float(v), now, int(step)) for step, values in batch.items() for k, v in values.items()]
        for i in range(0, len(metrics), BATCH):
            self.client.log_batch(self.run_id, metrics=metrics[i:i + BATCH])

    def run_end(self, end: RunEnd) -> None:
        self.flush()
        if end.run_dir is not None:
            rd = Path(end.run_dir)
            for name in ("summary.json", "config.toml"):
                if (rd / name).exists():
                    self.client.log_artifact(self.run_id, str(rd / name))
            if (rd / "plots").is_dir():
                self.client.log_artifacts(self.run_id, str(rd / "plots"), artifact_path="plots")
        self.client.set_terminated(self.run_id, status="FINISHED")
        self.run_id = ""

    def run_aborted(self, error: BaseException) -> None:
        self.flush()
        if isinstance(error, RunPaused):
            return          # a drop server's --once step: the next step continues this MLflow run
        if self.client is not None and self.run_id:
            self.client.set_terminated(self.run_id, status="KILLED" if isinstance(error, KeyboardInterrupt)
                                       else "FAILED")
            self.run_id = ""


    def close(self) -> None:
        if self.client is not None and self.run_id:
            self.flush()


PLUGIN = ObserverSpec(
    name="mlflow",
    description="an MLflow run per modfl run (default store: sqlite mlflow.db beside the run directory)",
    factory=MLflowLogger,
    params=(Param("mlflow_uri", str, "", "MLflow tracking URI for --log mlflow (default: sqlite:///<run dir's "
                  "parent>/mlflow.db)"),
            Param("mlflow_experiment", str, "", "MLflow experiment name (default: the suite's name, else modfl)")),
    requires=("mlflow",),
    install="pip install 'modfl[tracking]' (or run bin/bootstrap)",
)
