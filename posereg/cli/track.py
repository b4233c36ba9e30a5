"""``posereg track``: follow an object through a sequence (posereg.tracking.Tracker).

posereg track --root BOP_ROOT --split S --scene N [--obj-id K] [--detections DETS.json] [--dataset DS]
posereg track FRAMES --model MODEL (--K fx,fy,cx,cy | --camera CAMERA_FILE[:IM_ID]) [--obj-id K]
    [--depth-scale S] [--depth-units mm|m] [--mesh-units auto|mm|cm|m]
    [--out track.csv|track.json] [--overlay DIR] [--fallback-score S] [--fallback-overlap O] [--force]

FRAMES holds depth/STEM.{png,tif,npy}, mask/STEM.png or detections/STEM.json per frame, rgb/STEM.png
optionally. The first frame gets register's full search, later ones a short ICP from the previous pose
and the verification; a table gives each frame's mode (full / tracked / fallback) and time.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from posereg import outputs
from posereg.cli.app import app, check_seed, console
from posereg.cli.frame_input import FrameSettings, check_options, parse_camera, split_camera
from posereg.cli.register_output import pose_record
from posereg.cli.settings import SettingsCommand, with_settings
from posereg.errors import PoseregError, input_error
from posereg.fsutil import check_output, write_json
from posereg.methods.options import MethodSettings
from posereg.settings import setting
from posereg.tracking import TrackConfig


@dataclass(frozen=True)
class TrackSettings(TrackConfig, FrameSettings, MethodSettings):
    """``track``: a BOP scene or a frames folder, the object, the outputs; the camera and units as
    register's (FRAMES), the method, and when to search again in full (:class:`TrackConfig`)."""

    root: Path | None = setting(None, "A BOP root: track through one of its scenes instead.")
    dataset: str | None = setting(None, "With --root: the dataset's name (default: root name).")
    split: str | None = setting(None, "With --root: the split (default: the dataset's test split).")
    scene: int | None = setting(None, "With --root: the scene id.")
    obj_id: int | None = setting(
        None,
        "The object to track (--root: default every object of the scene's first image; FRAMES: the id in "
        "the rows, default from the model's obj_NNNNNN name, else 1, and the detections' object).",
    )
    detections: Path | None = setting(
        None, "With --root: a BOP detections JSON whose best detection is each mask."
    )
    model: Path | None = setting(None, "FRAMES: the object's mesh (PLY, OBJ, STL, GLB).")
    out: Path | None = setting(None, "Write the sequence's poses: BOP CSV rows (.csv) or JSON.")
    overlay: Path | None = setting(None, "Write each frame's overlay PNG (STEM.png) here.")
    erode: bool = setting(False, "Erode the masks first (LM / LM-O protocol).", flag="--erode")
    force: bool = setting(
        False, "Register frames whose masked depth cannot show the model (else: lost frames).", flag="--force"
    )


@app.command(cls=SettingsCommand)
@with_settings(
    TrackSettings,
    "track",
    shown=("root", "scene", "obj_id", "detections", "model", "K", "camera", "out", "overlay", "method"),
)
def track(
    settings: TrackSettings,
    frames: Path = typer.Argument(
        None, help="A sequence folder: depth/STEM.*, mask/STEM.png or detections/STEM.json, rgb/ optional."
    ),
    config_file: Path | None = None,
) -> int:
    """Track an object through a sequence of depth frames; print each frame's mode and time."""
    from posereg import diskcache

    s = settings
    check_seed(s.seed)
    root, dataset, split, scene, obj_id, detections = (
        s.root,
        s.dataset,
        s.split,
        s.scene,
        s.obj_id,
        s.detections,
    )
    model, K, camera, undistorted = s.model, s.K, s.camera, s.undistorted
    depth_units, depth_scale, mesh_units = s.depth_units, s.depth_scale, s.mesh_units
    out, overlay, erode, force, seed, colour = s.out, s.overlay, s.erode, s.force, s.seed, s.colour
    diskcache.use(s.cache_dir)
    config = TrackConfig(s.min_score, s.min_overlap)
    if (frames is None) == (root is None):
        raise PoseregError("give a sequence folder FRAMES or a BOP scene with --root R --scene N, not both")
    if root is not None:
        sequences, reads, names = _bop_sequences(root, dataset, split, scene, obj_id, detections, colour)
    else:
        sequences, reads, names = _folder_sequence(
            frames, model, K, camera, undistorted, depth_units, depth_scale, mesh_units, obj_id
        )
    outputs.check(
        [*reads, ("--config", config_file), *s.reads()],
        [outputs.file("--out", out), outputs.folder("--overlay", overlay, [f"{n}.png" for n in names])],
    )
    if out is not None and out.suffix.lower() not in (".csv", ".json"):
        raise input_error(out, "--out must end in .csv (BOP rows) or .json")
    if out is not None:
        check_output(out, "--out")
    return _run(sequences, s, config, seed, erode, force, out, overlay)  # s: the MethodSettings too


