"""Codecs in whole runs on the memory engine: the ledger is the bytes that travelled, the server's model stays every
client's, a resume with error feedback is bitwise, and `none` is the run without codecs (docs/architecture.md,
"Codecs")."""

from __future__ import annotations

import pytest
import torch

from fedutil import toy_federation
from modfl.core.codec import payload_bytes
from modfl.core.transport import Transport

STRATS = {"fedavg": {}, "static": {"modules": "cls_head,reg_head"}, "adaptive": {"zeta": 1}, "fedlama": {}, "iso": {}}


class Spy(Transport):
    """Counts payload_bytes of every message the loop hands the transport or gets back."""

    def __init__(self, inner):
        self.inner, self.up, self.down = inner, 0, 0

    def run_phase(self, work):
        self.down += payload_bytes(work.download) * len(work.clients)
        for reply in self.inner.run_phase(work):
            self.up += payload_bytes(reply.update) if work.upload_keys else 0
            yield reply

    def broadcast(self, clients, tensors):
        self.down += payload_bytes(tensors) * len(clients)
        self.inner.broadcast(clients, tensors)

    def client_states(self):
        return self.inner.client_states()

    def client_models(self, round):
        return self.inner.client_models(round)

    def load_client_states(self, states):
        self.inner.load_client_states(states)


