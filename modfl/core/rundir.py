"""Run directory layout, atomic file writes, TOML writing and safetensors checkpoints (DESIGN §6).

    runs/<date>-<name>/
      config.toml            fully resolved, re-runnable (`modfl train --config runs/.../config.toml`)
      metrics.jsonl          one line per phase and per evaluation
      ledger.csv             bytes per round x phase x direction x module x client
      checkpoints/           latest round: global model (+ clients' local states) as safetensors, state as JSON
      final.safetensors      the final global model (iso: final_clients.safetensors holds every client's model)
      summary.json
      plots/*.png

Every write goes to a temporary file, is fsynced and renamed into place, so a kill at any moment leaves either the old
or the new file, never half of one. No pickle anywhere.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
import tomllib
from pathlib import Path
from typing import Any, Mapping

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from modfl.errors import UserError


# -- atomic writes -----------------------------------------------------------------------------------------------------
from modfl.core.atomic import atomic_write_bytes, atomic_write_text


# -- TOML ----------------------------------------------------------------------------------------------------------------
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v:
            return "nan"
        if v in (float("inf"), float("-inf")):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)   # a JSON string literal is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(data: Mapping[str, Any]) -> str:
    """TOML for a mapping of scalars and one level of tables (None values are omitted)."""
    lines = []
    for k, v in data.items():
        if not isinstance(v, Mapping) and v is not None:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in data.items():
        if isinstance(v, Mapping):
            lines.append("")
            lines.append(f"[{k}]")
            for kk, vv in v.items():
                if isinstance(vv, Mapping):
                    raise TypeError("nested tables deeper than one level are not supported")
                if vv is not None:
                    lines.append(f"{kk} = {_toml_value(vv)}")
    return "\n".join(lines).lstrip("\n") + "\n"


def load_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise UserError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"config file {path} is not valid TOML: {e}") from None


def config_hash(config: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


# -- run directory ---------------------------------------------------------------------------------------------------------
def new_run_dir(base: Path, name: str, date: str) -> Path:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-") or "run"
    d = Path(base) / f"{date}-{safe}"
    if d.exists():
        i = 2
        while (Path(base) / f"{date}-{safe}-{i}").exists():
            i += 1
        d = Path(base) / f"{date}-{safe}-{i}"
    (d / "checkpoints").mkdir(parents=True)
    return d


# -- safetensors -----------------------------------------------------------------------------------------------------------
def save_tensors(path: Path, tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str]) -> None:
    contiguous = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    atomic_write_bytes(path, save(contiguous, metadata={k: str(v) for k, v in metadata.items()}))


def load_tensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    from safetensors import safe_open
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        return load_file(str(path)), meta
    except FileNotFoundError:
        raise UserError(f"{path} does not exist") from None
    except (SafetensorError, OSError, ValueError) as e:
        raise UserError(f"{path} is not a readable safetensors file ({e}); it may be truncated") from None
