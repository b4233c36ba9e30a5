"""Symmetries found from the mesh: a cylinder's axis, a box's three flips, none on an asymmetric object."""

from __future__ import annotations

import json
import math

import numpy as np
import trimesh

from posereg.bop.models import write_model_ply
from posereg.cli import main
from posereg.geometry.symmetry import find_symmetries
from posereg.metrics.symmetry import symmetry_transforms
from posereg.synth.objects import make_object


def _moved(mesh: trimesh.Trimesh, seed: int) -> tuple[trimesh.Trimesh, np.ndarray]:
    """The mesh turned (R) and shifted off the origin: symmetries must not rely on an aligned frame."""
    m = mesh.copy()
    T = trimesh.transformations.random_rotation_matrix(np.random.default_rng(seed).random(3))
    m.apply_transform(T)
    m.apply_translation([12.0, -7.0, 30.0])
    return m, T[:3, :3]


def _angles(Ts: list[np.ndarray]) -> list[float]:
    return sorted(math.degrees(math.acos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))) for T in Ts)


def test_cylinder_has_one_continuous_axis_and_a_flip():
    m, R = _moved(trimesh.creation.cylinder(radius=30, height=100, sections=64), 1)
    s = find_symmetries(np.asarray(m.vertices), np.asarray(m.faces))
    assert len(s.continuous) == 1 and len(s.discrete) == 1
    axis = R @ np.array([0.0, 0.0, 1.0])  # trimesh's cylinder stands on z
    assert abs(float(np.asarray(s.continuous[0]["axis"]) @ axis)) > math.cos(math.radians(1.0))
    np.testing.assert_allclose(s.continuous[0]["offset"], m.centroid, atol=0.5)  # the axis passes the centre
    assert abs(_angles(s.discrete)[0] - 180.0) < 1.0


def test_box_has_three_180_degree_flips_that_map_its_vertices_onto_themselves():
    m, _ = _moved(trimesh.creation.box(extents=(40, 60, 100)), 2)
    s = find_symmetries(np.asarray(m.vertices), np.asarray(m.faces))
    assert s.continuous == [] and len(s.discrete) == 3
    assert all(abs(a - 180.0) < 0.5 for a in _angles(s.discrete))
    V = np.asarray(m.vertices)
    for T in s.discrete:
        moved = V @ T[:3, :3].T + T[:3, 3]
        assert np.linalg.norm(moved[:, None] - V[None], axis=2).min(1).max() < 0.5  # corners onto corners


def test_asymmetric_control_has_none():
    m = make_object("drill", 200.0, np.random.default_rng(0))
    s = find_symmetries(np.asarray(m.vertices), np.asarray(m.faces))
    assert s.continuous == [] and s.discrete == []


def test_cli_writes_a_new_models_info_the_metrics_can_read(tmp_path, capsys):
    d = tmp_path / "models"
    d.mkdir()
    box = trimesh.creation.box(extents=(40, 60, 100))
    write_model_ply(d / "obj_000001.ply", np.asarray(box.vertices), np.asarray(box.faces))
    original = {"1": {"diameter": 123.3, "note": "kept"}}
    (d / "models_info.json").write_text(json.dumps(original))
    assert main(["symmetries", str(d)]) == 0
    assert json.loads((d / "models_info.json").read_text()) == original  # the original is kept
    info = json.loads((d / "models_info_symmetries.json").read_text())["1"]
    assert info["note"] == "kept" and len(info["symmetries_discrete"]) == 3
    assert symmetry_transforms([np.array(s).reshape(4, 4) for s in info["symmetries_discrete"]]).shape == (
        4,
        4,
        4,
    )
    assert main(["symmetries", str(d), "--out", str(d / "models_info.json")]) == 2
    assert "would overwrite the original" in capsys.readouterr().err


def test_cli_shows_each_model_as_it_goes(tmp_path, capsys):
    """A bar over the models (a scanned mesh of millions of faces takes a while), told each model's faces."""
    from posereg.geometry.symmetry import models_info_with_symmetries
    from posereg.synth.writer import load_models

    d = tmp_path / "models"
    box, cyl = trimesh.creation.box(extents=(40, 60, 100)), trimesh.creation.cylinder(30, 100, sections=32)
    for i, m in enumerate((box, cyl), 1):
        write_model_ply(d / f"obj_{i:06d}.ply", np.asarray(m.vertices), np.asarray(m.faces))
    started: list[tuple[int, int]] = []
    models_info_with_symmetries(load_models(d), on_start=lambda o, f: started.append((o, f)))
    assert started == [(1, len(box.faces)), (2, len(cyl.faces))]
    assert main(["symmetries", str(d)]) == 0
    bar = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("symmetries "))
    assert "2/2" in bar


def test_the_first_look_at_a_few_samples_changes_no_verdict(monkeypatch):
    """A candidate is first checked on a few samples (a lower bound of the largest distance): on a box
    roughened to about half the tolerance, the symmetries found equal those of the check on every sample."""
    from posereg.geometry import symmetry

    box = trimesh.creation.box((50.0, 60.0, 70.0)).subdivide().subdivide()
    rough = np.random.default_rng(2).uniform(-0.6, 0.6, box.vertices.shape)  # mm; the tolerance is ~2.1 mm
    vertices, faces = np.asarray(box.vertices) + rough, np.asarray(box.faces)
    probed = find_symmetries(vertices, faces)
    monkeypatch.setattr(symmetry, "_PROBE", None)  # every sample from the start
    full = find_symmetries(vertices, faces)
    assert len(probed.discrete) == len(full.discrete) == 3  # the three flips survive the roughening
    for a, b in zip(probed.discrete, full.discrete, strict=True):
        np.testing.assert_array_equal(a, b)