def _bop_sequences(root, dataset, split, scene, obj_id, detections, colour):
    """(the object sequences of a BOP scene, each (scene id, obj id, model, its FrameSources), the inputs,
    the overlay names)."""
    from posereg.bop.dataset import BopDataset
    from posereg.bop.detections import DetectionIndex
    from posereg.bop.walk import SceneFiles
    from posereg.export import check_detections
    from posereg.tracking import bop_frames, scene_objects

    if scene is None:
        raise input_error("--root", "needs --scene N (the scene to track through)")
    ds = BopDataset(root, dataset)
    split = split or ds.preset.test_split
    if scene not in ds.scene_ids(split):
        raise input_error(ds.split_dir(split), f"has no scene {scene}")
    index = DetectionIndex(detections) if detections is not None else None
    if index is not None:
        check_detections(index, SceneFiles(ds, split))
    objs = [obj_id] if obj_id is not None else scene_objects(ds, split, scene)
    models = {o: ds.model(o) for o in objs}
    names = [f"{im:06d}" for im in sorted(ds.scene_gt(split, scene))]
    seqs = [(scene, o, models[o], bop_frames(ds, split, scene, o, index, colour)) for o in objs]
    for _, o, _, sources in seqs:
        if not sources:
            raise input_error(ds.scene_dir(split, scene), f"obj {o} is in none of the scene's images")
    return seqs, [("--root", root), ("--detections", detections)], names


def _folder_sequence(frames, model, K, camera, undistorted, depth_units, depth_scale, mesh_units, obj_id):
    """(the one sequence of a frames folder, the files it reads, the overlay names); every frame's files
    are found, and the first frame read, before any work."""
    import re

    from posereg.bop import io
    from posereg.bop.models import read_model, resolve_mesh_units
    from posereg.geometry.plausibility import implausible
    from posereg.tracking import FrameSource, folder_frames, read_folder_frame

    if model is None:
        raise input_error(frames, "a sequence folder needs --model MODEL")
    check_options(None, depth_scale, depth_units, mesh_units, "mm")
    files = folder_frames(frames)
    cam, _ = parse_camera(K, camera, depth_scale, undistorted)
    scale = depth_scale if depth_scale is not None else cam.depth_scale
    named = re.fullmatch(r"obj_(\d+)", model.stem)
    det_obj = obj_id if obj_id is not None else int(named[1]) if named else None  # detections of it only
    obj_id = det_obj if det_obj is not None else 1

    def read(f):
        return read_folder_frame(f, cam.K, scale, depth_units, det_obj)

    first = read(files[0])
    h, w = first.depth_mm.shape
    io.check_K(cam.K, w, h, "--K" if K is not None else camera)
    obj = read_model(model, obj_id)

    def fits(diameter_mm: float) -> bool:
        return implausible(first.depth_mm, first.mask, cam.K, diameter_mm) is None

    obj, _, _ = resolve_mesh_units(obj, mesh_units, fits)
    reads = [("--model", model), ("--camera", None if camera is None else Path(split_camera(camera)[0]))]
    for f in files:
        reads += [("FRAMES", f.depth), ("FRAMES", f.mask), ("FRAMES", f.rgb)]
    seq = [(0, obj_id, obj, [FrameSource(f.im_id, f.stem, partial(read, f)) for f in files])]
    return seq, reads, [f.stem for f in files]


