"""posereg.pipeline: estimate_pose and export_dataset on a tiny BOP dataset written in tmp_path.

The dataset (640×480, LM intrinsics, depth in 0.1 mm units) has two procedural objects and four images:
image 0 — both objects; image 1 — two instances of obj 1 (inst_count 2) and obj 2 with an empty mask;
image 2 — no depth PNG; image 3 — obj 1 whose mask file is missing. So 4 rows and 3 failures.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from posereg.bop.dataset import BopDataset
from posereg.bop.images import read_mask, write_depth, write_mask
from posereg.bop.models import write_model_ply
from posereg.bop.results import HEADER, read_results
from posereg.export import export_dataset
from posereg.fsutil import write_json
from posereg.geometry.render import DepthRenderer
from posereg.geometry.transforms import diameter_of, euler_zyx, rotation_error_deg
from posereg.methods.base import RegistrationMethod, RegistrationResult
from posereg.methods.registry import make_method
from posereg.pipeline import estimate_pose
from posereg.synth.objects import make_object

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
W, H = 640, 480
DEPTH_SCALE = 0.1

# image → [(obj_id, R, t)]; poses chosen so that ransac+icp recovers every one of them
POSES = {
    0: [
        (1, euler_zyx(2.0, 1.0, -2.5), (-110.0, 0.0, 800.0)),
        (2, euler_zyx(-1.0, 0.5, 0.8), (120.0, 10.0, 800.0)),
    ],
    1: [
        (1, euler_zyx(2.0, 1.0, -2.5), (-130.0, -40.0, 850.0)),
        (1, euler_zyx(0.3, 0.9, -1.2), (140.0, 30.0, 850.0)),
        (2, euler_zyx(-1.0, 0.5, 0.8), (0.0, 150.0, 900.0)),
    ],
    2: [(1, euler_zyx(2.0, 1.0, -2.5), (0.0, 0.0, 800.0))],
    3: [(1, euler_zyx(2.0, 1.0, -2.5), (0.0, 0.0, 800.0))],
}
N_ROWS, N_FAILURES = 4, 3


def _meshes():
    return {
        1: make_object("drill", 200.0, np.random.default_rng(1)),
        2: make_object("jug", 180.0, np.random.default_rng(1)),
    }


def write_tiny_bop(root: Path) -> Path:
    meshes = _meshes()
    info = {}
    for obj_id, m in meshes.items():
        write_model_ply(root / "models" / f"obj_{obj_id:06d}.ply", m.vertices, m.faces)
        info[str(obj_id)] = {"diameter": diameter_of(m.vertices)}
    write_json(root / "models" / "models_info.json", info)
    scene = root / "test" / "000000"
    renderer = DepthRenderer(K, W, H)
    cams, gts, targets = {}, {}, []
    for im, poses in POSES.items():
        depth, label = renderer.render(
            [(meshes[o].vertices, meshes[o].faces) for o, _, _ in poses],
            [(R, np.array(t)) for _, R, t in poses],
        )
        if im != 2:
            write_depth(scene / "depth" / f"{im:06d}.png", depth, DEPTH_SCALE)
        for gi in range(len(poses)):
            mask = label == gi
            if im == 1 and gi == 2:
                mask = np.zeros_like(mask)  # empty mask → failure
            if not (im == 3 and gi == 0):  # missing mask → failure
                write_mask(scene / "mask_visib" / f"{im:06d}_{gi:06d}.png", mask)
        cams[str(im)] = {"cam_K": K.ravel().tolist(), "depth_scale": DEPTH_SCALE}
        gts[str(im)] = [
            {"obj_id": o, "cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": list(t)} for o, R, t in poses
        ]
        counts: dict[int, int] = {}
        for o, _, _ in poses:
            counts[o] = counts.get(o, 0) + 1
        targets += [{"scene_id": 0, "im_id": im, "obj_id": o, "inst_count": n} for o, n in counts.items()]
    write_json(scene / "scene_camera.json", cams)
    write_json(scene / "scene_gt.json", gts)
    write_json(root / "test_targets_bop19.json", targets)
    return root


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> BopDataset:
    return BopDataset(write_tiny_bop(tmp_path_factory.mktemp("tiny") / "tiny"), "tiny")


class CentroidPose(RegistrationMethod):
    """Identity rotation at the target centroid: cheap, depends on the cloud; counts its calls."""

    name = "centroid"

    def __init__(self, network_s: float = 0.25, interrupt_after: int | None = None):
        self.network_s = network_s
        self.interrupt_after = interrupt_after
        self.calls: list[int] = []

    def register(self, model, target, init=None, view=None):
        return RegistrationResult(
            R=np.eye(3), t=target.mean(0), score=0.5, timings={"network": self.network_s}
        )

    def register_batch(self, models, targets, inits=None, views=None):
        if self.interrupt_after is not None and len(self.calls) >= self.interrupt_after:
            raise KeyboardInterrupt
        self.calls.append(len(models))
        return super().register_batch(models, targets, inits, views)


def gt_error(e) -> tuple[float, float, int]:
    """(rotation error °, translation error mm, GT index) of a row against the nearest GT instance of its
    object in POSES (nearest by translation)."""
    gts = [(i, R, np.array(t)) for i, (o, R, t) in enumerate(POSES[e.im_id]) if o == e.obj_id]
    i, R, t = min(gts, key=lambda g: np.linalg.norm(e.t - g[2]))
    return rotation_error_deg(e.R, R), float(np.linalg.norm(e.t - t)), i


def validate_csv(path: Path, ds: BopDataset) -> list:
    """Header, 9 + 3 finite numbers per row (read_results checks), ids in the targets, one time per image."""
    assert path.read_text().splitlines()[0] == ",".join(HEADER)
    rows = read_results(path)
    keys = {(t.scene_id, t.im_id, t.obj_id) for t in ds.targets("test")}
    assert all((e.scene_id, e.im_id, e.obj_id) in keys for e in rows)
    times: dict[tuple[int, int], set] = {}
    for e in rows:
        times.setdefault((e.scene_id, e.im_id), set()).add(e.time)
    assert all(len(v) == 1 for v in times.values())
    return rows


def test_estimate_pose_one_frame(tiny):
    cam = tiny.scene_camera("test", 0)[0]
    depth = tiny.depth("test", 0, 0, cam)
    mask = read_mask(tiny.mask_path("test", 0, 0, 0), depth.shape)
    res = estimate_pose(depth, mask, cam.K, tiny.model(1), make_method("ransac+icp"))
    obj, R, t = POSES[0][0]
    assert rotation_error_deg(res.R, R) < 2.0 and np.linalg.norm(res.t - np.array(t)) < 5.0
    assert {"cloud", "features", "register", "icp"} == set(res.timings)


def test_export_with_ransac_icp_recovers_poses_and_reports_failures(tiny, tmp_path):
    out = tmp_path / "ransac-icp_tiny-test.csv"
    seen = []
    report = export_dataset(
        tiny, "test", make_method("ransac+icp"), out, progress=lambda d, n: seen.append((d, n))
    )
    rows = validate_csv(out, tiny)
    assert len(rows) == report.n_rows == N_ROWS
    assert seen[-1] == (4, 4) and report.n_images == 4
    # inst_count 2: both instances of obj 1 in image 1, each matching one GT pose; RANSAC(FPFH) may flip the
    # near-symmetric jug end over end (which one depends on the cloud's draw), so 3 of the 4 rotations
    assert sum(r < 2.0 and t < 5.0 for r, t, _ in map(gt_error, rows)) >= 3
    assert sorted((e.im_id, e.obj_id) for e in rows) == [(0, 1), (0, 2), (1, 1), (1, 1)]
    # failures: reported with reasons, no rows
    reasons = {(f.im_id, f.obj_id): f.reason for f in report.failures}
    assert len(report.failures) == N_FAILURES
    assert "valid depth pixels" in reasons[(1, 2)]
    assert "000002.png" in reasons[(2, 1)] and "image not found" in reasons[(2, 1)]
    assert "000003_000000.png" in reasons[(3, 1)]
    ms = report.median_ms()
    assert {"cloud", "features", "register", "icp", "other", "total"} == set(ms)
    assert ms["total"] >= ms["icp"] > 0


def test_per_image_time_is_the_sum_of_its_instances(tiny, tmp_path):
    out = tmp_path / "r.csv"
    report = export_dataset(tiny, "test", CentroidPose(network_s=0.25), out)
    rows = validate_csv(out, tiny)
    im1 = [e for e in rows if e.im_id == 1]
    clouds = report.stage_seconds["cloud"]
    assert len(im1) == 2 and 0.5 <= im1[0].time < 0.5 + 2 * max(clouds) + 1e-9
    assert report.n_instances == 6 and report.n_targets == 6  # 7 GT instances: image 2 fails as a whole


class SlowBatch(CentroidPose):
    """A batch call that spends time its stages do not time (bookkeeping around them)."""

    def register_batch(self, models, targets, inits=None, views=None):
        import time

        time.sleep(0.3)
        return super().register_batch(models, targets, inits, views)


def test_image_times_cover_the_whole_batched_call(tiny, tmp_path):
    """The CSV's times add up to the wall time of register_batch, not only to what its stages timed (break
    it: with the stage times alone the images sum to 0 here)."""
    out = tmp_path / "r.csv"
    report = export_dataset(tiny, "test", SlowBatch(network_s=0.0), out)
    per_image = {(e.scene_id, e.im_id): e.time for e in validate_csv(out, tiny)}
    clouds = sum(report.stage_seconds["cloud"])
    assert 0.3 <= sum(per_image.values()) <= 0.3 + clouds + 0.2


def test_resume_skips_images_already_in_the_csv(tiny, tmp_path):
    out = tmp_path / "r.csv"
    only0 = tmp_path / "targets0.json"
    only0.write_text(
        json.dumps(
            [
                {"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": 1},
                {"scene_id": 0, "im_id": 0, "obj_id": 2, "inst_count": 1},
            ]
        )
    )
    first = CentroidPose()
    export_dataset(tiny, "test", first, out, targets=only0)
    before = read_results(out)
    assert sorted(e.obj_id for e in before) == [1, 2]
    second = CentroidPose()
    report = export_dataset(tiny, "test", second, out, batch_size=1)
    assert report.n_images_skipped == 1 and report.n_images == 3
    assert sum(second.calls) == 2  # image 1's two obj-1 instances only; image 0 was not redone
    after = validate_csv(out, tiny)
    assert [(e.im_id, e.obj_id) for e in after[:2]] == [(e.im_id, e.obj_id) for e in before]
    assert len(after) == N_ROWS
    # --no-resume starts over
    third = CentroidPose()
    export_dataset(tiny, "test", third, out, resume=False)
    assert sum(third.calls) == N_ROWS and len(read_results(out)) == N_ROWS


def test_interrupted_export_leaves_a_valid_csv_of_whole_images(tiny, tmp_path):
    out = tmp_path / "r.csv"
    with pytest.raises(KeyboardInterrupt):
        export_dataset(tiny, "test", CentroidPose(interrupt_after=1), out, batch_size=1)
    rows = validate_csv(out, tiny)
    assert sorted((e.im_id, e.obj_id) for e in rows) == [(0, 1), (0, 2)]  # image 0 complete, nothing else
    export_dataset(tiny, "test", CentroidPose(), out, batch_size=1)
    assert len(validate_csv(out, tiny)) == N_ROWS


def test_workers_do_not_change_the_results(tiny, tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    export_dataset(tiny, "test", CentroidPose(), a, workers=0)  # in this thread
    export_dataset(tiny, "test", CentroidPose(), b, workers=3, batch_size=2)
    ra, rb = read_results(a), read_results(b)
    assert len(ra) == len(rb) == N_ROWS
    for x, y in zip(ra, rb, strict=True):
        assert (x.im_id, x.obj_id) == (y.im_id, y.obj_id)
        np.testing.assert_array_equal(x.t, y.t)  # same clouds: seeded per instance


def test_all_instances_uses_scene_gt(tiny, tmp_path):
    report = export_dataset(tiny, "test", CentroidPose(), tmp_path / "r.csv", all_instances=True)
    assert report.n_rows == N_ROWS and len(report.failures) == N_FAILURES


LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo-real" / "lmo"


@pytest.mark.skipif(not LMO.is_dir(), reason="needs ../shared/data/lmo-real")
def test_icp24_export_on_the_real_lmo_frame_finds_most_gt_poses(tmp_path):
    from posereg.metrics import evaluate

    ds = BopDataset(LMO, "lmo")
    out = tmp_path / "icp-icp_lmo-test.csv"
    # the depth path (bench/colour.py scores this frame with colour too): no per-model symmetry search
    report = export_dataset(
        ds, "test", make_method("icp+icp", hypotheses=24, colour=False), out, colour=False
    )
    rows = validate_csv(out, ds)
    assert sorted(e.obj_id for e in rows) == [1, 5, 6, 8, 9, 10, 11, 12]
    assert report.failures == []
    assert all(0.0 <= e.score <= 1.0 and e.time > 0 for e in rows)
    gts = {g.obj_id: g for g in ds.scene_gt("test", rows[0].scene_id)[rows[0].im_id]}
    right = [
        e.obj_id
        for e in rows
        if rotation_error_deg(e.R, gts[e.obj_id].R) < 5.0 and np.linalg.norm(e.t - gts[e.obj_id].t) < 10.0
    ]
    assert len(right) >= 5, right  # 5, 6, 8, 9, 12 (BENCHMARKS-eval: AR 0.750)
    assert evaluate(rows, ds, "test").overall["ar"] >= 0.70


def test_on_result_sees_every_registered_instance(tiny, tmp_path):
    seen = []
    export_dataset(
        tiny, "test", CentroidPose(), tmp_path / "r.csv", on_result=lambda i, r: seen.append((i, r))
    )
    assert sorted((i.im_id, i.obj_id, i.gt_index) for i, _ in seen) == [
        (0, 1, 0),
        (0, 2, 1),
        (1, 1, 0),
        (1, 1, 1),
    ]
    assert all(isinstance(r, RegistrationResult) and r.timings["network"] == 0.25 for _, r in seen)
