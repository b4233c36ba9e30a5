"""The +icp verification's variants on recorded coarse results (docs/EXPERIMENTS.md, session 21).

    python -m bench.colour_replay record --set ycbv [--method dcp-mn+icp] [--work work/colour]
    python -m bench.colour_replay replay --set ycbv --name NAME [--set-field colour_weight=0.5] [--no-colour]
    python -m bench.colour_replay compare --set ycbv A B

``record`` exports a set of ``bench.colour`` once with colour (the defaults) and keeps every instance's
coarse result (the method's candidates before the verification), target cloud and view; ``replay`` runs
only the verification (``Verified.refine``) on them with ``VerifyConfig`` fields overridden and scores the
poses (AR per object, the refine time); ``compare`` prints the paired interval of two replays and the
instances whose errors moved. The coarse stage is deterministic, so a replay's poses equal an export's with
the same settings (checked: 260/260 YCB-V poses bit-equal to ``bop-export``'s), at a fifth of the time.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.colour import bench_sets  # noqa: E402


def _method(name: str, colour: bool, fields: dict):
    from posereg.methods.registry import make_method

    base = "icp+icp" if name == "icp24+icp" else name
    method = make_method(base, hypotheses=24, seed=0, colour=colour)
    # built again, not patched: the sample caches are sized by the config when the method is made
    config = replace(method.config, **fields)
    return type(method)(
        method.method,
        method.no_view_icp,
        config,
        method.surfaces.params,
        method.candidates,
        method.confidence,
    )


def record(set_name: str, name: str, work: Path) -> Path:
    """Export ``set_name`` with colour, keeping each instance's coarse result, cloud and view."""
    import posereg.export as export
    from posereg.bop.dataset import BopDataset

    (s,), _ = bench_sets([set_name], work)
    method = _method(name, True, {})
    recs: list[dict] = []
    register_many = export.register_many

    def keep(method, models, clouds, views, names, inits=None):
        coarse = method.method.register_batch(models, clouds, inits, views)
        for m, y, v, n, c in zip(models, clouds, views, names, coarse, strict=True):
            recs.append({"name": n, "obj_id": m.obj_id, "target": y, "view": v, "coarse": c})
        return register_many(method, models, clouds, views, names, inits)

    export.register_many = keep
    csv = work / "replay" / f"{set_name}_{name}_recorded.csv"
    csv.parent.mkdir(parents=True, exist_ok=True)
    export.export_dataset(
        BopDataset(s.root), s.split, method, csv, all_instances=s.all_instances, resume=False
    )
    out = work / "replay" / f"{set_name}_{name}.pkl"
    with open(out, "wb") as f:
        pickle.dump({"root": str(s.root), "split": s.split, "recs": recs}, f, protocol=5)
    return out


def replay(set_name: str, name: str, variant: str, fields: dict, colour: bool, work: Path) -> dict:
    """Only the verification on the recorded instances, with ``fields`` of VerifyConfig overridden."""
    from posereg.bop.dataset import BopDataset
    from posereg.bop.types import Estimate
    from posereg.errors import PoseregError
    from posereg.metrics import evaluate

    with open(work / "replay" / f"{set_name}_{name}.pkl", "rb") as f:
        data = pickle.load(f)
    dataset = BopDataset(data["root"])
    method = _method(name, colour, fields)
    models: dict = {}
    estimates, seconds, poses = [], [], {}
    for r in data["recs"]:
        oid = r["obj_id"]
        models.setdefault(oid, dataset.model(oid))
        view = r["view"] if colour else replace(r["view"], rgb=None)
        t0 = time.perf_counter()
        try:
            res = method.refine(models[oid], r["target"], r["coarse"], view)
        except PoseregError:
            continue
        finally:
            seconds.append(time.perf_counter() - t0)
        words = r["name"].split()  # "scene S image I obj O (gt G)"
        T = res.transformation
        poses[r["name"]] = T
        estimates.append(
            Estimate(int(words[1]), int(words[3]), oid, float(res.score), T[:3, :3], T[:3, 3], 1.0)
        )
    scores = evaluate(estimates, dataset, data["split"], method=variant)
    out = {"scores": scores, "poses": poses, "seconds": seconds}
    folder = work / "replay" / set_name / name
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / f"{variant}.pkl", "wb") as f:
        pickle.dump(out, f, protocol=5)
    return out


def compare(set_name: str, name: str, a: str, b: str, work: Path) -> list[str]:
    """The paired AR difference of replays ``a`` and ``b``, per object where it moves, and what moved."""
    from posereg.metrics.bootstrap import ar_difference, ar_interval

    folder = work / "replay" / set_name / name
    with open(folder / f"{a}.pkl", "rb") as f:
        A = pickle.load(f)
    with open(folder / f"{b}.pkl", "rb") as f:
        B = pickle.load(f)
    sa, sb = A["scores"], B["scores"]
    diff = ar_difference(sa, sb)
    lines = [f"{set_name} {a} {ar_interval(sa)} vs {b} {ar_interval(sb)}: {diff.signed()} {diff.verdict}"]
    lines.append(f"  refine ms {1000 * np.mean(A['seconds']):.1f} vs {1000 * np.mean(B['seconds']):.1f}")
    for o in sorted(sa.per_object):
        x, y = sa.per_object[o]["ar"], sb.per_object[o]["ar"]
        if x != y:
            lines.append(f"  obj {o}: {y:.3f} -> {x:.3f}")
    moved = {(r.scene_id, r.im_id, r.obj_id, r.gt_id): r.errors for r in sa.records}
    for r in sb.records:
        e = moved[(r.scene_id, r.im_id, r.obj_id, r.gt_id)]
        if e != r.errors:
            lines.append(
                f"  scene {r.scene_id} image {r.im_id} obj {r.obj_id}: "
                f"mssd {r.errors.get('mssd')} -> {e.get('mssd')}"
            )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("record", "replay", "compare"))
    ap.add_argument("variants", nargs="*", help="compare: the two replay names")
    ap.add_argument("--set", dest="set_name", default="ycbv")
    ap.add_argument("--method", default="dcp-mn+icp")
    ap.add_argument("--name", default="default", help="replay: the name it is stored under")
    ap.add_argument("--set-field", action="append", default=[], help="FIELD=JSON of VerifyConfig")
    ap.add_argument("--no-colour", action="store_true")
    ap.add_argument("--work", type=Path, default=Path("work/colour"))
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "0")) or torch.get_num_threads())
    from posereg import diskcache

    diskcache.use(args.work / "cache")
    if args.what == "record":
        print(record(args.set_name, args.method, args.work))
    elif args.what == "replay":
        fields = {}
        for item in args.set_field:
            key, value = item.split("=", 1)
            v = json.loads(value)
            fields[key] = tuple(v) if isinstance(v, list) else v
        out = replay(args.set_name, args.method, args.name, fields, not args.no_colour, args.work)
        s = out["scores"]
        per_object = {o: round(v["ar"], 3) for o, v in s.per_object.items()}
        print(json.dumps({"ar": round(s.overall["ar"], 4), "per_object": per_object}))
    else:
        if len(args.variants) != 2:
            ap.error("compare takes two replay names")
        print("\n".join(compare(args.set_name, args.method, *args.variants, args.work)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
