"""bench/gpu_check.sh in CI's way: on a machine without CUDA it runs its CPU part, says CUDA is absent and exits 0."""

import subprocess
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(torch.cuda.is_available(), reason="with CUDA the script runs the full GPU check (minutes)")
def test_gpu_check_without_cuda_runs_cpu_part_and_exits_0(tmp_path):
    out = tmp_path / "table.md"
    r = subprocess.run(["bash", str(ROOT / "bench" / "gpu_check.sh"), str(out)], capture_output=True, text=True,
                       timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "CUDA is not available" in r.stdout
    text = out.read_text()
    assert "kernel parity tests passed" in text and "CUDA is not available" in text
