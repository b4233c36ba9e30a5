"""The training loop: single process, or DistributedDataParallel when launched by ``torchrun``.

Item g of :class:`~posereg.data.pairs.PairDataset` is the g-th sample ever drawn; step s of rank r uses
g = (s·world + r)·B + b, so a resumed run (``resume``: weights, Adam state, step, best score, skipped steps,
RNG states from ``last.pt``) continues the same stream and, on CPU with the same seed, ends with the same
weights. Validation on held-out cache rows every ``val_every`` steps and at the end (loss, predicted and true
matches, inlier recall = true predicted / GT-labelled, rotation error); ``best.pt`` keeps the best accuracy
at 10° (ties: lower median error). ``init`` fine-tunes (a lower rate after a constant-rate run, real data
after synthetic): its weights, a fresh Adam at ``config.lr``, step 0, recorded in ``summary.json``. A
non-finite loss or gradient skips (and counts) the step. Only rank 0 writes checkpoints, metrics, summaries.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset, Sampler

from posereg.data.augment import RotationSchedule
from posereg.data.cache import PairCache
from posereg.data.pairs import PairDataset
from posereg.data.rendered import OnlineData, RenderedPairs
from posereg.errors import PoseregError, input_error
from posereg.fsutil import atomic_write, clean_stale_temps, file_lock, write_json
from posereg.geometry.transforms import rotation_error_deg
from posereg.losses import choose_symmetry, nll_loss, svd_loss
from posereg.models.dcp import build_model, matches_from_log_assignment, pose_from_matches
from posereg.models.device import resolve_device
from posereg.training import idam as idam_training
from posereg.training.checkpoint import read_checkpoint, save_checkpoint
from posereg.training.presets import TrainConfig
from posereg.training.validation import summarize


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _dist_from_env() -> DistInfo:
    """torchrun sets WORLD_SIZE/RANK/LOCAL_RANK; without them (or WORLD_SIZE=1) no process group is made."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    return DistInfo(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))


