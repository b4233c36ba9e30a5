"""posereg.synth.sequence: one static table-top seen by a camera that circles it, frame after frame."""

from __future__ import annotations

import numpy as np

from posereg import outputs
from posereg.bop import io
from posereg.bop.images import read_mask
from posereg.geometry.transforms import rotation_error_deg
from posereg.synth.sequence import generate_sequence


def test_the_scene_stays_put_while_the_camera_turns_by_its_step(tmp_path):
    out = tmp_path / "seq"
    summary = generate_sequence(out, n_frames=2, n_objects=1, seed=5, step_deg=4.0, noise=None, colour=False)
    assert summary["frames"] == 2 and outputs.is_marked(out)
    scene = out / "test" / "000000"
    cams, gts = io.read_scene_camera(scene / "scene_camera.json"), io.read_scene_gt(scene / "scene_gt.json")
    raw = io.load_json(scene / "scene_camera.json")
    world = []
    for k in (0, 1):
        R_w2c = np.reshape(raw[str(k)]["cam_R_w2c"], (3, 3))
        t_w2c = np.asarray(raw[str(k)]["cam_t_w2c"])
        g = gts[k][0]
        world.append((R_w2c.T @ g.R, R_w2c.T @ (np.ravel(g.t) - t_w2c)))  # the object in the world frame
        assert read_mask(scene / "mask_visib" / f"{k:06d}_000000.png").any()
        assert cams[k].K.shape == (3, 3)
    # the object does not move in the world (JSON floats: 1e-6 relative rounding of mm-sized values)
    assert rotation_error_deg(world[0][0], world[1][0]) < 1e-3
    assert np.linalg.norm(world[0][1] - world[1][1]) < 1e-3
    R0, R1 = (np.reshape(raw[str(k)]["cam_R_w2c"], (3, 3)) for k in (0, 1))
    assert abs(rotation_error_deg(R0, R1) - 4.0) < 1e-3  # the camera turned by one step about the vertical
    assert abs(rotation_error_deg(gts[0][0].R, gts[1][0].R) - 4.0) < 1e-3  # so its view turned as much
