"""The benchmark: one command that trains, exports and evaluates every method on the same inputs.

    python -m bench.run [--quick] [--out BENCHMARKS.md] [--work work/bench] [--reuse]

1. Data: a synthetic BOP dataset (train, held-out test) from ../shared/data's 8 LM-O and 21 YCB-V models
   (without them: procedural objects, and no real tables).
2. Training: DCP-MN, its ablations (``--norm batch``, ``--loss svd``; each pair at one budget), the IDAMs.
3. Per test set (real LM-O, real YCB-V, synthetic): every row on the same target clouds, BOP19 scores, mAP,
   ADD, median ms, matches for the learned methods; PPF+ICP too (slow, but not too slow to run everywhere).
4. BENCHMARKS.md: tables, command, date, commit, machine, targets met; its ``<!-- reading -->`` part kept.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from posereg.bop import BopDataset, Estimate, read_results
from posereg.bop.io import read_models_info, write_json
from posereg.errors import PoseregError
from posereg.fsutil import atomic_write
from posereg.metrics import Scores
from posereg.metrics.bootstrap import ar_difference

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
LMO = SHARED / "lmo-real" / "lmo"
YCBV = SHARED / "ycbv-real" / "ycbv"
INLIER_MM = 20.0  # a predicted match is a true inlier when < 2 cm after the GT pose (paper Table 5)


@dataclass(frozen=True)
class Mode:
    """Sizes of one benchmark mode."""

    name: str
    train_scenes: int
    train_images: int  # per scene
    test_images: int  # synthetic test split: 1 scene of this many images
    iterations: int | None  # training steps of the other networks (None: the preset's)
    ycbv_images: int | None  # real YCB-V frames used (None: all 60)
    main_iterations: int | None  # training steps of the main pair, DCP-MN and DCP-BN (None: the preset's)
    preset: str = "cpu"
    # then the main pair is fine-tuned (`train --init`) this many steps at this learning rate (None: not)
    finetune: tuple[int, float] | None = None


MODES = {
    # the runner, ~2 min (with a fine-tune stage, as in full)
    "smoke": Mode("smoke", 1, 4, 3, 20, 2, main_iterations=20, preset="tiny", finetune=(10, 1e-4)),
    "quick": Mode("quick", 4, 20, 8, 200, 8, main_iterations=200),
    # DCP-MN and its no-MN twin train the cpu preset's whole 7000 steps (~34 min side by side, one core
    # each); the other networks 1500 (~8 min each): all five at 7000 would take ~2 h here
    # the main pair's constant-rate run still improves at its end; 2000 more steps at a tenth of the rate
    # raised DCP-MN's validation accuracy (< 10°) from 0.23 to 0.27 in ~10 min (docs/EXPERIMENTS.md)
    "full": Mode("full", 8, 40, 16, 1500, None, main_iterations=None, finetune=(2000, 1e-4)),
    # no training: the full mode's test sets (its synthetic test split is drawn per test image, so the same)
    # for the classical rows and checkpoints given or shipped (`--networks none`)
    "eval": Mode("eval", 1, 1, 16, None, None, main_iterations=None),
}


@dataclass(frozen=True)
class Network:
    """A network variant to train: its name in the tables and the ``posereg train`` options."""

    name: str
    model: str
    norm: str = "mn"
    loss: str = "nll"
    main: bool = False  # trains Mode.main_iterations steps, else Mode.iterations


NETWORKS = (  # the long runs first, so they start first
    Network("dcp-mn", "dcp-mn", main=True),
    Network("dcp-bn", "dcp-mn", norm="batch", main=True),
    Network("dcp-mn-short", "dcp-mn"),  # DCP-MN at the SVD ablation's budget (when it differs)
    Network("dcp-mn-svd", "dcp-mn", loss="svd"),
    Network("idam-mn", "idam-mn"),
    Network("idam-fpfh", "idam-fpfh"),
)
CLASSICAL_ROWS = ("icp", "fgr+icp", "ransac+icp", "ppf+icp")
# the learned +icp rows without their network: ICP from the same 24 rotation hypotheses, the same verification
NO_NETWORK_ROW = "icp24+icp"
# SHIPPED: the package's own weights (posereg/weights); PROCEDURAL: a variant trained on procedural objects
# only (given with --checkpoint dcp-mn-procedural=PATH), to say how it does on real objects it never saw
SHIPPED, PROCEDURAL = "dcp-mn-shipped", "dcp-mn-procedural"
LEARNED_ROWS = (
    "dcp-mn",
    "dcp-mn+icp",
    SHIPPED,
    f"{SHIPPED}+icp",
    PROCEDURAL,
    f"{PROCEDURAL}+icp",
    "idam-mn",
    "idam-mn+icp",
    "idam-fpfh",
    "idam-fpfh+icp",
)
# Table 5 (Match Normalization) at the main budget; Table 4 (NLL vs SVD loss) at the other networks' budget
ABLATION_ROWS = (
    "dcp-mn",
    "dcp-bn",
    "dcp-mn+icp",
    "dcp-bn+icp",
    "dcp-mn-short",
    "dcp-mn-svd",
    "dcp-mn-short+icp",
    "dcp-mn-svd+icp",
)


def steps(net: Network, mode: Mode) -> int | None:
    """Training steps of ``net`` in ``mode`` (None: the preset's)."""
    return mode.main_iterations if net.main else mode.iterations


def networks(mode: Mode) -> list[Network]:
    """The networks ``mode`` trains: the short DCP-MN twin only when its budget differs from the main one."""
    return [n for n in NETWORKS if n.name != "dcp-mn-short" or mode.iterations != mode.main_iterations]


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# --- data ----------------------------------------------------------------------------------------


def merged_models(out: Path) -> Path:
    """LM-O's and YCB-V's models in one BOP models folder (ids renumbered 1..29; for training only)."""
    dst = out / "models"
    if (dst / "models_info.json").is_file():
        return dst
    tmp = out / "models.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    info: dict[str, dict] = {}
    new_id = 0
    for src in (LMO / "models", YCBV / "models"):
        src_info = json.loads((src / "models_info.json").read_text())
        for obj_id in sorted(int(k) for k in src_info):
            new_id += 1
            shutil.copy(src / f"obj_{obj_id:06d}.ply", tmp / f"obj_{new_id:06d}.ply")
            info[str(new_id)] = src_info[str(obj_id)]
    write_json(tmp / "models_info.json", info)
    read_models_info(tmp / "models_info.json")  # validate
    tmp.rename(dst)
    return dst


def make_synth(work: Path, mode: Mode, seed: int) -> Path:
    """The synthetic dataset every network trains on (and the synthetic test split)."""
    from posereg.synth import generate_dataset

    out = work / "synth"
    if (out / "test_targets_bop19.json").is_file():
        return out
    models = merged_models(work / "models_all") if LMO.is_dir() and YCBV.is_dir() else None
    log(f"generating synthetic dataset ({'real objects' if models else 'procedural objects'}) in {out}")
    generate_dataset(
        out,
        models_dir=models,
        scenes={"train": mode.train_scenes, "test": 1},
        images_per_scene={"train": mode.train_images, "test": mode.test_images},
        seed=seed,
    )
    return out


# the cluttered split of issue 22: YCB-V's bowl, mug, boxes, cans and clamps at rest on the table, 30–70 %
# visible, seen from low down; the test targets are the instances in that visibility range only
CLUTTER_OBJECTS = (2, 3, 4, 6, 13, 14, 19, 20)
CLUTTER_VISIBILITY = (0.3, 0.7)


def make_clutter(work: Path, mode: Mode, seed: int) -> Path | None:
    """The cluttered table-top test split (None without the shared YCB-V models)."""
    from posereg.synth import generate_dataset

    if not YCBV.is_dir():
        return None
    out = work / "clutter"
    if (out / "test_targets_bop19.json").is_file():
        return out
    images = 120 if mode.name in ("full", "eval") else 12
    log(f"generating the cluttered table-top split ({images} images) in {out}")
    generate_dataset(
        out,
        models_dir=YCBV / "models",
        scenes={"train": 0, "test": 1},
        images_per_scene={"train": 1, "test": images},
        seed=seed,
        table_top=True,
        visibility=CLUTTER_VISIBILITY,
        obj_ids=CLUTTER_OBJECTS,
    )
    return out


def make_cache(work: Path, synth: Path, seed: int) -> Path:
    from posereg.data.cache import save_cache
    from posereg.data.prepare import build_cache

    out = work / "cache-train"
    if (out / "meta.json").is_file():
        return out
    log("preparing the training cache")
    cache, report = build_cache(BopDataset(synth, "synth"), "train", seed=seed, workers=1)
    log(f"  kept {report.kept}, skipped {dict(report.skipped_by_reason)}")
    save_cache(out, cache)
    return out


# --- training ------------------------------------------------------------------------------------


def _run_dir(work: Path, net: Network, stage: int) -> Path:
    """Stage 0 trains ``net``; stage 1 fine-tunes stage 0's best checkpoint (Mode.finetune)."""
    return work / "runs" / (net.name if stage == 0 else f"{net.name}-ft")


def _stage_overrides(net: Network, mode: Mode, stage: int) -> tuple[int | None, float | None]:
    """(iterations, lr) of a stage; None keeps the preset's."""
    if stage == 1:
        assert mode.finetune is not None
        return mode.finetune
    return steps(net, mode), None


def _train_args(net: Network, cache: Path, work: Path, mode: Mode, seed: int, stage: int = 0) -> list[str]:
    run = _run_dir(work, net, stage)
    args = ["train", "--data", str(cache), "--model", net.model, "--preset", mode.preset, "--out", str(run)]
    args += ["--norm", net.norm, "--loss", net.loss, "--seed", str(seed), "--device", "auto"]
    iterations, lr = _stage_overrides(net, mode, stage)
    if iterations:
        args += ["--iterations", str(iterations)]
    if stage == 1:
        args += ["--lr", str(lr), "--init", str(_run_dir(work, net, 0) / "best.pt")]
    if (run / "last.pt").is_file():
        args.append("--resume")  # an interrupted benchmark continues its runs
    return args


def _same_config(run: Path, net: Network, mode: Mode, seed: int, stage: int = 0) -> bool:
    """Whether the finished run in ``run`` was trained with the configuration this benchmark asks for."""
    from posereg.training import make_config

    iterations, lr = _stage_overrides(net, mode, stage)
    want = make_config(
        mode.preset, model=net.model, norm=net.norm, loss=net.loss, seed=seed, iterations=iterations, lr=lr
    )
    try:
        have = json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return have == json.loads(json.dumps(want.to_dict()))


def train_networks(nets: list[Network], cache: Path, work: Path, mode: Mode, seed: int, parallel: int):
    """Train (or reuse) ``nets``, ``parallel`` at a time (one thread each), each main network then fine-tuned
    when the mode says so; → {name: (best.pt of its last stage, that stage's summary)}."""
    out: dict[str, tuple[Path, dict]] = {}
    running: list[tuple[Network, int, subprocess.Popen, float]] = []
    todo = [(n, 0) for n in nets]
    env = {**os.environ, "OMP_NUM_THREADS": "1"} if parallel > 1 else dict(os.environ)

    def done(net: Network, stage: int, summary: dict) -> None:
        if stage == 0 and net.main and mode.finetune:
            todo.insert(0, (net, 1))  # the fine-tune starts next
        else:
            out[net.name] = (_run_dir(work, net, stage) / "best.pt", summary)

    def finish(net: Network, stage: int, proc: subprocess.Popen, t0: float) -> None:
        run = _run_dir(work, net, stage)
        if proc.wait() != 0 or not (run / "best.pt").is_file():
            raise SystemExit(f"training {run.name} failed (exit {proc.returncode}); see {run}/train.log")
        summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else {}
        summary.setdefault("wall_s", time.perf_counter() - t0)
        log(f"  {run.name} trained in {(time.perf_counter() - t0) / 60:.1f} min")
        done(net, stage, summary)

    while todo or running:
        while todo and len(running) < parallel:
            net, stage = todo.pop(0)
            run = _run_dir(work, net, stage)
            if (run / "best.pt").is_file() and (run / "summary.json").is_file():
                if _same_config(run, net, mode, seed, stage):
                    done(net, stage, json.loads((run / "summary.json").read_text()))
                    continue
                stale = run.with_name(f"{run.name}.stale")
                shutil.rmtree(stale, ignore_errors=True)
                run.rename(stale)  # trained with another recipe: kept aside, trained again
                log(f"  {run.name}: the finished run used another configuration; moved to {stale}")
            later = _run_dir(work, net, 1)
            if stage == 0 and later.is_dir():  # a fine-tune of an earlier stage-0 run: set aside too
                shutil.rmtree(later.with_name(f"{later.name}.stale"), ignore_errors=True)
                later.rename(later.with_name(f"{later.name}.stale"))
            run.mkdir(parents=True, exist_ok=True)
            args = _train_args(net, cache, work, mode, seed, stage)
            log(f"training {run.name}: posereg {' '.join(args)}")
            logf = open(run / "train.log", "a")  # noqa: SIM115 - closed with the process
            proc = subprocess.Popen(
                [sys.executable, "-m", "posereg", *args], stdout=logf, stderr=logf, env=env
            )
            running.append((net, stage, proc, time.perf_counter()))
        for item in list(running):
            if item[2].poll() is not None:
                running.remove(item)
                finish(*item)
        time.sleep(1.0)
    return out


# --- export + evaluate ---------------------------------------------------------------------------


@dataclass
class TestSet:
    """One table's inputs: a dataset split and the images it uses."""

    name: str
    dataset: BopDataset
    split: str
    all_instances: bool
    images: set[tuple[int, int]] | None = None  # None: every image of the split's targets


def _image_keys(ds: BopDataset, split: str, all_instances: bool) -> list[tuple[int, int]]:
    targets = ds.all_targets(split) if all_instances else ds.targets(split)
    return sorted({(t.scene_id, t.im_id) for t in targets})


def test_sets(work: Path, synth: Path, mode: Mode) -> list[TestSet]:
    sets = []
    if LMO.is_dir():
        sets.append(TestSet("LM-O (real, 1 frame)", BopDataset(LMO, "lmo"), "test", False))
    if YCBV.is_dir():
        ds = BopDataset(YCBV, "ycbv")
        keys = _image_keys(ds, "train_real", True)
        step = max(1, len(keys) // mode.ycbv_images) if mode.ycbv_images else 1
        used = keys[::step][: mode.ycbv_images] if mode.ycbv_images else keys
        sets.append(TestSet("YCB-V (real)", ds, "train_real", True, set(used)))
    ds = BopDataset(synth, "synth")
    sets.append(TestSet("Synthetic (held-out test split)", ds, "test", False))
    clutter = make_clutter(work, mode, 0)
    if clutter is not None:
        sets.append(
            TestSet(
                "Clutter (synthetic YCB-V, table-top, 30–70 % visible)",
                BopDataset(clutter, "synth"),
                "test",
                False,
            )
        )
    return sets


@dataclass
class Row:
    """One method on one test set."""

    method: str
    overall: dict
    n_targets: int
    ms_per_instance: float | None
    pred_matches: float | None = None
    true_inliers: float | None = None
    failures: int = 0
    scores: Scores | None = field(default=None, repr=False, compare=False)  # for the paired intervals
    error: str | None = None  # the method could not be built or run: the row says so, it is not dropped


def _targets_file(ts: TestSet, images: set[tuple[int, int]] | None, path: Path) -> Path | None:
    if images is None:
        return None
    targets = ts.dataset.all_targets(ts.split) if ts.all_instances else ts.dataset.targets(ts.split)
    chosen = [t for t in targets if (t.scene_id, t.im_id) in images]
    write_json(path, [t.__dict__ for t in chosen])
    return path


def run_method(name: str, ts: TestSet, ckpts: dict[str, Path], work: Path, seed: int) -> Row:
    """Export ``name`` on ``ts`` (restricted to ``ts.images``) and evaluate it; a method that cannot be
    built gives a row marked failed (``error``)."""
    from posereg.methods.registry import make_method
    from posereg.metrics import evaluate
    from posereg.pipeline import export_dataset

    base = name.removesuffix("+icp")
    tag = ts.name.split()[0].lower()
    out_dir = work / "results" / tag
    out_dir.mkdir(parents=True, exist_ok=True)
    csv = out_dir / f"{name.replace('+', '-')}_{ts.dataset.name}-{ts.split}.csv"
    targets = _targets_file(ts, ts.images, out_dir / f"targets-{tag}.json")
    try:
        if base in ckpts:
            icp = "point" if name.endswith("+icp") else None
            method = make_method(str(ckpts[base]), icp=icp, hypotheses=24, seed=seed)
        elif name == NO_NETWORK_ROW:
            method = make_method("icp+icp", hypotheses=24, seed=seed)
        else:
            method = make_method(name, seed=seed)
    except Exception as e:  # e.g. PPF without opencv-contrib; a bug too: reported as a failed row
        log(f"  {name}: FAILED ({type(e).__name__}: {e})")
        return Row(name, {}, 0, None, error=f"{type(e).__name__}: {e}")
    matches: list[tuple[int, int]] = []

    def on_result(inst, result) -> None:
        if result.match_points is None:
            return
        gt = ts.dataset.scene_gt(ts.split, inst.scene_id)[inst.im_id][inst.gt_index]
        src, tgt = result.match_points[:, 0], result.match_points[:, 1]
        d = np.linalg.norm(src @ gt.R.T + gt.t - tgt, axis=1)
        matches.append((len(d), int((d < INLIER_MM).sum())))

    if csv.exists():
        csv.unlink()  # a benchmark row is always measured in this run
    report = export_dataset(
        ts.dataset,
        ts.split,
        method,
        csv,
        all_instances=ts.all_instances and targets is None,  # chosen images come as a targets file
        targets_path=targets,
        seed=seed,
        on_result=on_result,
    )
    ests: list[Estimate] = read_results(csv) if csv.is_file() else []
    scores = evaluate(ests, ts.dataset, ts.split, targets=targets, method=name)
    ms = report.median_ms().get("total")
    row = Row(name, scores.overall, scores.n_targets, ms, failures=len(report.failures), scores=scores)
    if matches:
        row.pred_matches = statistics.mean(m for m, _ in matches)
        row.true_inliers = statistics.mean(i for _, i in matches)
    log(f"  {name:16s} AR {_f(scores.overall.get('ar'))}  ms {_f(ms, 0)}  failures {row.failures}")
    return row


# --- report --------------------------------------------------------------------------------------

COLS = (
    ("rot_5", "R 5°"),
    ("rot_10", "R 10°"),
    ("rot_20", "R 20°"),
    ("trans_1cm", "t 1cm"),
    ("trans_2cm", "t 2cm"),
    ("trans_5cm", "t 5cm"),
    ("add_0.1d", "ADD 0.1d"),
    ("vsd", "VSD"),
    ("mssd", "MSSD"),
    ("mspd", "MSPD"),
    ("ar", "AR"),
)


def _f(v, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def table(rows: list[Row]) -> str:
    head = ["Method", *(c for _, c in COLS), "matches (pred / true)", "ms / inst."]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        m = "–" if r.pred_matches is None else f"{r.pred_matches:.1f} / {r.true_inliers:.1f}"
        name = r.method if r.error is None else f"{r.method} (failed: {r.error})"
        cells = [name, *(_f(r.overall.get(k)) for k, _ in COLS), m, _f(r.ms_per_instance, 0)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def machine() -> str:
    cpu = platform.processor() or "cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (
        f"{cpu}, {os.cpu_count()} cores, {gpu}, torch {torch.__version__}, Python {platform.python_version()}"
    )


def commit() -> str:
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def targets_met(
    tables: dict[str, list[Row]],
    ablation: list[Row],
    timing: dict[str, float | None],
    speed: dict[str, str],
) -> list[str]:
    """The issue's targets, checked on the numbers of this run; speed: the speed sections' printed text by
    title."""
    out = []

    def ar(r: Row | None) -> float | None:
        return None if r is None else r.overall.get("ar")

    def versus(where: str, by: dict[str, Row], classical: list[str]) -> None:
        ours = by.get("dcp-mn+icp")
        rivals = [by[m] for m in classical if ar(by.get(m)) is not None]
        if ar(ours) is None or not rivals:
            return
        best = max(rivals, key=ar)
        learned = [by[m] for m in ("dcp-mn+icp", "idam-mn+icp", "idam-fpfh+icp") if ar(by.get(m)) is not None]
        top = max(learned, key=ar)
        out.append(
            f"- {where}: DCP-MN+ICP AR {_f(ar(ours))} vs best classical {best.method} {_f(ar(best))} → "
            f"{'met' if ar(ours) > ar(best) else 'NOT met'} (best learned: {top.method} {_f(ar(top))}; "
            f"{paired(ours, best)})"
        )

    def paired(a: Row, b: Row) -> str:
        """a − b in AR with its 95 % interval over resampled images (metrics/bootstrap.py)."""
        if a.scores is None or b.scores is None:
            return "no paired interval"
        try:
            d = ar_difference(a.scores, b.scores)
        except PoseregError as e:
            return f"no paired interval: {e}"
        return f"paired difference {d.value:+.3f}, 95 % interval {d.signed(bounds_only=True)}: {d.verdict}"

    def network_adds(where: str, by: dict[str, Row]) -> None:
        ours, bare = by.get("dcp-mn+icp"), by.get(NO_NETWORK_ROW)
        if ar(ours) is not None and ar(bare) is not None:
            out.append(
                f"- (not an issue target) {where}: DCP-MN+ICP AR {_f(ar(ours))} vs the same hypotheses and "
                f"verification without the network ({NO_NETWORK_ROW}) {_f(ar(bare))} → the network "
                f"{'adds' if ar(ours) > ar(bare) else 'does not add'} {_f(ar(ours) - ar(bare))} "
                f"({paired(ours, bare)})"
            )

    for name, rows in tables.items():
        if "real" in name:
            versus(name, {r.method: r for r in rows}, list(CLASSICAL_ROWS))
    for name, rows in tables.items():
        network_adds(name, {r.method: r for r in rows})
    for name, rows in tables.items():
        by_name = {r.method: r for r in rows}
        alone, full = by_name.get(SHIPPED), by_name.get(f"{SHIPPED}+icp")
        floor = {"ycbv": 0.45, "lmo": 0.60}.get(name.split()[0].lower().replace("-", ""))
        if alone is not None and floor is not None and ar(alone) is not None:
            out.append(
                f"- {name}: the shipped DCP-MN alone AR {_f(ar(alone))} (target ≥ {floor:.2f}) → "
                f"{'met' if ar(alone) >= floor else 'NOT met'}"
            )
        for rival in (NO_NETWORK_ROW, "ppf+icp"):
            other = by_name.get(rival)
            if full is not None and other is not None and "real" in name:
                out.append(
                    f"- {name}: {SHIPPED}+icp {_f(ar(full))} vs {rival} {_f(ar(other))} "
                    f"({paired(full, other)})"
                )
    by = {r.method: r for r in ablation}
    mn, bn = by.get("dcp-mn"), by.get("dcp-bn")
    if mn and bn and mn.true_inliers is not None and bn.true_inliers is not None:
        ok = mn.true_inliers >= 2 * bn.true_inliers and mn.true_inliers > 0
        ratio = f"×{mn.true_inliers / bn.true_inliers:.2f}" if bn.true_inliers > 0 else "no-MN predicts none"
        out.append(
            f"- true-inlier matches per instance with MN {mn.true_inliers:.2f} vs without "
            f"{bn.true_inliers:.2f} ({ratio}; target ≥ 2×) → {'met' if ok else 'NOT met'}"
        )
    a, b = timing.get("dcp-mn+icp"), timing.get("ransac+icp")
    rounds = SPEED_LINE.search(speed.get(CPU_SPEED_TITLE, ""))
    table_text = f"{a:.0f} vs {b:.0f} ms (ratio {a / b:.2f})" if a and b else None
    if rounds:
        ours, theirs = float(rounds["ours"]), float(rounds["theirs"])
        seen = f"; in the YCB-V table, one pass each: {table_text}" if table_text else ""
        out.append(
            f"- per-instance time on YCB-V, DCP-MN+ICP (`cpu` preset, 24 hypotheses) {ours:.0f} ms vs "
            f"RANSAC+ICP {theirs:.0f} ms (ratio {ours / theirs:.2f}, medians of alternating rounds{seen}) → "
            f"{'met' if ours < theirs else 'NOT met'}"
        )
    elif a and b:
        out.append(
            f"- per-instance time on YCB-V, DCP-MN+ICP (`cpu` preset, 24 hypotheses) vs RANSAC+ICP: "
            f"{table_text} → {'met' if a < b else 'NOT met'}"
        )
    shipped_rounds = SPEED_LINE.search(speed.get(SHIPPED_SPEED_TITLE, ""))
    if shipped_rounds:
        ours, theirs = float(shipped_rounds["ours"]), float(shipped_rounds["theirs"])
        out.append(
            f"- per-instance time on YCB-V, the shipped DCP-MN+ICP (24 hypotheses) {ours:.0f} ms vs "
            f"RANSAC+ICP {theirs:.0f} ms (ratio {ours / theirs:.2f}, alternating rounds) → "
            f"{'met' if ours <= theirs else 'NOT met'}"
        )
    for title, text in speed.items():
        if title in (CPU_SPEED_TITLE, SHIPPED_SPEED_TITLE):
            continue
        m = SPEED_LINE.search(text)
        if m:
            ours, theirs = float(m["ours"]), float(m["theirs"])
            out.append(
                f"- per-instance time, paper-size DCP-MN+ICP (1 hypothesis) vs RANSAC+ICP, "
                f"{title.split(' — ')[1].split(' (')[0]}: {ours:.0f} vs {theirs:.0f} ms (median total) → "
                f"{'met' if ours < theirs else 'NOT met'}"
            )
    return out


SPEED_LINE = re.compile(r"median total ms: ransac\+icp (?P<theirs>[\d.]+), dcp-mn\+icp (?P<ours>[\d.]+)")


SPEED_TITLE = "Speed: paper-size DCP-MN vs RANSAC+ICP"
EXTRA_SECTIONS = (
    (f"{SPEED_TITLE} — LM-O (same run, same instances)", "bench/bench_speed.py", []),
    (
        f"{SPEED_TITLE} — YCB-V (same run, same instances)",
        "bench/bench_speed.py",
        ["--root", "../shared/data/ycbv-real/ycbv", "--split", "train_real", "--all"],  # from ROOT
    ),
    (
        "Metrics throughput (`posereg evaluate`)",
        "bench/bench_metrics.py",
        ["--workers", "1", "--repeat", "2"],
    ),
    ("One-shot `register`: cold and warm, against `bop-export` per instance", "bench/bench_register.py", []),
)


CPU_SPEED_TITLE = "Speed: the `cpu` DCP-MN (24 hypotheses) vs RANSAC+ICP — YCB-V (alternating rounds)"
SHIPPED_SPEED_TITLE = "Speed: the shipped DCP-MN (24 hypotheses) vs RANSAC+ICP — YCB-V (alternating rounds)"


def cpu_speed_args(checkpoint: Path, mode: Mode) -> list[str]:
    """bench_speed.py's arguments for the target's timing: the benchmark's DCP-MN with 24 hypotheses and
    RANSAC+ICP on the YCB-V frames of this mode, in alternating rounds (a slow spell of the shared machine
    then falls on both, not on whichever method the table ran at that moment)."""
    out = ["--root", "../shared/data/ycbv-real/ycbv", "--split", "train_real", "--all"]  # from ROOT
    if mode.ycbv_images:
        out += ["--max-images", str(mode.ycbv_images)]
    rounds = "3" if mode.name == "full" else "2"
    ckpt = Path(checkpoint).resolve()  # the script runs in ROOT
    ckpt_arg = str(ckpt.relative_to(ROOT)) if ckpt.is_relative_to(ROOT) else str(ckpt)
    return [*out, "--checkpoint", ckpt_arg, "--hypotheses", "24", "--rounds", rounds]


def _run_script(script: str, extra: list[str]) -> str:
    """Run one of the focused benchmark scripts and return what it printed (its markdown table)."""
    r = subprocess.run([sys.executable, script, *extra], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        return f"(failed: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode})"
    out = r.stdout.strip()
    return out if out.lstrip().startswith("|") or "\n|" in out else f"```\n{out}\n```"


def _steps_text(n: int | None, mode: Mode) -> str:
    from posereg.training import make_config

    return str(n or make_config(mode.preset).iterations)


def _main_steps_text(mode: Mode) -> str:
    text = f"{_steps_text(mode.main_iterations, mode)} steps"
    if mode.finetune:
        text += f", then fine-tuned {mode.finetune[0]} steps at learning rate {mode.finetune[1]:g}"
    return text


def write_report(
    path: Path,
    cmd: str,
    mode: Mode,
    tables: dict[str, list[Row]],
    ablation: list[Row],
    train_info: dict[str, dict],
    timing: dict[str, float | None],
    started: float,
    checkpoints: dict[str, Path] | None = None,
) -> None:
    sections = list(EXTRA_SECTIONS)
    if checkpoints and "dcp-mn" in checkpoints and YCBV.is_dir():
        args = cpu_speed_args(checkpoints["dcp-mn"], mode)
        sections.insert(0, (CPU_SPEED_TITLE, "bench/bench_speed.py", args))
    if checkpoints and SHIPPED in checkpoints and YCBV.is_dir():
        args = cpu_speed_args(checkpoints[SHIPPED], mode)
        sections.insert(0, (SHIPPED_SPEED_TITLE, "bench/bench_speed.py", args))
    extras = {title: _run_script(script, extra) for title, script, extra in sections}
    total = time.perf_counter() - started  # the whole run, these sections included
    speed = {
        t: text
        for t, text in extras.items()
        if t.startswith((SPEED_TITLE, CPU_SPEED_TITLE, SHIPPED_SPEED_TITLE))
    }
    reading = "<!-- reading -->\n_(no reading yet)_\n<!-- /reading -->"
    if path.is_file():
        text = path.read_text()
        if "<!-- reading -->" in text and "<!-- /reading -->" in text:
            reading = text[
                text.index("<!-- reading -->") : text.index("<!-- /reading -->") + len("<!-- /reading -->")
            ]
    parts = [
        "# Benchmarks",
        "",
        f"Generated by `{cmd}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit `{commit()}`, "
        f"mode `{mode.name}`, wall time {total / 60:.1f} min.",
        f"Machine: {machine()}.",
        "",
        "Columns: rotation mAP at 5/10/20°, translation mAP at 1/2/5 cm, ADD(-S) < 0.1·diameter, BOP19 "
        "recall of VSD / MSSD / MSPD and AR = their mean (`posereg evaluate`); predicted matches and true "
        f"inliers (< {INLIER_MM:.0f} mm after the GT pose) per instance for the learned methods; median wall "
        "time per instance (target cloud + network + ICP) on this machine. Learned rows use the best "
        f"checkpoint of the training below and 24 cube-group rotation hypotheses; `{NO_NETWORK_ROW}` is ICP "
        "from the same 24 hypotheses with the same verification and no network (what the network adds). "
        "Every row of a table runs on the same target clouds.",
        "",
        "## Reading",
        "",
        reading,
        "",
        "## Targets",
        "",
        *(targets_met(tables, ablation, timing, speed) or ["- (not enough rows to check)"]),
        "",
    ]
    for name, rows in tables.items():
        n = rows[0].n_targets if rows else 0
        parts += [f"## {name} — {n} targets", "", table(rows), ""]
    if ablation:
        parts += [
            "## Ablations (paper Tables 4–5) — synthetic test split",
            "",
            "`dcp-bn`: plain BatchNorm instead of Match Normalization (paper Table 5), trained like `dcp-mn` "
            f"({_main_steps_text(mode)}); `dcp-mn-svd`: DCP's SVD loss instead of NLL "
            f"(Table 4), trained like `dcp-mn-short` ({_steps_text(mode.iterations, mode)} steps; the same "
            "network as `dcp-mn` at that budget, shown only when the budgets differ). Same data, same seed.",
            "",
            table(ablation),
            "",
        ]
    parts += [
        "## Training",
        "",
        f"All networks: preset `{mode.preset}`, same cache, same seed; `dcp-mn` and `dcp-bn` trained "
        f"{_main_steps_text(mode)}, the others {_steps_text(mode.iterations, mode)} steps, "
        "two at a time with one thread each (so wall time includes sharing the 2 cores). A row given with "
        "`--checkpoint` shows its own run's summary; a fine-tune (`train --init`) shows its init's steps "
        "+ its own, and its own wall and CPU time.",
        "",
        "| Network | steps | wall (min) | CPU (min) | samples/s (wall) | "
        "best validation (step: median rot. error, < 10°) |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in train_info.items():
        b = s.get("best") or {}
        best = (
            f"{b.get('step')}: {_f(b.get('val_rot_median'), 1)}°, {_f(b.get('val_acc10'), 2)}"
            if isinstance(b, dict)
            else str(b)
        )
        wall = s.get("wall_seconds", s.get("wall_s"))
        cpu = s.get("cpu_s")
        origin = s.get("init")  # a fine-tune: steps of its init + its own (wall and CPU: its own)
        step = f"{origin['step']} + {s.get('step', '–')}" if origin else s.get("step", "–")
        parts.append(
            f"| {name} | {step} | {_f(wall / 60 if wall else None, 1)} | "
            f"{_f(cpu / 60 if cpu else None, 1)} | {_f(s.get('samples_per_s'), 1)} | {best} |"
        )
    for title, script, extra in sections:
        parts += [
            "",
            f"## {title}",
            "",
            f"`python {script} {' '.join(extra)}`:",
            "",
            extras[title],
        ]
    with atomic_write(path) as f:
        f.write("\n".join(parts) + "\n")
    figures = {
        name: {
            r.method: {**r.overall, "ms_per_instance": r.ms_per_instance, "n_targets": r.n_targets}
            for r in rows
        }
        for name, rows in tables.items()
    }
    write_json(path.with_suffix(".json"), {"commit": commit(), "mode": mode.name, "tables": figures})


# --- main ----------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="≤ 15 min on 2 cores: fewer images and steps")
    ap.add_argument("--mode", choices=sorted(MODES), default=None, help="overrides --quick")
    ap.add_argument("--out", type=Path, default=ROOT / "BENCHMARKS.md")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default work/bench[-quick])")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parallel", type=int, default=2, help="networks trained at once (one thread each)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: 1 per core)")
    ap.add_argument("--networks", default=",".join(n.name for n in NETWORKS), help="comma-separated subset")
    ap.add_argument(
        "--checkpoint", action="append", default=[], metavar="NAME=PATH", help="reuse a checkpoint"
    )
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    mode = MODES[args.mode or ("quick" if args.quick else "full")]
    work = args.work or ROOT / "work" / ("bench" if mode.name == "full" else f"bench-{mode.name}")
    work.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads or max(1, os.cpu_count() or 1))

    synth = make_synth(work, mode, args.seed)
    wanted = set(args.networks.split(","))
    given = dict(c.split("=", 1) for c in args.checkpoint)
    ckpts: dict[str, Path] = {k: Path(v) for k, v in given.items()}
    from posereg.weights import shipped_checkpoint

    shipped = shipped_checkpoint("dcp-mn")
    if shipped is not None:
        ckpts.setdefault(SHIPPED, shipped)
    train_info: dict[str, dict] = {}
    for name, path in ckpts.items():  # a given checkpoint's own training summary, when it lies beside it
        summary = path.parent / "summary.json"
        if summary.is_file():
            train_info[name] = json.loads(summary.read_text())
    nets = [n for n in networks(mode) if n.name in wanted and n.name not in ckpts]
    if nets:
        cache = make_cache(work, synth, args.seed)
        for name, (best, summary) in train_networks(
            nets, cache, work, mode, args.seed, args.parallel
        ).items():
            ckpts[name], train_info[name] = best, summary

    tables: dict[str, list[Row]] = {}
    timing: dict[str, float | None] = {}
    classical = {"icp", "fgr", "ransac", "ppf"}
    names = [n for n in (*CLASSICAL_ROWS, *LEARNED_ROWS) if n.removesuffix("+icp") in classical | set(ckpts)]
    names.insert(names.index("ppf+icp") + 1, NO_NETWORK_ROW)
    sets = test_sets(work, synth, mode)
    for ts in sets:
        log(f"test set {ts.name}")
        rows = []
        for name in names:
            row = run_method(name, ts, ckpts, work, args.seed)
            rows.append(row)
            if ts.dataset.name == "ycbv":
                timing[name] = row.ms_per_instance
        tables[ts.name] = rows
    ablation: list[Row] = []
    log("ablations")
    held_out = next(ts for ts in sets if ts.name.startswith("Synthetic (held-out"))
    synthetic = {r.method: r for r in tables.get(held_out.name, [])}
    for name in ABLATION_ROWS:
        if name in synthetic:  # the same run's row of the synthetic table
            ablation.append(synthetic[name])
            continue
        if name.removesuffix("+icp") in ckpts:
            ablation.append(run_method(name, held_out, ckpts, work, args.seed))
    argv = sys.argv[1:] if argv is None else argv
    make = {
        ("--out", "BENCHMARKS.md"): "make bench",
        ("--quick", "--out", "work/BENCHMARKS.quick.md"): "make bench-quick",
    }
    cmd = make.get(tuple(argv)) or " ".join(["python -m bench.run", *argv])
    write_report(args.out, cmd, mode, tables, ablation, train_info, timing, t0, ckpts)
    log(f"wrote {args.out} in {(time.perf_counter() - t0) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
