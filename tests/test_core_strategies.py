import pytest
import torch

from modfl.core.statedict import states_equal
from modfl.core.transport import PhaseWork
from modfl.errors import ConfigError
from modfl.strategies.adaptive import top_zeta

from fedutil import toy_federation


def test_top_zeta_ties_go_to_module_order():
    order = ("m1", "m2", "m3", "m4", "m5")
    s = {"m1": 0.2, "m2": 0.5, "m3": 0.5, "m4": 0.9, "m5": 0.5}
    assert top_zeta(s, order, 2) == ("m2", "m4")
    assert top_zeta(s, order, 3) == ("m2", "m3", "m4")
    assert top_zeta({m: 0.0 for m in order}, order, 2) == ("m1", "m2")


def _bytes(asm, modules):
    return sum(asm.federation.ctx.module_bytes[m] for m in modules)


def test_fedavg_ledger_equals_n_w_2R_plus_1():
    asm = toy_federation("fedavg", clients=3, rounds=4)
    s = asm.federation.run()
    n, R, w = 3, 4, asm.federation.ctx.model_bytes
    assert s["bytes_total"] == n * w * (2 * R + 1)
    assert s["bytes_up"] == n * w * R
    assert asm.strategy.label() == "t1"


def test_static_ledger_equals_paper_formula_and_m_notation():
    asm = toy_federation("static", clients=3, rounds=3, extra={"modules": "35"})
    assert asm.strategy.chosen == ("fusion", "reg_head")
    assert asm.strategy.label() == "m35"
    s = asm.federation.run()
    n, R, w = 3, 3, asm.federation.ctx.model_bytes
    wm = _bytes(asm, ("fusion", "reg_head"))
    assert s["bytes_total"] == 2 * n * R * (w + wm) + n * w
    est = asm.strategy.estimate_cost(asm.federation.ctx)
    assert est.exact and est.low == s["bytes_total"]


def test_adaptive_ledger_and_selection_follow_similarity():
    asm = toy_federation("adaptive", clients=4, rounds=3, extra={"zeta": 2})
    fed = asm.federation
    s = fed.run()
    n, w = 4, fed.ctx.model_bytes
    hist = asm.strategy.history
    assert len(hist) == 3
    for h in hist:
        assert tuple(h["selected"]) == top_zeta(h["similarity"], fed.ctx.modules, 2)
    expected = sum(2 * n * (w + _bytes(asm, h["selected"])) for h in hist) + n * w
    assert s["bytes_total"] == expected
    est = asm.strategy.estimate_cost(fed.ctx)
    assert est.low <= s["bytes_total"] <= est.high and not est.exact
    # the similarity logged per phase-1 equals what the strategy selected on
    full = [ln for ln in fed.metrics_lines if ln.get("phase") == "full"]
    assert [ln["similarity"] for ln in full] == [h["similarity"] for h in hist]


def test_iso_sends_nothing_and_evaluates_clients():
    asm = toy_federation("iso", clients=3, rounds=2)
    s = asm.federation.run()
    assert s["bytes_total"] == 0 and asm.federation.ledger.rows == []
    ev = s["final_eval"]
    assert "test/accuracy" in ev and "test/accuracy_std" in ev
    states = asm.transport.client_states()
    assert not states_equal(states[0], states[1])     # they really trained alone


def test_clients_hold_the_global_model_at_every_phase_start():
    """What the ledger counts is exactly what clients need: their rebuilt model equals the server's."""
    asm = toy_federation("adaptive", clients=3, rounds=3)
    fed = asm.federation
    checks = []
    orig = asm.transport.run_phase

    def spy(work: PhaseWork):
        for cid in work.clients:
            st = dict(asm.transport.runners[cid].state)
            for k, v in work.download.items():
                st[k] = v
            keys = list(fed.key_module)
            checks.append(states_equal(st, fed.global_state, keys))
        return orig(work)

    asm.transport.run_phase = spy
    fed.run()
    assert checks and all(checks)


def test_frozen_modules_are_bitwise_unchanged_after_phase2_update():
    asm = toy_federation("static", clients=2, rounds=1, extra={"modules": "45"})
    fed = asm.federation
    runner = asm.transport.runners[0]
    before = {k: v.clone() for k, v in runner.state.items()}
    trained = ("cls_head", "reg_head")
    up = tuple(fed.partition.keys_of(fed.global_state, trained))
    work = PhaseWork(0, 1, "partial", (0,), {}, trained, None, up, 2)
    reply = runner.work(work)
    after = runner.state
    for k in before:
        if fed.partition.module_of(k) in trained:
            continue
        assert torch.equal(before[k], after[k]), f"{k} changed although its module was frozen"
    assert before["encoder.1.num_batches_tracked"].item() == after["encoder.1.num_batches_tracked"].item()
    assert any(not torch.equal(before[k], after[k]) for k in up), "trained modules did not change"
    assert set(reply.update) == set(up)


