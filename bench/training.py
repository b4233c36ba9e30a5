"""The benchmark's training: each network in its own ``posereg train`` process, a few at a time, reused
when a finished run has the same configuration, the main pair then fine-tuned when the mode says so."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from bench.modes import Mode, Network, log, steps
from posereg.fsutil import write_json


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


def _cache_data(cache: Path) -> dict | None:
    """What the trainer records as a cache run's ``data`` in config.json (None: no readable meta.json)."""
    try:
        meta = json.loads((cache / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    return {"online": False, **meta} if isinstance(meta, dict) else None


def _same_config(run: Path, net: Network, mode: Mode, seed: int, cache: Path, stage: int = 0) -> bool:
    """Whether the finished run in ``run`` was trained with the configuration this benchmark asks for, on
    ``cache`` (the trainer writes its config with the ``data`` it trained on beside it)."""
    from posereg.training import make_config

    iterations, lr = _stage_overrides(net, mode, stage)
    want = make_config(
        mode.preset, model=net.model, norm=net.norm, loss=net.loss, seed=seed, iterations=iterations, lr=lr
    )
    try:
        have = json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(have, dict):
        return False
    data = have.pop("data", None)
    return have == json.loads(json.dumps(want.to_dict())) and data is not None and data == _cache_data(cache)


BENCH_RECORD = "bench-train.json"  # beside a run the bench trained: its process's CPU and wall seconds


def _reap(proc: subprocess.Popen) -> float | None:
    """A finished child's CPU seconds (user + system, its own), its exit code set; None while it runs."""
    pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
    if pid == 0:
        return None
    proc.returncode = os.waitstatus_to_exitcode(status)
    return usage.ru_utime + usage.ru_stime


def _summary(run: Path) -> dict:
    """The trainer's summary.json of ``run`` with the bench's record of its process (cpu_s, wall_s)."""
    out = {}
    for name in ("summary.json", BENCH_RECORD):
        with contextlib.suppress(OSError, ValueError):
            out.update(json.loads((run / name).read_text()))
    return out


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

    def finish(net: Network, stage: int, proc: subprocess.Popen, t0: float, cpu_s: float) -> None:
        run = _run_dir(work, net, stage)
        if proc.returncode != 0 or not (run / "best.pt").is_file():
            raise SystemExit(f"training {run.name} failed (exit {proc.returncode}); see {run}/train.log")
        write_json(run / BENCH_RECORD, {"cpu_s": cpu_s, "wall_s": time.perf_counter() - t0})
        summary = _summary(run)
        log(f"  {run.name} trained in {(time.perf_counter() - t0) / 60:.1f} min")
        done(net, stage, summary)

    while todo or running:
        while todo and len(running) < parallel:
            net, stage = todo.pop(0)
            run = _run_dir(work, net, stage)
            if (run / "best.pt").is_file() and (run / "summary.json").is_file():
                if _same_config(run, net, mode, seed, cache, stage):
                    done(net, stage, _summary(run))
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
            cpu_s = _reap(item[2])
            if cpu_s is not None:
                running.remove(item)
                finish(*item, cpu_s)
        if running:
            time.sleep(1.0)
    return out
