"""``posereg register``: the pose of each object in one frame (depth + masks + models + intrinsics).

posereg register DEPTH MASK.png MODEL (--K fx,fy,cx,cy | --camera CAMERA_FILE[:IM_ID]) [--out pose.json] …
posereg register DEPTH (--mask FILE[:OBJ_ID] … | --detections DETS.json | --labels PNG [--label-map MAP])
    (--model FILE … | --models DIR) [--csv FILE] [--out poses.json] …   (every instance in one call)

Runs the shipped DCP-MN, 24 rotation hypotheses and ICP unless told otherwise; --help lists every option
(--save-ply, --overlay, --rgb, --init, units). Inputs that disagree (geometry/plausibility.py) are refused
unless --force; a pose below --min-score or on too little depth is flagged ("reliable": false), and
--min-score exits 3. With several instances (posereg/frame.py) --out is a list; an instance that fails has an
"error" and the command exits 3 (2 when none registered).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

import typer

from posereg import outputs
from posereg.bop.images import read_colour, read_mask
from posereg.cli.app import app, check_seed, err_console
from posereg.cli.frame_input import FrameSettings, check_options, read_frame, read_init, split_camera
from posereg.cli.register_output import failure_line, frame_table, single_table, write_outputs
from posereg.cli.settings import SettingsCommand, with_settings
from posereg.errors import PoseregError, input_error
from posereg.fsutil import check_output
from posereg.methods.options import MethodSettings
from posereg.settings import setting


def _detection(path: Path, index: int | None, shape: tuple[int, int]):
    """Entry ``index`` of a detections JSON → (mask (H, W) bool, the Detection)."""
    from posereg.bop.detections import detection_mask, read_detections

    dets = read_detections(path)
    if index is None:
        if len(dets) != 1:
            raise input_error(path, f"holds {len(dets)} detections: choose one with --detection-index")
        index = 0
    if not 0 <= index < len(dets):
        raise input_error(path, f"--detection-index {index} is out of range (0..{len(dets) - 1})")
    try:
        m = detection_mask(dets[index], shape, f"detection {index}")
    except PoseregError as e:
        raise input_error(path, str(e)) from None
    if not m.any():
        raise input_error(path, f"detection {index}: mask is empty")
    return m, dets[index]


def check_detection_fits(det, path: Path, index: int | None, model: Path, camera: str | None) -> None:
    """Refuse a detection of another object than MODEL (named obj_NNNNNN) or of another image than
    --camera FILE:IM_ID: its mask would be registered against the wrong thing."""
    name = f"{path}: detection {index or 0}"
    if (m := re.fullmatch(r"obj_(\d+)", model.stem)) and int(m[1]) != det.obj_id:
        raise PoseregError(f"{name} is of object {det.obj_id}, the model {model.name} is object {int(m[1])}")
    if camera is not None and (m := re.fullmatch(r".*:(\d+)", camera)) and int(m[1]) != det.im_id:
        raise PoseregError(f"{name} is in image {det.im_id}, --camera names image {int(m[1])}")


@dataclass(frozen=True)
class RegisterSettings(FrameSettings, MethodSettings):
    """``register``: where the frame's masks, models and camera come from, and what it writes."""

    masks: list[str] = setting(
        [],
        "Several instances: a mask PNG, FILE:OBJ_ID with --models (repeatable; one --model each, or "
        "one for all).",
        flag="--mask",
    )
    detections: Path | None = setting(
        None,
        "Several instances: every detection of the image in a BOP detections JSON (the image: "
        "--scene-id / --im-id, else --camera FILE:IM_ID and its scene folder, else the file's only "
        "one).",
        everyday=True,
    )
    labels: Path | None = setting(
        None, "Several instances: an instance-label PNG (8 or 16 bit), each non-zero value one instance."
    )
    label_map: Path | None = setting(
        None, '--labels with --models: a JSON {"label value": obj_id} (default: the label value is it).'
    )
    model_files: list[Path] = setting(
        [], "The model of every instance, or one per --mask in order (repeatable).", flag="--model"
    )
    models_dir: Path | None = setting(
        None,
        "A BOP models folder (models_info.json, obj_NNNNNN.ply) or root: each instance's model by its"
        " obj_id (a detection's category_id, a label's --label-map entry, --mask FILE:OBJ_ID).",
        flag="--models",
        everyday=True,
    )
    pose_units: str = setting("mm", "mm | m: the units of t and cam_t_m2c in the --out pose.")
    init: Path | None = setting(
        None, "Initial pose JSON (R, t in mm or its pose_units), e.g. a previous --out."
    )
    detection_index: int | None = setting(None, "MASK is a detections JSON: use its entry I (0-based).")
    erode: bool = setting(False, "Erode the mask first (LM / LM-O protocol).", flag="--erode")
    out: Path | None = setting(
        None, "Write the pose as JSON here (several instances: a list, one record each).", everyday=True
    )
    csv: Path | None = setting(
        None, "Write the poses as BOP results CSV rows (scene_id, im_id, obj_id, …, time)."
    )
    scene_id: int | None = setting(None, "The frame's scene id (CSV rows, detections).")
    im_id: int | None = setting(None, "The frame's image id (CSV rows, detections).")
    overlay: Path | None = setting(
        None, "Write a PNG of every model drawn at its pose: outline, axes and 3D box.", everyday=True
    )
    rgb: Path | None = setting(
        None,
        "The colour image in the depth frame (same size): the verification matches the model's "
        "colours to it (see --no-colour) and the overlay is drawn on it (default: coloured depth).",
        everyday=True,
    )
    save_ply: Path | None = setting(
        None,
        "Write the masked depth as a point cloud (target.ply) and the model at the pose (model.ply), "
        "both in the camera frame in mm, into this folder, for a 3D viewer (several instances: "
        "NN_obj_OOOOOO_target.ply and NN_obj_OOOOOO_model.ply).",
    )
    min_score: float | None = setting(
        None,
        'A pose scored below this is still printed and written, flagged unreliable ("reliable": '
        "false), and the command exits 3; --detections below it are not registered.",
    )
    force: bool = setting(
        False,
        "Register even when the masked depth cannot show the model (a wrong depth scale, intrinsics, "
        'mesh units or mask); the reason is then a warning, in the JSON\'s "warnings" too.',
        flag="--force",
    )


