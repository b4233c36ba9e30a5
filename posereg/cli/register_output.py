"""What ``register`` prints and writes: the pose table(s), the JSON records, BOP rows, the overlay and
the debug clouds."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from rich.table import Table

from posereg.bop.models import write_model_ply
from posereg.cli.app import console
from posereg.fsutil import write_json
from posereg.units import MM_PER

if TYPE_CHECKING:
    from posereg.cli.register import RegisterSettings


def quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """The unit quaternion (4,) [w, x, y, z] of rotation R (3, 3), w ≥ 0 (what ROS and most robot stacks take
    beside t)."""
    from trimesh.transformations import quaternion_from_matrix

    T = np.eye(4)
    T[:3, :3] = R
    q = np.asarray(quaternion_from_matrix(T), np.float64)
    return q if q[0] >= 0 else -q


def pose_record(res, method: str, files: dict[str, str], pose_units: str = "mm") -> dict:
    """The JSON written by --out: pose (model→camera; t in ``pose_units``), BOP-style fields, score, matches,
    timings."""
    t = np.asarray(res.t, np.float64).ravel() / MM_PER[pose_units]  # (3,)
    return {
        "method": method,
        "R": np.asarray(res.R).tolist(),
        "t": t.tolist(),
        "cam_R_m2c": np.asarray(res.R).ravel().tolist(),
        "cam_t_m2c": t.tolist(),
        "pose_units": pose_units,
        "q_wxyz": quaternion_wxyz(np.asarray(res.R)).tolist(),
        "score": float(res.score),
        "reliable": bool(res.reliable),
        "reason": res.reason,
        "fitness": None if res.fitness is None else float(res.fitness),
        "n_matches": None if res.matches is None else int(len(res.matches)),
        "timings_s": {k: float(v) for k, v in res.timings.items()},
        **files,
    }


def write_outputs(
    s: RegisterSettings,
    method: str,
    results: list,
    done: list,
    below: list,
    assigned: list,
    loaded: dict,
    multi: bool,
    depth: Path,
    depth_mm: np.ndarray,
    K: np.ndarray,
    image: np.ndarray | None,
    image_ids: tuple[int | None, int | None],
    frame_units: dict,
    warnings: list[str],
) -> None:
    """--out (a record, or a list), --csv (BOP rows), --overlay and --save-ply, each when asked."""
    from posereg import frame as fr

    out, csv, overlay, save_ply, rgb, pose_units = s.out, s.csv, s.overlay, s.save_ply, s.rgb, s.pose_units
    extra = {"rgb": str(rgb)} if rgb is not None else {}
    if out is not None:
        records = [
            _record(r, method, assigned[i][1], loaded, depth, multi, pose_units, extra, frame_units, warnings)
            for i, r in enumerate(results)
        ]
        write_json(out, records if multi else records[0])
        console.print(f"{'poses' if multi else 'pose'} written to {out}")
    if csv is not None:
        from posereg.bop.results import write_results
        from posereg.bop.types import Estimate

        seconds = fr.frame_time(results)
        sid, iid = image_ids[0] or 0, image_ids[1] or 0
        rows = [
            Estimate(sid, iid, r.instance.obj_id, float(r.result.score), r.result.R, r.result.t, seconds)
            for r in done
            if r not in below
        ]
        write_results(csv, rows)
        console.print(f"{len(rows)} BOP row(s) written to {csv}")
    if overlay is not None:
        from posereg.viz import write_frame_overlay

        if image is not None and image.dtype != np.uint8:  # a 16-bit image, read as floats in [0, 1]
            image = (image * 255).astype(np.uint8)
        poses = [(r.instance.model, r.result.R, r.result.t) for r in done]
        names = [_name(r.instance) for r in done] if multi else None
        write_frame_overlay(
            overlay, K, poses, [r.instance.mask for r in done], names, rgb=image, depth_mm=depth_mm
        )
        console.print(f"overlay written to {overlay}")
    if save_ply is not None:
        for i, r in enumerate(results):
            if r.result is not None:
                prefix = f"{i:02d}_obj_{r.instance.obj_id or 0:06d}_" if multi else ""
                inst = r.instance
                write_debug_clouds(
                    save_ply, depth_mm, inst.mask, K, inst.model, r.result.transformation, prefix
                )
        console.print(f"target and model PLYs written to {save_ply}")


def failure_line(results: list, metres: dict, multi: bool) -> str:
    """The one line when no instance registered: the first failure, with how to register anyway."""
    r = results[0]
    problem = r.error
    if r.refused:  # a mesh that looks like metres explains it: say that, once
        units = metres.get(id(r.instance.model))
        problem = f"{units}; the masked depth agrees" if units else problem
        problem += " (--force registers anyway)"
    more = f" ({len(results) - 1} more failed)" if len(results) > 1 else ""
    return f"no instance registered: {problem}{more}" if multi else problem


def _short(source: str) -> str:
    """An instance's source with its file's name only (``dets.json: detection 3``)."""
    path, sep, rest = source.partition(": ")
    return f"{Path(path).name}{sep}{rest}"


def _name(inst) -> str:
    return f"obj {inst.obj_id}" if inst.obj_id is not None else Path(inst.source.split(": ")[0]).stem


def _record(r, method, model_path, loaded, depth, multi, pose_units, extra, frame_units, warnings) -> dict:
    """One instance's --out record: the single pose's record, with several also its obj_id and instance (where
    its mask came from); a failed instance's says why (``error``) and has no pose."""
    inst, units = r.instance, loaded[model_path]
    files = {"depth": str(depth), "mask": inst.source.split(": ")[0], "model": str(model_path)}
    head = {"obj_id": inst.obj_id, "instance": inst.source} if multi else {}
    if r.result is None:
        return {**head, "reliable": False, "error": r.error, **files}
    record = pose_record(r.result, method, {**files, **extra}, pose_units)
    units_of = {
        "depth_units": frame_units["depth_units"],
        "depth_units_from": frame_units["depth_units_from"],
    }
    units_of |= {"mesh_units": units.units, "mesh_units_from": units.units_from}
    units_of |= {"camera_format": frame_units["camera_format"]}
    own = [w for w in warnings if w in (units.metres, r.warning)]
    return {**head, **record, **units_of, "colour": r.colour, "warnings": own}


