"""The benchmark's report: BENCHMARKS.md (tables, targets, training, the focused scripts' sections; the
hand-written reading of an existing file kept, marked stale unless stamped for this commit and mode) and the
JSON of its figures beside it.

    python -m bench.report --stamp BENCHMARKS.md   # the reading was written for this file's run
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import time
from pathlib import Path

import torch

from bench.methods import Row, fmt
from bench.modes import INLIER_MM, NO_NETWORK_ROW, ROOT, Mode
from bench.sections import run_sections, sections
from bench.targets import targets_met
from posereg.fsutil import atomic_write, write_json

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


def table(rows: list[Row]) -> str:
    """A markdown table of rows; 'failed': instances the method gave no pose for (each is a miss in AR)."""
    head = ["Method", *(c for _, c in COLS), "matches (pred / true)", "ms / inst.", "failed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        m = "–" if r.pred_matches is None else f"{r.pred_matches:.1f} / {r.true_inliers:.1f}"
        name = r.method if r.error is None else f"{r.method} (failed: {r.error})"
        failed = "–" if r.error is not None else str(r.failures)
        cells = [name, *(fmt(r.overall.get(k)) for k, _ in COLS), m, fmt(r.ms_per_instance, 0), failed]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


READING = re.compile(r"<!-- reading(?: commit=(\S+) mode=(\S+))? -->\n(.*?)<!-- /reading -->", re.S)
STALE = "> **Stale:**"


def reading(previous: str | None, stamp: str, mode: str) -> str:
    """The hand-written reading of ``previous`` (a BENCHMARKS.md) for a new report of commit ``stamp`` and
    ``mode``: kept as written when it is stamped with both, else headed by a line saying it is stale (its
    figures are another run's). A reading is stamped by ``python -m bench.report --stamp FILE`` once it is
    written for that file's run."""
    m = READING.search(previous or "")
    if m is None:
        return "<!-- reading -->\n_(no reading yet)_\n<!-- /reading -->"
    commit_, mode_, body = m.group(1), m.group(2), m.group(3)
    body = "\n".join(line for line in body.splitlines() if not line.startswith(STALE)).strip("\n")
    head = f"<!-- reading commit={commit_} mode={mode_} -->" if commit_ else "<!-- reading -->"
    if (commit_, mode_) != (stamp, mode):
        written = f"commit `{commit_}`, mode `{mode_}`" if commit_ else "a run it does not name"
        body = (
            f"{STALE} written for {written}; this report is commit `{stamp}`, mode `{mode}`. Its figures "
            "are not this run's: check them against the tables below, then rewrite it and stamp it "
            "(`python -m bench.report --stamp BENCHMARKS.md`).\n\n" + body
        )
    return f"{head}\n{body}\n<!-- /reading -->"


def stamp_reading(path: Path) -> None:
    """Mark the reading of report ``path`` as written for its own run (the commit and mode of its JSON)."""
    figures = json.loads(path.with_suffix(".json").read_text())
    text = path.read_text()
    m = READING.search(text)
    if m is None:
        raise SystemExit(f"{path}: no <!-- reading --> block to stamp")
    body = "\n".join(line for line in m.group(3).splitlines() if not line.startswith(STALE)).strip("\n")
    block = f"<!-- reading commit={figures['commit']} mode={figures['mode']} -->\n{body}\n<!-- /reading -->"
    with atomic_write(path) as f:
        f.write(text[: m.start()] + block + text[m.end() :])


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


def commit(root: Path = ROOT) -> str:
    """HEAD's short hash, with ``-dirty`` when the tree differs from it (a changed or untracked file that git
    does not ignore): figures of a dirty tree come from code no commit holds."""
    try:
        head = subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], cwd=root, text=True).strip()
        status = subprocess.check_output(["git", "status", "--porcelain"], cwd=root, text=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{head}-dirty" if status.strip() else head


def _steps_text(n: int | None, mode: Mode) -> str:
    from posereg.training import make_config

    return str(n or make_config(mode.preset).iterations)


def _main_steps_text(mode: Mode) -> str:
    text = f"{_steps_text(mode.main_iterations, mode)} steps"
    if mode.finetune:
        text += f", then fine-tuned {mode.finetune[0]} steps at learning rate {mode.finetune[1]:g}"
    return text


def _init_steps(origin: dict) -> str:
    """A fine-tune's start: its init checkpoint's step, and of how many its init run trained when known."""
    try:
        trained = json.loads((Path(origin["checkpoint"]).parent / "summary.json").read_text())["step"]
    except (OSError, ValueError, KeyError, TypeError):
        return str(origin["step"])
    return f"{origin['step']} (of {trained})" if trained != origin["step"] else str(trained)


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
    annotated: dict[str, list[Row]] | None = None,
) -> None:
    chosen = sections(mode, checkpoints)
    extras, speed = run_sections(chosen)
    total = time.perf_counter() - started  # the whole run, these sections included
    stamp = commit()  # once, before this report makes the tree dirty
    kept = reading(path.read_text() if path.is_file() else None, stamp, mode.name)
    parts = [
        "# Benchmarks",
        "",
        f"Generated by `{cmd}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit `{stamp}`, "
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
        kept,
        "",
        "## Targets",
        "",
        *(targets_met(tables, ablation, timing, speed) or ["- (not enough rows to check)"]),
        "",
    ]
    for name, rows in tables.items():
        n = rows[0].n_targets if rows else 0
        parts += [f"## {name} — {n} targets", "", table(rows), ""]
    for name, rows in (annotated or {}).items():
        n = rows[0].n_targets if rows else 0
        parts += [
            f"## {name}, scored with symmetry annotations (not the headline) — {n} targets",
            "",
            "The same estimates as the table above, scored as if the models carried BOP's symmetry "
            "annotations: those `posereg symmetries` finds on the shared meshes (2 % of the diameter), given "
            "to the scoring as its models_info.json. The shared models carry none, so the table above, "
            "scored without them, is the headline; this one shows how much of MSSD/MSPD's error is a turn "
            "the shape cannot show (VSD does not depend on the annotations and is the same).",
            "",
            table(rows),
            "",
        ]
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
        "`--checkpoint` shows its own run's summary; a fine-tune (`train --init`) shows the step of the "
        "checkpoint it started from (its init run's best, of the steps that run trained) + its own, and its "
        "own wall and CPU time (CPU: the training process's user + system time, known for runs this bench "
        "trained).",
        "",
        "| Network | steps | wall (min) | CPU (min) | samples/s (wall) | "
        "best validation (step: median rot. error, < 10°) |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in train_info.items():
        b = s.get("best") or {}
        best = (
            f"{b.get('step')}: {fmt(b.get('val_rot_median'), 1)}°, {fmt(b.get('val_acc10'), 2)}"
            if isinstance(b, dict)
            else str(b)
        )
        wall = s.get("run_wall_seconds") or s.get("wall_seconds", s.get("wall_s"))  # a resumed run: all of it
        cpu = s.get("cpu_s")
        origin = s.get("init")  # a fine-tune: steps of its init + its own (wall and CPU: its own)
        step = f"{_init_steps(origin)} + {s.get('step', '–')}" if origin else s.get("step", "–")
        parts.append(
            f"| {name} | {step} | {fmt(wall / 60 if wall else None, 1)} | "
            f"{fmt(cpu / 60 if cpu else None, 1)} | {fmt(s.get('samples_per_s'), 1)} | {best} |"
        )
    for title, script, extra in chosen:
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
    symmetric = {
        name: {r.method: {**r.overall, "n_targets": r.n_targets} for r in rows}
        for name, rows in (annotated or {}).items()
    }
    write_json(
        path.with_suffix(".json"),
        {"commit": stamp, "mode": mode.name, "tables": figures, "tables_with_symmetries": symmetric},
    )


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Stamp a report's reading as written for its own run.")
    ap.add_argument("--stamp", type=Path, required=True, metavar="BENCHMARKS.md")
    stamp_reading(ap.parse_args().stamp)