def _run(sequences, options, config, seed, erode, force, out, overlay) -> int:
    """Track every sequence, print the table, write --out and --overlay; 2 when no frame was registered."""
    from posereg.bop.types import Estimate
    from posereg.geometry.clouds import CloudParams
    from posereg.pipeline import combined_score
    from posereg.tracking import Tracker, short_method, track

    full = options.build()
    short = short_method(options.colour)
    table = Table(title=f"track: {full.name}, then {short.name} from the previous pose")
    for col in ("frame", "obj", "mode", "score", "ms", "note"):
        table.add_column(col, justify="right" if col in ("score", "ms") else "left")
    records, rows, drawn = [], [], {}
    counts: dict[str, int] = {}
    for scene_id, obj_id, model, frames in sequences:
        tracker = Tracker(model, full, short, config, CloudParams(erode_mask=erode), seed)
        for src, f, step in track(tracker, frames, force):
            if isinstance(step, PoseregError):
                counts["lost"] = counts.get("lost", 0) + 1
                table.add_row(src.name, str(obj_id), "[red]lost[/]", "-", "-", str(step))
                records.append({"im_id": src.im_id, "frame": src.name, "obj_id": obj_id, "mode": "lost"})
                records[-1]["reason"] = str(step)
                continue
            r = step.result
            score = r.score if f.detection_score is None else combined_score(f.detection_score, r.score)
            counts[step.mode] = counts.get(step.mode, 0) + 1
            note = step.reason or ("" if step.overlap is None else f"box overlap {step.overlap:.2f}")
            table.add_row(f.name, str(obj_id), step.mode, f"{score:.3f}", f"{1000 * step.seconds:.0f}", note)
            rec = {"im_id": f.im_id, "frame": f.name, "obj_id": obj_id, "mode": step.mode}
            rec |= {"reason": step.reason, "overlap": step.overlap, "seconds": step.seconds}
            records.append(rec | pose_record(r, full.name if step.mode != "tracked" else short.name, {}))
            records[-1]["score"] = score
            rows.append(Estimate(scene_id, f.im_id, obj_id, score, r.R, r.t, step.seconds))
            if overlay is not None:
                drawn.setdefault(f.name, [f, []])[1].append((model, r, f.mask))
    console.print(table)
    console.print(", ".join(f"{n} {k}" for k, n in counts.items()))
    if not rows:
        first = next(r["reason"] for r in records if r["mode"] == "lost")
        raise PoseregError(f"no frame was registered: {len(records)} lost, the first as {first}")
    _write(out, rows, records, counts)
    if overlay is not None:
        _overlays(overlay, drawn)
        console.print(f"{len(drawn)} overlays written to {overlay}")
    return 0


def _write(out: Path | None, rows: list, records: list[dict], counts: dict[str, int]) -> None:
    """--out: BOP rows (one time per image: the sum over its objects) or the JSON of every frame."""
    if out is None:
        return
    from posereg.bop.results import write_results

    per_image: dict[int, float] = {}
    for e in rows:
        per_image[e.im_id] = per_image.get(e.im_id, 0.0) + e.time
    for e in rows:
        e.time = per_image[e.im_id]
    if out.suffix.lower() == ".csv":
        write_results(out, rows)
    else:
        write_json(out, {"frames": records, "modes": counts})
    console.print(f"poses written to {out}")


def _overlays(folder: Path, drawn: dict) -> None:
    """FOLDER/STEM.png per frame: every tracked object's silhouette on the colour (or coloured depth)."""
    from posereg.viz import colorize_depth, draw_overlay, write_png

    folder.mkdir(parents=True, exist_ok=True)
    for name, (f, posed) in drawn.items():
        img = f.rgb if f.rgb is not None else colorize_depth(f.depth_mm)
        if img.dtype != np.uint8:
            img = (np.clip(img, 0, 1) * 255).astype(np.uint8)
        for model, r, mask in posed:
            img = draw_overlay(img, model, f.K, (r.R, r.t), mask=mask)
        write_png(folder / f"{name}.png", img)