def _run(strategy, codec="none", down="none", rounds=3, run_dir=None, **kw):
    if run_dir is not None:
        (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    asm = toy_federation(strategy, rounds=rounds, run_dir=run_dir, extra=STRATS[strategy], codec=codec,
                         down_codec=down, **kw)
    fed = asm.federation
    spy = Spy(fed.transport)
    fed.transport = spy
    return asm, fed, spy


@pytest.mark.parametrize("strategy", list(STRATS))
@pytest.mark.parametrize("codec,down", [("int8", "int8"), ("topk:0.05", "int8:stochastic"),
                                        ("int8:stochastic", "fp16"), ("cls_head=fp16", "none")])
def test_ledger_is_the_bytes_that_travelled_and_the_prediction(strategy, codec, down):
    asm, fed, spy = _run(strategy, codec, down)
    predicted = []
    real = fed.phase_bytes
    fed.phase_bytes = lambda plan: predicted.append(real(plan)) or predicted[-1]
    fed.run()
    assert fed.ledger.total("up") == spy.up and fed.ledger.total("down") == spy.down
    phases = [ln for ln in fed.metrics_lines if ln["type"] == "phase"]
    assert [ln["bytes_up"] + ln["bytes_down"] for ln in phases] == predicted
    if strategy != "iso":
        assert fed.ledger.total() > 0


@pytest.mark.parametrize("strategy", ["fedavg", "adaptive", "static"])
def test_coded_downlink_keeps_every_client_equal_to_the_server(strategy):
    asm, fed, spy = _run(strategy, "topk:0.1", "int8:stochastic", rounds=4)
    fed.run()
    for node in spy.inner.runners.values():
        for k in fed.key_module:
            assert torch.equal(node.state[k], fed.global_state[k]), k
            assert torch.equal(node.coding.mirror[k], fed.global_state[k]), k


def test_codecs_compress_and_none_is_the_run_without_codecs():
    plain = _run("adaptive")[1]
    plain.run()
    explicit = toy_federation("adaptive", rounds=3, extra=STRATS["adaptive"], codec="none,cls_head=none").federation
    explicit.run()
    assert explicit.coding is None
    assert explicit.ledger.rows == plain.ledger.rows
    assert all(torch.equal(plain.global_state[k], explicit.global_state[k]) for k in plain.global_state)
    coded = _run("adaptive", "int8", "int8")[1]
    coded.run()
    assert coded.ledger.total("up") < 0.3 * plain.ledger.total("up")
    s = coded.summary()["codec"]
    assert s["up"] == "int8" and s["down"] == "int8" and s["lossless_up"] == []
    assert plain.summary()["codec"]["lossless_up"] == list(plain.partition.names)


def test_resume_with_error_feedback_is_bitwise(tmp_path):
    kw = dict(codec="topk:0.05", down="int8:stochastic")
    ref = _run("adaptive", rounds=4, run_dir=tmp_path / "ref", **kw)[1]
    ref.run()
    first = _run("adaptive", rounds=2, run_dir=tmp_path / "cut", **kw)[1]
    first.run()
    resumed = _run("adaptive", rounds=4, run_dir=tmp_path / "cut", **kw)[1]
    assert resumed.resume() == 2
    assert resumed.coding.held      # who holds what came back from the checkpoint
    resumed.run()
    for k in ref.global_state:
        assert torch.equal(ref.global_state[k], resumed.global_state[k]), k
    assert ref.ledger.rows == resumed.ledger.rows
    for cid, node in ref.transport.inner.runners.items():
        other = resumed.transport.inner.runners[cid]
        assert set(node.coding.residual) == set(other.coding.residual) and node.coding.residual
        for k, v in node.coding.residual.items():
            assert torch.equal(v, other.coding.residual[k])


def test_focus_policy_gives_the_picked_modules_more_bits():
    fed = _run("adaptive", codec="none", codec_policy="focus:fp16/int8")[1]
    fed.run()
    rows = fed.ledger.by("phase", "direction")
    plain = _run("adaptive")[1]
    plain.run()
    base = plain.ledger.by("phase", "direction")
    # phase 1 (every module) in int8: ~1/4; phase 2 (the picked module) in fp16: exactly half of the plain bytes
    # plus its key header (4 bytes per key)
    assert rows[("full", "up")] < 0.3 * base[("full", "up")]
    n_keys = sum(1 for k, m in fed.key_module.items())
    assert base[("partial", "up")] / 2 <= rows[("partial", "up")] <= base[("partial", "up")] / 2 + 4 * n_keys * 4 * 3
    assert fed.summary()["codec"]["policy"] == "focus:fp16/int8"


@pytest.mark.parametrize("args,msg", [
    (["--codec", "zip"], "unknown codec 'zip'; known codecs"),
    (["--codec", "x=int8"], "unknown module 'x'"),
    (["--codec", "topk"], "--codec topk:0.01"),
    (["--down-codec", "int8:fast"], "'stochastic' or 'nearest'"),
    (["--codec", "int8", "--codec-policy", "focus:fp16/int8"], "not both"),
    (["--codec-policy", "focus:fp16"], "focus:HI/LO"),
])
def test_bad_codec_flags_are_one_line_refusals_that_leave_nothing(capsys, tmp_path, args, msg):
    from cliutil import main
    code, _, err = main(capsys, "train", "--model", "toy", "--rounds", "1", "--out", str(tmp_path), *args)
    assert code == 2 and msg in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_resume_keeps_the_codecs(capsys, tmp_path):
    from cliutil import main
    code, out, err = main(capsys, "train", "--model", "toy", "--rounds", "1", "--out", str(tmp_path), "--codec",
                          "int8", "--json")
    assert code == 0, err
    run = next(tmp_path.iterdir())
    code, _, err = main(capsys, "train", "--resume", str(run), "--rounds", "2", "--codec", "fp16")
    assert code == 2 and "--codec cannot change" in err, err
    code, _, err = main(capsys, "train", "--resume", str(run), "--rounds", "2", "--codec", "int8")
    assert code == 0, err


def test_a_run_says_which_modules_its_codec_carried_losslessly():
    from modfl.reporting.progress import codec_line
    fed = toy_federation("fedavg", rounds=1, codec="fp16", down_codec="int8").federation
    for k, m in fed.key_module.items():
        if m == "cls_head":
            fed.space.dtypes[k] = torch.float16        # as if the module's tensors were float16
    s = fed.codec_summary()
    assert s["lossless_up"] == ["cls_head"] and s["lossless_down"] == []
    assert codec_line(s) == "codecs: up fp16, down int8; lossless up for cls_head"
    assert codec_line(toy_federation("fedavg", rounds=1).federation.codec_summary()) == ""
