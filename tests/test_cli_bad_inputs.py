"""Bad input across the five commands, as a new user would give it: exit 2, one line naming the problem,
no traceback, and nothing half-done (issue 24's matrix).

Each case builds its arguments from shared fixtures (a rendered register frame, the tiny BOP dataset of
tests/test_pipeline.py, a tiny training cache) and the case's own tmp_path.
"""

from __future__ import annotations

import fcntl
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from helpers_pairs import make_cache
from test_cli_register import R_GT, T_GT, K, drill_view
from test_pipeline import write_tiny_bop

from posereg.bop import io
from posereg.bop.results import HEADER
from posereg.cli import main
from posereg.data.cache import save_cache


@pytest.fixture(scope="module")
def ctx(tmp_path_factory) -> dict[str, Path]:
    """Files shared by every case: a register frame, a tiny BOP root, a training cache."""
    d = tmp_path_factory.mktemp("bad")
    V, F, depth, label = drill_view()
    io.write_depth(d / "depth.png", depth, 0.1)
    io.write_mask(d / "mask.png", label == 0)
    io.write_model_ply(d / "model.ply", V, F)
    io.write_json(d / "cam.json", {"0": {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}})
    io.write_json(d / "cam_noscale.json", {"0": {"cam_K": K.ravel().tolist()}})
    (d / "file").write_text("a regular file\n")
    save_cache(d / "cache", make_cache(n_samples=10, n_target=96))
    return {
        "dir": d,
        "depth": d / "depth.png",
        "mask": d / "mask.png",
        "model": d / "model.ply",
        "cam": d / "cam.json",
        "cam_noscale": d / "cam_noscale.json",
        "file": d / "file",
        "root": write_tiny_bop(d / "tiny"),
        "cache": d / "cache",
    }


def _pose_json(path: Path, R: np.ndarray, t: np.ndarray) -> Path:
    path.write_text(json.dumps({"R": np.asarray(R).tolist(), "t": np.asarray(t).tolist()}))
    return path


def _register(c: dict, *extra) -> list:
    return ["register", c["depth"], c["mask"], c["model"], *extra]


def _reg_cam(c: dict, *extra) -> list:
    return _register(c, "--camera", f"{c['cam']}:0", "--method", "icp", "--no-icp", *extra)


def _export(c: dict, out: Path | str, *extra) -> list:
    return ["bop-export", "--root", c["root"], "--dataset", "tiny", "--method", "icp", "--out", out, *extra]


def _csv(path: Path, rows: int = 1, encoding: str = "utf-8") -> Path:
    lines = [",".join(HEADER)]
    lines += ["0,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 800,0.1"] * rows
    path.write_text("\n".join(lines) + "\n", encoding=encoding)
    return path


def _evaluate(c: dict, *extra) -> list:
    return ["evaluate", *extra, "--root", c["root"], "--dataset", "tiny", "--metrics", "rot", "--draws", "0"]


def _train(c: dict, out: Path, *extra) -> list:
    return ["train", "--data", c["cache"], "--preset", "tiny", "--out", out, "--device", "cpu", *extra]


def _locked(lock: Path) -> Callable[[], None]:
    """Hold ``lock`` the way another posereg process would; returns the release."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    f = open(lock, "a")  # noqa: SIM115 - held until released
    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    return f.close


def _units_root(c: dict, tmp: Path) -> Path:
    """The tiny root with obj 1's PLY in metres (models_info.json still in mm)."""
    root = tmp / "tiny"
    shutil.copytree(c["root"], root)
    m = io.read_model(root / "models" / "obj_000001.ply", 1)
    io.write_model_ply(root / "models" / "obj_000001.ply", m.vertices / 1000.0, m.faces)
    return root


def _other_run(c: dict, tmp: Path) -> Path:
    """A CSV with its record saying another method made it."""
    out = _csv(tmp / "r.csv")
    io.write_json(tmp / "r.csv.json", {"run": {"method": "ppf"}, "done": [[0, 0, 1]]})
    return out


def _train_metrics_only(c: dict, tmp: Path) -> Path:
    """A run folder whose last.pt is gone but whose metrics.jsonl holds a run."""
    (tmp / "run").mkdir()
    (tmp / "run" / "metrics.jsonl").write_text('{"step": 10, "loss": 1.0}\n')
    return tmp / "run"


