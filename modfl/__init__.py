"""modfl: pluggable module-wise federated learning for multi-module robot models.

The Python entry point is `modfl.train(config)`: `config` is a dict in the config-file layout or the path of a TOML
config (a run's own `config.toml` works); it writes the same run directory as `modfl train --config` and returns the
run's summary; `observers=[...]` (modfl.core.observer.Observer) watch it beside the ones its config names
(`[run] log`). Importing `modfl` itself is cheap: torch and the plugins load on first use.
"""

from __future__ import annotations

from typing import Any

__all__ = ["train"]


def train(config: Any = None, *, resume: Any = None, observers: Any = ()) -> dict:
    """Train a federation (see `modfl.session.train`); returns the summary that `summary.json` holds."""
    from modfl.session import train as _train
    return _train(config, resume=resume, observers=observers)
