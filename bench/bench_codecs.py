"""Codec throughput on a `paper` EconomicGrasp update (docs/BENCHMARKS.md, "Codecs").

    .venv/bin/python bench/bench_codecs.py [--repeats 7] [--threads 1 2] [--clients 20]

1. Encode (client side, `encode_message`: flatten each module, encode, and for error feedback the residual) and
   decode (server side, `decode_message`: the exact layout check, decode, split back into keys) of one update of the
   `paper` preset's travelling tensors (3.2 M float32, 12.8 MB), per codec, against a plain copy (`clone`) of the same
   tensors in the same run: the ratio is copy seconds / codec seconds (higher = cheaper).
2. The aggregation of `--clients` int8 updates (decode + `UpdateAccumulator` with S_m) against the same accumulator on
   the float32 updates, in the same run.

Best of `--repeats`, interleaved, so load changes hit every variant alike.
"""

from __future__ import annotations

import argparse
import time

import torch

from modfl.core.accumulator import UpdateAccumulator
from modfl.core.codecspec import parse_codec_map
from modfl.core.coding import KeySpace, decode_message, encode_message
from modfl.core.partition import is_travelling
from modfl.models.economicgrasp_plugin import PLUGIN as ECONOMICGRASP

from bench_aggregation import interleaved_best     # bench/: the same best-of-repeats, interleaved

CODECS = ("fp16", "bf16", "int8", "int8:stochastic", "topk:0.01")


def paper_update(seed=0):
    model = ECONOMICGRASP.factory("paper")
    part = model.partition()
    state = {k: v for k, v in model.state_dict().items() if is_travelling(v)}
    key_module = {k: part.module_of(k) for k in state}
    g = torch.Generator().manual_seed(seed)
    update = {k: torch.randn(v.shape, generator=g) * 1e-3 for k, v in state.items()}
    return update, KeySpace(state, key_module), key_module


def codec_rows(update, space, repeats):
    keys = list(update)
    mb = sum(t.numel() * 4 for t in update.values()) / 1e6
    rows = []
    for spec in CODECS:
        codecs = parse_codec_map(spec)
        residual = {}
        msg, _ = encode_message(update, keys, space, codecs, (0, 1), residual)
        copy_s, enc_s, dec_s = interleaved_best([
            lambda: {k: v.clone() for k, v in update.items()},
            lambda: encode_message(update, keys, space, codecs, (0, 1), residual),
            lambda: decode_message(msg, keys, space, codecs, "bench")], repeats)
        sent = sum(t.numel() * t.element_size() for t in msg.values()) / 1e6
        rows.append((spec, sent, mb, copy_s, enc_s, dec_s))
    return rows


def aggregation_row(update, space, key_module, clients, repeats):
    keys = list(update)
    groups = {}
    for k in keys:
        groups.setdefault(key_module[k], []).append(k)
    g = torch.Generator().manual_seed(1)
    ups = [{k: v + torch.randn(v.shape, generator=g) * 1e-3 for k, v in update.items()} for _ in range(clients)]
    int8 = parse_codec_map("int8")
    msgs = [encode_message(u, keys, space, int8, (0, c))[0] for c, u in enumerate(ups)]

    def plain():
        acc = UpdateAccumulator(groups, update, similarity=True)
        for c, u in enumerate(ups):
            acc.add(c, 10 + c, u)
        acc.finalize()

    def coded():
        acc = UpdateAccumulator(groups, update, similarity=True)
        for c, m in enumerate(msgs):
            acc.add(c, 10 + c, decode_message(m, keys, space, int8, "bench")[0])
        acc.finalize()
    return interleaved_best([plain, coded], repeats)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--clients", type=int, default=20)
    a = ap.parse_args()
    update, space, key_module = paper_update()
    for t in a.threads:
        torch.set_num_threads(t)
        print(f"\n## {t} thread(s): one `paper` update, {len(update)} tensors")
        print("| codec | sent MB | of 12.8 MB | copy s | encode s | decode s | copy/encode | copy/decode |")
        print("|---|---|---|---|---|---|---|---|")
        for spec, sent, mb, cs, es, ds in codec_rows(update, space, a.repeats):
            print(f"| {spec} | {sent:.3f} | {sent / mb:.4f} | {cs:.4f} | {es:.4f} | {ds:.4f} | {cs / es:.2f} | "
                  f"{cs / ds:.2f} |")
        plain_s, coded_s = aggregation_row(update, space, key_module, a.clients, max(3, a.repeats // 2))
        print(f"\naggregation of {a.clients} updates with S_m: float32 {plain_s:.3f} s, int8 (decode + same "
              f"accumulator) {coded_s:.3f} s, ratio float32/int8 {plain_s / coded_s:.2f}")


if __name__ == "__main__":
    main()
