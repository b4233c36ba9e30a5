"""Golden regression on the real LM-O frame against an independent, slow reference written from the formulas.

The reference below shares no code with ``posereg.metrics``: it rasterises the eval meshes with a numpy
z-buffer (perspective-correct barycentric depth at integer pixel centres), converts depth to distance with
K⁻¹, applies the VSD / MSSD / MSPD / ADD(-S) definitions of Hodaň et al. (BOP 2019) literally, and averages
recall over the BOP19 thresholds for single-instance targets. It is slow (tens of seconds), so its output is
stored in ``tests/golden/lmo_real_errors.json`` (its ``made`` entry says how); regenerate it with

    .venv/bin/python tests/test_metrics_golden.py --regenerate

The test scores the same deterministic estimate sets with :func:`posereg.metrics.evaluate` and compares; one
entry is made again by the reference on every run. On generated data: test_metrics_reference_synth.py.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
LMO = ROOT.parent / "shared" / "data" / "lmo-real" / "lmo"
GOLDEN = ROOT / "tests" / "golden" / "lmo_real_errors.json"
SCENE, IM = 2, 3
LEVELS = {"exact": (0.0, 0.0), "small": (3.0, 3.0), "medium": (10.0, 10.0), "large": (25.0, 25.0)}  # deg, mm
TAUS = [0.05 * k for k in range(1, 11)]
THETAS = [0.05 * k for k in range(1, 11)]
THETAS_MSPD = [5.0 * k for k in range(1, 11)]


# ---------------------------------------------------------------------------------------------------------
# The independent reference (numpy + plain Python only).
# ---------------------------------------------------------------------------------------------------------
def _rodrigues(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def estimate_sets(gt: list[dict]) -> dict[str, list[dict]]:
    """Deterministic perturbations of the GT: a random axis, a fixed angle and translation norm per level."""
    rng = np.random.default_rng(2022)
    out = {}
    for level, (deg, mm) in LEVELS.items():
        ests = []
        for g in gt:
            axis, direction = rng.normal(size=3), rng.normal(size=3)
            R = _rodrigues(axis, math.radians(deg)) @ g["R"]
            t = g["t"] + mm * direction / np.linalg.norm(direction)
            ests.append({"obj_id": g["obj_id"], "R": R, "t": t})
        out[level] = ests
    return out


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) of a binary little-endian or ASCII PLY."""
    data = path.read_bytes()
    end = data.index(b"end_header") + len(b"end_header")
    end = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii").splitlines()
    fmt = next(ln.split()[1] for ln in header if ln.startswith("format"))
    elements, cur = [], None
    for ln in header:
        p = ln.split()
        if p[0] == "element":
            cur = {"name": p[1], "count": int(p[2]), "props": []}
            elements.append(cur)
        elif p[0] == "property":
            cur["props"].append(p[1:])
    sizes = {
        "float": "f4",
        "float32": "f4",
        "double": "f8",
        "uchar": "u1",
        "uint8": "u1",
        "int": "i4",
        "int32": "i4",
        "uint": "u4",
        "uint32": "u4",
        "short": "i2",
        "ushort": "u2",
        "char": "i1",
    }
    body = data[end:]
    if fmt == "ascii":
        rows = body.decode("ascii").split("\n")
        verts = np.array([[float(x) for x in r.split()[:3]] for r in rows[: elements[0]["count"]]])
        fcount = elements[1]["count"]
        faces = np.array([[int(x) for x in r.split()[1:4]] for r in rows[elements[0]["count"] :][:fcount]])
        return verts, faces
    off = 0
    verts = faces = None
    for el in elements:
        if el["name"] == "vertex":
            dt = np.dtype([(p[-1], "<" + sizes[p[0]]) for p in el["props"]])
            arr = np.frombuffer(body, dt, el["count"], off)
            off += dt.itemsize * el["count"]
            verts = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float64)
        elif el["name"] == "face":
            (cnt_t, idx_t) = el["props"][0][1:3]
            faces = []
            ci, ii = np.dtype("<" + sizes[cnt_t]), np.dtype("<" + sizes[idx_t])
            extra = el["props"][1:]
            for _ in range(el["count"]):
                n = int(np.frombuffer(body, ci, 1, off)[0])
                off += ci.itemsize
                faces.append(np.frombuffer(body, ii, n, off).astype(np.int64))
                off += ii.itemsize * n
                for p in extra:
                    off += np.dtype(sizes[p[0]]).itemsize
            faces = np.array(faces)
    return verts, faces


