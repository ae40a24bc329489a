"""A task's vocabulary: the names generic layers show for its results (docs/plugins.md, "The Task contract").

A task declares its evaluation splits in column order, its headline metric, and optionally a summary split: the split
whose headline metric ranks methods (an aggregate entry the task adds after its splits, or one of them). Reports, suite
tables, the progress display, plots and the file drop's status read these names from the task — through the run's
`summary.json`, where the federation records them, or the task's `TaskSpec` — and never name a task's splits or
metrics themselves. This module imports nothing, so reading a run's vocabulary imports no task code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping


@dataclass(frozen=True)
class Vocabulary:
    #: evaluation splits, in the order tables show them
    splits: tuple[str, ...] = ()
    #: the headline metric (higher is better): the one tables, plots and the round line show per split
    metric: str = ""
    #: the split whose headline metric ranks methods; None: the last split shown
    summary_split: str | None = None

    @property
    def columns(self) -> tuple[str, ...]:
        """Splits in table order: the declared splits, then the summary split when it is an extra entry."""
        extra = (self.summary_split,) if self.summary_split and self.summary_split not in self.splits else ()
        return self.splits + extra

    def order(self, found: Iterable[str]) -> list[str]:
        """`found` splits in the vocabulary's column order; splits it does not name follow in their given order."""
        cols = self.columns
        found = list(dict.fromkeys(found))
        return sorted(found, key=lambda s: cols.index(s) if s in cols else len(cols) + found.index(s))

    def headline_split(self, found: Iterable[str]) -> str | None:
        """The split that ranks methods among those a run reported: the summary split if reported, else the last."""
        shown = self.order(found)
        if self.summary_split in shown:
            return self.summary_split
        return shown[-1] if shown else None

    def headline(self, eval_line: Mapping[str, Any] | None) -> tuple[str, float] | None:
        """("<split> <metric>", value) of an evaluation line's headline entry, or None when it has none."""
        found = [k.split("/", 1)[0] for k in (eval_line or {}) if k.endswith("/" + self.metric)]
        split = self.headline_split(found) if self.metric else None
        if split is None:
            return None
        return f"{split} {self.metric}", float(eval_line[f"{split}/{self.metric}"])

    def to_json(self) -> dict:
        return {"splits": list(self.splits), "metric": self.metric, "summary_split": self.summary_split}

    @classmethod
    def from_json(cls, data: Any) -> "Vocabulary | None":
        """The vocabulary recorded in a summary (None when absent or not in this layout: a run from before it)."""
        if not isinstance(data, Mapping) or not isinstance(data.get("metric"), str):
            return None
        splits = data.get("splits") or []
        summary = data.get("summary_split")
        if not isinstance(splits, list) or not all(isinstance(s, str) for s in splits):
            return None
        return cls(tuple(splits), data["metric"], summary if isinstance(summary, str) and summary else None)

    @classmethod
    def of(cls, obj: Any) -> "Vocabulary | None":
        """The vocabulary a task (or a task class) declares in its `splits`, `primary_metric` and `summary_split`
        attributes; None when it declares no metric."""
        metric = getattr(obj, "primary_metric", None)
        if not isinstance(metric, str) or not metric:
            return None
        summary = getattr(obj, "summary_split", None)
        return cls(tuple(getattr(obj, "splits", None) or ()), metric, summary or None)