@app.command(cls=SettingsCommand)
@with_settings(RegisterSettings, "register")
def register(
    settings: RegisterSettings,
    depth: Path = typer.Argument(
        ...,
        help="Depth: a 16-bit PNG or TIFF (value × depth scale = mm), or a 32-bit float TIFF or NPY in "
        "--depth-units; NaN, inf and 0 are missing.",
    ),
    mask: Path = typer.Argument(
        None,
        help="Instance mask PNG (non-zero = object), same size as the depth; or a BOP detections JSON "
        "(COCO RLE segmentations; pick one with --detection-index). Optional with --mask, --detections or "
        "--labels.",
    ),
    model: Path = typer.Argument(
        None, help="Object model: PLY, OBJ, STL or GLB, in --mesh-units. Optional with --model or --models."
    ),
    config_file: Path | None = None,
) -> int:
    """Estimate the 6D pose of each object in one depth frame inside its mask; print, save JSON / CSV /
    an overlay. One MASK and MODEL, or every instance at once (--mask, --detections, --labels)."""
    from posereg import diskcache
    from posereg import frame as fr
    from posereg.geometry.clouds import CloudParams

    s = settings
    check_seed(s.seed)
    masks, detections, labels, label_map = s.masks, s.detections, s.labels, s.label_map
    model_files, models_dir, camera = s.model_files, s.models_dir, s.camera
    depth_units, mesh_units, pose_units = s.depth_units, s.mesh_units, s.pose_units
    depth_scale, init, erode = s.depth_scale, s.init, s.erode
    out, csv, scene_id, im_id = s.out, s.csv, s.scene_id, s.im_id
    overlay, rgb, save_ply, min_score = s.overlay, s.rgb, s.save_ply, s.min_score
    force, seed, cache_dir = s.force, s.seed, s.cache_dir
    diskcache.use(cache_dir)
    mask, model, masks, model_files, detections, multi = _forms(
        mask, model, list(masks or []), list(model_files or []), detections, labels, label_map, models_dir
    )
    check_options(min_score, depth_scale, depth_units, mesh_units, pose_units)
    reads = [("DEPTH", depth), ("MASK", mask), ("MODEL", model), ("--init", init), ("--rgb", rgb)]
    reads += [("--camera", None if camera is None else Path(split_camera(camera)[0]))]
    reads += [("--mask", fr.split_id(m, "--mask")[0]) for m in masks]
    reads += [("--detections", detections), ("--labels", labels), ("--label-map", label_map)]
    reads += [("--model", f) for f in model_files] + [("--models", models_dir)]
    plys = ("[0-9]*_target.ply", "[0-9]*_model.ply") if multi else ("target.ply", "model.ply")
    outputs.check(
        [*reads, ("--config", config_file), *s.reads()],
        [
            outputs.file("--out", out),
            outputs.file("--csv", csv),
            outputs.file("--overlay", overlay),
            outputs.folder("--save-ply", save_ply, plys),
        ],
    )
    for path, what in ((out, "--out"), (overlay, "--overlay"), (csv, "--csv")):
        if path is not None:
            check_output(path, what)
    cam, cam_format, depth_mm, depth_used, depth_how = read_frame(s, depth)
    image_ids = _image_ids(camera if cam_format == "bop" else None, scene_id, im_id)
    specs, image_ids = _mask_specs(
        multi,
        mask,
        masks,
        detections,
        labels,
        label_map,
        models_dir,
        model,
        model_files,
        camera,
        s,
        depth_mm.shape,
        image_ids,
    )
    assigned = fr.assign_models(specs, model_files, models_dir)
    if csv is not None and (unknown := [spec.source for spec, _, obj in assigned if obj is None]):
        raise input_error("--csv", f"the object id of {unknown[0]} is unknown: name the model obj_NNNNNN.ply")
    instances, loaded = fr.instances_of(
        assigned, lambda p, ms: fr.load_model(p, mesh_units, depth_mm, cam.K, ms)
    )
    if init is not None:
        if len(instances) != 1:
            raise input_error(init, f"--init holds one pose; the frame has {len(instances)} instances")
        instances[0] = dataclasses.replace(instances[0], init=read_init(init))
    image = read_colour(rgb, depth_mm.shape) if rgb is not None else None  # (H, W, 3)
    meth = s.build()
    results = fr.register_frame(
        depth_mm,
        cam.K,
        instances,
        meth,
        CloudParams(erode_mask=erode),
        seed=seed,
        rgb=image,
        force=force,
        depth_name=str(depth),
    )
    metres = {id(m.model): m.metres for m in loaded.values()}
    done = [r for r in results if r.result is not None]
    warnings = [w for w in dict.fromkeys(metres.values()) if w is not None]
    warnings += [r.warning for r in results if r.warning is not None]
    failed = [r.error for r in results if r.error is not None]
    if not done and all(r.refused for r in results):  # refused: the one line says why, nothing else
        raise PoseregError(failure_line(results, metres, multi))
    for warning in warnings + (failed if done else []):
        err_console.print(f"[yellow]warning:[/] {warning}", highlight=False, soft_wrap=True)
    if not done:
        raise PoseregError(failure_line(results, metres, multi))
    below = [r for r in done if min_score is not None and r.result.score < min_score]
    for r in below:
        if r.result.reliable:
            r.result.reliable = False
            r.result.reason = f"score {r.result.score:.4f} is below --min-score {min_score:g}"
    frame_units = {"depth_units": depth_used, "depth_units_from": depth_how, "camera_format": cam_format}
    if not multi:
        r = results[0]
        res, units = r.result, loaded[model_files[0]]
        single_table(meth.name, model, depth, res, pose_units, r.colour, units, frame_units)
    else:
        frame_table(meth.name, depth, results, pose_units, frame_units)
    write_outputs(
        s,
        meth.name,
        results,
        done,
        below,
        assigned,
        loaded,
        multi,
        depth,
        depth_mm,
        cam.K,
        image,
        image_ids,
        frame_units,
        warnings,
    )
    return 3 if below or len(done) < len(results) else 0