def ref_render(verts, faces, R, t, K, W, H) -> np.ndarray:
    """Z-buffer depth (H, W) of the posed mesh; pixel (u, v) sampled at image coordinates (u, v)."""
    X = verts @ R.T + t  # (V, 3)
    uv = np.stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]], 1)
    z = X[:, 2]
    depth = np.full((H, W), np.inf)
    for f in faces:
        (u0, v0), (u1, v1), (u2, v2) = uv[f]
        umin, umax = max(math.ceil(min(u0, u1, u2)), 0), min(math.floor(max(u0, u1, u2)), W - 1)
        vmin, vmax = max(math.ceil(min(v0, v1, v2)), 0), min(math.floor(max(v0, v1, v2)), H - 1)
        if umin > umax or vmin > vmax:
            continue
        area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
        if area == 0:
            continue
        uu, vv = np.meshgrid(np.arange(umin, umax + 1, dtype=float), np.arange(vmin, vmax + 1, dtype=float))
        l0 = ((u1 - uu) * (v2 - vv) - (u2 - uu) * (v1 - vv)) / area
        l1 = ((u2 - uu) * (v0 - vv) - (u0 - uu) * (v2 - vv)) / area
        l2 = 1.0 - l0 - l1
        inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
        if not inside.any():
            continue
        zf = 1.0 / (l0 / z[f[0]] + l1 / z[f[1]] + l2 / z[f[2]])  # perspective-correct depth
        blk = depth[vmin : vmax + 1, umin : umax + 1]
        np.copyto(blk, np.minimum(blk, zf), where=inside)
    depth[~np.isfinite(depth)] = 0.0
    return depth


