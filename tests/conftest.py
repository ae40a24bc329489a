import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODFL = str(Path(sys.executable).parent / "modfl")


@pytest.fixture
def modfl_bin():
    return MODFL


@pytest.fixture(autouse=True)
def _quiet_threads(monkeypatch):
    # two cores on CI: keep torch from oversubscribing when tests spawn subprocesses
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))
