"""The one naming of a run's scalars for every logger (docs/tracking.md, "What is logged"), so TensorBoard and MLflow
show the same series under the same names.

Steps count completed rounds: the untrained model's evaluation (round -1 in metrics.jsonl) is step 0, and everything
of round r (0-based, as metrics.jsonl numbers it) is step r + 1. The `by_comm/` series carry the same evaluation with
step = kilobytes moved so far (10^3 bytes, the ledger's count), so "metric against communication" is one chart in
either tool.
"""

from __future__ import annotations

import re
from typing import Any, Iterator, Mapping, Sequence

from modfl.core.observer import moved_bytes

_NOT_METRICS = ("type", "round", "bytes_cum")
_BAD = re.compile(r"[^A-Za-z0-9_\-. /]")


def tag(*parts: str) -> str:
    """A scalar name both tools accept (MLflow allows letters, digits, _ - . space /)."""
    return "/".join(_BAD.sub("_", str(p)) for p in parts)


def step_of(round_: int) -> int:
    return int(round_) + 1


def comm_step(bytes_cum: int) -> int:
    return int(bytes_cum) // 1000


def phase_scalars(line: Mapping, moved: Mapping[str, Mapping[str, int]], modules: Sequence[str]) -> dict[str, float]:
    """A phase line's scalars: loss, bytes per direction (and per module), S_m per module, which modules it trained
    (one 0/1 series per module), epsilon under DP."""
    p = line["phase"]
    out: dict[str, float] = {}
    if line.get("loss") is not None:
        out[tag("loss", p)] = float(line["loss"])
    out[tag("bytes", p, "up")] = float(line["bytes_up"])
    out[tag("bytes", p, "down")] = float(line["bytes_down"])
    for direction, per in sorted(moved.items()):
        for m, b in per.items():
            out[tag("bytes_module", p, direction, m)] = float(b)
    for m, s in (line.get("similarity") or {}).items():
        if s is not None:
            out[tag("similarity", p, m)] = float(s)
    trained = set(line.get("trained") or ())
    for m in modules:
        out[tag("trained", p, m)] = 1.0 if m in trained else 0.0
    if line.get("epsilon") is not None:
        out[tag("privacy", "epsilon")] = float(line["epsilon"])
    return out


def round_scalars(totals: Mapping) -> dict[str, float]:
    """A completed round's communication: cumulative GB (10^9 bytes) and the round's own."""
    return {tag("comm", "gb_cum"): totals["bytes_cum"] / 1e9, tag("comm", "gb_round"): totals["bytes_round"] / 1e9}


def eval_metrics(line: Mapping) -> dict[str, float]:
    """An evaluation line's numeric `split/metric` entries."""
    return {k: float(v) for k, v in line.items()
            if k not in _NOT_METRICS and "/" in k and isinstance(v, (int, float)) and not isinstance(v, bool)}


def eval_scalars(line: Mapping) -> dict[str, float]:
    return {tag("eval", *k.split("/")): v for k, v in eval_metrics(line).items()}


def comm_scalars(line: Mapping, metric: str) -> dict[str, float]:
    """The primary metric per split again, for the `by_comm/` charts (step: kilobytes moved)."""
    out = {}
    for k, v in eval_metrics(line).items():
        split, name = k.rsplit("/", 1)
        if not metric or name == metric:
            out[tag("by_comm", split, name)] = v
    return out


def phase_moved(ledger: Any, round_: int, phase_index: int) -> dict[str, dict[str, int]]:
    """A logged phase's bytes per direction and module, from the ledger (a resumed run's history)."""
    if ledger is None:
        return {}
    return moved_bytes(r for r in ledger.rows if r.round == round_ and r.phase_index == phase_index)


def round_totals(lines: Sequence[dict]) -> dict[int, dict]:
    """`round_end`'s totals for every round whose phase lines are in `lines` (a resumed run's history)."""
    out: dict[int, dict] = {}
    for ln in lines:
        if ln.get("type") != "phase":
            continue
        t = out.setdefault(ln["round"], {"bytes_round": 0, "bytes_cum": 0, "wall_s": 0.0})
        t["bytes_round"] += ln["bytes_up"] + ln["bytes_down"]
        t["bytes_cum"] = ln["bytes_cum"]
        t["wall_s"] += ln.get("wall_s", 0.0)
    return out


def history(lines: Sequence[Mapping], ledger, modules: Sequence[str], metric: str
            ) -> Iterator[tuple[int, dict[str, float]]]:
    """(step, scalars) of every line already logged (a resumed run's), as the live events would have given them."""
    totals = round_totals(lines)
    last_phase = {}
    for i, ln in enumerate(lines):
        if ln.get("type") == "phase":
            last_phase[ln["round"]] = i
    for i, ln in enumerate(lines):
        if ln.get("type") == "phase":
            yield step_of(ln["round"]), phase_scalars(ln, phase_moved(ledger, ln["round"], ln["phase_index"]), modules)
            if last_phase.get(ln["round"]) == i:
                yield step_of(ln["round"]), round_scalars(totals[ln["round"]])
        elif ln.get("type") == "eval":
            yield step_of(ln["round"]), eval_scalars(ln)
            yield comm_step(ln.get("bytes_cum", 0)), comm_scalars(ln, metric)
