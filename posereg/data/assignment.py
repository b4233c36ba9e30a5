"""Ground-truth assignment for the NLL loss (docs/DESIGN.md §3): after moving the source by the GT pose, a
source and a target point are matched when they are mutual nearest neighbours closer than a threshold; every
other point goes to its bin. The threshold must exceed the point spacing (a tighter one labels few pairs
and the network collapses to sending everything to the bins), so it is given relative to the object
diameter by the training preset.
"""

from __future__ import annotations

import torch


def gt_assignment(
    source: torch.Tensor,
    target: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    threshold: torch.Tensor | float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """source (B, M, 3), target (B, N, 3), R (B, 3, 3), t (B, 3), threshold (B,) or scalar (same unit).

    → src_to_tgt (B, M) long (target index, or N = bin), tgt_to_src (B, N) long (source index, or M = bin).
    """
    B, M, _ = source.shape
    N = target.shape[1]
    moved = source @ R.transpose(1, 2) + t[:, None, :]  # (B, M, 3)
    d = torch.cdist(moved, target)  # (B, M, N)
    d_row, nn_row = d.min(dim=2)  # (B, M): nearest target of each source point
    nn_col = d.argmin(dim=1)  # (B, N): nearest source of each target point
    thr = torch.as_tensor(threshold, dtype=d.dtype, device=d.device).reshape(-1, 1).expand(B, 1)  # (B, 1)
    mutual = torch.gather(nn_col, 1, nn_row) == torch.arange(M, device=d.device)  # (B, M)
    ok = mutual & (d_row < thr)  # (B, M)
    src_to_tgt = torch.where(ok, nn_row, torch.full_like(nn_row, N))  # (B, M)
    tgt_to_src = torch.full((B, N), M, dtype=torch.long, device=d.device)  # (B, N)
    b_idx, s_idx = ok.nonzero(as_tuple=True)
    tgt_to_src[b_idx, nn_row[b_idx, s_idx]] = s_idx
    return src_to_tgt, tgt_to_src
