"""Bad input across the six commands, as a new user would give it: exit 2, one line naming the problem,
no traceback, and nothing half-done (issues 24 and 33's matrix).

Each case builds its arguments from shared fixtures (a rendered register frame, the tiny BOP dataset of
tests/test_pipeline.py, a tiny training cache, broken meshes and caches) and the case's own tmp_path. Every
file a case names (and every file under a folder it names, and under its tmp_path) keeps its bytes.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from helpers_pairs import make_cache
from test_cli_register import R_GT, T_GT, K, drill_view
from test_pipeline import write_tiny_bop

from posereg.bop.images import write_depth, write_mask
from posereg.bop.models import read_model, write_model_ply
from posereg.bop.results import HEADER
from posereg.cli import main
from posereg.data.cache import save_cache
from posereg.fsutil import write_json


@pytest.fixture(scope="module")
def ctx(tmp_path_factory) -> dict[str, Path]:
    """Files shared by every case: a register frame, a tiny BOP root, a training cache."""
    d = tmp_path_factory.mktemp("bad")
    V, F, depth, label = drill_view()
    write_depth(d / "depth.png", depth, 0.1)
    write_mask(d / "mask.png", label == 0)
    write_model_ply(d / "model.ply", V, F)
    write_json(d / "cam.json", {"0": {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}})
    write_json(d / "cam_noscale.json", {"0": {"cam_K": K.ravel().tolist()}})
    (d / "file").write_text("a regular file\n")
    cache = make_cache(n_samples=10, n_target=96)
    save_cache(d / "cache", cache)
    cache.target[3, 7, 1] = np.nan  # one NaN point in sample 3
    save_cache(d / "nan_cache", cache)
    F_bad = F.copy()
    F_bad[5, 1] = len(V) + 2  # face 5 names a vertex past the end
    write_model_ply(d / "bad_faces" / "obj_000001.ply", V, F_bad)
    write_model_ply(d / "zero_size" / "obj_000001.ply", np.zeros_like(V), F)  # every vertex at 0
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
        "nan_cache": d / "nan_cache",
        "bad_faces": d / "bad_faces",
        "zero_size": d / "zero_size",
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


def _evaluate(c: dict, *extra, draws: str = "0") -> list:
    return [
        "evaluate",
        *extra,
        "--root",
        c["root"],
        "--dataset",
        "tiny",
        "--metrics",
        "rot",
        "--draws",
        draws,
    ]


def _train(c: dict, out: Path, *extra, data: str = "cache") -> list:
    return ["train", "--data", c[data], "--preset", "tiny", "--out", out, "--device", "cpu", *extra]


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
    m = read_model(root / "models" / "obj_000001.ply", 1)
    write_model_ply(root / "models" / "obj_000001.ply", m.vertices / 1000.0, m.faces)
    return root


def _targets(path: Path, im_id: int = 0, inst_count: int = 1, scene_id: int = 0) -> Path:
    path.write_text(
        json.dumps([{"scene_id": scene_id, "im_id": im_id, "obj_id": 1, "inst_count": inst_count}])
    )
    return path


def _renamed_root(c: dict, tmp: Path, name: str) -> Path:
    """The tiny root (LM's camera) in a folder named like another dataset."""
    return Path(shutil.copytree(c["root"], tmp / name))


def _other_run(c: dict, tmp: Path) -> Path:
    """A CSV with its record saying another method made it."""
    out = _csv(tmp / "r.csv")
    write_json(tmp / "r.csv.json", {"run": {"method": "ppf"}, "done": [[0, 0, 1]]})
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
    (
        "reg-face-index-out-of-range",
        lambda c, t: [
            "register",
            c["depth"],
            c["mask"],
            c["bad_faces"] / "obj_000001.ply",
            "--camera",
            c["cam"],
        ],
        "1 face(s) name a vertex the mesh does not have (face 5:",
    ),
    (
        "reg-checkpoint-is-text",
        lambda c, t: _register(c, "--camera", f"{c['cam']}:0", "--checkpoint", c["file"]),
        "file: not a posereg checkpoint (not a torch.save archive)",
    ),
    (
        "reg-method-is-text",
        lambda c, t: _register(c, "--camera", f"{c['cam']}:0", "--method", c["file"]),
        "file: not a posereg checkpoint (not a torch.save archive)",
    ),
    ("reg-device-for-classical", lambda c, t: _reg_cam(c, "--device", "cpu"), "device apply only to learned"),
    (
        "reg-seed-negative",
        lambda c, t: _reg_cam(c, "--seed", "-1"),
        "--seed must be an integer in 0..4294967295",
    ),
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
    (
        "export-targets-inst-count-0",
        lambda c, t: _export(c, t / "r.csv", "--targets", _targets(t / "t.json", inst_count=0)),
        "t.json: target 0 (scene 0, image 0, obj 1): inst_count 0, must be ≥ 1",
    ),
    (
        "export-targets-missing-image",
        lambda c, t: _export(c, t / "r.csv", "--targets", _targets(t / "t.json", im_id=99)),
        "t.json: scene 0 image 99: no such image (",
    ),
    (
        "export-targets-missing-scene",
        lambda c, t: _export(c, t / "r.csv", "--targets", _targets(t / "t.json", scene_id=5)),
        "t.json: scene 5 image 0: no scene folder",
    ),
    (
        "export-all-with-targets",
        lambda c, t: _export(c, t / "r.csv", "--all", "--targets", _targets(t / "t.json")),
        "--targets: does not apply with --all",
    ),
    (
        "export-device-for-classical",
        lambda c, t: _export(c, t / "r.csv", "--device", "cpu"),
        "option(s) device apply only to learned methods",
    ),
    (
        "export-preset-contradicted",
        lambda c, t: [
            "bop-export",
            "--root",
            _renamed_root(c, t, "ycbv"),
            "--method",
            "icp",
            "--out",
            t / "r.csv",
        ],
        "does not match the ycbv preset's (1066.78, 1067.49) that the folder name 'ycbv' chose",
    ),
    (
        "export-seed-negative",
        lambda c, t: _export(c, t / "r.csv", "--seed", "-1"),
        "--seed must be an integer",
    ),
    # evaluate
    (
        "eval-seed-negative",
        lambda c, t: _evaluate(c, _csv(t / "r.csv"), "--seed", "-1", draws="100"),
        "--seed must be an integer in 0..4294967295, got -1",
    ),
    (
        "eval-draws-huge",
        lambda c, t: _evaluate(c, _csv(t / "r.csv"), draws="100000000"),
        "--draws must be 0 (no interval) or in 100..20000, got 100000000",
    ),
    (
        "eval-targets-inst-count-0",
        lambda c, t: _evaluate(c, _csv(t / "r.csv"), "--targets", _targets(t / "t.json", inst_count=0)),
        "t.json: target 0 (scene 0, image 0, obj 1): inst_count 0, must be ≥ 1",
    ),
    (
        "eval-targets-missing-image",
        lambda c, t: _evaluate(c, _csv(t / "r.csv"), "--targets", _targets(t / "t.json", im_id=99)),
        "t.json: scene 0 image 99: no such image (",
    ),
    (
        "eval-preset-contradicted",
        lambda c, t: [
            "evaluate",
            _csv(t / "r.csv"),
            "--root",
            _renamed_root(c, t, "tudl"),
            "--metrics",
            "rot",
        ],
        "does not match the tudl preset's (515, 515) that the folder name 'tudl' chose",
    ),
    ("eval-draws-one", lambda c, t: _evaluate(c, _csv(t / "r.csv"), draws="1"), "in 100..20000, got 1"),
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
    (
        "train-seed-negative",
        lambda c, t: _train(c, t / "run", "--seed", "-1"),
        "--seed must be an integer in",
    ),
    (
        "train-cache-nan-point",
        lambda c, t: _train(c, t / "run", data="nan_cache"),
        "nan_cache/samples.npz: target holds non-finite numbers (1 of 10 rows, first 3)",
    ),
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
    ("prepare-seed-too-large", lambda c, t: ["prepare", "synth", "--seed", str(2**32)], "--seed must be"),
    # symmetries
    (
        "symmetries-samples-huge",
        lambda c, t: [
            "symmetries",
            t / "models",
            "--samples",
            "10000000",
        ],  # refused before the folder is read
        "in 100..100000",
    ),
    ("symmetries-zero-size-mesh", lambda c, t: ["symmetries", c["zero_size"]], "mesh has zero size"),
    (
        "symmetries-face-index-out-of-range",
        lambda c, t: ["symmetries", c["bad_faces"]],
        "obj_000001.ply: 1 face(s) name a vertex the mesh does not have",
    ),
]


