"""Declared parameters of plugins (strategies, models, tasks).

A plugin declares its knobs as `Param`s; the CLI turns them into `--flags`, config files set them by name, and both are
validated here with one-line errors. Names are snake_case; the flag is the name with dashes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from modfl.errors import ConfigError

_TYPES = {int: "int", float: "float", str: "str", bool: "bool"}


@dataclass(frozen=True)
class Param:
    name: str
    type: type
    default: Any
    help: str
    choices: tuple | None = None
    min: float | None = None
    max: float | None = None
    nullable: bool = False

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def coerce(self, value: Any, where: str) -> Any:
        """Convert a CLI string or TOML value to the declared type, then range-check it."""
        if value is None:
            if self.nullable:
                return None
            raise ConfigError(f"{where}: {self.flag} needs a value ({_TYPES[self.type]})")
        try:
            if self.type is bool:
                if isinstance(value, bool):
                    v = value
                elif str(value).lower() in ("1", "true", "yes", "on"):
                    v = True
                elif str(value).lower() in ("0", "false", "no", "off"):
                    v = False
                else:
                    raise ValueError
            elif self.type is int:
                if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                    raise ValueError
                v = int(value)
            elif self.type is float:
                if isinstance(value, bool):
                    raise ValueError
                v = float(value)
            else:
                v = str(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: {self.flag} must be {_TYPES[self.type]}, got {value!r}") from None
        if self.choices is not None and v not in self.choices:
            raise ConfigError(f"{where}: {self.flag} must be one of {', '.join(map(str, self.choices))}; got {v!r}")
        if self.min is not None and v < self.min:
            raise ConfigError(f"{where}: {self.flag} must be >= {self.min:g}; got {v!r}")
        if self.max is not None and v > self.max:
            raise ConfigError(f"{where}: {self.flag} must be <= {self.max:g}; got {v!r}")
        return v


def resolve_params(params: Iterable[Param], given: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Defaults overlaid with `given`; unknown names are an error that lists the known ones."""
    params = list(params)
    by_name = {p.name: p for p in params}
    unknown = [k for k in given if k not in by_name]
    if unknown:
        known = ", ".join(p.name for p in params) or "(none)"
        raise ConfigError(f"{where}: unknown parameter(s) {', '.join(sorted(unknown))}; known: {known}")
    out = {}
    for p in params:
        out[p.name] = p.coerce(given[p.name], where) if p.name in given else p.default
    return out
