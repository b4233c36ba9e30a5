"""bench/targets.py's rules: "met" needs the paired verdict "ahead" of every rival (icp24+icp among them),
a failed rival leaves a target "not checked", speed is judged on wall time per round and a tie is not met."""

from __future__ import annotations

import numpy as np
import pytest

from bench.methods import Row
from bench.modes import CLASSICAL_ROWS, NO_NETWORK_ROW, SHIPPED
from bench.sections import CPU_SPEED_TITLE, SHIPPED_SPEED_TITLE, SPEED_TITLE
from bench.targets import RIVALS, TIE, floor_target, speed_target, targets_met, versus_rivals
from posereg.metrics.evaluate import Scores
from posereg.metrics.protocol import BOP_METRICS
from posereg.metrics.recall import ImageCounts

N = 4  # instances per image


def _scores(name: str, hits: list[int]) -> Scores:
    """Scores over len(hits) images of N instances each, right on hits[i] of image i at every threshold."""
    images = [(0, i) for i in range(len(hits))]
    tp = np.repeat(np.array(hits)[:, None], 10, axis=1)  # (I, T)
    n = np.full(len(hits), N)
    counts = {m: ImageCounts(images, tp, n) for m in BOP_METRICS}
    counts["vsd"] = ImageCounts(images, np.repeat(tp[:, None, :], 10, axis=1), n)  # (I, T_τ, T)
    ar = sum(hits) / (N * len(hits))
    total = N * len(hits)
    return Scores(
        name, "x", "test", BOP_METRICS, {"ar": ar}, {}, {}, {}, total, total, total, image_counts=counts
    )


def _row(name: str, hits: list[int]) -> Row:
    s = _scores(name, hits)
    return Row(name, dict(s.overall), s.n_targets, 100.0, scores=s)


def _failed(name: str) -> Row:
    return Row(name, {}, 0, None, error="ImportError: no cv2.ppf_match_3d")


def _table(ours: list[int], rivals: dict[str, list[int]] | None = None) -> dict[str, Row]:
    """dcp-mn+icp right on ``ours`` of each image's 4, every rival on 2 unless ``rivals`` says otherwise."""
    given = rivals or {}
    rows = {"dcp-mn+icp": _row("dcp-mn+icp", ours)}
    return rows | {m: _row(m, given.get(m, [2] * len(ours))) for m in RIVALS}


def test_icp24_is_a_rival():
    assert NO_NETWORK_ROW in RIVALS and set(CLASSICAL_ROWS) <= set(RIVALS)


def test_ahead_of_every_rival_on_every_image_is_met():
    line = versus_rivals("YCB-V (real)", _table([3] * 12))
    assert line.count(": ahead") == len(RIVALS) and "→ met" in line


def test_a_point_estimate_ahead_on_one_image_is_not_met():
    """0.75 vs 0.5 on one image has no interval: not "met" (the bench printed 0.847 vs 0.846 as met)."""
    line = versus_rivals("LM-O (real, 1 frame)", _table([3]))
    assert "→ NOT met" in line and "one image: no interval" in line


def test_not_told_apart_is_not_met():
    ours = [2] * 12
    ppf = [3, 1] * 5 + [3, 0]  # ours − ppf: ±1 per image, +1/48 in all: ahead on the point estimate only
    rows = _table(ours, {m: ppf if m == "ppf+icp" else [1] * 12 for m in RIVALS})
    assert rows["dcp-mn+icp"].overall["ar"] > rows["ppf+icp"].overall["ar"]
    line = versus_rivals("YCB-V (real)", rows)
    assert "→ NOT met" in line and "vs ppf+icp 0.479: +0.021 [" in line and "not told apart" in line


def test_icp24_counts_a_rival_the_classical_rows_do_not_beat():
    rows = _table([3] * 12)
    rows[NO_NETWORK_ROW] = _row(NO_NETWORK_ROW, [3] * 12)  # the hypotheses + verification alone: a tie
    line = versus_rivals("YCB-V (real)", rows)
    assert "→ NOT met" in line and f"vs {NO_NETWORK_ROW} 0.750" in line


@pytest.mark.parametrize("missing", ["failed", "not run"])
def test_a_missing_rival_is_not_checked_never_replaced(missing):
    """PPF failing to load used to leave RANSAC as the best classical row: 0.700 vs 0.332 printed met."""
    rows = _table([3] * 12)
    if missing == "failed":
        rows["ppf+icp"] = _failed("ppf+icp")
    else:
        del rows["ppf+icp"]
    line = versus_rivals("YCB-V (real)", rows)
    assert f"→ not checked: ppf+icp {missing}" in line and "met" not in line.replace("not checked", "")
    assert "vs ransac+icp" in line  # the others are still shown, with their paired verdicts