def ref_dist(depth, K) -> np.ndarray:
    """Distance of the back-projected point ‖z · K⁻¹ (u, v, 1)‖ for every pixel (0 where depth is 0)."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # (H, W, 3)
    return np.linalg.norm(rays * depth[..., None], axis=-1)


def ref_vsd(d_est, d_gt, d_test, K, delta, diameter) -> list[float]:
    """VSD from the definition, BOP19 visibility (missing test depth = visible), step cost, τ·diameter."""
    D_est, D_gt, D_test = ref_dist(d_est, K), ref_dist(d_gt, K), ref_dist(d_test, K)
    v_gt = (D_gt > 0) & ((D_gt - D_test <= delta) | (D_test == 0))
    v_est = ((D_est > 0) & ((D_est - D_test <= delta) | (D_test == 0))) | (v_gt & (D_est > 0))
    union, inter = v_gt | v_est, v_gt & v_est
    if union.sum() == 0:
        return [1.0] * len(TAUS)
    diff = np.abs(D_est - D_gt)[inter] / diameter
    return [float(((diff >= tau).sum() + union.sum() - inter.sum()) / union.sum()) for tau in TAUS]


def ref_syms(info: dict, max_step: float = 0.01) -> list[tuple[np.ndarray, np.ndarray]]:
    """(R, t) of every symmetry as BOP builds them: the identity and the discrete ones, each composed with
    every rotation of a continuous axis in ceil(π / max_step) equal turns (the continuous one last)."""
    disc = [(np.eye(3), np.zeros(3))]
    for s in info.get("symmetries_discrete", []):
        S = np.asarray(s, float).reshape(4, 4)
        disc.append((S[:3, :3], S[:3, 3]))
    cont = []
    for c in info.get("symmetries_continuous", []):
        offset = np.asarray(c.get("offset", [0.0, 0.0, 0.0]), float)
        n = math.ceil(math.pi / max_step)
        for k in range(n):
            R = _rodrigues(c["axis"], 2 * math.pi * k / n)
            cont.append((R, offset - R @ offset))
    if not cont:
        return disc
    return [(Rc @ Rd, Rc @ td + tc) for Rd, td in disc for Rc, tc in cont]


def ref_errors(est, gt, verts, info, K) -> dict:
    Re, te, Rg, tg = est["R"], est["t"], gt["R"], gt["t"]
    pe = verts @ Re.T + te

    def proj(P):
        return np.stack([K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2], K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]], 1)

    mssd = mspd = math.inf
    for SR, St in ref_syms(info):
        pg = verts @ (Rg @ SR).T + (Rg @ St + tg)
        mssd = min(mssd, max(np.linalg.norm(pe - pg, axis=1)))
        mspd = min(mspd, max(np.linalg.norm(proj(pe) - proj(pg), axis=1)))
    pg = verts @ Rg.T + tg
    if info.get("symmetries_discrete") or info.get("symmetries_continuous"):  # ADD-S: closest point
        add = float(np.mean([np.min(np.linalg.norm(pe - q, axis=1)) for q in pg]))
    else:
        add = float(np.mean(np.linalg.norm(pe - pg, axis=1)))
    cos = (np.trace(Re @ np.linalg.inv(Rg)) - 1) / 2
    return {
        "mssd": float(mssd),
        "mspd": float(mspd),
        "add": add,
        "rot": math.degrees(math.acos(min(1.0, max(-1.0, cos)))),
        "trans": float(np.linalg.norm(te - tg)),
    }


def ref_scores(errs: list[dict], diam: dict[int, float], width: int) -> dict:
    """Single-instance targets: recall(θ) = fraction of targets with normalised error < θ."""

    def rec(vals, ths):
        return [float(np.mean([v < th for v in vals])) for th in ths]

    vsd = float(np.mean([rec([e["vsd"][k] for e in errs], THETAS) for k in range(len(TAUS))]))
    mssd = float(np.mean(rec([e["mssd"] / diam[e["obj_id"]] for e in errs], THETAS)))
    mspd = float(np.mean(rec([e["mspd"] * 640.0 / width for e in errs], THETAS_MSPD)))
    return {
        "vsd": vsd,
        "mssd": mssd,
        "mspd": mspd,
        "ar": (vsd + mssd + mspd) / 3,
        "rot_5": rec([e["rot"] for e in errs], [5.0])[0],
        "trans_2cm": rec([e["trans"] for e in errs], [20.0])[0],
        "add_0.1d": rec([e["add"] / diam[e["obj_id"]] for e in errs], [0.1])[0],
    }


def _load_frame():
    import imageio.v3 as iio

    scene = LMO / "test" / f"{SCENE:06d}"
    cam = json.loads((scene / "scene_camera.json").read_text())[str(IM)]
    K = np.asarray(cam["cam_K"], float).reshape(3, 3)
    depth = iio.imread(scene / "depth" / f"{IM:06d}.png").astype(float) * cam["depth_scale"]
    gt = [
        {
            "obj_id": g["obj_id"],
            "R": np.asarray(g["cam_R_m2c"], float).reshape(3, 3),
            "t": np.asarray(g["cam_t_m2c"], float),
        }
        for g in json.loads((scene / "scene_gt.json").read_text())[str(IM)]
    ]
    info = {int(k): v for k, v in json.loads((LMO / "models_eval" / "models_info.json").read_text()).items()}
    return K, depth, gt, info


MADE = {
    "command": "python tests/test_metrics_golden.py --regenerate",
    "reference": "tests/test_metrics_golden.py: numpy z-buffer and the BOP 2019 formulas, no posereg code",
    "data": "../shared/data/lmo-real/lmo, test scene 2 image 3, models_eval; estimate_sets() seeded 2022",
}


def regenerate(levels: tuple[str, ...] = tuple(LEVELS), obj_ids: tuple[int, ...] | None = None) -> dict:
    """The golden file's content from the reference: every level (scores only when all objects are in)."""
    K, depth, gt, info = _load_frame()
    H, W = depth.shape
    chosen = [g for g in gt if obj_ids is None or g["obj_id"] in obj_ids]
    meshes = {g["obj_id"]: read_ply(LMO / "models_eval" / f"obj_{g['obj_id']:06d}.ply") for g in chosen}
    gt_depth = {g["obj_id"]: ref_render(*meshes[g["obj_id"]], g["R"], g["t"], K, W, H) for g in chosen}
    out = {"made": MADE, "scene_id": SCENE, "im_id": IM, "levels": {}}
    for level, ests in estimate_sets(gt).items():  # every level drawn, so each keeps its perturbations
        if level not in levels:
            continue
        errs = []
        for e, g in zip(ests, gt, strict=True):
            if g not in chosen:
                continue
            V, F = meshes[g["obj_id"]]
            r = ref_errors(e, g, V, info[g["obj_id"]], K)
            r["vsd"] = ref_vsd(
                ref_render(V, F, e["R"], e["t"], K, W, H),
                gt_depth[g["obj_id"]],
                depth,
                K,
                15.0,
                info[g["obj_id"]]["diameter"],
            )
            r["obj_id"] = g["obj_id"]
            errs.append(r)
        diam = {o: v["diameter"] for o, v in info.items()}
        out["levels"][level] = {"errors": errs}
        if obj_ids is None:
            out["levels"][level]["scores"] = ref_scores(errs, diam, W)
    return out


