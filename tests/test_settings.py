"""Settings defined once (posereg.settings, posereg.cli.settings): config files, --set, --show-config."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest
import typer

from posereg.cli import main
from posereg.cli.app import app
from posereg.errors import PoseregError
from posereg.settings import build, fields, parse_set, read_config, setting
from posereg.training.settings import TrainSettings


@dataclass(frozen=True)
class Demo:
    threads: int | None = setting(None, "threads")
    ratio: float = setting(0.5, "a ratio")
    on: bool = setting(True, "a switch")
    paths: list[Path] = setting([], "files")


def test_build_coerces_strings_to_each_fields_type():
    d = build(Demo, {"threads": "3", "ratio": "2", "on": "no", "paths": "a,b"}, "here")
    assert d == Demo(threads=3, ratio=2.0, on=False, paths=[Path("a"), Path("b")])
    assert build(Demo, {"threads": "none"}, "here", base=d).threads is None


@pytest.mark.parametrize(
    "values, words",
    [
        ({"thread": "2"}, "unknown setting 'thread' (settings: threads)"),
        ({"threads": "2.5"}, "threads = '2.5' is not an int"),
        ({"on": "maybe"}, "on = 'maybe' is not a bool"),
        ({"ratio": "none"}, "ratio = 'none' is not a float"),
    ],
)
def test_a_bad_setting_is_one_line_naming_where_it_came_from(values, words):
    with pytest.raises(PoseregError) as e:
        build(Demo, values, "cfg.toml")
    assert str(e.value) == f"cfg.toml: {words}"


def test_parse_set_needs_key_equals_value():
    assert parse_set(["lr=0.1", "batch-size = 4"]) == {"lr": "0.1", "batch_size": "4"}
    with pytest.raises(PoseregError, match="'lr' is not key=value"):
        parse_set(["lr"])


@pytest.mark.parametrize(
    "name, text",
    [
        ("c.toml", 'preset = "tiny"\nlr = 0.01\n[train]\niterations = 3\n'),
        ("c.json", '{"train": {"preset": "tiny", "lr": 0.01, "iterations": 3}}'),
        ("c.yaml", "train:\n  preset: tiny\n  lr: 0.01\n  iterations: 3\n"),
    ],
)
def test_config_files_of_each_format_read_the_commands_section(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    values = read_config(path, "train")
    s = build(TrainSettings, values, str(path))
    if name == "c.toml":  # the [train] table wins over the top level: only its keys are read
        assert (s.preset, s.lr, s.iterations) == ("cpu", None, 3)
    else:
        assert (s.preset, s.lr, s.iterations) == ("tiny", 0.01, 3)


def _shown(argv: list[str], capsys) -> str:
    assert main(argv) == 0
    return capsys.readouterr().out


def test_flags_beat_the_config_file_and_set_beats_both(tmp_path, capsys):
    cfg = tmp_path / "train.json"
    cfg.write_text(json.dumps({"preset": "tiny", "lr": 0.01, "iterations": 7}))
    out = _shown(
        ["train", "--config", str(cfg), "--iterations", "9", "--set", "lr=0.5", "--show-config"], capsys
    )
    shown = tmp_path / "shown.toml"
    shown.write_text(out)
    s = build(TrainSettings, read_config(shown), str(shown))
    assert (s.preset, s.iterations, s.lr) == ("tiny", 9, 0.5)


@pytest.mark.parametrize(
    "command, missing",
    [("register", "'depth'"), ("evaluate", "'results'"), ("prepare", "'dataset'"), ("track", "FRAMES")],
)
def test_show_config_needs_none_of_the_commands_arguments(command, missing, capsys):
    out = _shown([command, "--seed", "7", "--show-config"], capsys)
    assert "\nseed = 7\n" in f"\n{out}"  # the flags given are still read
    assert main([command]) == 2  # without --show-config its arguments are still required
    assert missing in capsys.readouterr().err


def test_show_config_reads_back_to_the_same_settings(tmp_path, capsys):
    argv = ["train", "--preset", "tiny", "--render", "a", "--render", "b", "--no-online", "--workers", "2"]
    out = _shown([*argv, "--show-config"], capsys)
    shown = tmp_path / "shown.toml"
    shown.write_text(out)
    again = _shown(["train", "--config", str(shown), "--show-config"], capsys)
    assert again == out
    s = build(TrainSettings, read_config(shown), str(shown))
    assert s.render == [Path("a"), Path("b")] and s.workers == 2


def test_a_bad_config_is_one_line_and_exit_2(tmp_path, capsys):
    cfg = tmp_path / "train.toml"
    cfg.write_text("preset = tiny\n")  # not TOML: the string is unquoted
    assert main(["train", "--config", str(cfg), "--show-config"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {cfg}: not valid TOML") and "\n" not in err
    cfg.write_text('presett = "tiny"\n')
    assert main(["train", "--config", str(cfg), "--show-config"]) == 2
    assert "unknown setting 'presett'" in capsys.readouterr().err


def test_every_setting_has_an_option_and_old_flags_still_parse():
    command = typer.main.get_command(app).commands["train"]
    names = {o for p in command.params for o in (*p.opts, *p.secondary_opts)}
    for f in fields(TrainSettings):
        assert f.help, f.name
        flag = "--" + f.name.replace("_", "-")
        assert flag in names or f.flag, f.name
    assert {"--model", "--network", "--lr-schedule", "--max-minutes", "--fpfh-radius-normal"} <= names


def test_bop_export_reads_a_config_and_records_its_settings(tmp_path, capsys):
    from test_pipeline import write_tiny_bop

    from posereg.export import sidecar_path

    root = write_tiny_bop(tmp_path / "tiny")
    cfg = tmp_path / "export.yaml"
    cfg.write_text("bop-export:\n  method: icp\n  icp: false\n  all-instances: true\n  batch_size: 2\n")
    out = tmp_path / "r.csv"
    argv = ["bop-export", "--root", str(root), "--dataset", "tiny", "--out", str(out), "--config", str(cfg)]
    assert main(argv) == 0
    recorded = json.loads(sidecar_path(out).read_text())["settings"]
    assert (recorded["method"], recorded["icp"], recorded["all_instances"]) == ("icp", False, True)
    assert (recorded["batch_size"], recorded["root"]) == (2, str(root))
    assert len(out.read_text().splitlines()) > 1  # --all: rows for the GT instances


def test_prepare_synth_is_an_alias_of_synth(tmp_path, monkeypatch):
    """`prepare synth --out` (the old form, kept) asks the generator what `synth` asks, option for option."""
    import posereg.synth

    calls = []
    monkeypatch.setattr(
        posereg.synth, "generate_dataset", lambda out, **kw: calls.append(kw) or {"out": str(out)}
    )
    common = ["--scenes", "2", "--images-per-scene", "3", "--seed", "5", "--no-colour", "--table-top"]
    common += ["--visibility", "0.3,0.7", "--symmetric-objects", "1"]
    assert main(["synth", "--out", str(tmp_path / "a"), *common]) == 0
    assert main(["prepare", "synth", "--out", str(tmp_path / "b"), *common]) == 0
    for kw in calls:
        kw.pop("progress")
    assert calls[0] == calls[1]
    assert (calls[0]["scenes"], calls[0]["colour"], calls[0]["visibility"]) == (2, False, (0.3, 0.7))
