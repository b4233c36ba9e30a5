"""``posereg symmetries``: find each model's symmetries and write them as BOP's models_info fields.

    posereg symmetries MODELS_DIR [--out MODELS_DIR/models_info_symmetries.json] [--tolerance 0.02]

The original models_info.json is kept; the new file holds every entry of it (or the diameter and extents
computed from the mesh) with ``symmetries_continuous`` / ``symmetries_discrete`` replaced by what was
found (see :mod:`posereg.geometry.symmetry`).
"""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from posereg import outputs
from posereg.cli.app import app, console, progress_bar
from posereg.errors import PoseregError, input_error

TOLERANCE = 0.02  # posereg.geometry.symmetry.TOLERANCE, without importing Open3D for --help
# --samples: fewer miss thin features; each sample is a closest-point query per candidate symmetry (~10³),
# so 10⁵ already takes minutes a model
SAMPLES = (100, 100_000)


@app.command()
def symmetries(
    models_dir: Path = typer.Argument(..., help="A BOP models folder (obj_NNNNNN.ply, mm)."),
    out: Path = typer.Option(
        None, "--out", help="The new models_info JSON (default MODELS_DIR/models_info_symmetries.json)."
    ),
    tolerance: float = typer.Option(
        TOLERANCE,
        "--tolerance",
        help="Largest distance off the surface, × diameter, a symmetry may move a point.",
    ),
    samples: int = typer.Option(3000, "--samples", help="Surface samples tested per candidate."),
) -> None:
    """Find the continuous axes and discrete rotations that map each model's surface onto itself."""
    import time

    from posereg.fsutil import write_json
    from posereg.geometry.symmetry import Symmetries, models_info_with_symmetries
    from posereg.synth.writer import load_models

    if not 0.0 < tolerance < 0.5:
        raise PoseregError(f"--tolerance must lie in (0, 0.5), got {tolerance}")
    if not SAMPLES[0] <= samples <= SAMPLES[1]:
        raise PoseregError(f"--samples must lie in {SAMPLES[0]}..{SAMPLES[1]}, got {samples}")
    out = out or models_dir / "models_info_symmetries.json"
    if out.resolve() == (models_dir / "models_info.json").resolve():
        raise input_error(out, "would overwrite the original models_info.json; choose another --out")
    outputs.check([("MODELS_DIR", models_dir)], [outputs.file("--out", out)])
    if out.parent.exists() and not out.parent.is_dir():
        raise input_error(out, "its folder is a file")
    with console.status(f"reading the models in {models_dir}"):
        models = load_models(models_dir)
    table = Table(title=f"symmetries of {models_dir} (tolerance {tolerance:g} × diameter)")
    for col in ("obj_id", "continuous axes", "discrete", "ms"):
        table.add_column(col, justify="right")
    t0 = time.perf_counter()

    def row(obj_id: int, found: Symmetries) -> None:
        axes = ", ".join("[" + " ".join(f"{v:+.2f}" for v in c["axis"]) + "]" for c in found.continuous)
        table.add_row(str(obj_id), axes or "–", str(len(found.discrete)), f"{1000 * found.seconds:.0f}")

    with progress_bar("[bold]symmetries", info=True, transient=False) as bar:
        task = bar.add_task("models", total=len(models), info="")

        def start(obj_id: int, n_faces: int) -> None:  # a scanned mesh of millions of faces takes a while
            bar.update(task, info=f"obj {obj_id} ({n_faces:,} faces)")

        def done(obj_id: int, found: Symmetries) -> None:
            row(obj_id, found)
            bar.advance(task)

        info = models_info_with_symmetries(models, tolerance, samples, on_model=done, on_start=start)
        bar.update(task, info="")
    write_json(out, info)
    console.print(table)
    console.print(f"wrote {out} ({len(models)} models, {time.perf_counter() - t0:.1f} s)", highlight=False)
