"""Trainer: tiny learns (loss decreases, < 60 s), exact resume after a simulated kill, non-finite skips."""

import dataclasses
import json
import shutil
import time

import pytest
import torch
from helpers_pairs import make_cache

from posereg.errors import PoseregError
from posereg.training import load_checkpoint, make_config, read_checkpoint, train
from posereg.training import trainer as trainer_mod


@pytest.fixture(scope="module")
def cache():
    return make_cache(n_samples=16, n_target=96)


def _rows(run_dir):
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_tiny_trains_fast_and_loss_decreases(cache, tmp_path):
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    result = train(cache, make_config("tiny"), tmp_path / "run", device="cpu")
    assert time.perf_counter() - t0 < 60
    losses = [r["loss"] for r in _rows(tmp_path / "run") if "loss" in r]
    assert len(losses) >= 6
    assert sum(losses[-2:]) / 2 < 0.8 * sum(losses[:2]) / 2
    assert result.step == 40 and result.skipped_steps == 0 and result.samples_per_s > 0
    for name in ("last.pt", "best.pt", "metrics.csv", "config.json", "summary.json"):
        assert (tmp_path / "run" / name).is_file()
    model, config, info = load_checkpoint(tmp_path / "run" / "best.pt")
    assert config == make_config("tiny").model and not model.training
    assert info["train_config"]["preset"] == "tiny"


class _Killed(Exception):
    pass


def test_resume_after_kill_equals_uninterrupted_run(cache, tmp_path):
    torch.set_num_threads(1)
    cfg = dataclasses.replace(make_config("tiny"), iterations=12, ckpt_every=4, val_every=6, log_every=2)
    train(cache, cfg, tmp_path / "a", device="cpu")

    def kill_at_10(d):
        if d["step"] == 10:
            raise _Killed  # like kill -9 after step 10: last.pt holds step 8

    with pytest.raises(_Killed):
        train(cache, cfg, tmp_path / "b", device="cpu", callback=kill_at_10)
    assert read_checkpoint(tmp_path / "b" / "last.pt")["step"] == 8
    shutil.copy(tmp_path / "b" / "last.pt", tmp_path / "b" / "snap8.pt")
    with pytest.raises(PoseregError, match="--resume"):
        train(cache, cfg, tmp_path / "b", device="cpu")  # refuses to overwrite a run silently
    steps = []
    result = train(
        cache, cfg, tmp_path / "b", device="cpu", resume=True, callback=lambda d: steps.append(d["step"])
    )
    assert steps[0] == 9 and result.step == 12
    a, b = read_checkpoint(tmp_path / "a" / "last.pt"), read_checkpoint(tmp_path / "b" / "last.pt")
    assert a["step"] == b["step"] == 12
    for k, v in a["model_state"].items():
        assert torch.allclose(v, b["model_state"][k], atol=1e-6), k
    logged = [r["step"] for r in _rows(tmp_path / "b") if "loss" in r]
    assert logged == [r["step"] for r in _rows(tmp_path / "a") if "loss" in r]  # no duplicate or lost rows
    # summary.json counts the whole run: the resumed segment plus the 8 steps before the kill
    sa, sb = (json.loads((tmp_path / r / "summary.json").read_text()) for r in ("a", "b"))
    assert sa["run_train_seconds"] == pytest.approx(sa["train_seconds"], rel=1e-6)
    assert sb["run_train_seconds"] > sb["train_seconds"] > 0 and sb["run_wall_seconds"] > sb["wall_seconds"]
    assert sb["run_train_seconds"] - sb["train_seconds"] == pytest.approx(
        read_checkpoint(tmp_path / "b" / "snap8.pt")["run_train_seconds"], rel=1e-6
    )


def test_snapshots_keep_each_steps_weights(cache, tmp_path):
    """--snapshot-every 4 of 8 steps: step-4 holds what a 4-step run ends with, step-8 what last.pt holds."""
    torch.set_num_threads(1)
    cfg = dataclasses.replace(make_config("tiny"), iterations=8, ckpt_every=4, val_every=4, log_every=2)
    train(cache, cfg, tmp_path / "a", device="cpu", snapshot_every=4)
    snaps = sorted(p.name for p in (tmp_path / "a" / "snapshots").iterdir())
    assert snaps == ["step-000004.pt", "step-000008.pt"]
    s4, s8 = (read_checkpoint(tmp_path / "a" / "snapshots" / n) for n in snaps)
    last = read_checkpoint(tmp_path / "a" / "last.pt")
    short = read_checkpoint(
        train(cache, dataclasses.replace(cfg, iterations=4), tmp_path / "b", device="cpu").run_dir / "last.pt"
    )
    assert (s4["step"], s8["step"]) == (4, 8) and not (tmp_path / "b" / "snapshots").exists()
    for k, v in s4["model_state"].items():
        assert torch.equal(v, short["model_state"][k]), k
        assert torch.equal(s8["model_state"][k], last["model_state"][k]), k
    assert any(not torch.equal(v, s8["model_state"][k]) for k, v in s4["model_state"].items())
    with pytest.raises(PoseregError, match="snapshot interval"):
        train(cache, cfg, tmp_path / "c", device="cpu", snapshot_every=-1)


