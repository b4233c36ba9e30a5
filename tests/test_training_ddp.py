"""DDP on CPU (gloo, 2 processes under torchrun): one rank's non-finite loss skips the step on both, and
one rank's time limit stops both at the same step; neither case hangs (a timeout fails the test)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


def _torchrun(out: Path, *modes: str) -> dict[str, list[dict]]:
    """Both ranks' results of each mode, from one torchrun launch → {mode: [rank 0, rank 1]}."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(HERE.parent)}
    try:
        subprocess.run(
            [*cmd, str(HERE / "ddp_worker.py"), str(out), *modes],
            env=env,
            check=True,
            capture_output=True,
            timeout=120,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"DDP run ({', '.join(modes)}) hung")
    return {m: [json.loads((out / m / f"rank{r}.json").read_text()) for r in (0, 1)] for m in modes}


def test_ranks_agree_on_a_skipped_step_and_on_stopping(tmp_path):
    runs = _torchrun(tmp_path, "nan", "stop")
    r0, r1 = runs["nan"]
    assert r0 == r1 and r0["step"] == 4 and r0["skipped"] == 1  # rank 1's NaN: skipped on both
    s0, s1 = runs["stop"]
    assert s0["step"] == s1["step"] == 1  # only rank 1 had a time limit: both stop after step 1
