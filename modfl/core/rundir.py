"""Run directory layout, atomic file writes, TOML writing and safetensors checkpoints (docs/architecture.md, "Determinism and resume").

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
import re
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
    except IsADirectoryError:
        raise UserError(f"config file {path} is a directory; pass a .toml file (e.g. a run's config.toml)") from None
    except PermissionError:
        raise UserError(f"config file {path} cannot be read (permission denied)") from None
    except UnicodeDecodeError:
        raise UserError(f"config file {path} is not text (not UTF-8); pass a TOML file") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"config file {path} is not valid TOML: {e}") from None


def read_json(path: Path, what: str = "") -> Any:
    """A JSON file the run wrote; missing, truncated or damaged is one line naming the file."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{path} is missing{what}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path} is damaged (not valid JSON: {e}){what}") from None


def config_hash(config: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


MAX_NAME = 100     # a run directory is <date>-<name>[-k]; file systems refuse names over 255 bytes


# -- run directory ---------------------------------------------------------------------------------------------------------
class RunDir:
    """The layout of one run directory: every file name lives here, and every writer and reader goes through it."""

    CONFIG = "config.toml"
    METRICS = "metrics.jsonl"
    LEDGER = "ledger.csv"
    DATA = "data.json"
    SUMMARY = "summary.json"
    FINAL = "final.safetensors"
    FINAL_CLIENTS = "final_clients.safetensors"
    CHECKPOINTS = "checkpoints"
    LATEST = "latest.json"
    PLOTS = "plots"

    def __init__(self, path: Path):
        self.path = Path(path)

    @classmethod
    def create(cls, base: Path, name: str, date: str) -> "RunDir":
        """A new, empty run directory `<base>/<date>-<name>` (a numbered suffix if it exists)."""
        safe = re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-") or "run"
        if len(safe) > MAX_NAME:
            raise UserError(f"run name is {len(safe)} characters; at most {MAX_NAME} (it becomes a directory name)")
        d = Path(base) / f"{date}-{safe}"
        if d.exists():
            i = 2
            while (Path(base) / f"{date}-{safe}-{i}").exists():
                i += 1
            d = Path(base) / f"{date}-{safe}-{i}"
        (d / cls.CHECKPOINTS).mkdir(parents=True)
        return cls(d)

    def __fspath__(self) -> str:
        return str(self.path)

    def __str__(self) -> str:
        return str(self.path)

    # -- paths
    @property
    def config(self) -> Path:
        return self.path / self.CONFIG

    @property
    def metrics(self) -> Path:
        return self.path / self.METRICS

    @property
    def ledger(self) -> Path:
        return self.path / self.LEDGER

    @property
    def data(self) -> Path:
        return self.path / self.DATA

    @property
    def summary(self) -> Path:
        return self.path / self.SUMMARY

    @property
    def final(self) -> Path:
        return self.path / self.FINAL

    @property
    def final_clients(self) -> Path:
        return self.path / self.FINAL_CLIENTS

    @property
    def checkpoints(self) -> Path:
        return self.path / self.CHECKPOINTS

    @property
    def latest(self) -> Path:
        return self.checkpoints / self.LATEST

    @property
    def plots(self) -> Path:
        return self.path / self.PLOTS

    def round_files(self, r: int) -> tuple[Path, Path]:
        """(global model, clients' states) of the checkpoint after round r."""
        return (self.checkpoints / f"round_{r:04d}.safetensors",
                self.checkpoints / f"round_{r:04d}.clients.safetensors")

    def round_checkpoints(self) -> list[Path]:
        """Global-model checkpoints present, oldest first."""
        pat = re.compile(r"^round_(\d+)\.safetensors$")
        found = [(int(m.group(1)), p) for p in self.checkpoints.glob("round_*.safetensors") if (m := pat.match(p.name))]
        return [p for _, p in sorted(found)]

    # -- files
    def write_config(self, config: Mapping[str, Any]) -> None:
        atomic_write_text(self.config, dump_toml(config))

    def read_config(self) -> dict:
        return load_toml(self.config)

    def write_json(self, path: Path, obj: Any) -> None:
        atomic_write_text(path, json.dumps(obj, indent=1))

    def append_metrics(self, line: Mapping[str, Any]) -> None:
        # one write of a whole line; a kill mid-write leaves at most a partial last line, which read_metrics drops
        with open(self.metrics, "a", encoding="utf-8") as f:
            f.write(json.dumps(line) + "\n")

    def read_metrics(self) -> list[dict]:
        """The complete lines of metrics.jsonl (a partial last line, from a kill mid-write, is dropped)."""
        if not self.metrics.exists():
            return []
        out = []
        lines = self.metrics.read_text(encoding="utf-8").split("\n")
        for i, ln in enumerate(lines):
            if not ln.strip():
                continue
            try:
                out.append(json.loads(ln))
            except json.JSONDecodeError:
                if i == len(lines) - 1:       # the unterminated last line of an interrupted append
                    break
                raise UserError(f"{self.metrics}: line {i + 1} is not JSON; the file is damaged") from None
        return out

    def rewrite_metrics(self, lines: list[dict]) -> None:
        atomic_write_text(self.metrics, "".join(json.dumps(ln) + "\n" for ln in lines))


def new_run_dir(base: Path, name: str, date: str) -> Path:
    return RunDir.create(base, name, date).path


# -- safetensors -----------------------------------------------------------------------------------------------------------
DIGEST_KEY = "tensors_sha256"


def tensors_digest(tensors: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over every tensor's name, dtype, shape and bytes, in name order (what a checkpoint's metadata holds,
    so a bit flip or a tensor copied in from elsewhere is caught on load)."""
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().to("cpu").contiguous()
        h.update(f"{k}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _canonical(blob: bytes) -> bytes:
    """safetensors bytes with the JSON header written in sorted key order: the library keeps its metadata in a hash
    map, so two saves of the same tensors and metadata can order the header differently (non-identical files)."""
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8:8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-(8 + len(text)) % 8)    # the data starts 8-byte aligned, as the library writes it
    return len(text).to_bytes(8, "little") + text + blob[8 + n:]


def save_tensors(path: Path, tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str]) -> str:
    """Write `tensors` with `metadata` and their digest (returned: what a checkpoint's integrity record holds)."""
    contiguous = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    meta = {k: str(v) for k, v in metadata.items()}
    meta[DIGEST_KEY] = tensors_digest(contiguous)
    atomic_write_bytes(path, _canonical(save(contiguous, metadata=meta)))
    return meta[DIGEST_KEY]


def verify_tensors(path: Path, tensors: Mapping[str, torch.Tensor], meta: Mapping[str, str]) -> None:
    """Refuse tensors whose digest differs from the one stored when they were written (files written before digests
    existed have none and are accepted)."""
    want = meta.get(DIGEST_KEY)
    if want is not None and tensors_digest(tensors) != want:
        raise UserError(f"{path}: the tensors do not match the digest stored in the file; the file is damaged "
                        "(restore it or start a new run)")


def load_tensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    from safetensors import safe_open
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        tensors = load_file(str(path))
    except FileNotFoundError:
        raise UserError(f"{path} does not exist") from None
    except (SafetensorError, OSError, ValueError) as e:
        raise UserError(f"{path} is not a readable safetensors file ({e}); it may be truncated") from None
    verify_tensors(path, tensors, meta)
    return tensors, meta
