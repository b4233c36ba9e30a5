"""Where the +icp verification's colour term gives evidence and where it stays out (issue 32, session 21).

A model without print in hue is matched in log luminance when its albedo has light and dark parts (a black
cap on a white body), else not at all; a view where no candidate's colours correlate with the image is
ranked on depth alone. Each gate's case is asserted with the gate on and off (CONTRIBUTING: a test of a
term fails with its term off).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from posereg.geometry.clouds import target_cloud
from posereg.geometry.colour import log_luminance, print_spread
from posereg.geometry.transforms import axis_angle, rotation_error_deg
from posereg.methods.base import View
from posereg.methods.registry import make_method
from posereg.methods.verify import Silhouette
from tests.test_colour import K, _box, _painted, _pose, _render


def _method(**config):
    method = make_method("icp+icp", colour=True)
    method.config = replace(method.config, **config)
    return method


def _black_cap(V: np.ndarray) -> np.ndarray:
    """An achromatic print only luminance shows: the +x end black, the rest white."""
    return np.where(V[:, :1] > 30.0, [0.04, 0.04, 0.04], [0.9, 0.9, 0.9])


def test_log_luminance_and_print_spread_exact():
    rgb = np.array([[0.2, 0.1, 0.3], [0.9, 0.9, 0.9]])
    np.testing.assert_allclose(log_luminance(rgb)[:, 0], np.log([0.2 + 0.02, 0.9 + 0.02]))
    chroma, luma = print_spread(rgb)
    c = rgb / (rgb.sum(1, keepdims=True) + 0.05)
    assert chroma == pytest.approx(c.std(0).mean(), abs=1e-12)
    assert luma == pytest.approx(np.log([0.22, 0.92]).std(), abs=1e-12)


@pytest.mark.parametrize("luminance", [True, False])
def test_luminance_turns_the_black_cap_back(luminance):
    """A box started at its 180° turn about z fits the depth exactly; its black +x end tells the turn apart
    in luminance only (break it: with the luminance gate shut the pose stays turned)."""
    model = _painted(_box(), _black_cap)
    n = len(model.faces)
    chroma, luma = print_spread(model.colour.at(np.arange(n), np.full((n, 3), 1 / 3)))  # at face centres
    assert chroma < 0.055  # the default gate opens for it: no print in hue …
    assert luma >= 0.9  # … but one in luminance
    T = _pose(axis_angle(np.array([1.0, 0.3, 0.2]), 0.6))
    depth, mask, rgb = _render(model, T)
    flip = np.eye(4)
    flip[:3, :3] = axis_angle(np.array([0.0, 0.0, 1.0]), np.pi)
    method = _method() if luminance else _method(colour_luma_max_chroma_std=0.0)
    target = target_cloud(depth, mask, K, model.size, np.random.default_rng(0))
    est = method.register(model, target, T @ flip, View(depth, mask, K, rgb)).transformation
    err = rotation_error_deg(est[:3, :3], T[:3, :3])
    if luminance:
        assert err < 2.0
    else:
        assert err > 170.0


@pytest.mark.parametrize("floor", [0.03, 0.0])
def test_one_colour_model_has_no_colour_term(floor):
    """A model whose chromaticity barely varies (scan noise on one paint) gets no colour term at the default
    floor (0.03); with the floor at 0 it does (break it: the gate dropped)."""
    rng = np.random.default_rng(0)
    model = _painted(_box(), lambda V: np.clip([0.7, 0.2, 0.15] + rng.normal(0, 0.01, (len(V), 3)), 0, 1))
    T = _pose(axis_angle(np.array([0.2, 1.0, 0.1]), 0.7))
    depth, mask, rgb = _render(model, T)
    method = _method(colour_min_chroma_std=floor)
    cfg = method.config
    view = View(depth, mask, K, rgb)
    sil = Silhouette(view, cfg.max_distance_mm, cfg.silhouette_radius_px)
    match = method._colour_match(model, view, sil, method._silhouette_samples(model))
    assert (match is None) == (floor > 0)


@pytest.mark.parametrize("gate", [0.2, -1.0])
def test_view_without_print_is_ranked_on_depth_alone(gate):
    """The image shows another print than the model's (its colours do not correlate at any candidate): with
    the view gate the colour evidence is 0 and the pose is the depth-only one, to the bit; without it the
    term runs (break it: the gate dropped, the evidence is not 0)."""
    model = _painted(_box(), lambda V: np.where(V[:, :1] > 0, [0.8, 0.15, 0.1], [0.1, 0.2, 0.8]))
    other = _painted(_box(), lambda V: np.where(V[:, 1:2] > 0, [0.8, 0.15, 0.1], [0.1, 0.2, 0.8]))
    T = _pose(axis_angle(np.array([1.0, 0.3, 0.2]), 0.6))
    depth, mask, rgb = _render(other, T)
    init = T.copy()
    init[:3, 3] += [6.0, -4.0, 3.0]
    target = target_cloud(depth, mask, K, model.size, np.random.default_rng(0))
    res = _method(colour_min_view_correlation=gate).register(model, target, init, View(depth, mask, K, rgb))
    alone = make_method("icp+icp", colour=False).register(model, target, init, View(depth, mask, K, rgb))
    if gate > -1.0:
        assert res.evidence["colour"] == 0.0
        np.testing.assert_array_equal(res.transformation, alone.transformation)
    else:
        assert res.evidence["colour"] != 0.0
