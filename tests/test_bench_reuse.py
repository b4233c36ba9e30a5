"""The bench reuses only what was built for this run: finished training runs of the same configuration and
data, inputs of the same manifest (seed, mode, code), AR scores of the same checkpoint content, set and code;
its commit stamp says when the tree is dirty."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from bench import inputs, training
from bench.modes import Mode, Network

MODE = Mode("t", 1, 1, 1, 3, None, main_iterations=3, preset="tiny")
NET = Network("dcp-t", "dcp-mn")


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> tuple[Path, Path]:
    """(work folder holding runs/dcp-t trained as the bench asks, its cache), trained the trainer's way."""
    import torch
    from helpers_pairs import make_cache

    from posereg.data.cache import load_cache, save_cache
    from posereg.training import make_config, train

    torch.set_num_threads(1)
    work = tmp_path_factory.mktemp("bench")
    save_cache(work / "cache", make_cache(n_samples=4, n_target=96))
    cfg = make_config("tiny", model=NET.model, norm=NET.norm, loss=NET.loss, seed=0, iterations=3)
    train(load_cache(work / "cache"), cfg, work / "runs" / NET.name, device="cpu")
    shutil.copy(work / "runs" / NET.name / "best.pt", work / "best.pt")  # for tests that need a checkpoint
    return work, work / "cache"


def test_a_finished_run_of_the_same_configuration_and_data_is_recognised(finished, tmp_path):
    work, cache = finished
    run = work / "runs" / NET.name
    assert "data" in json.loads((run / "config.json").read_text())  # what the old check tripped on
    assert training._same_config(run, NET, MODE, 0, cache)
    assert not training._same_config(run, NET, MODE, 1, cache)  # another seed
    assert not training._same_config(run, Network("dcp-t", "dcp-mn", norm="batch"), MODE, 0, cache)
    other = tmp_path / "other-cache"
    other.mkdir()
    meta = json.loads((cache / "meta.json").read_text())
    (other / "meta.json").write_text(json.dumps({**meta, "seed": 99}))
    assert not training._same_config(run, NET, MODE, 0, other)  # trained on other data


def test_train_networks_reuses_the_finished_run_without_training(finished, monkeypatch):
    work, cache = finished

    def no_training(*a, **k):
        raise AssertionError("trained again although a finished run of this configuration was there")

    monkeypatch.setattr(training.subprocess, "Popen", no_training)
    out = training.train_networks([NET], cache, work, MODE, 0, parallel=1)
    assert out[NET.name][0] == work / "runs" / NET.name / "best.pt"


@pytest.fixture
def fake_generator(monkeypatch) -> list[dict]:
    """generate_dataset replaced by one that writes a marker and its arguments; → the calls."""
    calls: list[dict] = []

    def generate(out, **kw):
        calls.append(kw)
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "test_targets_bop19.json").write_text(json.dumps(kw["seed"]))

    import posereg.synth

    monkeypatch.setattr(posereg.synth, "generate_dataset", generate)
    monkeypatch.setattr(inputs, "LMO", Path("/nonexistent"))  # procedural objects: no model copying
    return calls


def test_inputs_are_rebuilt_when_seed_mode_or_code_differ(tmp_path, fake_generator, monkeypatch):
    calls = fake_generator
    synth = inputs.make_synth(tmp_path, MODE, 0)
    assert inputs.make_synth(tmp_path, MODE, 0) == synth and len(calls) == 1  # the same manifest: reused
    assert json.loads((tmp_path / "synth.inputs.json").read_text())["seed"] == 0
    inputs.make_synth(tmp_path, MODE, 1)  # another seed: rebuilt, the old one gone
    assert (
        len(calls) == 2 and calls[-1]["seed"] == 1 and (synth / "test_targets_bop19.json").read_text() == "1"
    )
    inputs.make_synth(tmp_path, Mode("u", 1, 2, 1, 3, None, main_iterations=3), 1)  # another mode
    assert len(calls) == 3 and calls[-1]["images_per_scene"]["train"] == 2
    inputs.make_synth(tmp_path, MODE, 1)
    assert len(calls) == 4
    monkeypatch.setattr(inputs, "code_version", lambda *parts: "changed")  # the generator's code changed
    inputs.make_synth(tmp_path, MODE, 1)
    inputs.make_synth(tmp_path, MODE, 1)
    assert len(calls) == 5  # rebuilt once for the new code


def test_an_input_of_an_unrecorded_run_is_rebuilt_and_an_unfinished_one_resumed(tmp_path, fake_generator):
    old = tmp_path / "synth"
    old.mkdir()
    (old / "test_targets_bop19.json").write_text("from a bench that wrote no manifest")
    (old / "stray.png").write_text("")
    inputs.make_synth(tmp_path, MODE, 0)
    assert len(fake_generator) == 1 and not (old / "stray.png").exists()
    (old / "test_targets_bop19.json").unlink()  # interrupted: same manifest, not finished
    (old / "partial.png").write_text("")
    inputs.make_synth(tmp_path, MODE, 0)
    assert len(fake_generator) == 2 and (old / "partial.png").exists()  # left for the generator to resume


def test_the_code_version_follows_the_sources(tmp_path, monkeypatch):
    pkg = tmp_path / "posereg" / "synth"
    pkg.mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    monkeypatch.setattr(inputs, "ROOT", tmp_path)
    before = inputs.code_version("synth")
    (pkg / "a.py").write_text("x = 2\n")
    assert inputs.code_version("synth") != before


def test_ar_curve_cache_key_changes_with_checkpoint_content_set_and_code(finished, tmp_path):
    from test_pipeline import write_tiny_bop

    from bench.ar_curve import cache_key, file_sha256
    from bench.inputs import TestSet
    from posereg.bop.dataset import BopDataset

    work, _ = finished
    ckpt = tmp_path / "best.pt"
    shutil.copy(work / "best.pt", ckpt)
    ds = BopDataset(write_tiny_bop(tmp_path / "tiny"), "tiny")
    ts = TestSet("Tiny", ds, "test", False)
    key = cache_key(ckpt, ts, "code-a")
    assert cache_key(ckpt, ts, "code-a") == key
    assert cache_key(ckpt, ts, "code-b") != key
    assert cache_key(ckpt, TestSet("Tiny", ds, "test", False, {(0, 0)}), "code-a") != key  # other images
    (tmp_path / "tiny.inputs.json").write_text(json.dumps({"seed": 3}))  # a generated set's manifest
    assert cache_key(ckpt, ts, "code-a") != key
    (tmp_path / "tiny.inputs.json").unlink()
    other = tmp_path / "other" / "best.pt"  # the same name and step, other weights
    other.parent.mkdir()
    shutil.copy(ckpt, other)
    with open(other, "ab") as f:
        f.write(b"\0")
    file_sha256.cache_clear()
    assert json.loads(cache_key(other, ts, "code-a"))[0] != json.loads(key)[0]


def test_the_commit_stamp_marks_a_dirty_tree(tmp_path):
    from bench.report import commit

    def git(*args: str) -> None:
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "a")
    clean = commit(tmp_path)
    assert len(clean) >= 7 and not clean.endswith("-dirty")
    (tmp_path / "a.py").write_text("x = 2\n")
    assert commit(tmp_path) == f"{clean}-dirty"
    git("checkout", "a.py")
    (tmp_path / "new.py").write_text("")  # untracked and not ignored: also code no commit holds
    assert commit(tmp_path) == f"{clean}-dirty"
    assert commit(tmp_path / "nowhere") == "unknown"
