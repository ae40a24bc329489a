"""File-drop wire cost: pack + sign + publish + open + verify + load of one client update of the EconomicGrasp `paper`
preset (every floating-point tensor of its state dict: 3,197,282 values, 12.8 MB), against a raw safetensors write +
read of the same tensors in the same run and directory.

    .venv/bin/python bench/bench_filedrop.py [--repeats 7] [--dir DIR]

Baselines: `raw+fsync` = `safetensors.torch.save` to bytes, write, fsync, then `load_file` (the same durability as
`publish`, without signing or checks); `raw` = `save_file` + `load_file` with no fsync. Prints best-of-repeats seconds
per step and the ratios modfl / baseline (lower is better; the target is <= 1.5x against raw+fsync), and the time of
one pass of the payload digest (BLAKE3, one thread, as `pack` and `open_message` compute it) and, for comparison, of
sha256 (the digest of format version 1): the format hashes the payload once when packing and once when opening, which
no checked format avoids, so `raw+fsync + 2 digests` is the floor.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import tempfile
import time
from pathlib import Path

import blake3
import torch
from safetensors.torch import load_file, save, save_file

from modfl.transports.filedrop import generate_key, open_message, pack, publish


def paper_update() -> dict[str, torch.Tensor]:
    from modfl.models.economicgrasp import build_model

    g = torch.Generator().manual_seed(0)
    sd = build_model("paper").state_dict()
    # an update carries the floating tensors (parameters and float buffers); random values like a real dw
    return {k: torch.randn(v.shape, generator=g).to(v.dtype) for k, v in sd.items() if v.is_floating_point()}


def interleaved_best(fns, repeats):
    """Best-of-repeats seconds for each function, run round-robin so load changes hit all of them alike."""
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--dir", type=Path, default=None, help="where the files go (default: a temporary directory)")
    a = ap.parse_args()
    tensors = paper_update()
    numel = sum(t.numel() for t in tensors.values())
    nbytes = sum(t.numel() * t.element_size() for t in tensors.values())
    key = generate_key()
    pub = key.public_key()
    fields = dict(federation="fed-bench", round=3, phase=1, phase_name="full", sender="c1", base="ab" * 32,
                  body={"samples": 100, "keys": sorted(tensors)})
    expect = dict(federation="fed-bench", kind="update", sender="c1", round=3, phase=1, base="ab" * 32)
    with tempfile.TemporaryDirectory(dir=a.dir) as d:
        d = Path(d)
        p_drop, p_raw, p_plain = d / "u.safetensors", d / "raw.safetensors", d / "plain.safetensors"
        out = {}

        def modfl_full():
            publish(p_drop, pack("update", tensors, fields, key))
            m = open_message(p_drop, pub, expect)
            assert len(m.tensors) == len(tensors)

        def raw_fsync():
            data = save(tensors)
            with open(p_raw, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            assert len(load_file(p_raw)) == len(tensors)

        def raw_plain():
            save_file(tensors, p_plain)
            assert len(load_file(p_plain)) == len(tensors)

        def step_pack():
            out["data"] = pack("update", tensors, fields, key)

        def step_publish():
            publish(p_drop, out["data"])

        def step_open():
            open_message(p_drop, pub, expect)

        blob = bytes(save(tensors))

        def blake3_once():
            blake3.blake3(blob, max_threads=1).digest()

        def sha256_once():
            hashlib.sha256(blob).digest()

        modfl_full(), raw_fsync(), raw_plain()           # warm the page cache and allocator
        t_modfl, t_rawf, t_raw = interleaved_best([modfl_full, raw_fsync, raw_plain], a.repeats)
        t_pack, t_pub, t_open, t_b3, t_sha = interleaved_best(
            [step_pack, step_publish, step_open, blake3_once, sha256_once], a.repeats)
        size = p_drop.stat().st_size
    print(f"update: {len(tensors)} tensors, {numel:,} values, {nbytes / 1e6:.2f} MB payload, {size / 1e6:.2f} MB file")
    print(f"modfl pack+sign+publish+open+verify+load  {t_modfl * 1e3:8.1f} ms")
    print(f"  pack+sign {t_pack * 1e3:.1f} ms   publish (write+fsync+rename) {t_pub * 1e3:.1f} ms   "
          f"open+verify+load {t_open * 1e3:.1f} ms")
    print(f"  of which the payload digest (blake3, 1 thread), once per side: 2 x {t_b3 * 1e3:.1f} ms (the floor is "
          f"raw+fsync + 2 digests: {(t_rawf + 2 * t_b3) / t_rawf:.2f}x; with sha256, 2 x {t_sha * 1e3:.1f} ms: "
          f"{(t_rawf + 2 * t_sha) / t_rawf:.2f}x)")
    print(f"raw safetensors save+write+fsync+load     {t_rawf * 1e3:8.1f} ms   ratio modfl/raw+fsync {t_modfl / t_rawf:.2f}x")
    print(f"raw safetensors save_file+load_file       {t_raw * 1e3:8.1f} ms   ratio modfl/raw       {t_modfl / t_raw:.2f}x")


if __name__ == "__main__":
    main()
