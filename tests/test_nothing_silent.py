"""Issue 24's cases that are not a plain exit 2: right results where the input used to give wrong ones
(resume per target, duplicate targets, GT instances by visibility, the learned method's cloud cache,
run_icp's score), the unit warning, stale temp files, evaluate's labels and the bench's failed rows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_pipeline import CentroidPose, validate_csv, write_tiny_bop
from tiny_bop import make_tiny_dataset

from posereg.bop import io
from posereg.bop.dataset import BopDataset
from posereg.bop.images import write_depth, write_mask
from posereg.bop.models import model_units_warning, read_model, write_model_ply
from posereg.bop.results import read_results
from posereg.bop.types import ObjectModel
from posereg.cli import main
from posereg.cli.evaluate import labels
from posereg.cli.export import file_sha256, provenance
from posereg.errors import PoseregError
from posereg.export import export_dataset, sidecar_path
from posereg.fsutil import write_json
from posereg.methods.options import MethodSettings


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> BopDataset:
    return BopDataset(write_tiny_bop(tmp_path_factory.mktemp("silent") / "tiny"), "tiny")


def _targets(path: Path, entries: list[tuple[int, int, int, int]]) -> Path:
    keys = ("scene_id", "im_id", "obj_id", "inst_count")
    path.write_text(json.dumps([dict(zip(keys, e, strict=True)) for e in entries]))
    return path


def test_resume_is_per_target_and_keeps_one_time_per_image(tiny, tmp_path):
    out = tmp_path / "r.csv"
    export_dataset(tiny, "test", CentroidPose(), out, targets=_targets(tmp_path / "a.json", [(0, 0, 1, 1)]))
    first = read_results(out)
    assert [(e.im_id, e.obj_id) for e in first] == [(0, 1)]
    again = CentroidPose()
    full = _targets(tmp_path / "b.json", [(0, 0, 1, 1), (0, 0, 2, 1)])
    report = export_dataset(tiny, "test", again, out, targets=full)
    rows = read_results(out)
    assert sorted((e.im_id, e.obj_id) for e in rows) == [(0, 1), (0, 2)]  # image 0's obj 2 is not lost
    assert sum(again.calls) == 1 and report.n_rows == 1
    # BOP: one time per image, the earlier run's instance plus this run's (its cloud and its network)
    assert len({e.time for e in rows}) == 1
    assert rows[0].time == pytest.approx(first[0].time + report.stage_seconds["total"][0], abs=2e-6)
    record = json.loads(sidecar_path(out).read_text())
    assert record["run"]["method"] == "centroid" and [0, 0, 2] in record["done"]


def test_resume_refuses_another_method_and_no_resume_overwrites(tiny, tmp_path):
    out = tmp_path / "r.csv"
    export_dataset(tiny, "test", CentroidPose(), out)

    class Other(CentroidPose):
        name = "other"

    with pytest.raises(PoseregError, match="made by another run.*method 'centroid'"):
        export_dataset(tiny, "test", Other(), out)
    with pytest.raises(PoseregError, match="made by another run.*seed"):
        export_dataset(tiny, "test", CentroidPose(), out, seed=1)
    export_dataset(tiny, "test", Other(), out, resume=False)
    assert json.loads(sidecar_path(out).read_text())["run"]["method"] == "other"


def test_duplicate_targets_are_merged(tiny, tmp_path):
    dup = _targets(tmp_path / "t.json", [(0, 0, 1, 1), (0, 0, 2, 1), (0, 0, 1, 1)])
    assert len(io.read_targets(dup)) == 2
    out = tmp_path / "r.csv"
    export_dataset(tiny, "test", CentroidPose(), out, targets=dup)
    rows = validate_csv(out, tiny)
    assert sorted((e.im_id, e.obj_id) for e in rows) == [(0, 1), (0, 2)]


def test_export_picks_the_visible_instance_as_bop_counts_it(tmp_path):
    root = make_tiny_dataset(tmp_path / "tiny", splits=("test",))
    scene = root / "test" / "000000"
    info = json.loads((scene / "scene_gt_info.json").read_text())
    info["0"][0]["visib_fract"] = 0.02  # image 0 holds obj 1 twice (gt 0 and 2): gt 0 is now hidden
    info["0"][2]["visib_fract"] = 0.9
    write_json(scene / "scene_gt_info.json", info)
    seen = []
    export_dataset(
        BopDataset(root, "tiny"),
        "test",
        CentroidPose(),
        tmp_path / "r.csv",
        targets=_targets(tmp_path / "t.json", [(0, 0, 1, 1)]),
        on_result=lambda inst, r: seen.append(inst.gt_index),
    )
    assert seen == [2]


def test_stale_temp_files_are_removed_by_the_next_export(tiny, tmp_path):
    out = tmp_path / "r.csv"
    stale = [tmp_path / ".r.csv.x1y2.tmp", tmp_path / ".r.csv.json.abc.tmp"]
    for p in stale:
        p.write_text("half")
    keep = tmp_path / ".other.csv.z.tmp"  # another file's temp is not this run's to remove
    keep.write_text("x")
    export_dataset(tiny, "test", CentroidPose(), out)
    assert not any(p.exists() for p in stale) and keep.exists()


def test_stale_temp_files_are_removed_by_the_next_training_run(tmp_path):
    from helpers_pairs import make_cache

    from posereg.training import make_config, train

    run = tmp_path / "run"
    run.mkdir()
    stale = run / ".metrics.jsonl.k9.tmp"
    stale.write_text("half")
    train(make_cache(n_samples=6, n_target=96), make_config("tiny", iterations=1), run, device="cpu")
    assert not stale.exists() and (run / "last.pt").is_file()


def test_train_resume_without_last_pt_leaves_metrics_alone(tmp_path):
    from helpers_pairs import make_cache

    from posereg.training import make_config, train

    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text('{"step": 4}\n')
    with pytest.raises(PoseregError, match="no last.pt"):
        train(make_cache(n_samples=6, n_target=96), make_config("tiny", iterations=1), run, resume=True)
    assert (run / "metrics.jsonl").read_text() == '{"step": 4}\n'
    with pytest.raises(PoseregError, match="> 0"):
        train(make_cache(n_samples=6, n_target=96), make_config("tiny"), tmp_path / "r2", max_seconds=0)


def test_model_units_against_models_info_and_the_metres_warning(tmp_path):
    from posereg.synth.objects import make_object

    m = make_object("drill", 200.0, np.random.default_rng(1))
    write_model_ply(tmp_path / "m.ply", np.asarray(m.vertices) / 1000.0, np.asarray(m.faces))
    with pytest.raises(PoseregError, match="m.ply: mesh diameter .* looks like metres"):
        read_model(tmp_path / "m.ply", 1, {"diameter": 200.0})
    model = read_model(tmp_path / "m.ply", 1)
    assert "looks like metres" in model_units_warning(model)
    write_model_ply(tmp_path / "mm.ply", np.asarray(m.vertices), np.asarray(m.faces))
    assert model_units_warning(read_model(tmp_path / "mm.ply", 1)) is None


def test_register_warns_about_a_model_in_metres_told_mm_and_reads_it_as_metres_on_auto(tmp_path, capsys):
    from test_cli_register import KARG

    from posereg.synth.objects import make_object

    m = make_object("drill", 200.0, np.random.default_rng(1))
    write_model_ply(tmp_path / "m.ply", np.asarray(m.vertices) / 1000.0, np.asarray(m.faces))
    depth = np.zeros((480, 640), np.float32)
    depth[200:260, 300:360] = 700.0
    write_depth(tmp_path / "d.png", depth)
    write_mask(tmp_path / "k.png", depth > 0)
    args = [
        "register",
        str(tmp_path / "d.png"),
        str(tmp_path / "k.png"),
        str(tmp_path / "m.ply"),
        "--K",
        KARG,
    ]
    out = tmp_path / "pose.json"
    assert main([*args, "--method", "icp", "--no-icp", "--out", str(out)]) == 0  # auto: 0.2 across is m
    assert "mesh units" in capsys.readouterr().out and json.loads(out.read_text())["mesh_units"] == "m"
    args += ["--mesh-units", "mm"]  # told mm, as register read every mesh before --mesh-units
    assert main(args) == 2  # the masked depth is ~70 mm across, the mesh 0.2: refused, saying why
    err = capsys.readouterr().err
    assert "looks like metres" in err and "--force" in err and len(err.strip().splitlines()) == 1
    main([*args, "--force", "--method", "icp"])  # forced past the check: warned, then what the fit says
    err = capsys.readouterr().err
    assert "warning:" in err and "looks like metres" in err and "--force registers anyway" not in err


def test_camera_depth_scale_is_required_unless_given(tmp_path):
    K = [572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, 1]
    write_json(tmp_path / "c.json", {"0": {"cam_K": K}})
    with pytest.raises(PoseregError, match="image 0 has no depth_scale"):
        io.read_scene_camera(tmp_path / "c.json")
    assert io.read_scene_camera(tmp_path / "c.json", depth_scale=0.1)[0].depth_scale == 0.1
    with pytest.raises(PoseregError, match="row-major"):
        io.parse_K(np.asarray(K).reshape(3, 3).T.ravel())
    io.check_K(np.asarray(K).reshape(3, 3), 640, 480)  # a real camera passes


def test_run_icp_scores_the_pose_it_returns():
    from posereg._open3d import o3d
    from posereg.methods.icp import run_icp

    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, (500, 3))
    surface = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts + [2.0, 0.0, 0.0]))
    T0 = np.eye(4)
    T, res = run_icp(scene, surface, T0, (20.0, 1e-9))  # the last stage finds nothing: the first's pose
    assert res is not None and res.fitness > 0.9
    assert np.allclose(T[:3, 3], [2.0, 0.0, 0.0], atol=0.5)
    far = np.eye(4)
    far[0, 3] = 1000.0
    T, res = run_icp(scene, surface, far, (20.0,))
    assert res is None and np.allclose(T, far)


def test_learned_source_cloud_is_keyed_by_the_mesh(tmp_path):
    from posereg.methods.learned import LearnedMethod
    from posereg.networks.build import build_model
    from posereg.synth.objects import make_object
    from posereg.training import make_config, save_checkpoint

    cfg = make_config("tiny")
    save_checkpoint(tmp_path / "c.pt", build_model(cfg.model), cfg.model, train_config=cfg.to_dict(), step=0)
    lm = LearnedMethod(tmp_path / "c.pt", device="cpu")
    a, b = (make_object(k, 200.0, np.random.default_rng(1)) for k in ("drill", "jug"))
    ma, mb = (ObjectModel(0, np.asarray(m.vertices), np.asarray(m.faces), 200.0) for m in (a, b))
    src_a, src_b = lm.source_for(ma), lm.source_for(mb)  # both obj_id 0, as the CLI loads them
    assert not np.allclose(src_a, src_b)
    assert lm.source_for(ma) is src_a  # still drawn once per mesh
    assert lm.checkpoint == tmp_path / "c.pt"
    record = provenance(MethodSettings(hypotheses=1, device="cpu"), lm)
    assert record["checkpoint_sha256"] == file_sha256(tmp_path / "c.pt")


def test_evaluate_labels_tell_same_named_inputs_apart():
    paths = [Path("runs/a/x.csv"), Path("runs/b/x.csv"), Path("y.csv"), Path("y.csv")]
    out = labels(paths)
    assert out[:2] == ["a/x", "b/x"] and out[2] == "y" and out[3] == "y#2"
    assert labels([Path("a.csv"), Path("b.csv")]) == ["a", "b"]


def test_evaluate_writes_one_folder_per_same_named_input(tiny, tmp_path, capsys):
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        export_dataset(tiny, "test", CentroidPose(), tmp_path / d / "x.csv")
    out = tmp_path / "o"
    args = [
        "evaluate",
        str(tmp_path / "a" / "x.csv"),
        str(tmp_path / "b" / "x.csv"),
        "--root",
        str(tiny.root),
    ]
    assert main([*args, "--dataset", "tiny", "--metrics", "rot", "--draws", "0", "--out", str(out)]) == 0
    assert (out / "a-x" / "scores.json").is_file() and (out / "b-x" / "scores.json").is_file()
    text = capsys.readouterr().out
    assert "a/x" in text and "b/x" in text


def test_bench_reports_a_method_that_fails_as_a_failed_row(tiny, tmp_path, monkeypatch):
    import posereg.methods.registry as registry
    from bench import run as bench_run

    def broken(*a, **k):
        raise RuntimeError("a bug")

    monkeypatch.setattr(registry, "make_method", broken)
    row = bench_run.run_method("icp", bench_run.TestSet("T", tiny, "test", False), {}, tmp_path, 0)
    assert row.error == "RuntimeError: a bug"
    assert "icp (failed: RuntimeError: a bug)" in bench_run.table([row])
