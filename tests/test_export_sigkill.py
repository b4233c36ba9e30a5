"""A real SIGKILL of ``posereg bop-export`` mid-run, then a resumed run: the CSV equals an uninterrupted
run's (every column but the measured time), and nothing the killed run left behind survives."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_pipeline import write_tiny_bop

from posereg.bop.results import read_results
from posereg.cli import main

ROOT = Path(__file__).resolve().parents[1]
N_COPIES = 12  # images added as copies of image 0: enough work to be killed in the middle of


def _many_images(root: Path) -> Path:
    """The tiny dataset with image 0 (two recoverable objects) copied N_COPIES times."""
    scene = root / "test" / "000000"
    cams, gts = (json.loads((scene / n).read_text()) for n in ("scene_camera.json", "scene_gt.json"))
    targets = json.loads((root / "test_targets_bop19.json").read_text())
    for k in range(100, 100 + N_COPIES):
        shutil.copy(scene / "depth" / "000000.png", scene / "depth" / f"{k:06d}.png")
        for gi in range(2):
            shutil.copy(
                scene / "mask_visib" / f"000000_{gi:06d}.png", scene / "mask_visib" / f"{k:06d}_{gi:06d}.png"
            )
        cams[str(k)], gts[str(k)] = cams["0"], gts["0"]
        targets += [{"scene_id": 0, "im_id": k, "obj_id": o, "inst_count": 1} for o in (1, 2)]
    for name, obj in (("scene_camera.json", cams), ("scene_gt.json", gts)):
        (scene / name).write_text(json.dumps(obj))
    (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    return root


def _args(root: Path, out: Path) -> list[str]:
    """One image per batch, so the CSV grows image by image and a kill lands between or inside writes."""
    return [
        "bop-export",
        "--root",
        str(root),
        "--dataset",
        "tiny",
        "--method",
        "icp",
        "--batch-size",
        "1",
    ] + [
        "--out",
        str(out),
    ]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def _rows(path: Path) -> list[tuple]:
    """Every column but the time, in file order."""
    return [
        (e.scene_id, e.im_id, e.obj_id, e.score, e.R.tobytes(), e.t.tobytes()) for e in read_results(path)
    ]


def _data_lines(path: Path) -> int:
    try:
        return max(len(path.read_text().splitlines()) - 1, 0)
    except FileNotFoundError:
        return 0


def test_sigkill_mid_export_then_resume_equals_an_uninterrupted_run(tmp_path):
    root = _many_images(write_tiny_bop(tmp_path / "tiny"))
    whole, killed = tmp_path / "whole.csv", tmp_path / "killed.csv"
    assert main(_args(root, whole)) == 0  # in this process: the same command, no second start-up
    n_rows = len(read_results(whole))
    assert n_rows == 4 + 2 * N_COPIES

    proc = subprocess.Popen(
        [sys.executable, "-m", "posereg", *_args(root, killed)],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 60
    while _data_lines(killed) < 6 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    if proc.poll() is not None:
        pytest.fail(f"the export ended before it could be killed: {proc.stderr.read().decode()[-500:]}")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    partial = len(read_results(killed))  # what the kill left is a valid CSV of whole images
    assert 0 < partial < n_rows

    assert main(_args(root, killed)) == 0
    assert _rows(killed) == _rows(whole)
    assert not list(tmp_path.glob(".*.tmp"))  # temp files of the killed write are gone
    assert sorted(map(tuple, json.loads(Path(f"{killed}.json").read_text())["done"])) == sorted(
        map(tuple, json.loads(Path(f"{whole}.json").read_text())["done"])
    )
