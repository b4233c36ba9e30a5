"""The score of a verified pose: the probability that it is right, from what the data say of it.

A pose counts as right when its MSSD is below 0.1 × the object's diameter (BOP's middle threshold). The
probability is a logistic function of the verification's evidence (methods/refine.py: fitness, truncated
distance, silhouette, free space, colour, the gap to the best rival pose, support), fitted on generated
data by ``python -m bench.calibrate`` and shipped as ``posereg/weights/confidence.json``; its calibration on
the real sets is in BENCHMARKS-calibration.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

SHIPPED = Path(__file__).resolve().parents[1] / "weights" / "confidence.json"


@dataclass(frozen=True)
class Confidence:
    """P(right | evidence) = σ(bias + Σ weights[k] · evidence[k]); a term the evidence lacks counts as 0.

    >>> Confidence({"fitness": 8.0}, -4.0)({"fitness": 1.0}) > 0.98
    True
    """

    weights: dict[str, float]
    bias: float

    def __call__(self, evidence: dict[str, float]) -> float:
        z = self.bias + sum(w * float(evidence.get(k, 0.0)) for k, w in self.weights.items())
        return 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0

    def to_json(self, path: str | Path, provenance: dict) -> None:
        from posereg.fsutil import write_json

        write_json(path, {"weights": self.weights, "bias": self.bias, "provenance": provenance})

    @classmethod
    def from_json(cls, path: str | Path) -> Confidence:
        d = json.loads(Path(path).read_text())
        return cls({str(k): float(v) for k, v in d["weights"].items()}, float(d["bias"]))

    @staticmethod
    @cache
    def shipped() -> Confidence:
        """The package's calibration (posereg/weights/confidence.json)."""
        return Confidence.from_json(SHIPPED)


def fit_logistic(
    X: np.ndarray, y: np.ndarray, names: list[str], l2: float = 1e-2, steps: int = 50
) -> Confidence:
    """Maximum-likelihood logistic regression by Newton's method: evidence rows X (N, F) named ``names``,
    labels y (N,) in {0, 1}; ``l2`` on the weights (not the bias) keeps separable data finite."""
    A = np.concatenate([np.ones((len(X), 1)), np.asarray(X, np.float64)], axis=1)  # (N, F + 1)
    w = np.zeros(A.shape[1])
    reg = np.full(A.shape[1], l2)
    reg[0] = 0.0
    for _ in range(steps):
        p = 1.0 / (1.0 + np.exp(-np.clip(A @ w, -30, 30)))  # (N,)
        grad = A.T @ (p - y) + reg * w
        H = (A * (p * (1 - p))[:, None]).T @ A + np.diag(reg) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(H, grad)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    return Confidence({n: float(v) for n, v in zip(names, w[1:], strict=True)}, float(w[0]))