def _error_line(capsys) -> str:
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "Traceback" not in err + captured.out
    assert err and "\n" not in err, err
    return err


def _input_digests(argv: list[str], tmp: Path) -> dict[Path, str]:
    """SHA-256 of every file the case names (``FILE:ID`` too), under a folder it names, or under ``tmp``."""
    named = [Path(a.rsplit(":", 1)[0]) if ":" in a else Path(a) for a in argv]
    files = set()
    for p in [*named, tmp]:
        if p.is_file():
            files.add(p)
        elif p.is_dir():
            files.update(q for q in p.rglob("*") if q.is_file())
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(files)}


@pytest.mark.parametrize("build, expected", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_exit_2(ctx, tmp_path, capsys, build, expected):
    argv = [str(a) for a in build(ctx, tmp_path)]
    before = _input_digests(argv, tmp_path)
    rc = main(argv)
    err = _error_line(capsys)
    assert rc == 2, err
    assert expected in err
    after = _input_digests(argv, tmp_path)
    assert {p: after.get(p) for p in before} == before  # nothing the user had is changed or removed


def test_the_matrix_covers_every_command():
    prefixes = {"reg": "register", "export": "bop-export", "eval": "evaluate", "train": "train"}
    commands = {prefixes.get(name.split("-")[0], name.split("-")[0]) for name, _, _ in CASES}
    assert commands == {"prepare", "train", "register", "evaluate", "bop-export", "symmetries"}
    assert len(CASES) >= 40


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


def _rename(arrays: dict) -> dict:
    return {f"old_{k}": v for k, v in arrays.items()}  # an entry of another layout: its keys differ


def _nan_point(arrays: dict) -> dict:
    if "points" not in arrays:
        return arrays
    points = arrays["points"].copy()
    points[0, 0] = np.nan
    return {**arrays, "points": points}


def _table_past_end(arrays: dict) -> dict:
    return {k: v + 10**6 if k == "table" else v for k, v in arrays.items()}  # cells naming no sample


def _normals_short(arrays: dict) -> dict:
    return {k: v[:-1] if k == "normals" else v for k, v in arrays.items()}  # one normal fewer than points


@pytest.mark.parametrize("damage", [_rename, _nan_point, _table_past_end, _normals_short])
def test_a_damaged_disk_cache_entry_is_a_miss_and_rebuilt(ctx, tmp_path, monkeypatch, capsys, damage):
    """register on a cache whose entries were damaged gives the clean run's pose and rewrites them."""
    from posereg import diskcache

    monkeypatch.setenv(diskcache.ENV, str(tmp_path / "dc"))
    argv = [str(a) for a in _register(ctx, "--camera", f"{ctx['cam']}:0", "--method", "icp", "--out")]
    assert main([*argv, str(tmp_path / "clean.json")]) == 0
    entries = sorted((tmp_path / "dc").glob("*.npz"))
    assert {e.name.split("-")[0] for e in entries} == {"surface", "grid"}
    good = {e: dict(np.load(e)) for e in entries}
    damaged = []
    for e, arrays in good.items():
        broken = damage(arrays)
        if broken is not arrays:
            with open(e, "wb") as f:
                np.savez(f, **broken)
            damaged.append(e)
    assert damaged
    rc = main([*argv, str(tmp_path / "again.json")])
    assert rc == 0, capsys.readouterr().err
    clean, again = (json.loads((tmp_path / n).read_text()) for n in ("clean.json", "again.json"))
    assert (again["R"], again["t"], again["score"]) == (clean["R"], clean["t"], clean["score"])
    for e in damaged:  # rebuilt and written over: the entry holds the clean run's arrays again
        now = dict(np.load(e))
        assert now.keys() == good[e].keys()
        for k in now:
            np.testing.assert_array_equal(now[k], good[e][k])


def test_a_damaged_symmetries_entry_is_a_miss(tmp_path, monkeypatch):
    """The found-symmetries entry (methods/turns.py) is checked by the same rule: keys, shapes, finite."""
    from posereg import diskcache
    from posereg.methods import turns

    monkeypatch.setenv(diskcache.ENV, str(tmp_path))
    good = {"continuous": np.zeros((1, 6)), "discrete": np.zeros((2, 4, 4))}
    for arrays, hit in [
        (good, True),
        ({"continuous": good["continuous"]}, False),
        ({**good, "discrete": np.zeros((2, 16))}, False),
        ({**good, "continuous": np.full((1, 6), np.nan)}, False),
    ]:
        diskcache.save("symmetries", "m", turns._SPEC, arrays)
        assert (diskcache.load("symmetries", "m", turns._SPEC, turns.ARRAYS) is not None) == hit


@pytest.mark.parametrize(
    "name, dataset, note",
    [
        (
            "lm",
            None,
            "dataset lm (from the folder name {root}): its preset (test split 'test', masks eroded)",
        ),
        ("ycbv", "tiny", "dataset tiny (--dataset): no preset of that name, generic BOP settings"),
        ("tiny", None, "dataset tiny (from the folder name {root}): no preset of that name"),
    ],
)
def test_export_says_which_preset_it_uses_and_why(ctx, tmp_path, capsys, name, dataset, note):
    """A folder named lm whose camera is LM's is read as LM (eroded masks), and the run says so; --dataset
    overrides the name (the ycbv folder's LM camera is then not checked)."""
    root = _renamed_root(ctx, tmp_path, name)
    argv = ["bop-export", "--root", str(root), "--method", "icp", "--out", str(tmp_path / "r.csv")]
    assert main(argv + (["--dataset", dataset] if dataset else [])) == 0
    assert note.format(root=root) in capsys.readouterr().out.splitlines()[0]
