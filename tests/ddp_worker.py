"""One rank of tests/test_training_ddp.py, run under torchrun (gloo, CPU): rank 1 sees a non-finite loss
at its second step, and (``stop`` mode) only rank 1 has a time limit. Runs each MODE given, one after the
other in the same process group (one launch: torchrun's start-up is most of the test's time), and writes
OUT/MODE/rank{R}.json."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from helpers_pairs import make_cache  # noqa: E402

from posereg.training import (  # noqa: E402
    make_config,
    train,
    trainer,  # noqa: E402
)


def main() -> None:
    out, modes = Path(sys.argv[1]), sys.argv[2:]
    rank = int(os.environ["RANK"])
    compute_loss, calls = trainer.compute_loss, []

    def poisoned(model, batch, config):
        loss, extra = compute_loss(model, batch, config)
        if model.training:
            calls.append(1)
            if rank == 1 and len(calls) == 2:
                loss = loss * torch.tensor(float("nan"))
        return loss, extra

    trainer.compute_loss = poisoned
    for mode in modes:
        calls.clear()
        max_seconds = 1e-6 if mode == "stop" and rank == 1 else None
        result = train(
            make_cache(n_samples=8, n_target=96),
            make_config("tiny", iterations=4, batch_size=2),
            out / mode / "run",
            device="cpu",
            max_seconds=max_seconds,
        )
        (out / mode / f"rank{rank}.json").write_text(
            json.dumps({"step": result.step, "skipped": result.skipped_steps, "train_steps": len(calls)})
        )


if __name__ == "__main__":
    main()