def single_table(method, model, depth, res, pose_units, colour_used, units, frame_units) -> None:
    """The table of one pose (``register DEPTH MASK MODEL``)."""
    table = Table(title=f"{method}: {model.name} in {depth.name}", show_header=False)
    R = np.asarray(res.R)
    table.add_row("R", "\n".join(" ".join(f"{v:+.5f}" for v in row) for row in R))
    t_out = np.asarray(res.t, np.float64).ravel() / MM_PER[pose_units]  # (3,) in --pose-units
    table.add_row(
        f"t ({pose_units})", " ".join(f"{v:.2f}" if pose_units == "mm" else f"{v:.5f}" for v in t_out)
    )
    table.add_row(
        "score", f"{res.score:.4f}" + ("" if res.reliable else f" [yellow]unreliable: {res.reason}[/]")
    )
    table.add_row("colour", "matched (--rgb)" if colour_used else "not used (depth only)")
    table.add_row("depth units", f"{frame_units['depth_units']} ({frame_units['depth_units_from']})")
    table.add_row("mesh units", f"{units.units} ({units.units_from})")
    table.add_row("camera", frame_units["camera_format"])
    table.add_row("matches", "-" if res.matches is None else str(len(res.matches)))
    table.add_row("time (ms)", ", ".join(f"{k} {1000 * v:.1f}" for k, v in res.timings.items()))
    table.add_row("total (ms)", f"{1000 * sum(res.timings.values()):.1f}")
    console.print(table)


def frame_table(method, depth, results, pose_units, frame_units) -> None:
    """One row per instance: where its mask came from, its object, t, score (or why it failed), time."""
    from posereg.frame import frame_time

    table = Table(title=f"{method}: {len(results)} instances in {depth.name}")
    for col in ("#", "instance", "obj", f"t ({pose_units})", "score", "ms"):
        table.add_column(col)
    for i, r in enumerate(results):
        obj = "-" if r.instance.obj_id is None else str(r.instance.obj_id)
        if r.result is None:
            table.add_row(str(i), _short(r.instance.source), obj, "-", f"[red]failed: {r.error}[/]", "-")
            continue
        res = r.result
        t = np.asarray(res.t, np.float64).ravel() / MM_PER[pose_units]  # (3,)
        score = f"{res.score:.4f}" + ("" if res.reliable else f" [yellow]unreliable: {res.reason}[/]")
        ms = f"{1000 * sum(res.timings.values()):.1f}"
        table.add_row(str(i), _short(r.instance.source), obj, " ".join(f"{v:.2f}" for v in t), score, ms)
    console.print(table)
    console.print(
        f"depth units {frame_units['depth_units']} ({frame_units['depth_units_from']}), camera "
        f"{frame_units['camera_format']}, total {1000 * frame_time(results):.1f} ms",
        highlight=False,
    )


def write_debug_clouds(
    folder: Path, depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray, obj, T: np.ndarray, prefix: str = ""
) -> None:
    """FOLDER/PREFIXtarget.ply: every valid masked depth pixel back-projected (camera frame, mm);
    FOLDER/PREFIXmodel.ply: the model's mesh moved by the pose T (4, 4)."""
    import trimesh

    from posereg.fsutil import atomic_write
    from posereg.geometry.clouds import backproject

    folder.mkdir(parents=True, exist_ok=True)
    with atomic_write(folder / f"{prefix}target.ply", "wb") as f:
        f.write(trimesh.PointCloud(backproject(depth_mm, mask, K)).export(file_type="ply"))
    V = obj.vertices @ T[:3, :3].T + T[:3, 3]  # (V, 3) camera frame, mm
    write_model_ply(folder / f"{prefix}model.ply", V, obj.faces)
