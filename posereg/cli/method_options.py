"""The method options shared by ``register`` and ``bop-export``: one definition, one help text each.

``MethodOptions`` collects them so both commands build their method with one call.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer

from posereg.cli.app import seed_option
from posereg.methods.base import RegistrationMethod
from posereg.methods.config import VerifyConfig
from posereg.methods.registry import ICP_SUFFIX, METHODS

VERIFY = VerifyConfig()  # the refinement the help texts describe
Method = Annotated[
    str,
    typer.Option(
        "--method", help=f"{' | '.join(METHODS)} [{ICP_SUFFIX}], or a checkpoint file (a learned method)."
    ),
]
Checkpoint = Annotated[
    Path | None,
    typer.Option(
        "--checkpoint", help="Learned methods: RUN_DIR/best.pt (default: the shipped dcp-mn weights)."
    ),
]
_ICP_HELP = (
    "Verify and refine with ICP: the method's candidate poses aligned point-to-plane to the model at "
    f"{'→'.join(f'{d:g}' for d in VERIFY.coarse_distances_mm)} mm, ranked by their fit to the depth and the "
    f"mask, the best {VERIFY.keep} aligned to both at {VERIFY.fine_distance_mm:g} mm"
)
UseICP = Annotated[
    bool, typer.Option("--icp/--no-icp", help=f"{_ICP_HELP}; --no-icp: the method's own pose.")
]
ICPCandidates = Annotated[
    int | None,
    typer.Option(
        "--icp-candidates",
        help="With --icp: align the method's K best-ranked poses coarsely, refine the best "
        f"{VERIFY.keep} with ICP, keep the closest fit (default: a learned method's pose from each rotation "
        "hypothesis, then the hypotheses: up to 48; icp: its 24 starts; PPF: its first 24 pose clusters).",
    ),
]
ICPKeep = Annotated[
    int | None,
    typer.Option(
        "--icp-keep",
        help=f"With --icp: refine the K best coarse fits on every scene point (default {VERIFY.keep}; more "
        "cost time per instance and did not help on every data set).",
    ),
]
Hypotheses = Annotated[
    int | None,
    typer.Option(
        "--hypotheses",
        help="Learned methods and icp: 1 or 24 rotation hypotheses (learned default: 24 for a network "
        "trained on a limited rotation range, as the shipped one, else 1).",
    ),
]
Device = Annotated[str, typer.Option("--device", help="Learned methods: auto | cpu | cuda.")]
Precision = Annotated[
    str,
    typer.Option(
        "--precision", help="Learned methods: auto (bf16 transformer on CPUs with bf16 units) | fp32 | bf16."
    ),
]
Threads = Annotated[
    int | None, typer.Option("--threads", help="Learned methods on CPU: torch threads (default: 1 per core).")
]
CacheDir = Annotated[
    Path | None,
    typer.Option(
        "--cache-dir",
        help="Folder of the per-model preparation kept between runs (default $XDG_CACHE_HOME/posereg; "
        "'off' disables it).",
    ),
]
UseColour = Annotated[
    bool,
    typer.Option(
        "--colour/--no-colour",
        help="With --icp: also rank poses by how well the model's colours match the image, where both have "
        "colour (--rgb; bop-export: the split's rgb/ or gray/), and try the turns depth cannot tell apart.",
    ),
]
Seed = Annotated[int, seed_option("Seed of the cloud sampling and RANSAC.")]


def checkpoint_inputs(method: str, checkpoint: Path | None) -> list[tuple[str, Path | None]]:
    """The files a method reads besides the data (for :func:`posereg.outputs.check`): --checkpoint, or
    --method given as a checkpoint file."""
    return [("--checkpoint", checkpoint), ("--method", Path(method) if Path(method).is_file() else None)]


@dataclass(frozen=True)
class MethodOptions:
    """What the shared options say; :meth:`build` turns them into a method."""

    method: str
    checkpoint: Path | None
    icp: bool
    icp_candidates: int | None
    icp_keep: int | None
    hypotheses: int | None
    device: str
    precision: str
    threads: int | None
    seed: int
    colour: bool = True

    def build(self) -> RegistrationMethod:
        from posereg.methods.registry import make_method

        learned = {"hypotheses": self.hypotheses, "threads": self.threads}
        if self.precision != "auto":  # only learned methods take it; 'auto' is their default
            learned["precision"] = self.precision
        return make_method(
            self.method,
            checkpoint=self.checkpoint,
            # 'point' names only the no-view polish: with a mask the mask-aware alignment is the last stage
            icp="point" if self.icp else None,
            icp_candidates=self.icp_candidates,
            icp_keep=self.icp_keep,
            colour=self.colour,
            device=self.device,
            seed=self.seed,
            **learned,
        )