class StepSampler(Sampler[list[int]]):
    """Batches of global sample indices for steps [start, end) of one rank."""

    def __init__(self, start: int, end: int, batch: int, dist_info: DistInfo):
        self.start, self.end, self.batch, self.d = start, end, batch, dist_info

    def __len__(self) -> int:
        return max(0, self.end - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        for s in range(self.start, self.end):
            base = (s * self.d.world + self.d.rank) * self.batch
            yield list(range(base, base + self.batch))


def split_rows(n: int, val_size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Training rows and held-out validation rows (≤ val_size, ≤ 10 % of the rows), seeded permutation."""
    perm = np.random.default_rng([seed, 7919]).permutation(n)
    n_val = min(val_size, max(1, n // 10)) if n >= 2 else 0
    if n_val == 0:
        return perm, perm  # one sample: validate on it (reported honestly as not held out)
    return perm[n_val:], perm[:n_val]


def compute_loss(model: nn.Module, batch: dict, config: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """→ (scalar loss, log assignment (B, M+1, N+1)); IDAM: (loss, its IDAMOutput)."""
    if idam_training.is_idam(model):
        loss, out, _ = idam_training.compute_loss(model, batch)
        return loss, out
    log_p = model(batch["source"], batch["target"])  # (B, M+1, N+1)
    if config.loss == "nll":
        s2t, t2s = batch["src_to_tgt"], batch["tgt_to_src"]  # (B, M), (B, N)
        if "sym_src_to_tgt" in batch:  # a symmetric object: the equivalent GT closest to the prediction
            sym = batch["sym_src_to_tgt"], batch["sym_tgt_to_src"]  # (B, K, M), (B, K, N)
            s2t, t2s = choose_symmetry(log_p, *sym, config.nll_balance)
        return nll_loss(log_p, s2t, t2s, config.nll_balance), log_p
    return svd_loss(log_p, batch["source"], batch["target"], batch["R"], batch["t"]), log_p


def all_ranks_true(flag: bool, device: torch.device) -> bool:
    """Whether ``flag`` holds on every rank (all-reduce MIN); the flag itself without a process group."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return flag
    t = torch.tensor([1 if flag else 0], dtype=torch.int32, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item())


def any_rank_true(flag: bool, device: torch.device) -> bool:
    """Whether ``flag`` holds on some rank (all-reduce MAX), e.g. one rank's time limit stops them all."""
    return not all_ranks_true(not flag, device)


def train_step(
    model: nn.Module, optimizer: torch.optim.Optimizer, batch: dict, config: TrainConfig
) -> float | None:
    """One Adam step; returns the loss, or None when the loss or a gradient was non-finite (step skipped).

    Under DDP every rank takes the same decision: a non-finite loss on one rank skips the step on all
    before backward (whose gradient all-reduce the others would otherwise wait in for ever); gradients
    are averaged, so the gradient check agrees by itself, and is all-reduced anyway."""
    model.train()
    optimizer.zero_grad(set_to_none=True)
    loss, _ = compute_loss(model, batch, config)
    device = loss.device
    if not all_ranks_true(bool(torch.isfinite(loss)), device):
        return None
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    if not all_ranks_true(all(bool(torch.isfinite(g).all()) for g in grads), device):
        optimizer.zero_grad(set_to_none=True)
        return None
    optimizer.step()
    return float(loss.detach())


@torch.no_grad()
def evaluate_batches(model: nn.Module, loader, config: TrainConfig, device: torch.device) -> dict:
    """Held-out metrics: loss, matches, true matches, inlier recall, rotation errors (see module doc)."""
    if idam_training.is_idam(model):
        return idam_training.evaluate_batches(model, loader, device)
    model.eval()
    threshold = model.config.match_threshold
    losses, n_pred, n_true, n_gt, rot = [], 0, 0, 0, []
    for batch in loader:
        batch = {k: v.to(device) for k, v in batch.items()}
        loss, log_p = compute_loss(model, batch, config)
        losses.append(float(loss))
        src_idx, _, keep = matches_from_log_assignment(log_p, threshold)  # (B, N) ×3
        R, _ = pose_from_matches(batch["source"], batch["target"], src_idx, keep)
        M = batch["source"].shape[1]
        gt_src = batch["tgt_to_src"]  # (B, N), M = bin
        n_pred += int(keep.sum())
        n_true += int((keep & (src_idx == gt_src)).sum())
        n_gt += int((gt_src < M).sum())
        gt = batch["sym_R"] if "sym_R" in batch else batch["R"][:, None]  # (B, K, 3, 3): equivalent GT poses
        for b in range(len(R)):
            est = R[b].double().cpu().numpy()
            rot.append(min(rotation_error_deg(est, g.double().cpu().numpy()) for g in gt[b]))
    return summarize(losses, n_pred, n_true, n_gt, rot)


def _score(metrics: dict) -> tuple[float, float]:
    return (metrics["val_acc10"], -metrics["val_rot_median"])


class MetricsLog:
    """metrics.jsonl (append-only, truncated to the resumed step) mirrored as metrics.csv."""

    def __init__(self, run_dir: Path, resume_step: int | None):
        self.jsonl = run_dir / "metrics.jsonl"
        self.csv = run_dir / "metrics.csv"
        self.rows: list[dict] = []
        if resume_step is not None and self.jsonl.exists():
            for line in self.jsonl.read_text(encoding="utf-8").splitlines():
                with contextlib.suppress(ValueError):
                    row = json.loads(line)
                    if row.get("step", 0) <= resume_step:
                        self.rows.append(row)
        self._rewrite()

    def _rewrite(self) -> None:
        with atomic_write(self.jsonl) as f:
            for r in self.rows:
                f.write(json.dumps(r) + "\n")
        keys: list[str] = []
        for r in self.rows:
            keys += [k for k in r if k not in keys]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys)
        w.writeheader()
        w.writerows(self.rows)
        with atomic_write(self.csv) as f:
            f.write(buf.getvalue())

    def add(self, row: dict) -> None:
        self.rows.append(row)
        self._rewrite()


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    skipped_steps: int
    samples_per_s: float
    seconds: float
    data_wait_fraction: float
    best: dict | None
    last_val: dict | None


def _check_writable(run_dir: Path) -> None:
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise input_error(run_dir, f"run folder is not writable ({e.strerror or e})") from None


def _datasets(data: PairCache | OnlineData, config: TrainConfig, per_step: int) -> tuple[Dataset, Dataset]:
    """(training stream, fixed held-out set): cache rows split once, or pairs rendered on the fly."""
    mc = config.model
    if isinstance(data, OnlineData):
        common = (data.models, mc.n_source, mc.n_target, config.assign_ratio, config.rotation, config.seed)
        train_ds = RenderedPairs(
            *common, spec=data.spec, samples_per_step=per_step, length=config.iterations * per_step
        )
        return train_ds, RenderedPairs(*common, spec=data.spec, length=config.val_size, held_out=True)
    train_rows, val_rows = split_rows(len(data), config.val_size, config.seed)
    train_ds = PairDataset(
        data,
        mc.n_source,
        mc.n_target,
        config.assign_ratio,
        config.rotation,
        config.seed,
        rows=train_rows,
        samples_per_step=per_step,
        length=config.iterations * per_step,
    )
    val_ds = PairDataset(
        data,
        mc.n_source,
        mc.n_target,
        config.assign_ratio,
        RotationSchedule(config.rotation.end, config.rotation.end),
        config.seed + 1,
        rows=val_rows,
        fixed=True,
        length=len(val_rows),
    )
    return train_ds, val_ds


def _check_dataset(check: PairCache, config: TrainConfig) -> PairDataset:
    """Every row of a (real) check cache once, at the schedule's final angle: the curve on real data."""
    mc = config.model
    angle = RotationSchedule(config.rotation.end, config.rotation.end)
    return PairDataset(
        check, mc.n_source, mc.n_target, config.assign_ratio, angle, config.seed + 2, fixed=True
    )


def learning_rate(config: TrainConfig, step: int) -> float:
    """The rate at ``step``: constant, or cosine from ``lr`` to ``lr · lr_final`` over the run."""
    if config.lr_schedule == "constant":
        return config.lr
    f = min(max(step / max(config.iterations, 1), 0.0), 1.0)
    return config.lr * (config.lr_final + (1.0 - config.lr_final) * 0.5 * (1.0 + math.cos(math.pi * f)))


RUN_FILES = ("last.pt", "best.pt", "metrics.jsonl", "metrics.csv", "config.json", "summary.json")


def train(
    data: PairCache | OnlineData,
    config: TrainConfig,
    run_dir: str | Path,
    *,
    device: str = "auto",
    resume: bool = False,
    init: str | Path | None = None,
    workers: int = 0,
    max_seconds: float | None = None,
    callback: Callable[[dict], None] | None = None,
    check: PairCache | None = None,
) -> TrainResult:
    """Train ``config`` on ``data`` into ``run_dir``; ``callback`` gets a dict after every step.

    data: a prepare cache, or :class:`~posereg.data.rendered.OnlineData` (pairs rendered on the fly).
    init: a checkpoint whose weights the run starts from (ignored when ``resume`` continues a run).
    check: a cache (e.g. real frames) also scored at every validation, logged as ``check_*``.
    max_seconds: stop (validate + checkpoint) after this long; must be > 0 (None: no limit).

    Rank 0 holds an advisory lock on RUN_DIR/.lock for the whole run, so a second run on the same
    folder fails at once, and removes the temp files a killed run left."""
    run_dir = Path(run_dir)
    if max_seconds is not None and not max_seconds > 0:
        raise PoseregError(f"the time limit must be > 0 seconds, got {max_seconds}")
    with contextlib.ExitStack() as held:
        if _dist_from_env().main:
            _check_writable(run_dir)
            held.enter_context(file_lock(run_dir / ".lock", run_dir))
            for name in RUN_FILES:
                clean_stale_temps(run_dir / name)
            metrics = run_dir / "metrics.jsonl"
            if resume and not (run_dir / "last.pt").exists() and metrics.is_file() and metrics.stat().st_size:
                raise input_error(
                    run_dir,
                    "--resume: no last.pt to continue from, but metrics.jsonl holds a run; "
                    "restore last.pt or pick another --out (nothing was changed)",
                )
        return _train(
            data,
            config,
            run_dir,
            device=device,
            resume=resume,
            init=init,
            workers=workers,
            max_seconds=max_seconds,
            callback=callback,
            check=check,
        )


def _train(
    data: PairCache | OnlineData,
    config: TrainConfig,
    run_dir: str | Path,
    *,
    device: str = "auto",
    resume: bool = False,
    init: str | Path | None = None,
    workers: int = 0,
    max_seconds: float | None = None,
    callback: Callable[[dict], None] | None = None,
    check: PairCache | None = None,
) -> TrainResult:
    """:func:`train` once the run folder is locked."""
    dinfo = _dist_from_env()
    if dinfo.world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    dev = resolve_device(device)
    if dev.type == "cuda" and dinfo.world > 1:
        dev = torch.device("cuda", dinfo.local_rank)
        torch.cuda.set_device(dev)
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
    ckpt = None
    if resume and last_path.exists():
        ckpt = read_checkpoint(last_path)
        saved = TrainConfig.from_dict(ckpt["train_config"])
        same_loss = (saved.loss, saved.nll_balance) == (config.loss, config.nll_balance)
        if saved.model != config.model or not same_loss:
            raise input_error(last_path, "checkpoint was trained with another model/loss configuration")
        config = TrainConfig.from_dict({**saved.to_dict(), "iterations": config.iterations})
    elif not resume and last_path.exists():
        raise input_error(
            run_dir, "already holds a run (last.pt); pass --resume to continue it or pick another --out"
        )

    mc = config.model
    torch.manual_seed(config.seed)
    model = build_model(mc).to(dev)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    start, skipped, best, best_metrics = 0, 0, None, None
    origin = ckpt.get("init") if ckpt is not None else None  # {"checkpoint", "step"} of a fine-tune
    if ckpt is None and init is not None:
        first = read_checkpoint(init)
        if first.get("model_config") != mc.to_dict():
            raise input_error(init, "checkpoint has another model configuration than this run")
        model.load_state_dict(first["model_state"])
        origin = {"checkpoint": str(init), "step": int(first.get("step", 0))}
    if ckpt is not None:
        model.load_state_dict(ckpt["model_state"])
        optimizer.load_state_dict(ckpt["optimizer_state"])
        start, skipped = int(ckpt["step"]), int(ckpt["skipped_steps"])
        best_metrics = ckpt.get("best_metrics")
        best = _score(best_metrics) if best_metrics else None
        torch.set_rng_state(ckpt["torch_rng"])
    train_model: nn.Module = model
    if dinfo.world > 1:
        train_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[dev.index] if dev.type == "cuda" else None
        )

    per_step = config.batch_size * dinfo.world
    train_ds, val_ds = _datasets(data, config, per_step)
    loader = DataLoader(
        train_ds,
        batch_sampler=StepSampler(start, config.iterations, config.batch_size, dinfo),
        num_workers=workers,
    )
    val_loader = DataLoader(val_ds, batch_size=config.batch_size, shuffle=False, num_workers=0)
    check_loader = None
    if check is not None:
        check_loader = DataLoader(_check_dataset(check, config), batch_size=config.batch_size, num_workers=0)

    log = MetricsLog(run_dir, start if ckpt is not None else None) if dinfo.main else None
    if dinfo.main:
        described = data.describe() if isinstance(data, OnlineData) else {"online": False, **data.meta}
        write_json(run_dir / "config.json", {**config.to_dict(), "data": described})

    def checkpoint(path: Path, step: int) -> None:
        save_checkpoint(
            path,
            model,
            mc,
            train_config=config.to_dict(),
            optimizer_state=optimizer.state_dict(),
            step=step,
            skipped_steps=skipped,
            best_metrics=best_metrics,
            torch_rng=torch.get_rng_state(),
            init=origin,
        )

    def validate(step: int) -> dict:
        nonlocal best, best_metrics
        m = evaluate_batches(model, val_loader, config, dev)
        m = {"step": step, **m}
        if check_loader is not None:
            c = evaluate_batches(model, check_loader, config, dev)
            m.update({"check_" + k.removeprefix("val_"): v for k, v in c.items()})
        log.add(m)
        if best is None or _score(m) > best:
            best, best_metrics = _score(m), m
            checkpoint(best_path, step)
        return m

    t0 = time.perf_counter()
    train_time, done, step, last_val = 0.0, 0, start, None
    window: list[float] = []
    wait_time = 0.0  # of train_time: the optimizer waiting for the next batch
    ts = time.perf_counter()  # throughput counts data loading + the step, not validation or checkpoints
    for batch in loader:
        wait_time += time.perf_counter() - ts
        batch = {k: v.to(dev) for k, v in batch.items()}
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(config, step)
        loss = train_step(train_model, optimizer, batch, config)
        train_time += time.perf_counter() - ts
        step += 1
        done += 1
        if loss is None:
            skipped += 1
        else:
            window.append(loss)
        # every rank stops at the same step: a per-rank clock would leave the others in the next all-reduce
        stop = any_rank_true(max_seconds is not None and time.perf_counter() - t0 > max_seconds, dev)
        row = None
        if dinfo.main and (step % config.log_every == 0 or step == config.iterations or stop):
            row = {
                "step": step,
                "loss": float(np.mean(window)) if window else math.nan,
                "skipped_steps": skipped,
                "max_rotation_deg": config.rotation.at(step),
                "labelled_fraction": float((batch["tgt_to_src"] < mc.n_source).float().mean()),
                "samples_per_s": done * per_step / max(train_time, 1e-9),
                "data_wait_fraction": wait_time / max(train_time, 1e-9),
                "lr": optimizer.param_groups[0]["lr"],
            }
            if not window:
                row["loss"] = None
            log.add(row)
            window = []
        validated = dinfo.main and (step % config.val_every == 0 or step == config.iterations or stop)
        if validated:
            last_val = validate(step)
        if dinfo.main and (step % config.ckpt_every == 0 or validated):
            checkpoint(last_path, step)
        if callback is not None and dinfo.main:
            callback(
                {"step": step, "total": config.iterations, "loss": loss, "skipped": skipped, "val": last_val}
            )
        if dinfo.world > 1:
            dist.barrier()
        if stop:
            break
        ts = time.perf_counter()
    seconds = time.perf_counter() - t0
    sps = done * per_step / max(train_time, 1e-9)
    if dinfo.main:
        write_json(
            run_dir / "summary.json",
            {
                "step": step,
                "skipped_steps": skipped,
                "samples_per_s": sps,
                "data_wait_fraction": wait_time / max(train_time, 1e-9),
                "train_seconds": train_time,
                "wall_seconds": seconds,
                "best": best_metrics,
                "last_val": last_val,
                "device": str(dev),
                "world_size": dinfo.world,
                "init": origin,
            },
        )
    return TrainResult(
        run_dir, step, skipped, sps, seconds, wait_time / max(train_time, 1e-9), best_metrics, last_val
    )
