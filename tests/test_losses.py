"""NLL on the assignment map (hand-computed value) and the SVD loss (zero at the truth, gradients flow)."""

import math

import numpy as np
import torch

from posereg.geometry.transforms import random_rotation
from posereg.losses import choose_symmetry, nll_loss, soft_pose, svd_loss


def test_nll_equals_hand_computed_value():
    # M = 2 source, N = 2 target; source 0 ↔ target 1 matched, source 1 and target 0 unmatched
    P = torch.tensor([[[0.1, 0.6, 0.3], [0.2, 0.2, 0.6], [0.7, 0.2, 0.1]]])  # (1, 3, 3)
    s2t = torch.tensor([[1, 2]])  # source 1 → bin (N = 2)
    t2s = torch.tensor([[2, 0]])  # target 0 → bin (M = 2)
    want = -(math.log(0.6) + math.log(0.6) + math.log(0.7)) / 3
    assert math.isclose(float(nll_loss(P.log(), s2t, t2s)), want, rel_tol=1e-6)


def test_balanced_nll_equals_hand_computed_value():
    # same case: one matched pair (P = 0.6), two bin entries (source 1 → bin 0.6, bin → target 0 0.7)
    P = torch.tensor([[[0.1, 0.6, 0.3], [0.2, 0.2, 0.6], [0.7, 0.2, 0.1]]])  # (1, 3, 3)
    s2t, t2s = torch.tensor([[1, 2]]), torch.tensor([[2, 0]])
    want = -(0.8 * math.log(0.6) + 0.2 * (math.log(0.6) + math.log(0.7)) / 2)
    assert math.isclose(float(nll_loss(P.log(), s2t, t2s, balance=0.8)), want, rel_tol=1e-6)


def test_nll_gradient_pushes_towards_the_truth():
    scores = torch.zeros(1, 3, 3, requires_grad=True)
    loss = nll_loss(
        torch.log_softmax(scores.view(1, -1), 1).view(1, 3, 3), torch.tensor([[0, 1]]), torch.tensor([[0, 1]])
    )
    loss.backward()
    assert scores.grad[0, 0, 0] < 0 and scores.grad[0, 1, 1] < 0 and scores.grad[0, 0, 1] > 0


def test_svd_loss_zero_for_the_true_assignment_and_differentiable():
    torch.manual_seed(0)
    x = torch.randn(1, 10, 3, dtype=torch.float64)
    R = torch.tensor(random_rotation(np.random.default_rng(0)), dtype=torch.float64)[None]
    t = torch.tensor([[0.0, 0.1, 0.7]], dtype=torch.float64)
    y = x @ R.transpose(1, 2) + t[:, None]
    logits = torch.full((1, 11, 11), -30.0, dtype=torch.float64)
    logits[0, torch.arange(10), torch.arange(10)] = 0.0
    logits.requires_grad_(True)
    R_e, t_e = soft_pose(logits, x, y)
    assert torch.allclose(R_e, R, atol=1e-6) and torch.allclose(t_e, t, atol=1e-6)
    loss = svd_loss(logits, x, y, R, t)
    assert float(loss.detach()) < 1e-10
    wrong = torch.full((1, 11, 11), -30.0, dtype=torch.float64)
    wrong[0, torch.arange(10), torch.arange(10).roll(3)] = 0.0  # a wrong permutation
    assert float(svd_loss(wrong, x, y, R, t)) > 1e-2
    loss.backward()
    assert torch.isfinite(logits.grad).all()


def test_choose_symmetry_keeps_the_candidate_the_prediction_agrees_with():
    torch.manual_seed(0)
    B, K, M, N = 3, 4, 6, 5
    s2t = torch.randint(0, N + 1, (B, K, M))
    t2s = torch.full((B, K, N), M)
    favoured = torch.tensor([2, 0, 3])
    log_p = torch.full((B, M + 1, N + 1), math.log(0.01))
    for b in range(B):
        log_p[b, torch.arange(M), s2t[b, favoured[b]]] = math.log(0.9)  # the prediction follows one candidate
    for balance in (None, 0.5):
        got_s2t, got_t2s = choose_symmetry(log_p, s2t, t2s, balance)
        for b in range(B):
            assert torch.equal(got_s2t[b], s2t[b, favoured[b]])
            assert torch.equal(got_t2s[b], t2s[b, favoured[b]])
    same = choose_symmetry(log_p, s2t[:, :1].expand(B, K, M), t2s[:, :1].expand(B, K, N), 0.5)
    assert torch.equal(same[0], s2t[:, 0])  # one distinct candidate: the plain GT