def _forms(
    mask: Path | None,
    model: Path | None,
    masks: list[str],
    model_files: list[Path],
    detections: Path | None,
    labels: Path | None,
    label_map: Path | None,
    models_dir: Path | None,
) -> tuple[Path | None, Path | None, list[str], list[Path], Path | None, bool]:
    """Which way the masks and the models were given → (MASK, MODEL, --mask, --model, --detections, whether
    it is the several-instance form); one way each, or one line."""
    from posereg import frame as fr

    if mask is not None and model is None and mask.suffix.lower() in fr.MESH_SUFFIXES:
        mask, model = None, mask  # `register DEPTH MODEL --detections …`: the one positional is the model
    sources = [n for n, v in (("MASK", mask), ("--mask", masks), ("--detections", detections)) if v]
    sources += ["--labels"] if labels is not None else []
    objects = [n for n, v in (("MODEL", model), ("--model", model_files), ("--models", models_dir)) if v]
    multi = sources != ["MASK"] or objects != ["MODEL"]
    if len(sources) != 1:
        raise PoseregError(
            "give the masks one way: MASK, --mask FILE ..., --detections FILE or --labels FILE"
        )
    if len(objects) != 1:
        raise PoseregError("give the models one way: MODEL, --model FILE ... or --models DIR")
    if label_map is not None and (labels is None or models_dir is None):
        raise input_error(label_map, "--label-map maps --labels values to obj_ids of --models")
    model_files = model_files or ([model] if model is not None else [])
    # `register DEPTH MASK --models DIR`: MASK is the one --mask, or the --detections
    if multi and mask is not None:
        is_json = mask.suffix.lower() == ".json"
        detections, masks, mask = (mask, [], None) if is_json else (None, [str(mask)], None)
    return mask, model, masks, model_files, detections, multi


