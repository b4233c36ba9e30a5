"""The benchmark's modes (sizes), the networks it trains and the rows of its tables (`bench/run.py`)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
LMO = SHARED / "lmo-real" / "lmo"
YCBV = SHARED / "ycbv-real" / "ycbv"
INLIER_MM = 20.0  # a predicted match is a true inlier when < 2 cm after the GT pose (paper Table 5)


@dataclass(frozen=True)
class Mode:
    """Sizes of one benchmark mode."""

    name: str
    train_scenes: int
    train_images: int  # per scene
    test_images: int  # synthetic test split: 1 scene of this many images
    iterations: int | None  # training steps of the other networks (None: the preset's)
    ycbv_images: int | None  # real YCB-V frames used (None: all 60)
    main_iterations: int | None  # training steps of the main pair, DCP-MN and DCP-BN (None: the preset's)
    preset: str = "cpu"
    # then the main pair is fine-tuned (`train --init`) this many steps at this learning rate (None: not)
    finetune: tuple[int, float] | None = None


MODES = {
    # the runner, ~2 min (with a fine-tune stage, as in full)
    "smoke": Mode("smoke", 1, 4, 3, 20, 2, main_iterations=20, preset="tiny", finetune=(10, 1e-4)),
    "quick": Mode("quick", 4, 20, 8, 200, 8, main_iterations=200),
    # DCP-MN and its no-MN twin train the cpu preset's whole 7000 steps (~34 min side by side, one core
    # each); the other networks 1500 (~8 min each): all five at 7000 would take ~2 h here
    # the main pair's constant-rate run still improves at its end; 2000 more steps at a tenth of the rate
    # raised DCP-MN's validation accuracy (< 10°) from 0.23 to 0.27 in ~10 min (docs/EXPERIMENTS.md)
    "full": Mode("full", 8, 40, 16, 1500, None, main_iterations=None, finetune=(2000, 1e-4)),
    # no training: the full mode's test sets (its synthetic test split is drawn per test image, so the same)
    # for the classical rows and checkpoints given or shipped (`--networks none`)
    "eval": Mode("eval", 1, 1, 16, None, None, main_iterations=None),
}


@dataclass(frozen=True)
class Network:
    """A network variant to train: its name in the tables and the ``posereg train`` options."""

    name: str
    model: str
    norm: str = "mn"
    loss: str = "nll"
    main: bool = False  # trains Mode.main_iterations steps, else Mode.iterations


NETWORKS = (  # the long runs first, so they start first
    Network("dcp-mn", "dcp-mn", main=True),
    Network("dcp-bn", "dcp-mn", norm="batch", main=True),
    Network("dcp-mn-short", "dcp-mn"),  # DCP-MN at the SVD ablation's budget (when it differs)
    Network("dcp-mn-svd", "dcp-mn", loss="svd"),
    Network("idam-mn", "idam-mn"),
    Network("idam-fpfh", "idam-fpfh"),
)
CLASSICAL_ROWS = ("icp", "fgr+icp", "ransac+icp", "ppf+icp")
# the learned +icp rows without their network: ICP from the same 24 rotation hypotheses, the same verification
NO_NETWORK_ROW = "icp24+icp"
# SHIPPED: the package's own weights (posereg/weights); PROCEDURAL: a variant trained on procedural objects
# only (given with --checkpoint dcp-mn-procedural=PATH), to say how it does on real objects it never saw
SHIPPED, PROCEDURAL = "dcp-mn-shipped", "dcp-mn-procedural"
LEARNED_ROWS = (
    "dcp-mn",
    "dcp-mn+icp",
    SHIPPED,
    f"{SHIPPED}+icp",
    PROCEDURAL,
    f"{PROCEDURAL}+icp",
    "idam-mn",
    "idam-mn+icp",
    "idam-fpfh",
    "idam-fpfh+icp",
)
# Table 5 (Match Normalization) at the main budget; Table 4 (NLL vs SVD loss) at the other networks' budget
ABLATION_ROWS = (
    "dcp-mn",
    "dcp-bn",
    "dcp-mn+icp",
    "dcp-bn+icp",
    "dcp-mn-short",
    "dcp-mn-svd",
    "dcp-mn-short+icp",
    "dcp-mn-svd+icp",
)


def steps(net: Network, mode: Mode) -> int | None:
    """Training steps of ``net`` in ``mode`` (None: the preset's)."""
    return mode.main_iterations if net.main else mode.iterations


def networks(mode: Mode) -> list[Network]:
    """The networks ``mode`` trains: the short DCP-MN twin only when its budget differs from the main one."""
    return [n for n in NETWORKS if n.name != "dcp-mn-short" or mode.iterations != mode.main_iterations]


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)
