"""The README's commands run as they are written: its "one example per command" block on the synthetic data
its first line makes, and a newcomer's first pose on the shared LM-O frame (skipped without ../shared)."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from posereg.cli import main
from posereg.geometry.transforms import rotation_error_deg

ROOT = Path(__file__).resolve().parents[1]
LMO = ROOT.parent / "shared" / "data" / "lmo-real" / "lmo"


def block(heading: str) -> str:
    """The first bash block under ``## heading`` of the README."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split(f"## {heading}\n", 1)[1]
    return re.search(r"```bash\n(.*?)```", section, flags=re.S).group(1)


def commands(code: str) -> list[list[str]]:
    """Each ``posereg …`` command of a block as argv (continuation lines joined, comments dropped)."""
    joined = re.sub(r"\\\n\s*", " ", code)
    out = []
    for line in joined.splitlines():
        argv = shlex.split(line, comments=True)
        if argv:
            assert argv[0] == "posereg", line
            out.append(argv[1:])
    return out


EXAMPLES = commands(block("One example per command"))
# the block after its first line (the synthetic dataset the others use), in three groups that run apart
GROUPS = [("prepare", "train"), ("register", "bop-export", "evaluate"), ("track", "symmetries")]


def test_the_groups_cover_every_readme_example_in_order():
    assert [a[0] for a in EXAMPLES] == ["synth", *[c for g in GROUPS for c in g]]


@pytest.fixture(scope="session")
def readme_work(tmp_path_factory) -> Path:
    """The ``work/`` folder after the block's first line, run once for every group (and every parallel
    worker: the first to take the lock runs it, the others wait for its ``done`` file)."""
    base = tmp_path_factory.getbasetemp()  # this run's; under pytest-xdist, a worker's, in the run's folder
    shared = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "readme-examples"
    shared.mkdir(exist_ok=True)
    done = shared / "done"
    try:
        (shared / "lock").mkdir()
    except FileExistsError:
        deadline = time.monotonic() + 300
        while not done.exists():
            assert time.monotonic() < deadline, "the worker running the README's first line did not finish"
            time.sleep(0.1)
    else:
        cwd, rc = os.getcwd(), "raised"
        os.chdir(shared)
        try:
            rc = main(EXAMPLES[0])
        finally:  # the waiting workers learn of a failure too
            os.chdir(cwd)
            done.write_text(str(rc))
    assert done.read_text() == "0", f"the README's first line failed: posereg {shlex.join(EXAMPLES[0])}"
    return shared / "work"


@pytest.mark.parametrize("group", GROUPS, ids=["-".join(g) for g in GROUPS])
def test_every_readme_example_runs_on_the_synthetic_data(group, readme_work, tmp_path, monkeypatch, capsys):
    shutil.copytree(readme_work, tmp_path / "work")  # each group writes beside the dataset, on its own copy
    monkeypatch.chdir(tmp_path)
    for argv in [a for a in EXAMPLES if a[0] in group]:
        assert main(argv) == 0, (argv, capsys.readouterr().err)
    if "evaluate" in group:
        assert (
            json.loads(Path("work/scores/scores.json").read_text())["scores"]["ar"] > 0
        )  # the CSV was scored
    if "train" in group:
        assert Path("work/runs/tiny/best.pt").is_file()
    if "track" in group:
        assert Path("work/track.csv").is_file() and Path("work/symmetries.json").is_file()


@pytest.mark.skipif(not LMO.is_dir(), reason="needs ../shared/data/lmo-real (the LM-O frame)")
def test_a_newcomers_first_pose_on_the_lmo_frame(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (argv,) = commands(block("A first pose").replace("$LMO", str(LMO)))
    assert main(argv) == 0
    pose = json.loads(Path("pose.json").read_text())
    gt = json.loads((LMO / "test" / "000002" / "scene_gt.json").read_text())["3"][3]
    assert gt["obj_id"] == 8 and Path("driller.png").is_file()
    R_gt = np.array(gt["cam_R_m2c"]).reshape(3, 3)
    assert rotation_error_deg(np.array(pose["R"]), R_gt) < 5.0  # the driller's pose, not a flip of it
    assert np.linalg.norm(np.array(pose["t"]) - np.array(gt["cam_t_m2c"])) < 10.0  # mm
