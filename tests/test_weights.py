"""The weights that ship: a file in the package, its record, the learned method's default and register."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_cli_register import KARG, R_GT, T_GT, base_args, frame, run  # noqa: F401 (the fixture)

from posereg.geometry.transforms import rotation_error_deg
from posereg.weights import shipped_checkpoint, shipped_info

SHIPPED = shipped_checkpoint("dcp-mn")
needs_weights = pytest.mark.skipif(SHIPPED is None, reason="no weights ship in this checkout")


@needs_weights
def test_the_shipped_file_is_small_and_says_how_it_was_made():
    assert SHIPPED.stat().st_size <= 10 * 1024 * 1024
    info = shipped_info("dcp-mn")
    assert info["file"] == SHIPPED.name and info["bytes"] == SHIPPED.stat().st_size
    assert info["step"] > 0 and info["hours"] > 0 and info["recipe"]["preset"] == "long"
    assert info["data"]["online"] is True and info["validation"]["val_acc10"] > 0


@needs_weights
def test_the_learned_method_defaults_to_the_shipped_weights_and_24_hypotheses():
    from posereg.methods.registry import make_method

    m = make_method("dcp-mn", device="cpu")
    assert m.name == "dcp-mn" and len(m.rotations) == 24 and m.checkpoint == SHIPPED
    # alone it refines its own pose; under ICP the verification does, unless asked
    assert m.refine_passes == 3 and m.default_candidates == 49
    assert make_method("dcp-mn+icp", device="cpu").method.refine_passes == 0
    assert make_method("dcp-mn+icp", device="cpu", refine_passes=2).method.refine_passes == 2


@needs_weights
def test_register_without_a_checkpoint_recovers_a_rendered_pose(frame, tmp_path):  # noqa: F811
    out = tmp_path / "pose.json"
    assert run([*base_args(frame), "--K", KARG, "--depth-scale", 0.1, "--out", out, "--device", "cpu"]) == 0
    pose = json.loads(out.read_text())
    assert pose["method"] == "dcp-mn+icp"
    assert rotation_error_deg(np.array(pose["R"]), R_GT) < 5.0 and np.linalg.norm(pose["t"] - T_GT) < 10.0


@needs_weights
def test_training_continues_from_the_shipped_weights(tmp_path):
    import torch

    from posereg.data.rendered import OnlineData, RenderSpec
    from posereg.training import make_config, read_checkpoint, train

    torch.set_num_threads(1)
    cfg = dataclasses.replace(make_config("long", iterations=2), val_every=2, val_size=2, log_every=1)
    train(OnlineData([], RenderSpec(n_procedural=4)), cfg, tmp_path, device="cpu", init=SHIPPED)
    last = read_checkpoint(tmp_path / "last.pt")
    assert last["init"]["checkpoint"] == str(SHIPPED)
    # the shipped weights were loaded: 2 Adam steps move a weight by ≤ ~2 × lr, a fresh net is far away
    shipped = read_checkpoint(SHIPPED)["model_state"]
    from posereg.models.build import build_model

    fresh = build_model(make_config("long").model).state_dict()
    for name, w in shipped.items():
        if w.is_floating_point() and w.numel() > 1 and "running" not in name:
            assert (last["model_state"][name] - w).abs().max() <= 3 * cfg.lr, name
    moved = [
        (fresh[n] - w).abs().max() for n, w in shipped.items() if w.is_floating_point() and w.numel() > 16
    ]
    assert max(moved) > 100 * cfg.lr  # so the bound above tells the shipped weights from a fresh init
