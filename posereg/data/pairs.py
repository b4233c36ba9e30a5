"""A torch Dataset of registration pairs drawn from a :class:`~posereg.data.cache.PairCache`.

Item ``g`` is the g-th sample the trainer ever draws: its cache row, source points and augmentation all come
from ``np.random.default_rng([seed, g])``. Training is therefore reproducible, independent of ``--workers``,
and a resumed run continues the exact sample stream (the trainer starts at g = step · batch · world).

Units: the cache is in mm; items are in metres (what the networks see). The clouds are not centred: Match
Normalization centres features itself, and the plain-BatchNorm ablation sees raw coordinates as in the paper.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from posereg.data.assignment import gt_assignment
from posereg.data.augment import RotationSchedule, augment_pair
from posereg.data.cache import PairCache
from posereg.errors import PoseregError
from posereg.units import M_PER_MM


class PairDataset(Dataset):
    """Pairs (source (M,3), target (N,3), R_gt, t_gt, assignment) in metres.

    rows: the cache rows to draw from (e.g. the training split); ``fixed=True`` makes item g use row
    ``rows[g % len(rows)]`` (validation: a fixed set), otherwise the row is drawn at random.
    ``samples_per_step`` converts g to the training step for the rotation curriculum.
    """

    def __init__(
        self,
        cache: PairCache,
        n_source: int,
        n_target: int,
        assign_ratio: float,
        schedule: RotationSchedule = RotationSchedule(),
        seed: int = 0,
        rows: np.ndarray | None = None,
        fixed: bool = False,
        samples_per_step: int = 1,
        length: int | None = None,
    ):
        if n_target > cache.n_target:
            raise PoseregError(
                f"the cache holds {cache.n_target} target points per sample but the model needs {n_target}; "
                "re-run prepare with --n-target ≥ that, or use a smaller preset"
            )
        self.cache = cache
        self.n_source, self.n_target = int(n_source), int(n_target)
        self.assign_ratio = float(assign_ratio)
        self.schedule = schedule
        self.seed = int(seed)
        self.rows = np.arange(len(cache)) if rows is None else np.asarray(rows)
        if len(self.rows) == 0:
            raise PoseregError("no samples to draw pairs from")
        self.fixed = fixed
        self.samples_per_step = max(1, int(samples_per_step))
        self.length = len(self.rows) if length is None else int(length)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, g: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, int(g)])
        row = int(self.rows[g % len(self.rows)] if self.fixed else self.rows[rng.integers(len(self.rows))])
        c = self.cache
        obj = int(c.obj_id[row])
        source = c.source(obj, self.n_source, rng).astype(np.float64) * M_PER_MM  # (M, 3)
        tgt_all = c.target[row]
        pick = rng.choice(len(tgt_all), self.n_target, replace=False)
        target = tgt_all[pick].astype(np.float64) * M_PER_MM  # (N, 3)
        R = c.R_gt[row].astype(np.float64)
        t = c.t_gt[row].astype(np.float64) * M_PER_MM
        max_deg = self.schedule.at(g // self.samples_per_step)
        source, target, R, t = augment_pair(source, target, R, t, rng, max_deg)
        item = {
            "source": torch.from_numpy(source.astype(np.float32)),  # (M, 3)
            "target": torch.from_numpy(target.astype(np.float32)),  # (N, 3)
            "R": torch.from_numpy(R.astype(np.float32)),  # (3, 3)
            "t": torch.from_numpy(t.astype(np.float32)),  # (3,)
            "diameter": torch.tensor(float(c.diameter[row]) * M_PER_MM, dtype=torch.float32),
            "row": torch.tensor(row, dtype=torch.long),
        }
        return with_assignment(item, self.assign_ratio, rng)


def with_assignment(
    item: dict[str, torch.Tensor],
    assign_ratio: float,
    rng: np.random.Generator,
    symmetries: np.ndarray | None = None,
) -> dict:
    """A pair's item (source, target, R, t, diameter) completed with its GT assignment src_to_tgt (M,) and
    tgt_to_src (N,) within ``assign_ratio`` × diameter, and a seed for model-side sampling (drawn last, so
    the draws before it are unchanged; e.g. IDAM training keypoints).

    symmetries: (K, 4, 4) transforms of the *source* frame (t in metres) that map the object onto itself,
    the identity first. They add sym_src_to_tgt (K, M), sym_tgt_to_src (K, N) and sym_R (K, 3, 3): the GT
    pose composed with each symmetry, from which the loss takes the one the prediction is closest to.
    """
    s2t, t2s = gt_assignment(
        item["source"][None],
        item["target"][None],
        item["R"][None],
        item["t"][None],
        assign_ratio * item["diameter"],
    )
    item["src_to_tgt"], item["tgt_to_src"] = s2t[0], t2s[0]  # (M,), (N,)
    if symmetries is not None:
        # padding repeats the identity: assign each distinct transform once
        distinct, which = np.unique(
            np.asarray(symmetries, np.float32).reshape(len(symmetries), 16), axis=0, return_inverse=True
        )
        S = torch.from_numpy(distinct.reshape(-1, 4, 4))  # (U, 4, 4)
        U = len(S)
        R = item["R"][None] @ S[:, :3, :3]  # (U, 3, 3): x ↦ R (S x + s) + t
        t = S[:, :3, 3] @ item["R"].T + item["t"]  # (U, 3)
        s2t, t2s = gt_assignment(
            item["source"][None].expand(U, -1, -1),
            item["target"][None].expand(U, -1, -1),
            R,
            t,
            assign_ratio * item["diameter"],
        )
        idx = torch.from_numpy(np.asarray(which).reshape(-1))  # (K,) each candidate's distinct transform
        s2t, t2s, R = s2t[idx], t2s[idx], R[idx]
        item["sym_src_to_tgt"], item["sym_tgt_to_src"], item["sym_R"] = s2t, t2s, R
    item["seed"] = torch.tensor(int(rng.integers(1 << 62)), dtype=torch.long)
    return item