# ---------------------------------------------------------------------------------------------------------
# The tests.
# ---------------------------------------------------------------------------------------------------------
needs_lmo = pytest.mark.skipif(not LMO.is_dir(), reason="../shared/data/lmo-real is absent")


@needs_lmo
@pytest.mark.parametrize("level", list(LEVELS))
def test_evaluate_matches_the_golden_reference(level):
    from posereg.bop.dataset import BopDataset
    from posereg.bop.types import Estimate
    from posereg.metrics import evaluate

    golden = json.loads(GOLDEN.read_text())["levels"][level]
    _, _, gt, _ = _load_frame()
    ests = [Estimate(SCENE, IM, e["obj_id"], 1.0, e["R"], e["t"]) for e in estimate_sets(gt)[level]]
    s = evaluate(ests, BopDataset(LMO, "lmo"), "test")
    recs = {r.obj_id: r.errors for r in s.records}
    for ref in golden["errors"]:
        ours = recs[ref["obj_id"]]
        for m in ("mssd", "mspd", "add", "rot", "trans"):
            assert ours[m] == pytest.approx(ref[m], rel=1e-6, abs=1e-6), (level, ref["obj_id"], m)
        # equal today; a boundary pixel of ~1000 may fall differently with another Embree build
        assert np.allclose(ours["vsd"], ref["vsd"], atol=1e-3), (
            level,
            ref["obj_id"],
            ours["vsd"],
            ref["vsd"],
        )
    for k, v in golden["scores"].items():
        assert s.overall[k] == pytest.approx(v, abs=1e-9), (level, k)


@needs_lmo
def test_reference_rasteriser_agrees_with_ray_casting():
    """Keeps the reference honest: its z-buffer equals Open3D ray casting on a real model and pose."""
    from posereg.metrics.rendering import ModelRaycaster

    K, depth, gt, _ = _load_frame()
    g = next(g for g in gt if g["obj_id"] == 1)
    V, F = read_ply(LMO / "models_eval" / "obj_000001.ply")
    ref = ref_render(V, F, g["R"], g["t"], K, depth.shape[1], depth.shape[0])
    crop = ModelRaycaster(V, F).render(g["R"], g["t"], K, depth.shape[1], depth.shape[0])
    u0, v0, u1, v1 = crop.box
    assert np.count_nonzero(ref) == pytest.approx(np.count_nonzero(crop.depth), abs=2)
    both = (ref[v0:v1, u0:u1] > 0) & (crop.depth > 0)
    assert np.abs(ref[v0:v1, u0:u1][both] - crop.depth[both]).max() < 1e-2


@needs_lmo
def test_the_golden_file_is_what_the_reference_makes():
    """One object of one level made again by the reference (the whole file: ``--regenerate``, ~20 s)."""
    golden = json.loads(GOLDEN.read_text())
    assert golden["made"] == MADE
    part = regenerate(levels=("medium",), obj_ids=(6,))["levels"]["medium"]["errors"]
    stored = [e for e in golden["levels"]["medium"]["errors"] if e["obj_id"] == 6]
    assert len(part) == len(stored) == 1
    for k, v in stored[0].items():
        assert part[0][k] == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_golden_scores_are_what_the_levels_promise():
    golden = json.loads(GOLDEN.read_text())["levels"]
    assert golden["exact"]["scores"]["ar"] == 1.0
    ars = [golden[k]["scores"]["ar"] for k in LEVELS]
    assert all(a > b for a, b in zip(ars, ars[1:], strict=False))  # more noise, lower AR


if __name__ == "__main__":
    if "--regenerate" in sys.argv:
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        data = regenerate()
        GOLDEN.write_text(json.dumps(data, indent=1) + "\n")
        print(json.dumps({k: v["scores"] for k, v in data["levels"].items()}, indent=1))
