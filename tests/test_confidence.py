"""The verified pose's score is a calibrated probability (methods/confidence.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from posereg.methods.confidence import SHIPPED, Confidence, fit_logistic


def test_the_fit_recovers_known_coefficients_and_is_calibrated():
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 1, (20000, 2))  # (N, 2)
    truth = Confidence({"a": 6.0, "b": -3.0}, -1.0)
    p = np.array([truth({"a": a, "b": b}) for a, b in X])
    y = (rng.random(len(p)) < p).astype(float)
    fit = fit_logistic(X, y, ["a", "b"], l2=0.0)
    # 20 000 draws: the coefficients' standard errors are ~0.1
    assert fit.weights["a"] == pytest.approx(6.0, abs=0.4) and fit.weights["b"] == pytest.approx(
        -3.0, abs=0.3
    )
    assert fit.bias == pytest.approx(-1.0, abs=0.3)
    s = np.array([fit({"a": a, "b": b}) for a, b in X])
    for lo in (0.1, 0.5, 0.8):  # in each score band the fraction of positives is the band's mean score
        m = (s >= lo) & (s < lo + 0.1)
        assert y[m].mean() == pytest.approx(s[m].mean(), abs=0.03)


def test_separable_data_stays_finite_with_the_l2_term():
    X = np.array([[0.0], [0.1], [0.9], [1.0]])
    fit = fit_logistic(X, np.array([0.0, 0.0, 1.0, 1.0]), ["x"])
    assert np.isfinite(fit.weights["x"]) and fit({"x": 1.0}) > 0.9 > 0.1 > fit({"x": 0.0})


def test_a_missing_term_counts_as_zero_and_extremes_do_not_overflow():
    c = Confidence({"x": 2.0, "y": 1.0}, 0.0)
    assert c({"x": 0.0}) == 0.5 and c({"x": 1e6}) == 1.0 and c({"x": -1e6}) == 0.0


def test_json_round_trip_and_the_shipped_file(tmp_path):
    c = Confidence({"fitness": 3.5, "gap": 1.25}, -2.0)
    c.to_json(tmp_path / "c.json", {"made_by": "test"})
    assert Confidence.from_json(tmp_path / "c.json") == c
    shipped = json.loads(SHIPPED.read_text())
    assert shipped["provenance"]["made_by"].startswith("python -m bench.calibrate")
    assert set(Confidence.shipped().weights) == set(shipped["weights"])
