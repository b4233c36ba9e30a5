"""The trainer's data: the training stream and the fixed held-out set (cache rows split once, or pairs
rendered on the fly), and the check set of a (real) cache."""

from __future__ import annotations

import numpy as np
from torch.utils.data import Dataset

from posereg.data.augment import RotationSchedule
from posereg.data.cache import PairCache
from posereg.data.pairs import PairDataset
from posereg.data.rendered import OnlineData, RenderedPairs
from posereg.errors import PoseregError
from posereg.training.presets import TrainConfig


def split_rows(n: int, val_size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Training rows and held-out validation rows (≤ val_size, ≤ 10 % of the rows), seeded permutation."""
    perm = np.random.default_rng([seed, 7919]).permutation(n)
    n_val = min(val_size, max(1, n // 10)) if n >= 2 else 0
    if n_val == 0:
        return perm, perm  # one sample: validate on it (reported honestly as not held out)
    return perm[n_val:], perm[:n_val]


def train_datasets(
    data: PairCache | OnlineData, config: TrainConfig, per_step: int
) -> tuple[Dataset, Dataset]:
    """(training stream, fixed held-out set): cache rows split once, or pairs rendered on the fly."""
    mc = config.model
    colour = mc.inputs == "xyzrgb"
    if isinstance(data, OnlineData):
        common = (data.models, mc.n_source, mc.n_target, config.assign_ratio, config.rotation, config.seed)
        train_ds = RenderedPairs(
            *common,
            spec=data.spec,
            samples_per_step=per_step,
            length=config.iterations * per_step,
            colour=colour,
        )
        val_ds = RenderedPairs(*common, spec=data.spec, length=config.val_size, held_out=True, colour=colour)
        return train_ds, val_ds
    if colour:
        raise PoseregError(
            "inputs 'xyzrgb' train on rendered pairs (--render/--online): a prepare cache holds no colour"
        )
    train_rows, val_rows = split_rows(len(data), config.val_size, config.seed)
    train_ds = PairDataset(
        data,
        mc.n_source,
        mc.n_target,
        config.assign_ratio,
        config.rotation,
        config.seed,
        rows=train_rows,
        samples_per_step=per_step,
        length=config.iterations * per_step,
    )
    val_ds = PairDataset(
        data,
        mc.n_source,
        mc.n_target,
        config.assign_ratio,
        RotationSchedule(config.rotation.end, config.rotation.end),
        config.seed + 1,
        rows=val_rows,
        fixed=True,
        length=len(val_rows),
    )
    return train_ds, val_ds


def check_dataset(check: PairCache, config: TrainConfig) -> PairDataset:
    """Every row of a (real) check cache once, at the schedule's final angle: the curve on real data (an
    "xyzrgb" network sees zero colours there: a cache holds none)."""
    mc = config.model
    angle = RotationSchedule(config.rotation.end, config.rotation.end)
    return PairDataset(
        check, mc.n_source, mc.n_target, config.assign_ratio, angle, config.seed + 2, fixed=True
    )
