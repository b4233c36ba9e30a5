"""Files posereg writes get the mode ``open()`` would give them (0666 less the umask), not mkstemp's 0600
(issue 33, part 7): a results CSV or a generated dataset can be shared as the user's umask says."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from test_pipeline import write_tiny_bop

from posereg.cli import main
from posereg.fsutil import atomic_write, umask


@pytest.fixture
def umask_027():
    old = os.umask(0o027)  # not the default 022: a mode of 0644 or 0600 would fail the checks below
    try:
        yield 0o640
    finally:
        os.umask(old)


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_umask_is_read_without_changing_it(umask_027):
    assert umask() == 0o027
    assert umask() == 0o027


def test_atomic_write_follows_the_umask(tmp_path, umask_027):
    with atomic_write(tmp_path / "a.txt") as f:
        f.write("x")
    assert _mode(tmp_path / "a.txt") == umask_027
    os.umask(0o002)
    with atomic_write(tmp_path / "b.bin", "wb") as f:
        f.write(b"x")
    assert _mode(tmp_path / "b.bin") == 0o664


def test_every_file_an_export_writes_follows_the_umask(tmp_path, umask_027):
    root = write_tiny_bop(tmp_path / "tiny")  # written under the umask too
    out = tmp_path / "out"
    rc = main(
        [
            "bop-export",
            "--root",
            str(root),
            "--method",
            "icp",
            "--out",
            f"{out}/",
            "--json",
            str(out / "s.json"),
        ]
    )
    assert rc == 0
    written = [p for p in [*root.rglob("*"), *out.rglob("*")] if p.is_file()]
    assert len([p for p in written if p.suffix == ".csv"]) == 1 and len(written) > 10
    assert {p: _mode(p) for p in written} == {p: umask_027 for p in written}
