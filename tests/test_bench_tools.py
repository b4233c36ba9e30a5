"""The benchmark's own tools: the timing targets read bench_speed.py's JSON, and bench/house.py's figures."""

from __future__ import annotations

import json

from bench import house
from bench.sections import CPU_SPEED_TITLE, SHIPPED_SPEED_TITLE, SPEED_TITLE
from bench.targets import targets_met


def _speed(ours: float, theirs: float) -> dict:
    return {"median_total_ms": {"dcp-mn+icp": ours, "ransac+icp": theirs}}


def test_the_timing_targets_read_the_speed_figures():
    speed = {
        SHIPPED_SPEED_TITLE: _speed(90.0, 90.0),
        CPU_SPEED_TITLE: _speed(80.0, 100.0),
        f"{SPEED_TITLE} — LM-O (same run, same instances)": _speed(300.0, 200.0),
    }
    lines = targets_met({}, [], {"dcp-mn+icp": 120.0, "ransac+icp": 100.0}, speed)
    assert lines == [
        "- per-instance time on YCB-V, DCP-MN+ICP (`cpu` preset, 24 hypotheses) 80 ms vs RANSAC+ICP 100 ms "
        "(ratio 0.80, medians of alternating rounds; in the YCB-V table, one pass each: 120 vs 100 ms "
        "(ratio 1.20)) → met",
        "- per-instance time on YCB-V, the shipped DCP-MN+ICP (24 hypotheses) 90 ms vs RANSAC+ICP 90 ms "
        "(ratio 1.00, alternating rounds) → met",
        "- per-instance time, paper-size DCP-MN+ICP (1 hypothesis) vs RANSAC+ICP, LM-O: 300 vs 200 ms "
        "(median total) → NOT met",
    ]
    # without the alternating rounds' figures (the script failed): the table's one pass
    assert targets_met({}, [], {"dcp-mn+icp": 120.0, "ransac+icp": 100.0}, {}) == [
        "- per-instance time on YCB-V, DCP-MN+ICP (`cpu` preset, 24 hypotheses) vs RANSAC+ICP: "
        "120 vs 100 ms (ratio 1.20) → NOT met"
    ]


def test_house_counts_docstrings_long_files_and_import_cycles(tmp_path):
    pkg = tmp_path / "posereg"
    (pkg / "sub").mkdir(parents=True)
    (tmp_path / "bench").mkdir()
    (pkg / "__init__.py").write_text('"""The package."""\n')
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text('"""A.\n' + "more\n" * 11 + '"""\n\nfrom posereg import b\n')  # 12 text lines
    (pkg / "b.py").write_text("from . import a\n\n\ndef f():\n    from posereg.sub.c import X\n")
    (pkg / "sub" / "c.py").write_text(
        "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from posereg import a\n\n\n"
        "def g():\n    from ..b import f\n"
    )
    (tmp_path / "bench" / "big.py").write_text("x = 1\n" * 351)
    fig = house.figures(tmp_path)
    assert fig["docstrings_over_10"] == 1 and fig["docstrings_top10"] == [
        {"file": "posereg/a.py", "lines": 12}
    ]
    assert fig["bench_over_350"] == [{"file": "bench/big.py", "lines": 351}] and fig["posereg_over_400"] == []
    top, every = fig["import_cycles"]["module_level"], fig["import_cycles"]["all"]
    assert (top["groups"], top["modules"], top["cycles"]) == (1, 2, 1)
    assert top["members"] == [["posereg.a", "posereg.b"]]
    assert (every["groups"], every["modules"], every["cycles"]) == (1, 3, 2)  # a↔b and b→c→b
    out = tmp_path / "house.json"
    assert house.main(["--root", str(tmp_path), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["import_cycles"] == fig["import_cycles"]


def test_ar_curve_takes_a_runs_snapshots_in_step_order_then_best(tmp_path):
    """Snapshots sort by the step they hold, not by name (an older copy named step-99.pt holds step 10)."""
    import dataclasses

    import torch
    from helpers_pairs import make_cache

    from bench.ar_curve import checkpoints
    from posereg.training import make_config, read_checkpoint, train

    torch.set_num_threads(1)
    cfg = dataclasses.replace(make_config("tiny"), iterations=30, ckpt_every=10, val_every=10, log_every=5)
    run = train(
        make_cache(n_samples=8, n_target=96), cfg, tmp_path / "run", device="cpu", snapshot_every=10
    ).run_dir
    (run / "snapshots" / "step-000010.pt").rename(run / "snapshots" / "step-99.pt")
    found = checkpoints(run)
    assert [p.name for p in found] == ["step-99.pt", "step-000020.pt", "step-000030.pt", "best.pt"]
    assert [read_checkpoint(p)["step"] for p in found[:3]] == [10, 20, 30]
