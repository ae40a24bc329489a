"""Codec specs as users write them (`--codec`, `--down-codec`, `[codec] up / down`; docs/architecture.md, "Codecs"):

    SPEC  := ENTRY ("," ENTRY)*        e.g. "int8", "topk:0.01", "backbone=int8,view=fp16", "int8,view=none"
    ENTRY := [MODULE "="] CODEC        an entry without a module sets the default of every module not named
    CODEC := NAME [":" ARG] ["+ef" | "-ef"]

Codec names are plugins (`modfl.codecs` entry points); `+ef` / `-ef` turn error feedback on / off against the codec's
default (top-k has it on).
"""

from __future__ import annotations

from typing import Sequence

from modfl.core import plugins
from modfl.core.codec import NONE, Codec, CodecError, CodecMap, Codecs, FocusPolicy
from modfl.errors import PluginError


def parse_codec(text: str, where: str = "--codec") -> Codec:
    body = text.strip()
    ef = None
    for suffix, value in (("+ef", True), ("-ef", False)):
        if body.endswith(suffix):
            body, ef = body[: -len(suffix)], value
    name, sep, arg = body.partition(":")
    if not name:
        raise CodecError(f"{where}: empty codec in {text!r}; e.g. --codec int8 or --codec topk:0.01")
    try:
        spec = plugins.load("codecs", name)
    except PluginError as e:
        raise CodecError(f"{where}: {e}") from None
    try:
        codec = spec.factory(arg if sep else None, ef)
    except CodecError as e:
        raise CodecError(f"{where}: {e}") from None
    if not isinstance(codec, Codec):
        raise PluginError(f"codec plugin {name} returned {type(codec).__name__}, not a modfl.core.codec.Codec")
    return codec


def parse_codec_map(text: str | None, modules: Sequence[str] | None = None, where: str = "--codec") -> CodecMap:
    """The codec of every module. `modules` (the model's, when known) checks the names an entry gives."""
    if text is None or not str(text).strip():
        return CodecMap()
    default: Codec = NONE
    per: dict[str, Codec] = {}
    seen_default = False
    for entry in str(text).split(","):
        mod, eq, codec_text = entry.partition("=")
        if not eq:
            if seen_default:
                raise CodecError(f"{where}: two default codecs in {text!r}; give one, and MODULE=CODEC for the rest")
            default, seen_default = parse_codec(entry, where), True
            continue
        mod = mod.strip()
        if modules is not None and mod not in modules:
            raise CodecError(f"{where}: unknown module {mod!r} in {text!r}; this model's modules are "
                             f"{', '.join(modules)}")
        if mod in per:
            raise CodecError(f"{where}: module {mod} is given twice in {text!r}")
        per[mod] = parse_codec(codec_text, where)
    return CodecMap(default, per)


def parse_policy(text: str | None, modules: Sequence[str] | None = None) -> FocusPolicy | None:
    """`focus:HI/LO` (e.g. focus:fp16/int8, focus:none/topk:0.01); "" or None: no policy."""
    if text is None or not str(text).strip():
        return None
    name, _, body = str(text).partition(":")
    hi, slash, lo = body.partition("/")
    if name != "focus" or not slash or not hi or not lo:
        raise CodecError(f"--codec-policy {text!r}: write focus:HI/LO, e.g. focus:fp16/int8 (the modules the "
                         "strategy picked get HI, a phase of every module LO)")
    return FocusPolicy(parse_codec_map(hi, modules, "--codec-policy HI"), parse_codec_map(lo, modules,
                                                                                          "--codec-policy LO"))


def parse_codecs(section, modules: Sequence[str] | None = None) -> Codecs:
    """A run's codecs from its `[codec]` table (up, down, policy)."""
    section = section or {}
    policy = parse_policy(section.get("policy"), modules)
    up = parse_codec_map(section.get("up"), modules, "[codec] up / --codec")
    if policy is not None and up.active:
        raise CodecError("give --codec or --codec-policy, not both: the policy chooses the uplink codec per phase")
    return Codecs(up, parse_codec_map(section.get("down"), modules, "[codec] down / --down-codec"), policy)
