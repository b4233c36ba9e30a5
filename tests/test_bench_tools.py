"""The benchmark's own tools: bench/house.py's figures, the AR curve's snapshots, the twins (the targets:
test_bench_targets.py)."""

from __future__ import annotations

import json

from bench import house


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
    (tmp_path / "bench" / "long.py").write_text("def f():\n" + "    x = 1\n" * 80)  # 81 lines
    (tmp_path / "README.md").write_text("# x\n\nsome words\nposereg register a b c\n")
    fig = house.figures(tmp_path)
    assert fig["functions_over_80"] == [{"function": "bench/long.py:f", "lines": 81}]
    assert fig["readme_lines"] == {"total": 4, "before_first_register": 3}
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


def test_twin_of_a_rendered_split_is_the_split_and_noise_stays_on_the_objects(tmp_path):
    """The clean twin of an image that is itself a render over a wall gives back its depth and visible
    masks; the noisy twin changes object pixels only, the same way for the same seed."""
    import numpy as np
    from tiny_bop import _pose, _write_scene, write_models

    from bench.twin import write_twin
    from posereg.bop.dataset import BopDataset
    from posereg.bop.images import read_depth, read_mask, write_depth

    root = tmp_path / "ds"
    write_models(root)
    scene = root / "test" / "000000"
    objs = [(1, _pose(450, x=-70)), (2, _pose(500, x=60, angles=(1.0, 0.5, -0.6)))]
    _write_scene(scene, {0: objs}, depth_scale=0.1)
    depth_png = scene / "depth" / "000000.png"
    real = read_depth(depth_png, 0.1)
    wall = real == 0
    write_depth(depth_png, np.where(wall, 1200.0, real), 0.1)  # a wall behind the objects
    real = read_depth(depth_png, 0.1)
    ds = BopDataset(root, "synth")

    clean = write_twin(ds, "test", tmp_path / "clean" / "ds", "clean")
    twin = read_depth(clean / "test" / "000000" / "depth" / "000000.png", 0.1)
    np.testing.assert_allclose(twin, real, atol=0.051)  # 0.1 mm units: rounding only
    for k in range(2):
        name = f"000000_{k:06d}.png"
        got = read_mask(clean / "test" / "000000" / "mask_visib" / name)
        assert (got == read_mask(scene / "mask_visib" / name)).all()
    assert BopDataset(clean, "synth").scene_gt("test", 0)[0][1].obj_id == 2  # GT linked, not copied
    assert (clean / "models").is_symlink()

    noisy = [write_twin(ds, "test", tmp_path / d / "ds", "noisy") for d in ("n1", "n2")]
    a, b = (read_depth(n / "test" / "000000" / "depth" / "000000.png", 0.1) for n in noisy)
    assert (a == b).all()  # deterministic
    assert (a[wall] == 1200.0).all()  # the background is the image's own
    obj = ~wall
    changed = obj & (a != real)
    assert changed.sum() > 0.5 * obj.sum()  # axial noise on nearly every object pixel
    kept = obj & (a > 0)
    assert np.median(np.abs(a[kept] - real[kept])) < 5.0  # a sensor's noise, not another surface