def test_a_missing_rival_does_not_hide_one_that_is_ahead():
    rows = _table([2] * 12, {"ransac+icp": [3] * 12})
    rows["ppf+icp"] = _failed("ppf+icp")
    assert "→ NOT met" in versus_rivals("YCB-V (real)", rows)


def test_the_method_itself_failing_is_not_checked():
    rows = _table([3] * 12)
    rows["dcp-mn+icp"] = _failed("dcp-mn+icp")
    assert (
        versus_rivals("YCB-V (real)", rows) == "- YCB-V (real): dcp-mn+icp → not checked: dcp-mn+icp failed"
    )
    assert versus_rivals("YCB-V (real)", {}) is None


def test_the_floor_needs_the_low_end_of_the_interval():
    assert "→ met" in floor_target("YCB-V (real)", _row(SHIPPED, [2] * 12))  # 0.5 every image ≥ 0.45
    spread = [4, 0] * 6  # AR 0.5, but the interval reaches well below 0.45
    assert "→ NOT met" in floor_target("YCB-V (real)", _row(SHIPPED, spread))
    assert "not checked: one image" in floor_target("LM-O (real, 1 frame)", _row(SHIPPED, [3]))
    assert floor_target("Synthetic (held-out test split)", _row(SHIPPED, [3])) is None


def _speed(ours: list[float], theirs: list[float]) -> dict:
    return {
        "median_total_ms": {"dcp-mn+icp": 1.0, "ransac+icp": 1000.0},  # the stage sums: not what is judged
        "wall_ms_per_round": {"dcp-mn+icp": ours, "ransac+icp": theirs},
    }


@pytest.mark.parametrize(
    ("ours", "verdict"),
    [
        ([90.0, 95.0, 92.0], "→ met"),
        ([100.0, 100.0, 100.0], "→ NOT met (a tie)"),  # the shipped target used to count <= as met
        ([100.0 * (1 - TIE / 2)] * 3, "→ NOT met (a tie)"),  # within the tie band
        ([90.0, 120.0, 90.0], "→ NOT met (a tie)"),  # the rounds disagree
        ([130.0, 140.0, 135.0], "→ NOT met"),
    ],
)
def test_speed_is_wall_time_in_every_round(ours, verdict):
    line = speed_target("t", _speed(ours, [100.0, 100.0, 100.0]))
    assert line.endswith(verdict) and "wall per instance" in line


def test_speed_without_rounds_is_not_checked_and_the_tables_one_pass_is_only_shown():
    lines = targets_met({}, [], {"dcp-mn+icp": 80.0, "ransac+icp": 100.0}, {})
    assert lines == [
        "- per-instance time on YCB-V, DCP-MN+ICP (`cpu` preset, 24 hypotheses): → not checked: no wall time "
        "per round (bench_speed.py failed or predates them) (the YCB-V table's one pass each: 80 vs 100 ms)"
    ]
    old = {"median_total_ms": {"dcp-mn+icp": 80.0, "ransac+icp": 100.0}}  # figures without the rounds
    assert "not checked" in speed_target("t", old)


def test_targets_met_checks_every_real_table_and_each_speed_section():
    tables = {
        "YCB-V (real)": [
            *_table([3] * 12).values(),
            _row(SHIPPED, [2] * 12),
            _row(f"{SHIPPED}+icp", [3] * 12),
        ],
        "Synthetic (held-out test split)": list(_table([3] * 12).values()),
    }
    speed = {
        SHIPPED_SPEED_TITLE: _speed([100.0, 100.0], [100.0, 100.0]),
        CPU_SPEED_TITLE: _speed([80.0, 85.0], [100.0, 100.0]),
        f"{SPEED_TITLE} — LM-O (same run, same instances)": _speed([300.0, 310.0], [200.0, 200.0]),
    }
    lines = targets_met(tables, [], {}, speed)
    assert [line.split(" → ")[-1].split(" (")[0] for line in lines] == [
        "met",  # dcp-mn+icp ahead of every rival on YCB-V
        "the network adds 0.250",  # paired: ahead of icp24+icp
        "the network adds 0.250",
        "met",  # the shipped network alone's floor
        "met",  # the shipped +icp ahead of every rival
        "met",  # cpu DCP-MN faster in both rounds
        "NOT met",  # the shipped one ties
        "NOT met",  # paper-size, LM-O
    ]
    assert "Synthetic" not in "".join(lines[:1] + lines[3:5])  # the rival targets are on the real sets