def test_frozen_modules_get_no_grad_and_no_optimizer_state(monkeypatch):
    from modfl.core import trainer
    seen = {}
    real_adam = torch.optim.Adam

    def spy_adam(params, **kw):
        params = list(params)
        seen["n"] = len(params)
        return real_adam(params, **kw)

    monkeypatch.setattr(torch.optim, "Adam", spy_adam)
    asm = toy_federation("fedavg", clients=1, rounds=1)
    model, part = asm.model, asm.partition
    modes = []
    model.encoder[1].register_forward_hook(lambda mod, i, o: modes.append(mod.training))
    stats = trainer.local_update(model, part, asm.task.client_dataset(0), asm.task.collate, ("cls_head",), 1, 8, 0)
    assert stats.steps > 0
    assert seen["n"] == 2     # cls_head weight + bias only
    assert modes and not any(modes), "BatchNorm of a frozen module ran in train mode"
    modes.clear()
    trainer.local_update(model, part, asm.task.client_dataset(0), asm.task.collate, ("encoder",), 1, 8, 0)
    assert modes and all(modes)
    for p in model.parameters():
        p.grad = None
    trainer.local_update(model, part, asm.task.client_dataset(0), asm.task.collate, ("cls_head",), 1, 8, 0)
    assert all(p.grad is None for n, p in model.named_parameters() if not n.startswith("cls_head."))


def test_zeta_out_of_range_and_bad_modules():
    with pytest.raises(ConfigError, match="zeta must be in 1..5"):
        toy_federation("adaptive", extra={"zeta": 6})
    # the declared lower bound refuses zeta = 0 when the config is resolved, before any model is built
    with pytest.raises(ConfigError, match="--zeta must be >= 1; got 0"):
        toy_federation("adaptive", extra={"zeta": 0})
    with pytest.raises(ConfigError, match="unknown module 'headz'"):
        toy_federation("static", extra={"modules": "headz"})
    with pytest.raises(ConfigError, match="needs --modules"):
        toy_federation("static")


def test_budget_stops_before_exceeding():
    asm = toy_federation("fedavg", clients=2, rounds=10)
    w = asm.federation.ctx.model_bytes
    # initial round costs 2*(w+w+w) = 6w; later rounds 4w: a budget of 12w allows rounds 0 and 1 (10w) only
    asm.federation.budget_bytes = 12 * w
    s = asm.federation.run()
    assert s["rounds_completed"] == 2 and s["bytes_total"] == 10 * w <= 12 * w
    assert "budget" in s["stopped"]


def test_federation_aggregates_in_client_order_whatever_order_replies_arrive():
    """A transport that answers in a shuffled order (network, file drop) gives the bitwise-same run."""
    import random

    def shuffled(transport, seed):
        inner = transport.run_phase

        def run_phase(work):
            replies = list(inner(work))
            random.Random(seed + work.round * 10 + work.phase_index).shuffle(replies)
            assert [r.client_id for r in replies] != sorted(r.client_id for r in replies) or len(replies) < 3
            yield from replies
        transport.run_phase = run_phase

    ref = toy_federation("adaptive", clients=5, rounds=2, extra={"zeta": 2})
    ref.federation.run()
    other = toy_federation("adaptive", clients=5, rounds=2, extra={"zeta": 2})
    shuffled(other.transport, 7)
    other.federation.run()
    assert states_equal(ref.federation.global_state, other.federation.global_state)
    sims = [ln["similarity"] for ln in ref.federation.metrics_lines if ln.get("type") == "phase"]
    assert sims == [ln["similarity"] for ln in other.federation.metrics_lines if ln.get("type") == "phase"]


def test_federation_refuses_duplicate_or_foreign_replies():
    from modfl.core.transport import Reply

    fed = toy_federation("fedavg", clients=3, rounds=1)
    inner = fed.transport.run_phase

    def dup(work):
        replies = list(inner(work))
        yield from replies + [Reply(replies[0].client_id, 1, replies[0].update, 0.0, {})]
    fed.transport.run_phase = dup
    with pytest.raises(RuntimeError, match="unexpected reply from client 0"):
        fed.federation.run()


def test_a_transport_plugin_is_selected_by_name_and_gives_the_same_run(monkeypatch):
    """`--transport NAME` picks a registered transport; one that answers out of order changes nothing (bitwise)."""
    from modfl.core import plugins
    from modfl.core.plugins import TransportSpec
    from modfl.transports.memory import MemoryTransport

    class Reversed(MemoryTransport):
        def run_phase(self, work):
            yield from reversed(list(super().run_phase(work)))

    monkeypatch.setitem(plugins._cache, ("transports", "reversed"),
                        TransportSpec("reversed", "memory, replies in reverse client order",
                                      lambda nodes, ctx: Reversed(nodes)))
    ref = toy_federation("adaptive", clients=4, rounds=2, extra={"zeta": 2})
    ref.federation.run()
    other = toy_federation("adaptive", clients=4, rounds=2, extra={"zeta": 2}, transport="reversed")
    assert isinstance(other.transport, Reversed) and other.config["run"]["transport"] == "reversed"
    other.federation.run()
    assert states_equal(ref.federation.global_state, other.federation.global_state)


def test_unknown_transport_is_a_one_line_error_listing_the_known_ones():
    from modfl.errors import PluginError

    with pytest.raises(PluginError, match=r"unknown transport 'carrier-pigeon'; known transports: .*memory"):
        toy_federation("fedavg", transport="carrier-pigeon")
