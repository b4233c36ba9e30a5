"""Durability of atomic writes: each one fsyncs its file, except inside ``one_sync()``, which syncs once at
the end of a block that succeeded (a generated dataset's staging folder); the rename stays either way."""

from __future__ import annotations

import os

import pytest

from posereg.fsutil import atomic_write, one_sync
from posereg.synth.writer import generate_dataset


@pytest.fixture
def syncs(monkeypatch):
    calls = {"fsync": 0, "sync": 0}
    real_fsync = os.fsync

    def fsync(fd):
        calls["fsync"] += 1
        real_fsync(fd)

    def sync():
        calls["sync"] += 1

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "sync", sync)
    return calls


def test_an_atomic_write_fsyncs_its_file(tmp_path, syncs):
    with atomic_write(tmp_path / "a.txt") as f:
        f.write("x")
    assert syncs == {"fsync": 1, "sync": 0}
    assert (tmp_path / "a.txt").read_text() == "x" and not list(tmp_path.glob(".*.tmp"))


def test_one_sync_replaces_every_fsync_of_its_block_by_one_sync(tmp_path, syncs):
    with one_sync():
        for k in range(3):
            with atomic_write(tmp_path / f"{k}.txt") as f:
                f.write(str(k))
        assert syncs == {"fsync": 0, "sync": 0}
    assert syncs == {"fsync": 0, "sync": 1}
    with atomic_write(tmp_path / "after.txt") as f:  # outside the block: its own fsync again
        f.write("y")
    assert syncs == {"fsync": 1, "sync": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.txt", "1.txt", "2.txt", "after.txt"]


def test_a_failed_block_does_not_sync_and_leaves_no_temp_file(tmp_path, syncs):
    with pytest.raises(RuntimeError), one_sync(), atomic_write(tmp_path / "a.txt") as f:
        f.write("x")
        raise RuntimeError("killed mid-write")
    assert syncs == {"fsync": 0, "sync": 0}
    assert list(tmp_path.iterdir()) == []


def test_a_generated_dataset_syncs_once(tmp_path, syncs):
    generate_dataset(tmp_path / "d", scenes=1, images_per_scene=1, n_objects=1, splits=("test",))
    assert syncs == {"fsync": 0, "sync": 1}
    assert (tmp_path / "d" / "test" / "000000" / "depth" / "000000.png").is_file()
