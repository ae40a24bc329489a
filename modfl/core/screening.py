"""What makes an update unusable before it reaches any aggregation rule: a NaN or Inf, or values whose squares
overflow float32 (the accumulator's float32 squared norms). Every transport that takes updates from clients it does not
run screens them here — the file drop quarantines such an update, Flower leaves its node out of the phase — and a
sender checks its own before it publishes (docs/architecture.md, "Robust aggregation").
"""

from __future__ import annotations

import math
from typing import Mapping

import torch


def all_finite(t: torch.Tensor) -> bool:
    # A NaN or Inf anywhere makes the sum NaN or Inf whatever the order of additions, so a finite sum proves every value
    # finite in one reduction without a temporary; only a non-finite sum (a bad value, or an overflow of large finite
    # values) pays for the exact element-wise test. About 20x cheaper than isfinite().all() on a 12.8 MB update.
    return math.isfinite(float(t.sum())) or bool(torch.isfinite(t).all())


def non_finite(tensors: Mapping[str, torch.Tensor]) -> str | None:
    """The name of the first floating tensor (in name order) holding a NaN or Inf, else None: what `open_message`
    refuses, for a sender to check before it signs and publishes."""
    for n in sorted(tensors):
        t = tensors[n].detach()
        if t.is_floating_point() and t.numel() and not all_finite(t.reshape(-1)):
            return n
    return None


# The federation's accumulator refuses a tensor whose squared norm exceeds float32's range (core/accumulator.py), and
# a refusal there stops the server. What would come close is refused before (a margin of 4 in the square): an enrolled
# client's finite but enormous update is quarantined with its reason, and never stops the federation.
SQ_NORM_LIMIT = float(torch.finfo(torch.float32).max) / 4


def too_large_to_average(tensors: Mapping[str, torch.Tensor]) -> str | None:
    """The name of the first floating tensor (in name order) whose squared norm exceeds `SQ_NORM_LIMIT`, else None.
    One min/max reduction per tensor; only a tensor whose largest value could reach the limit pays for its norm."""
    for n in sorted(tensors):
        t = tensors[n].detach().reshape(-1)
        if not t.is_floating_point() or not t.numel():
            continue
        lo, hi = torch.aminmax(t)
        m = max(abs(float(lo)), abs(float(hi)))
        if m * m * t.numel() <= SQ_NORM_LIMIT:
            continue
        if not float(torch.linalg.vector_norm(t, dtype=torch.float64)) ** 2 <= SQ_NORM_LIMIT:
            return n
    return None


class Unusable(Exception):
    """An update the server cannot aggregate; `str(e)` is the reason a transport records (quarantine, closure)."""


def decoded_for_screening(decode, update: Mapping[str, torch.Tensor]) -> Mapping[str, torch.Tensor]:
    """What the server would aggregate of `update` (`PhaseWork.decode_upload`, None: the update itself); a coded
    update that does not decode raises Unusable with the reason."""
    if decode is None:
        return update
    from modfl.core.codec import CodecError
    try:
        return decode(update)
    except CodecError as e:
        raise Unusable(str(e)) from None
    except (ValueError, RuntimeError, IndexError) as e:      # a codec plugin's own failure
        raise Unusable(f"coded update does not decode ({type(e).__name__}: {str(e)[:120]})") from None


def unusable_values(tensors: Mapping[str, torch.Tensor]) -> str | None:
    """Why these (decoded) tensors cannot be averaged — a NaN/Inf, or values whose squares overflow — or None."""
    bad = non_finite(tensors)
    if bad is not None:
        return f"tensor {bad!r} holds NaN or Inf"
    big = too_large_to_average(tensors)
    if big is not None:
        return f"tensor {big!r} has values too large to average (its squared norm is beyond float32's range)"
    return None
