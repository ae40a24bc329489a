"""`modfl cost --codec ...`: the bytes a run with codecs will bill, by planning its phases without training.

A codec's payload is a function of the vector's length (docs/architecture.md, "Codecs"), so the bytes of each message
follow from the phase plan and from which receivers hold the server's mirror (the first downlink of a key goes as
values). The simulation walks the strategy's rounds with `plan_phase` and the server's own `ServerCoding.phase_bytes`
- the functions the loop bills with - so for a strategy whose plan does not depend on training (`estimate_cost` says
exact) the figure is the ledger's, to the byte. For one that selects modules by S_m it runs twice, with S_m ordered so
that the cheapest and then the dearest modules are picked: the bounds of that selection. A strategy that adapts on
other signals (FedLAMA's intervals, from the clients' spread) gets its own bounds scaled by the codecs' byte ratio on
a simulated plan, marked approximate.
"""

from __future__ import annotations

from typing import Mapping

import torch

from modfl.core.codec import Codecs
from modfl.core.coding import KeySpace, ServerCoding
from modfl.core.plan import plan_phase
from modfl.core.strategy import PhaseResult, StrategyContext


def _fake_similarity(ctx: StrategyContext, coding: ServerCoding, cheap_first: bool) -> dict[str, float]:
    """S_m that ranks the modules by their coded upload bytes: highest S_m for the cheapest (or the dearest)."""
    size = {m: coding.phase_bytes((), (), [k for k, mm in ctx.key_module.items() if mm == m], (m,), (0,))[1]
            for m in ctx.modules}
    ranked = sorted(ctx.modules, key=lambda m: (size[m], ctx.modules.index(m)), reverse=not cheap_first)
    return {m: 1.0 - i / (len(ranked) + 1) for i, m in enumerate(ranked)}


def dry_result(r: int, phase, plan, state: Mapping[str, torch.Tensor], similarity: Mapping[str, float]) -> PhaseResult:
    """What a planned phase tells its strategy when nothing trains (dry runs: `modfl cost`): uniform weights, the given
    S_m for the uploaded modules, zero updates and spreads."""
    zeros = {k: 0.0 for k in plan.upload}
    return PhaseResult(round=r, phase=phase, participants=plan.clients,
                       weights={c: 1.0 / len(plan.clients) for c in plan.clients},
                       similarity={m: similarity[m] for m in plan.uploaded} if phase.similarity else {},
                       update={k: torch.zeros(state[k].shape) for k in plan.upload},
                       key_sq_norm_weighted=zeros, key_sq_norm_mean=dict(zeros))


def simulate_bytes(strategy, ctx: StrategyContext, state: Mapping[str, torch.Tensor], codecs: Codecs,
                   cheap_first: bool = True, asked: list | None = None) -> int:
    """The ledger total of a run of `strategy` (already `setup(ctx)`) with `codecs`, without training. `asked`, when
    given, gains True if a phase asked for S_m (the plan then depends on it)."""
    coding = ServerCoding(codecs, KeySpace(state, ctx.key_module), state, ctx.seed, ctx.modules)
    similarity = _fake_similarity(ctx, coding, cheap_first)
    total = 0
    for r in range(ctx.rounds):
        phase = strategy.begin_round(r)
        while phase is not None:
            plan = plan_phase(ctx, phase, where=f"strategy {strategy.label()}, round {r}")
            down, up = coding.phase_bytes(plan.download, plan.broadcast, plan.upload, plan.trained, plan.clients)
            total += len(plan.clients) * (down + up)
            coding.delivered(plan.download, plan.clients)
            coding.delivered(plan.broadcast, plan.clients)
            if phase.similarity and asked is not None:
                asked.append(True)
            phase = strategy.end_phase(r, phase, dry_result(r, phase, plan, state, similarity))
    return total