def test_init_starts_a_new_run_from_another_checkpoints_weights(cache, tmp_path):
    torch.set_num_threads(1)
    cfg = dataclasses.replace(make_config("tiny"), iterations=4, ckpt_every=2, val_every=4, log_every=1)
    train(cache, cfg, tmp_path / "a", device="cpu")
    a = read_checkpoint(tmp_path / "a" / "last.pt")
    # lr ~0: Adam (steps ≈ lr) leaves every parameter where the init put it (BN statistics may move)
    frozen = dataclasses.replace(cfg, iterations=2, lr=1e-12)
    result = train(cache, frozen, tmp_path / "b", device="cpu", init=tmp_path / "a" / "last.pt")
    b = read_checkpoint(tmp_path / "b" / "last.pt")
    assert result.step == 2 and b["step"] == 2  # a new run: its own step count
    params = [k for k in a["model_state"] if "running_" not in k and "num_batches" not in k]
    assert params and all(torch.allclose(a["model_state"][k], b["model_state"][k], atol=1e-9) for k in params)
    fresh = read_checkpoint(train(cache, frozen, tmp_path / "c", device="cpu").run_dir / "last.pt")
    assert not all(torch.allclose(a["model_state"][k], fresh["model_state"][k], atol=1e-3) for k in params)
    origin = {"checkpoint": str(tmp_path / "a" / "last.pt"), "step": 4}
    assert b["init"] == origin
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["init"] == origin
    wider = dataclasses.replace(frozen, model=dataclasses.replace(cfg.model, emb_dims=cfg.model.emb_dims * 2))
    with pytest.raises(PoseregError, match="another model configuration"):
        train(cache, wider, tmp_path / "d", device="cpu", init=tmp_path / "a" / "last.pt")


def test_rotation_start_keeps_a_fine_tune_at_the_final_angle():
    """--rotation-start: at or above the preset's end, the end from step 0; below it, the ramp from there."""
    from posereg.data.augment import RotationSchedule

    long = make_config("long").rotation
    assert (long.start, long.end) == (30.0, 70.0) and long.at(0) == 30.0
    assert make_config("long", rotation_start=70.0).rotation == RotationSchedule(70.0, 70.0, 0)
    assert make_config("long", rotation_start=90.0).rotation.at(0) == 90.0
    r = make_config("long", rotation_start=50.0).rotation
    assert r.at(0) == 50.0 and r.at(long.ramp_steps // 2) == 60.0 and r.at(10**6) == 70.0
    for bad in (0.0, -5.0, 181.0):
        with pytest.raises(PoseregError, match="rotation start"):
            make_config("long", rotation_start=bad)


def test_non_finite_steps_are_skipped_counted_and_never_saved(cache, tmp_path, monkeypatch):
    real = trainer_mod.compute_loss
    calls = {"n": 0}

    def flaky(model, batch, config):
        loss, out = real(model, batch, config)
        if model.training:
            calls["n"] += 1
            if calls["n"] in (2, 3):
                return loss * float("nan"), out
        return loss, out

    monkeypatch.setattr(trainer_mod, "compute_loss", flaky)
    cfg = dataclasses.replace(make_config("tiny"), iterations=6, ckpt_every=2, val_every=6, log_every=1)
    result = train(cache, cfg, tmp_path / "run", device="cpu")
    assert result.skipped_steps == 2
    rows = [r for r in _rows(tmp_path / "run") if "loss" in r]
    assert [r["loss"] is None for r in rows] == [False, True, True, False, False, False]
    state = read_checkpoint(tmp_path / "run" / "last.pt")
    assert state["skipped_steps"] == 2
    assert all(torch.isfinite(v).all() for v in state["model_state"].values() if v.is_floating_point())
