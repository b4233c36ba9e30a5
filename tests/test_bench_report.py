"""bench/report.py: the copied reading says when it was written for another run; the tables show each row's
failures; a fine-tune's steps say where it started; the bench's training records each process's CPU time."""

from __future__ import annotations

import json
import subprocess
import sys
import time

from bench.methods import Row
from bench.report import STALE, _init_steps, reading, stamp_reading, table

BODY = "What this run says: PPF+ICP 0.846 on LM-O."


def _report(commit: str | None, mode: str | None, body: str = BODY) -> str:
    head = f"<!-- reading commit={commit} mode={mode} -->" if commit else "<!-- reading -->"
    return f"# Benchmarks\n\n## Reading\n\n{head}\n{body}\n<!-- /reading -->\n\n## Targets\n"


def test_a_reading_stamped_for_this_commit_and_mode_is_kept_as_written():
    kept = reading(_report("abc1234", "full"), "abc1234", "full")
    assert kept == f"<!-- reading commit=abc1234 mode=full -->\n{BODY}\n<!-- /reading -->"


def test_a_reading_of_another_commit_mode_or_none_is_shown_stale():
    for commit, mode, says in (
        ("abc1234", "full", "written for commit `abc1234`, mode `full`"),
        ("def5678", "quick", "written for commit `def5678`, mode `quick`"),
        (None, None, "written for a run it does not name"),
    ):
        text = reading(_report(commit, mode), "abc1234-dirty" if commit == "abc1234" else "abc1234", "full")
        stale = [line for line in text.splitlines() if line.startswith(STALE)]
        assert len(stale) == 1 and says in stale[0] and BODY in text, text
    again = reading(f"## Reading\n\n{text}\n", "0123abc", "full")  # the stale report regenerated again
    assert again.count(STALE) == 1 and "this report is commit `0123abc`" in again  # one notice, not one a run
    assert reading(None, "abc1234", "full") == "<!-- reading -->\n_(no reading yet)_\n<!-- /reading -->"


def test_stamping_marks_the_reading_as_this_runs(tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    path.write_text(_report(None, None, f"{STALE} old notice\n\n{BODY}"))
    path.with_suffix(".json").write_text(json.dumps({"commit": "abc1234", "mode": "full"}))
    stamp_reading(path)
    text = path.read_text()
    assert "<!-- reading commit=abc1234 mode=full -->" in text and STALE not in text and BODY in text
    assert reading(text, "abc1234", "full").count(STALE) == 0 and text.endswith("## Targets\n")


def test_the_tables_show_each_rows_failures():
    rows = [
        Row("icp", {"ar": 0.5}, 10, 12.0, failures=3),
        Row("ppf+icp", {}, 0, None, error="ImportError: no contrib"),
    ]
    lines = table(rows).splitlines()
    assert lines[0].endswith("| failed |")
    assert lines[2].endswith("| 12 | 3 |") and lines[3].endswith("| – | – |")


def test_a_fine_tunes_steps_say_the_checkpoint_it_started_from(tmp_path):
    (tmp_path / "summary.json").write_text(json.dumps({"step": 7000}))
    origin = {"checkpoint": str(tmp_path / "best.pt"), "step": 6500}
    assert _init_steps(origin) == "6500 (of 7000)"
    assert _init_steps({**origin, "step": 7000}) == "7000"
    assert _init_steps({"checkpoint": str(tmp_path / "elsewhere" / "best.pt"), "step": 6500}) == "6500"


def test_the_bench_reaps_a_training_process_with_its_cpu_time():
    from bench.training import _reap

    busy = (
        "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.3: pass\nraise SystemExit(3)"
    )
    proc = subprocess.Popen([sys.executable, "-c", busy])
    while (cpu := _reap(proc)) is None:
        time.sleep(0.05)
    assert proc.returncode == 3 and 0.25 < cpu < 5.0
