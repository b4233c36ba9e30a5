"""Where the +icp verification's colour term gives evidence and where it stays out (issue 32, session 21).

A model without print in hue is matched in log luminance when its albedo has light and dark parts (a black
cap on a white body), else not at all. Each gate's case is asserted with the gate on and off (CONTRIBUTING:
a test of a term fails with its term off).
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
    """An achromatic print only luminance shows: the +x half dark grey, the other white (chromaticity std
    ≈ 0.02, under the 0.03 floor; log-luminance std ≈ 1.0)."""
    return np.where(V[:, :1] > 0.0, [0.1, 0.1, 0.1], [0.95, 0.95, 0.95])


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
    assert chroma < 0.03  # no print in hue: without the luminance match, no colour term at all …
    assert luma >= 0.9  # … but the default luminance gate opens for it
    T = _pose(axis_angle(np.array([1.0, 0.3, 0.2]), 0.6))
    depth, mask, rgb = _render(model, T)
    flip = np.eye(4)
    flip[:3, :3] = axis_angle(np.array([0.0, 0.0, 1.0]), np.pi)
    method = _method() if luminance else _method(colour_luma_max_chroma_std=0.0)
    view = View(depth, mask, K, rgb)
    sil = Silhouette(view, method.config.max_distance_mm, method.config.silhouette_radius_px)
    match = method._colour_match(model, view, sil)
    if luminance:  # the image is compared in one channel, its log luminance
        np.testing.assert_array_equal(match.image.shape[-1:], (1,))
    target = target_cloud(depth, mask, K, model.size, np.random.default_rng(0))
    est = method.register(model, target, T @ flip, view).transformation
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
    match = method._colour_match(model, view, sil)
    assert (match is None) == (floor > 0)
