"""evaluate() against the independent reference of test_metrics_golden.py on data every clone can make:
multi-instance targets (two boxes of one object per image, inst_count 2, matched greedily by score) and a
continuous symmetry (a cylinder turned about its axis), beside the shared LM-O frame's golden file.

The reference (numpy z-buffer, the BOP 2019 definitions written out, BOP's greedy matching per threshold)
shares no code with ``posereg.metrics``; here it runs live on a dataset written in tmp_path (~1 s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from test_metrics_golden import TAUS, THETAS, THETAS_MSPD, _rodrigues, ref_errors, ref_render, ref_vsd

from posereg.bop.dataset import BopDataset
from posereg.bop.images import read_depth, write_depth
from posereg.bop.models import write_model_ply
from posereg.bop.types import Estimate
from posereg.fsutil import write_json
from posereg.geometry.render import DepthRenderer
from posereg.metrics import evaluate

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
W, H = 640, 480
AXIS = {"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}


def _meshes() -> dict[int, trimesh.Trimesh]:
    return {
        1: trimesh.creation.box((60.0, 40.0, 20.0)),
        2: trimesh.creation.cylinder(25.0, 60.0, sections=24),
    }


def _gt() -> dict[int, list[tuple[int, np.ndarray, np.ndarray]]]:
    """Per image: (obj_id, R, t mm); two boxes (obj 1) and one cylinder (obj 2), all well visible."""
    tilt = _rodrigues([1.0, 0.3, 0.0], 0.6)
    return {
        0: [  # two boxes side by side, 50 mm apart: at loose thresholds an estimate fits either
            (
                1,
                _rodrigues([1.0, 0.0, 0.0], 0.4) @ _rodrigues([0.0, 0.0, 1.0], 0.05),
                np.array([-60.0, -45.0, 650.0]),
            ),
            (
                1,
                _rodrigues([1.0, 0.0, 0.0], 0.4) @ _rodrigues([0.0, 0.0, 1.0], 0.08),
                np.array([-60.0, 5.0, 650.0]),
            ),
            (2, tilt, np.array([60.0, 80.0, 620.0])),
        ],
        1: [
            (1, _rodrigues([0.0, 0.3, 1.0], 1.1), np.array([-70.0, 30.0, 700.0])),
            (1, _rodrigues([0.5, 1.0, 0.0], 0.3), np.array([90.0, 20.0, 640.0])),
            (2, tilt @ _rodrigues([0.0, 1.0, 0.0], 0.4), np.array([10.0, -90.0, 680.0])),
        ],
    }


def write_dataset(root) -> BopDataset:
    meshes = _meshes()
    info = {}
    for obj_id, m in meshes.items():
        write_model_ply(root / "models" / f"obj_{obj_id:06d}.ply", m.vertices, m.faces)
        V = np.asarray(m.vertices)
        info[str(obj_id)] = {"diameter": float(max(np.linalg.norm(V[:, None] - V[None], axis=2).ravel()))}
    info["2"]["symmetries_continuous"] = [AXIS]
    write_json(root / "models" / "models_info.json", info)
    scene = root / "test" / "000000"
    gt_json, cams, infos, targets = {}, {}, {}, []
    for im, poses in _gt().items():
        depth, _ = DepthRenderer(K, W, H).render(
            [(meshes[o].vertices, meshes[o].faces) for o, _, _ in poses], [(R, t) for _, R, t in poses]
        )
        write_depth(scene / "depth" / f"{im:06d}.png", depth)
        gt_json[str(im)] = [
            {"obj_id": o, "cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist()} for o, R, t in poses
        ]
        cams[str(im)] = {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}
        infos[str(im)] = [{"px_count_valid": 1000, "px_count_visib": 900, "visib_fract": 0.9} for _ in poses]
        targets += [{"scene_id": 0, "im_id": im, "obj_id": 1, "inst_count": 2}]
        targets += [{"scene_id": 0, "im_id": im, "obj_id": 2, "inst_count": 1}]
    write_json(scene / "scene_gt.json", gt_json)
    write_json(scene / "scene_camera.json", cams)
    write_json(scene / "scene_gt_info.json", infos)
    write_json(root / "test_targets_bop19.json", targets)
    return BopDataset(root, "synth")


def _moved(R, t, deg: float, mm: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=3)
    return _rodrigues(rng.normal(size=3), math.radians(deg)) @ R, t + mm * d / np.linalg.norm(d)


def estimates() -> list[Estimate]:
    """Image 0: both boxes found, the best-scored estimate on the second box (so the greedy matching must take
    the GT of least error, not the first free one), a third box estimate below the top 2; the cylinder turned
    250° about its axis (a symmetry only the whole turn's discretisation holds) and moved 2 mm. Image 1: one
    box found, one missing; the cylinder at its GT moved 2 mm (the identity must be among the symmetries)."""
    g = _gt()
    out = []
    for im, obj, which, deg, mm, score, seed in (
        (0, 1, 1, 3.0, 3.0, 0.9, 4),  # 48 px from the other box: under MSPD's 50 px for both
        (0, 1, 0, 12.0, 8.0, 0.8, 3),  # moved away from the other box: 57 px from it
        (0, 1, 0, 0.0, 0.0, 0.1, 0),  # exact, but the third of inst_count 2: never scored
        (1, 1, 0, 6.0, 5.0, 0.7, 16),
        (1, 2, 2, 0.0, 2.0, 0.5, 12),
    ):
        _, R, t = g[im][which]
        R, t = _moved(R, t, deg, mm, seed)
        out.append(Estimate(0, im, obj, score, R, t))
    _, R, t = g[0][2]
    out.append(
        Estimate(0, 0, 2, 0.6, R @ _rodrigues([0.0, 0.0, 1.0], math.radians(250.0)), t + [0.0, 2.0, 0.0])
    )
    return out


def _matched(pairs: dict, order: list[int], gts: list[int], err_of, th: float) -> int:
    """BOP's greedy matching at one threshold: the estimates in ``order`` (by score), each to the unmatched GT
    of least error below ``th``; → how many GT instances are matched."""
    free, hits = set(gts), 0
    for i in order:
        ok = [(err_of(pairs[(i, j)]), j) for j in free if err_of(pairs[(i, j)]) < th]
        if ok:
            free.discard(min(ok)[1])
            hits += 1
    return hits


def _reference(ds: BopDataset, ests: list[Estimate]) -> tuple[dict, dict]:
    """(errors per (estimate index, gt index) pair of each target, the BOP19 scores) from the reference."""
    meshes, info = _meshes(), ds.models_info
    plain = {o: ({"symmetries_continuous": [AXIS]} if o == 2 else {}) for o in meshes}
    errs: dict[tuple[int, int, int], dict] = {}
    tp: dict[str, list[float]] = {"vsd": [], "mssd": [], "mspd": []}
    n_gt = 0
    for im, poses in _gt().items():
        depth = read_depth(ds.root / "test" / "000000" / "depth" / f"{im:06d}.png", 1.0)
        for obj in sorted({o for o, _, _ in poses}):
            gts = [(j, R, t) for j, (o, R, t) in enumerate(poses) if o == obj]
            mine = sorted(
                [(i, e) for i, e in enumerate(ests) if e.im_id == im and e.obj_id == obj],
                key=lambda p: -p[1].score,
            )[: len(gts)]  # the target's inst_count best-scored estimates
            V, F = np.asarray(meshes[obj].vertices), np.asarray(meshes[obj].faces)
            diam = info[obj]["diameter"]
            for i, e in mine:
                d_est = ref_render(V, F, e.R, e.t, K, W, H)
                for j, R, t in gts:
                    r = ref_errors({"R": e.R, "t": e.t}, {"R": R, "t": t}, V, plain[obj], K)
                    r["vsd"] = ref_vsd(d_est, ref_render(V, F, R, t, K, W, H), depth, K, 15.0, diam)
                    errs[(im, i, j)] = r
            n_gt += len(gts)

            pairs = {(i, j): errs[(im, i, j)] for i, _ in mine for j, _, _ in gts}
            order, free = [i for i, _ in mine], [j for j, _, _ in gts]
            vsd = [
                _matched(pairs, order, free, lambda r, k=k: r["vsd"][k], th)
                for k in range(len(TAUS))
                for th in THETAS
            ]
            tp["vsd"].append(vsd)
            tp["mssd"].append(
                [_matched(pairs, order, free, lambda r, d=diam: r["mssd"] / d, th) for th in THETAS]
            )
            mspd = [_matched(pairs, order, free, lambda r: r["mspd"] * 640.0 / W, th) for th in THETAS_MSPD]
            tp["mspd"].append(mspd)
    scores = {m: float(np.mean(np.sum(v, axis=0) / n_gt)) for m, v in tp.items()}
    scores["ar"] = (scores["vsd"] + scores["mssd"] + scores["mspd"]) / 3
    return errs, scores


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    ds = write_dataset(tmp_path_factory.mktemp("refsynth") / "synth")
    ests = estimates()
    return ests, evaluate(ests, ds, "test"), _reference(ds, ests)


def test_errors_match_the_reference_for_every_assigned_pair(scored):
    ests, s, (errs, _) = scored
    checked = 0
    for r in s.records:
        if r.est_row < 0:
            continue
        ref = errs[(r.im_id, r.est_row, r.gt_id)]
        for m in ("mssd", "mspd", "add", "rot", "trans"):
            assert r.errors[m] == pytest.approx(ref[m], rel=1e-6, abs=1e-6), (r.im_id, r.obj_id, m)
        assert np.allclose(r.errors["vsd"], ref["vsd"], atol=1e-3), (r.im_id, r.obj_id)
        checked += 1
    assert checked == 5  # 2 + 1 in image 0, 1 + 1 in image 1; the missing box has no estimate


def test_the_continuous_symmetry_makes_a_turn_about_the_axis_no_error(scored):
    ests, s, (errs, _) = scored
    turned = next(r for r in s.records if r.obj_id == 2 and r.im_id == 0)
    assert turned.errors["mssd"] < 0.02 * 60.0 + 2.0  # a step of the discretised axis (~1 % d) + the 2 mm
    assert turned.errors["rot"] == pytest.approx(110.0, abs=1e-6)  # the paper's rotation error ignores it


def test_scores_match_the_reference(scored):
    _, s, (_, want) = scored
    assert s.n_targets == 6  # inst_count 2 + 1 per image: the missing box counts
    for k, v in want.items():
        assert s.overall[k] == pytest.approx(v, abs=1e-9), k
    assert 0.3 < want["ar"] < 0.9  # the case has hits and misses at every metric
