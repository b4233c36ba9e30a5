"""The BOP results CSV: ``scene_id,im_id,obj_id,score,R,t,time`` (R row-major, t in mm)."""

from __future__ import annotations

import csv
import io as _io
import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from posereg.bop.types import Estimate
from posereg.errors import input_error
from posereg.fsutil import atomic_write

HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


def _numbers(path: Path, row: int, name: str, text: str, n: int, finite: bool = True) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split()], dtype=np.float64)
    except ValueError:
        raise input_error(path, f"row {row}: {name} is not numbers") from None
    if v.size != n:
        raise input_error(path, f"row {row}: {name} has {v.size} numbers, expected {n}")
    if finite and not np.all(np.isfinite(v)):
        raise input_error(path, f"row {row}: {name} holds NaN or inf")
    return v


def parse_results(path: str | Path, text: str, allow_nonfinite_pose: bool = False) -> list[Estimate]:
    """Parse CSV text; the row numbers in errors are line numbers of the file (the header is row 1).

    allow_nonfinite_pose: keep rows whose R or t holds NaN/inf (the evaluator counts them as wrong)."""
    path = Path(path)
    numbered = [(i, ln) for i, ln in enumerate(text.lstrip("\ufeff").splitlines(), start=1) if ln.strip()]
    if not numbered:
        raise input_error(path, "empty results file")
    records = zip((i for i, _ in numbered), csv.reader(ln for _, ln in numbered), strict=True)
    _, header = next(records)
    header = [h.strip() for h in header]
    if header != HEADER:
        raise input_error(path, f"bad header {','.join(header)!r}, expected {','.join(HEADER)!r}")
    out = []
    for i, rec in records:
        if len(rec) != 7:
            raise input_error(path, f"row {i}: {len(rec)} fields, expected 7")
        try:
            scene_id, im_id, obj_id = int(rec[0]), int(rec[1]), int(rec[2])
            score, time = float(rec[3]), float(rec[6])
        except ValueError:
            raise input_error(path, f"row {i}: ids must be integers and score/time numbers") from None
        if not (math.isfinite(score) and math.isfinite(time)):
            raise input_error(path, f"row {i}: score or time is NaN or inf")
        R = _numbers(path, i, "R", rec[4], 9, not allow_nonfinite_pose).reshape(3, 3)
        t = _numbers(path, i, "t", rec[5], 3, not allow_nonfinite_pose)
        out.append(Estimate(scene_id, im_id, obj_id, score, R, t, time))
    return out


def read_results(path: str | Path, allow_nonfinite_pose: bool = False) -> list[Estimate]:
    """Read a BOP results CSV, validating every row (see :func:`parse_results`)."""
    path = Path(path)
    return parse_results(path, read_text(path), allow_nonfinite_pose)


def read_text(path: str | Path) -> str:
    """A results file's text; a missing, unreadable or non-UTF-8 file is a one-line error."""
    path = Path(path)
    if not path.is_file():
        raise input_error(path, "results file not found")
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise input_error(path, f"not UTF-8 text ({e.reason} at byte {e.start}); save it as UTF-8") from None
    except OSError as e:
        raise input_error(path, f"cannot read ({e.strerror or e})") from None


def format_row(e: Estimate) -> str:
    R = " ".join(f"{v:.8g}" for v in np.asarray(e.R, dtype=np.float64).ravel())
    t = " ".join(f"{v:.6f}" for v in np.asarray(e.t, dtype=np.float64).ravel())
    return f"{e.scene_id},{e.im_id},{e.obj_id},{e.score:.6g},{R},{t},{e.time:.6f}"


def write_results(path: str | Path, estimates: Iterable[Estimate]) -> None:
    """Write estimates atomically (the previous file stays intact if this is interrupted)."""
    buf = _io.StringIO()
    buf.write(",".join(HEADER) + "\n")
    for e in estimates:
        buf.write(format_row(e) + "\n")
    with atomic_write(path) as f:
        f.write(buf.getvalue())


def method_file_name(method: str, dataset: str, split: str) -> str:
    """BOP naming: ``METHOD_DATASET-SPLIT.csv`` (underscores in the method name become dashes)."""
    return f"{method.replace('_', '-')}_{dataset}-{split}.csv"
