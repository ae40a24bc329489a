"""File-drop server throughput: one phase of 20 client updates of the EconomicGrasp `paper` preset (12.8 MB each) read,
verified and accumulated from the drop by the filedrop transport, against the in-memory path (the same
`UpdateAccumulator` fed the same tensors, already in memory), in the same run.

    .venv/bin/python bench/bench_filedrop_server.py [--clients 20] [--repeats 3] [--dir DIR]

`drop` is `FileDropTransport.run_phase` exactly as `modfl drop serve` runs it (signature, enrolled key, round/phase/base
binding, sample cap, tensor spec, payload digest, finiteness, keeping each accepted file until the round's checkpoint
(a hard link into the state directory, synced before the phase's broadcast; the kept copies are removed before each
timed call, so every call pays for keeping all 20), the quarantine sweep of the outboxes, an empty broadcast), with every reply added to an `UpdateAccumulator` with similarity on (the adaptive method's full phase),
in client-id order as the federation loop does. `memory` feeds that accumulator the same tensors. `raw` is the
unchecked baseline: `safetensors.torch.load_file` of each file + the same accumulation. The updates are written once
before timing (not timed: that is the clients' cost, see bench_filedrop.py), so the files are read from the page cache:
this measures the server's CPU cost, not the disk or the sync. Best of --repeats, interleaved.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from safetensors.torch import load_file

from modfl.core.accumulator import UpdateAccumulator
from modfl.core.transport import PhaseWork
from modfl.transports.filedrop import DropLayout, enroll, init_server_state, load_server_state, pack, publish, read_bundle
from modfl.transports.filedrop.server import DropPending, FileDropTransport


def paper_state() -> dict[str, torch.Tensor]:
    from modfl.models.economicgrasp import build_model
    sd = build_model("paper").state_dict()
    return {k: v.detach().clone() for k, v in sd.items() if v.is_floating_point()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dir", type=Path, default=None, help="where the drop goes (default: a temporary directory)")
    a = ap.parse_args()
    template = paper_state()
    keys = sorted(template)
    nbytes = sum(t.numel() * t.element_size() for t in template.values())
    g = torch.Generator().manual_seed(0)
    updates = [{k: (torch.randn(v.shape, generator=g) * 1e-3).to(v.dtype) for k, v in template.items()}
               for _ in range(a.clients)]
    names = [f"c{i:03d}" for i in range(a.clients)]
    groups = {"all": keys}

    with tempfile.TemporaryDirectory(dir=a.dir) as d:
        d = Path(d)
        layout = DropLayout(d / "drop")
        init_server_state(d / "state", drop=layout.root)
        for n in names:
            enroll(d / "state", n, 100, d / "bundles" / n, drop=layout.root)
        st = load_server_state(d / "state")
        # once: the setup call below returns (DropPending) instead of waiting for updates that are not written yet
        tr = FileDropTransport(layout, st, names, template, once=True)
        work = PhaseWork(3, 0, "full", tuple(range(a.clients)), {}, ("all",), None, tuple(keys), 1)
        # publish the work (what run_phase does first), then every client's signed update against its digest
        try:
            next(tr.run_phase(work))
        except DropPending:
            pass
        wd = tr._phase[3]
        for i, n in enumerate(names):
            b = read_bundle(d / "bundles" / n)
            publish(layout.update_path(n, 3, 0),
                    pack("update", updates[i], {"federation": st.federation, "round": 3, "phase": 0,
                                                "phase_name": "full", "sender": n, "base": wd,
                                                "body": {"samples": 100, "seconds": 1.0, "metrics": {}}}, b.key))
        file_mb = layout.update_path(names[0], 3, 0).stat().st_size / 1e6

        def via_drop():
            acc = UpdateAccumulator(groups, template, similarity=True)
            n = 0
            for reply in tr.run_phase(work):
                acc.add(reply.client_id, reply.num_samples, reply.update)
                n += 1
            assert n == a.clients
            agg = acc.finalize()
            tr.broadcast(tuple(range(a.clients)), {})     # closes the phase: the kept files are synced first
            return agg

        def in_memory():
            acc = UpdateAccumulator(groups, template, similarity=True)
            for i in range(a.clients):
                acc.add(i, 100, updates[i])
            return acc.finalize()

        def raw():
            acc = UpdateAccumulator(groups, template, similarity=True)
            for i, n in enumerate(names):
                acc.add(i, 100, load_file(layout.update_path(n, 3, 0)))
            return acc.finalize()

        ra, rb = via_drop(), in_memory()          # warm up; and the drop must give the memory path's result bitwise
        assert all(torch.equal(ra.update[k], rb.update[k]) for k in keys) and ra.similarity == rb.similarity
        raw()
        best = {"drop": float("inf"), "memory": float("inf"), "raw": float("inf")}
        for _ in range(a.repeats):
            for name, fn in (("drop", via_drop), ("memory", in_memory), ("raw", raw)):
                tr._prune_accepted(None)          # untimed: a fresh phase, nothing kept yet
                t0 = time.perf_counter()
                fn()
                best[name] = min(best[name], time.perf_counter() - t0)
    total = a.clients * nbytes / 1e6
    print(f"{a.clients} updates x {nbytes / 1e6:.2f} MB payload ({file_mb:.2f} MB file), {len(keys)} tensors each; "
          f"best of {a.repeats}, torch threads {torch.get_num_threads()}")
    for name in ("drop", "memory", "raw"):
        t = best[name]
        print(f"  {name:7s} {t:7.2f} s   {a.clients / t:6.1f} updates/s   {total / t:7.1f} MB/s   "
              f"{best[name] / best['memory']:.2f}x memory")
    print(f"  drop - memory = {(best['drop'] - best['memory']) / a.clients * 1e3:.1f} ms per update "
          f"(read + verify)")


if __name__ == "__main__":
    main()
