"""Atomic writes: the new content or the old file, never half a file, and no temporary left."""

import os

import pytest

from torch_lsoc._atomic import write_atomic


def test_a_write_replaces_the_file_with_plain_permissions(tmp_path):
    path = tmp_path / "out.bin"
    path.write_bytes(b"old")
    write_atomic(path, lambda f: f.write(b"new"))
    assert path.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == ["out.bin"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "out.bin"
    path.write_bytes(b"old")

    def half(f):
        f.write(b"ne")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_atomic(path, half)
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["out.bin"]


def test_the_rename_is_synced_in_its_directory(tmp_path, monkeypatch):
    # Without a directory fsync a power loss after the rename can bring back the old file.
    synced = []
    real_fsync = os.fsync

    def spy(fd):
        synced.append(os.path.realpath(f"/proc/self/fd/{fd}") if os.path.exists("/proc/self/fd") else fd)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", spy)
    write_atomic(tmp_path / "out.bin", lambda f: f.write(b"new"))
    assert len(synced) == 2  # the file, then its directory
    if isinstance(synced[1], str):
        assert synced[1] == os.path.realpath(tmp_path)
