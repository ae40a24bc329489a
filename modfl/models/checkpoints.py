"""Loading an upstream (official) checkpoint's state dict into a GPD model plugin: the steps the models share."""

from __future__ import annotations

from typing import Mapping, Sequence

import torch

from modfl.errors import UserError


def _first(items: Sequence[str]) -> str:
    return f"{', '.join(items[:3])}{' ...' if len(items) > 3 else ''}"


def load_official_state_dict(model: torch.nn.Module, state_dict: Mapping[str, torch.Tensor], strict: bool, *,
                             shapes_of: str, keys_of: str, shape_hint: str = "") -> None:
    """Load an upstream state dict into `model`, with a leading `module.` (DataParallel) stripped.

    Mis-shaped keys always raise a UserError ("checkpoint shapes differ from `shapes_of`: ...`shape_hint`"); with
    `strict`, missing or unexpected keys do too ("checkpoint keys do not match `keys_of`: ..."); each names the first
    three.
    """
    sd = {k[len("module."):] if k.startswith("module.") else k: v for k, v in state_dict.items()}
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    wrong = [f"{k} {tuple(sd[k].shape)} (model {tuple(own[k].shape)})" for k in own
             if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
    if wrong:
        raise UserError(f"checkpoint shapes differ from {shapes_of}: {'; '.join(wrong[:3])}"
                        f"{' ...' if len(wrong) > 3 else ''}{shape_hint}")
    if strict and (missing or unexpected):
        parts = []
        if missing:
            parts.append(f"missing {_first(missing)}")
        if unexpected:
            parts.append(f"unexpected {_first(unexpected)}")
        raise UserError(f"checkpoint keys do not match {keys_of}: {'; '.join(parts)}")
    model.load_state_dict(sd, strict=strict)
