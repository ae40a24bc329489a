#!/usr/bin/env bash
# One-command GPU check (issue 25). Run as is on a machine with CUDA, from the repository root:
#
#     bench/gpu_check.sh [table.md]        # default: gpu_check.md; at most ~8 minutes
#
# 1. CPU part (always): the kernel parity tests (new kernels against the old ones).
# 2. Without CUDA: says so, writes that line to the table file and exits 0 (CI runs it this way).
# 3. With CUDA: the tests marked `cuda` (every op CPU vs CUDA, a `paper` 2-round federation, predict), then the
#    training / inference benchmarks (old vs new kernels) and the predict latency on CUDA, as Markdown tables.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${MODFL_PYTHON:-$root/.venv/bin/python}"
out="$(realpath -m "${1:-gpu_check.md}")"
cd "$root"
[ -x "$py" ] || { echo "gpu_check: no python at $py (run bin/bootstrap first)" >&2; exit 2; }
fail=0

echo "## gpu_check $(date -u +%Y-%m-%dT%H:%MZ), commit $(git rev-parse --short HEAD 2>/dev/null || echo '?')" > "$out"
echo "[gpu_check] CPU part: kernel parity tests"
if ! OMP_NUM_THREADS=1 timeout 120 "$py" -m pytest -q -p no:cacheprovider tests/test_ops_kernels_reference.py; then
  echo "CPU part: kernel parity tests FAILED" >> "$out"; fail=1
else
  echo "CPU part: kernel parity tests passed" >> "$out"
fi

if ! "$py" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
  echo "[gpu_check] CUDA is not available on this machine: ran the CPU part only"
  echo "CUDA is not available on this machine: ran the CPU part only." >> "$out"
  exit "$fail"
fi

card="$("$py" -c 'import torch; print(torch.cuda.get_device_name(0))')"
echo "[gpu_check] CUDA device: $card"
echo "CUDA device: $card" >> "$out"
if timeout 330 "$py" -m pytest -q -p no:cacheprovider -m cuda tests/test_cuda.py; then
  echo "CUDA tests (tests/test_cuda.py, -m cuda): passed" >> "$out"
else
  echo "CUDA tests (tests/test_cuda.py, -m cuda): FAILED" >> "$out"; fail=1
fi
echo >> "$out"
timeout 90 "$py" bench/bench_kernels.py --device cuda --repeats 3 --md "$out" || { echo "bench_kernels on CUDA FAILED" >> "$out"; fail=1; }
tmp="$(mktemp -d)"
if timeout 60 "$py" bench/bench_predict.py --device cuda --presets tiny,paper --out "$tmp/predict.jsonl" > "$tmp/predict.txt"; then
  { echo '```'; cat "$tmp/predict.txt"; echo '```'; } >> "$out"
else
  echo "bench_predict on CUDA FAILED" >> "$out"; fail=1
fi
rm -rf "$tmp"
echo "[gpu_check] table written to $out"
exit "$fail"
