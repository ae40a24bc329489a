"""The one atomic-write helper: content, file mode from the umask, no temp file left behind, old file kept on failure."""

import os
import stat

import pytest

from modfl.core import atomic, rundir
from modfl.grasp import fileio


def test_writes_replace_and_leave_no_temp_file(tmp_path):
    target = tmp_path / "sub" / "a.txt"
    atomic.atomic_write_text(target, "one")
    atomic.atomic_write_bytes(target, b"two")
    assert target.read_bytes() == b"two"
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.txt"]


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_mode_follows_the_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        atomic.atomic_write_bytes(tmp_path / "f.bin", b"x")
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "f.bin").st_mode) == 0o666 & ~mask


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "keep.txt"
    atomic.atomic_write_text(target, "old")

    def boom(fd):
        raise OSError("disk gone")

    monkeypatch.setattr(atomic.os, "fsync", boom)
    with pytest.raises(OSError, match="disk gone"):
        atomic.atomic_write_text(target, "new")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_one_helper_for_run_dirs_and_grasp_files():
    # the run directory and the GraspNet-format writers share the helper, so they share its durability rule
    assert rundir.atomic_write_bytes is atomic.atomic_write_bytes
    assert rundir.atomic_write_text is atomic.atomic_write_text
    assert fileio.atomic_write_bytes is atomic.atomic_write_bytes


def test_grasp_writer_is_durable(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    fileio.save_npy(tmp_path / "a.npy", [1.0, 2.0])
    assert len(synced) == 2  # the file, then its directory