def _mask_specs(
    multi: bool,
    mask: Path | None,
    masks: list[str],
    detections: Path | None,
    labels: Path | None,
    label_map: Path | None,
    models_dir: Path | None,
    model: Path | None,
    model_files: list[Path],
    camera: str | None,
    s: RegisterSettings,
    shape: tuple[int, int],
    image_ids: tuple[int | None, int | None],
) -> tuple[list, tuple[int | None, int | None]]:
    """The frame's masks, from whichever form gave them → (mask specs, the frame's (scene_id, im_id))."""
    from posereg import frame as fr

    if not multi:
        specs = [_single_mask(mask, s.detection_index, shape, model, camera)]
    elif s.detection_index is not None:
        raise input_error("--detection-index", "picks one entry of a detections JSON given as MASK")
    elif masks:
        specs = fr.masks_from_files(masks, shape)
    elif labels is not None:
        specs = fr.masks_from_labels(labels, shape, label_map, labels_are_ids=models_dir is not None)
    else:
        specs, image_ids = fr.masks_from_detections(detections, shape, image_ids, s.min_score)
        specs = _of_model(specs, detections, model_files)
    return specs, image_ids


def _image_ids(camera: str | None, scene_id: int | None, im_id: int | None) -> tuple[int | None, int | None]:
    """The frame's (scene_id, im_id): the options, else a BOP scene_camera.json:IM_ID and its folder name."""
    if camera is not None:
        path, im = split_camera(camera)
        folder = Path(path).resolve().parent.name
        scene_id = scene_id if scene_id is not None else (int(folder) if folder.isdigit() else None)
        im_id = im_id if im_id is not None else (int(im) if im.isdigit() else None)
    return scene_id, im_id


def _single_mask(mask: Path, index: int | None, shape: tuple[int, int], model: Path, camera: str | None):
    """The one instance of ``register DEPTH MASK MODEL``: a mask PNG, or one entry of a detections JSON."""
    from posereg.frame import MaskSpec

    if mask.suffix.lower() == ".json":
        mask_b, det = _detection(mask, index, shape)
        check_detection_fits(det, mask, index, model, camera)
        return MaskSpec(str(mask), mask_b, det.obj_id, det.score)
    if index is not None:
        raise input_error(mask, "--detection-index needs MASK to be a detections JSON")
    mask_b = read_mask(mask, shape)  # (H, W) bool
    if not mask_b.any():
        raise input_error(mask, "mask is empty")
    return MaskSpec(str(mask), mask_b)


def _of_model(specs: list, detections: Path, files: list[Path]) -> list:
    """With one --model named obj_NNNNNN, the detections of that object only (a detector finds others too)."""
    from posereg.frame import model_id

    named = model_id(files[0]) if len(files) == 1 else None
    if named is None:
        return specs
    kept = [s for s in specs if s.obj_id == named]
    if not kept:
        raise input_error(detections, f"holds no detection of object {named} ({files[0].name}) in the image")
    return kept
