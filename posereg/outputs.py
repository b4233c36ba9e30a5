"""Outputs never overwrite inputs: the one check every command hands what it reads and writes to.

:func:`check` refuses, before any work, with one line naming both paths: an output that is an input
(compared resolved: symlinks, ``..``, relative paths, hard links), a folder output that would write a file
over an input or delete one, and an output onto a dataset's own files (:func:`dataset_file`). ``--overwrite``
replaces only a folder posereg made, which it marks with :data:`MARKER` (:func:`mark`, :func:`removable`).
"""

from __future__ import annotations

import fnmatch
import json
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from posereg.errors import input_error

MARKER = ".posereg"  # in a folder posereg made whole (a generated dataset, a run): posereg may clear it
_ROOT_FILES = ("camera*.json", "test_targets*", "dataset_info*")  # a BOP root's own top-level files


@dataclass(frozen=True)
class Output:
    """What one option writes: a file, or a folder with the names (fnmatch patterns relative to it) written
    inside it and the top-level entries it deletes first (``removes``; ``("*",)``: the whole folder)."""

    option: str
    path: Path
    writes: tuple[str, ...] | None = None  # None: ``path`` is a file
    removes: tuple[str, ...] = ()


def file(option: str, path: str | Path | None) -> Output | None:
    return None if path is None else Output(option, Path(path))


def folder(
    option: str, path: str | Path | None, writes: Iterable[str], removes: Iterable[str] = ()
) -> Output | None:
    return None if path is None else Output(option, Path(path), tuple(writes), tuple(removes))


def _resolved(p: Path) -> Path:
    return Path(os.path.realpath(os.path.abspath(p)))


def _inode(p: Path) -> tuple[int, int] | None:
    try:
        st = p.stat()
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _is_split(d: Path) -> bool:
    """A folder of BOP scene folders (NNNNNN/scene_camera.json or scene_gt.json)."""
    return d.is_dir() and any(
        s.name.isdigit() and ((s / "scene_camera.json").is_file() or (s / "scene_gt.json").is_file())
        for s in d.iterdir()
    )


def dataset_file(path: str | Path) -> Path | None:
    """The dataset ``path`` belongs to, if it is one of that dataset's own files: in a BOP root (a folder
    with models/), its top-level camera*.json, test_targets*.json and dataset_info*, its models folders'
    obj_NNNNNN.* and models_info.json, anything in a split's scene folders; in a models folder (holds
    obj_NNNNNN.ply), its obj_NNNNNN.* and models_info.json. None otherwise (a new file beside them, as
    models_info_symmetries.json, is not a dataset's own file)."""
    p = _resolved(Path(path))
    name = p.name
    model_file = re.fullmatch(r"obj_\d+\.\w+", name) is not None or name == "models_info.json"
    if model_file and any(p.parent.glob("obj_[0-9]*.ply")):
        return p.parent
    for root in p.parents:
        if not (root / "models").is_dir():
            continue
        rel = p.relative_to(root).parts
        if len(rel) == 1 and any(fnmatch.fnmatch(name, g) for g in _ROOT_FILES):
            return root
        if len(rel) == 2 and rel[0].startswith("models") and model_file:
            return root
        if len(rel) >= 3 and not rel[0].startswith("models") and _is_split(root / rel[0]):
            return root
    return None


def check(inputs: Iterable[tuple[str, str | Path | None]], outputs: Iterable[Output | None]) -> None:
    """Refuse an output that lands on an input or on a dataset's own files; see the module docstring.

    inputs: (option, path) of every file or folder the run reads (None: not given)."""
    ins = [(opt, Path(p), _resolved(Path(p))) for opt, p in inputs if p is not None]
    for out in outputs:
        if out is None:
            continue
        where = _resolved(out.path)
        if out.writes is None:
            _check_file(out.option, out.path, where, ins)
            continue
        _check_file(out.option, out.path, where, ins, folder=True)
        if out.removes:
            removable(out.path)
        for opt, given, real in ins:
            if where not in real.parents:
                continue
            rel = real.relative_to(where)
            if out.removes and any(fnmatch.fnmatch(rel.parts[0], g) for g in out.removes):
                raise input_error(out.path, f"{out.option} would delete the input {opt} {given}")
            if any(fnmatch.fnmatch(rel.as_posix(), g) for g in out.writes):
                raise input_error(out.path, f"{out.option} would write over the input {opt} {given}")
        if where.is_dir():  # what it would write there: a link to an input, or a dataset's own file
            nodes = {_inode(real): (opt, given) for opt, given, real in ins}
            for p in (p for g in out.writes for p in where.glob(g) if p.is_file()):
                if _inode(p) in nodes:
                    opt, given = nodes[_inode(p)]
                    raise input_error(
                        out.path, f"{out.option} would write over the input {opt} {given} ({p})"
                    )
                cleared = any(fnmatch.fnmatch(p.relative_to(where).parts[0], g) for g in out.removes)
                if not cleared and dataset_file(p) is not None:  # cleared: posereg's own (marked)
                    raise input_error(out.path, f"{out.option} would write over the dataset file {p}")


def _check_file(option: str, given: Path, where: Path, ins: list, folder: bool = False) -> None:
    node = _inode(where)
    for opt, path, real in ins:
        if real == where or (node is not None and node == _inode(real)):
            kind = "folder" if folder else "file"
            raise input_error(given, f"{option} {kind} is the input {opt} {path}; choose another {option}")
    # a folder: what it writes is a dataset's own file when the folder is, or lies in, a scene folder
    root = dataset_file(where / ".posereg-output" if folder else where)
    if root is not None:
        raise input_error(given, f"{option} would write into the dataset {root}'s own files; choose another")


def mark(folder: str | Path, what: str) -> None:
    """Write the marker that says posereg made ``folder`` whole (``what``: a generated dataset, a run)."""
    from posereg.fsutil import write_json

    write_json(Path(folder) / MARKER, {"made_by": "posereg", "what": what})


def is_marked(folder: str | Path) -> bool:
    p = Path(folder) / MARKER
    try:
        return json.loads(p.read_text()).get("made_by") == "posereg"
    except (OSError, ValueError, AttributeError):
        return False


def removable(folder: str | Path, option: str = "--overwrite") -> None:
    """Refuse to clear a non-empty ``folder`` posereg did not mark as its own (a user's folder, a real
    BOP root): ``--overwrite`` deletes only what posereg wrote."""
    folder = Path(folder)
    if folder.is_dir() and any(folder.iterdir()) and not is_marked(folder):
        raise input_error(
            folder,
            f"{option} replaces only folders posereg made (with its {MARKER} marker), and this one has none; "
            "delete it yourself or choose another --out",
        )
