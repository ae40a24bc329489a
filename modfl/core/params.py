"""Declared parameters of plugins (strategies, models, tasks).

A plugin declares its knobs as `Param`s; the CLI turns them into `--flags`, config files set them by name, and both are
validated here with one-line errors. Names are snake_case; the flag is the name with dashes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from modfl.errors import ConfigError

class _NoNeutral:
    def __repr__(self) -> str:
        return "NO_NEUTRAL"


NO_NEUTRAL = _NoNeutral()      # the parameter has been there since run identities were first hashed
_TYPES = {int: "int", float: "float", str: "str", bool: "bool", list: "list of names"}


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
    #: floats: NaN and ±inf are refused unless a parameter says they mean something (a NaN lr trains garbage silently)
    allow_nonfinite: bool = False
    #: a parameter added after runs existed: the value at which a run goes exactly as it did before the parameter
    #: existed. Runs made then carry an identity hash without it, and resume still accepts them (session.identity_hashes)
    neutral: Any = NO_NEUTRAL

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
            elif self.type is list:
                v = _names(value)
            elif self.type is float:
                if isinstance(value, bool):
                    raise ValueError
                v = float(value)
                if not self.allow_nonfinite and not math.isfinite(v):
                    raise ConfigError(f"{where}: {self.flag} must be a finite number, got {value!r}")
            else:
                v = str(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: {self.flag} must be {_TYPES[self.type]}, got {value!r}") from None
        if self.choices is not None and (v not in self.choices if self.type is not list else
                                         any(x not in self.choices for x in v)):
            raise ConfigError(f"{where}: {self.flag} must be one of {', '.join(map(str, self.choices))}; got {v!r}")
        if self.min is not None and v < self.min:
            raise ConfigError(f"{where}: {self.flag} must be >= {self.min:g}; got {v!r}")
        if self.max is not None and v > self.max:
            raise ConfigError(f"{where}: {self.flag} must be <= {self.max:g}; got {v!r}")
        return v


def _names(value: Any) -> list[str]:
    """A list parameter's value: a TOML list of names, or one comma-separated string (a command line's form)."""
    items = value.split(",") if isinstance(value, str) else value
    if not isinstance(items, (list, tuple)) or not all(isinstance(x, str) for x in items):
        raise ValueError
    out = [x.strip() for x in items if x.strip()]
    if len(set(out)) != len(out):
        raise ValueError
    return out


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


def check_file_types(params: Iterable[Param], given: Mapping[str, Any], where: str) -> None:
    """Values from a config file (TOML, or a dict in its layout) carry their own type: a quoted number is a mistake
    there (`rounds = "3"`), where on a command line every value is text and is converted."""
    by_name = {p.name: p for p in params}
    for k, v in given.items():
        p = by_name.get(k)
        if p is not None and p.type not in (str, list) and isinstance(v, str):
            raise ConfigError(f"{where}: {k} = {v!r} is a string; write it without quotes ({_TYPES[p.type]})")


# -- declaring knobs once --------------------------------------------------------------------------------------------------
class Knob:
    """A declared parameter as a class attribute: the one place its name, type, default, help and limits are written.

        class Adaptive(TwoPhase):
            zeta = Knob(int, 2, "number of modules trained in phase 2", min=1)

    `Configurable.declared_params()` turns the knobs of a class (and its bases, in declaration order) into the `Param`s that
    become CLI flags and config keys; `Configurable.__init__(**values)` validates values through the same `Param`s and
    sets them as attributes. So signature, validation, attribute copies and the spec's parameter list cannot drift.
    """

    def __init__(self, type: type, default: Any, help: str, *, choices: tuple | None = None,
                 min: float | None = None, max: float | None = None, nullable: bool | None = None,
                 neutral: Any = NO_NEUTRAL):
        self.spec = (type, default, help, choices, min, max, default is None if nullable is None else nullable,
                     neutral)
        self.name = ""

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    @property
    def param(self) -> Param:
        type_, default, help_, choices, lo, hi, nullable, neutral = self.spec
        return Param(self.name, type_, default, help_, choices=choices, min=lo, max=hi, nullable=nullable,
                     neutral=neutral)

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        return obj.__dict__.get(self.name, self.spec[1])

    def __set__(self, obj, value) -> None:
        obj.__dict__[self.name] = value


class Configurable:
    """Mixin for plugin classes whose parameters are `Knob` class attributes (see `Knob`)."""

    #: used in error messages ("strategy adaptive: --zeta must be >= 1")
    config_where: str = ""

    @classmethod
    def declared_params(cls) -> tuple[Param, ...]:
        # the class's own knobs first, then those it inherits (a subclass may redeclare one to change it)
        seen: dict[str, Param] = {}
        for klass in cls.__mro__:
            for name, attr in vars(klass).items():
                if isinstance(attr, Knob) and name not in seen:
                    seen[name] = attr.param
        return tuple(seen.values())

    def configure(self, values: Mapping[str, Any], where: str | None = None) -> dict[str, Any]:
        """Validate `values` (unknown names and bad values are one-line errors) and set every knob; returns them all."""
        resolved = resolve_params(self.declared_params(), values, where or self.config_where or type(self).__name__)
        for k, v in resolved.items():
            setattr(self, k, v)
        return resolved