# (id, build(ctx, tmp) -> argv, words the error must hold); the id's first word names the command
CASES: list[tuple[str, Callable[[dict, Path], list], str]] = [
    # register
    (
        "reg-no-depth-scale",
        lambda c, t: _register(c, "--camera", c["cam_noscale"], "--method", "icp"),
        "no depth_scale",
    ),
    (
        "reg-K-column-order",
        lambda c, t: _register(c, "--K", ",".join(str(v) for v in K.T.ravel()), "--method", "icp"),
        "row-major",
    ),
    (
        "reg-K-cx-outside",
        lambda c, t: _register(c, "--K", "572,573,2000,240", "--depth-scale", "0.1"),
        "principal point",
    ),
    (
        "reg-K-focal-tiny",
        lambda c, t: _register(c, "--K", "2,2,320,240", "--depth-scale", "0.1"),
        "implausible",
    ),
    (
        "reg-K-focal-huge",
        lambda c, t: _register(c, "--K", "1e6,1e6,320,240", "--depth-scale", "0.1"),
        "implausible",
    ),
    (
        "reg-init-zero-R",
        lambda c, t: _reg_cam(c, "--init", _pose_json(t / "p.json", np.zeros((3, 3)), T_GT)),
        "not a rotation",
    ),
    (
        "reg-init-reflection",
        lambda c, t: _reg_cam(c, "--init", _pose_json(t / "p.json", -R_GT, T_GT)),
        "not a rotation",
    ),
    (
        "reg-icp-no-correspondences",
        lambda c, t: _reg_cam(c, "--init", _pose_json(t / "p.json", R_GT, T_GT + [3000.0, 0.0, 0.0])),
        "no correspondences",
    ),
    ("reg-out-under-file", lambda c, t: _reg_cam(c, "--out", c["file"] / "pose.json"), "is a file"),
    ("reg-overlay-under-file", lambda c, t: _reg_cam(c, "--overlay", c["file"] / "o.png"), "is a file"),
    ("reg-out-is-folder", lambda c, t: _reg_cam(c, "--out", t), "is a folder"),
    ("reg-depth-scale-zero", lambda c, t: _reg_cam(c, "--depth-scale", "0"), "must be positive"),
    # bop-export
    ("export-out-under-file", lambda c, t: _export(c, c["file"] / "r.csv"), "is a file"),
    ("export-out-folder-is-file", lambda c, t: _export(c, f"{c['file']}/"), "is a file"),
    ("export-other-run", lambda c, t: _export(c, _other_run(c, t)), "made by another run"),
    ("export-no-record", lambda c, t: _export(c, _csv(t / "r.csv")), "no r.csv.json"),
    (
        "export-model-in-metres",
        lambda c, t: ["bop-export", "--root", _units_root(c, t), "--method", "icp", "--out", t / "r.csv"],
        "wrong units",
    ),
    (
        "export-targets-utf16",
        lambda c, t: _export(c, t / "r.csv", "--targets", _csv(t / "t.json", encoding="utf-16")),
        "invalid JSON",
    ),
    # evaluate
    ("eval-utf16", lambda c, t: _evaluate(c, _csv(t / "r.csv", encoding="utf-16")), "not UTF-8"),
    (
        "eval-second-utf16",
        lambda c, t: _evaluate(c, _csv(t / "a.csv"), _csv(t / "b.csv", encoding="utf-16"), "--out", t / "o"),
        "b.csv: not UTF-8",
    ),
    (
        "eval-out-under-file",
        lambda c, t: _evaluate(c, _csv(t / "r.csv"), "--out", c["file"] / "o"),
        "is a file",
    ),
    ("eval-out-is-file", lambda c, t: _evaluate(c, _csv(t / "r.csv"), "--out", c["file"]), "is a file"),
    ("eval-missing", lambda c, t: _evaluate(c, t / "none.csv"), "results file not found"),
    # train
    (
        "train-max-minutes-zero",
        lambda c, t: _train(c, t / "run", "--max-minutes", "0"),
        "--max-minutes must be > 0",
    ),
    (
        "train-snapshot-every-negative",
        lambda c, t: _train(c, t / "run", "--snapshot-every", "-5"),
        "--snapshot-every must be ≥ 0",
    ),
    ("train-max-minutes-negative", lambda c, t: _train(c, t / "run", "--max-minutes", "-1"), "must be > 0"),
    (
        "train-resume-without-last",
        lambda c, t: _train(c, _train_metrics_only(c, t), "--resume"),
        "no last.pt to continue from",
    ),
    ("train-out-under-file", lambda c, t: _train(c, c["file"] / "run"), "not writable"),
    # prepare
    (
        "prepare-out-under-file",
        lambda c, t: ["prepare", "synth", "--root", c["root"], "--split", "test", "--out", c["file"] / "c"],
        "is a file",
    ),
    (
        "prepare-out-is-file",
        lambda c, t: ["prepare", "synth", "--root", c["root"], "--split", "test", "--out", c["file"]],
        "is a file",
    ),
    (
        "prepare-synth-out-under-file",
        lambda c, t: ["prepare", "synth", "--out", c["file"] / "s"],
        "is a file",
    ),
    (
        "prepare-root-missing",
        lambda c, t: ["prepare", "lm", "--root", t / "nope"],
        "dataset root not found",
    ),
]


def _error_line(capsys) -> str:
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "Traceback" not in err + captured.out
    assert err and "\n" not in err, err
    return err


@pytest.mark.parametrize("build, expected", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_exit_2(ctx, tmp_path, capsys, build, expected):
    argv = [str(a) for a in build(ctx, tmp_path)]
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    rc = main(argv)
    err = _error_line(capsys)
    assert rc == 2, err
    assert expected in err
    for p, data in before.items():  # nothing the user had is changed or removed
        assert p.read_bytes() == data, p


def test_the_matrix_covers_every_command():
    prefixes = {"reg": "register", "export": "bop-export", "eval": "evaluate", "train": "train"}
    commands = {prefixes.get(name.split("-")[0], name.split("-")[0]) for name, _, _ in CASES}
    assert commands == {"prepare", "train", "register", "evaluate", "bop-export"}
    assert len(CASES) >= 25


def test_export_onto_a_locked_csv_is_refused(ctx, tmp_path, capsys):
    out = _csv(tmp_path / "r.csv", rows=0)
    release = _locked(tmp_path / ".r.csv.lock")
    try:
        rc = main([str(a) for a in _export(ctx, out)])
    finally:
        release()
    assert rc == 2 and "in use by another posereg process" in _error_line(capsys)
    assert out.read_text() == ",".join(HEADER) + "\n"  # untouched
    assert main([str(a) for a in _export(ctx, out)]) == 0  # released: the export runs


def test_train_on_a_locked_run_folder_is_refused(ctx, tmp_path, capsys):
    release = _locked(tmp_path / "run" / ".lock")
    try:
        rc = main([str(a) for a in _train(ctx, tmp_path / "run", "--iterations", "2")])
    finally:
        release()
    assert rc == 2 and "in use by another posereg process" in _error_line(capsys)
    assert not (tmp_path / "run" / "last.pt").exists()
