"""The issue's targets, checked on one benchmark run's rows and on the speed sections' JSON figures.

A method is "met" against its rivals only when the paired difference over resampled images says "ahead" of
every one of them (``metrics/bootstrap.py``), never on the point estimate alone; a rival that failed or did
not run leaves the target "not checked", it is never replaced by the next one. Speed is judged on the wall
time per instance of ``bench_speed.py``'s alternating rounds: "met" only when the method is faster by more
than :data:`TIE` in every round.
"""

from __future__ import annotations

import statistics

from bench.methods import Row, fmt
from bench.modes import CLASSICAL_ROWS, NO_NETWORK_ROW, SHIPPED
from bench.sections import CPU_SPEED_TITLE, SHIPPED_SPEED_TITLE
from posereg.errors import PoseregError
from posereg.metrics.bootstrap import ar_difference, ar_interval

OURS = "dcp-mn+icp"
# every rival a +icp learned row must be ahead of: the classical rows and ICP from the same 24 hypotheses
RIVALS = (*CLASSICAL_ROWS, NO_NETWORK_ROW)
LEARNED = ("dcp-mn+icp", "idam-mn+icp", "idam-fpfh+icp")
FLOORS = {"ycbv": 0.45, "lmo": 0.60}  # the network alone's AR targets (issue 20)
TIE = 0.02  # a wall-time ratio within 2 % of 1 in a round is a tie: not faster
SPEED_RIVAL = "ransac+icp"


def ar(r: Row | None) -> float | None:
    """A row's AR, None when it failed or has none."""
    return None if r is None or r.error is not None else r.overall.get("ar")


def paired(a: Row, b: Row) -> tuple[str, str]:
    """(a − b in AR with its 95 % interval over resampled images and the verdict, as text; the verdict:
    'ahead', 'behind', 'not told apart', 'one image: no interval' or 'no paired interval')."""
    if a.scores is None or b.scores is None:
        return "no paired interval", "no paired interval"
    try:
        d = ar_difference(a.scores, b.scores)
    except PoseregError as e:
        return f"no paired interval: {e}", "no paired interval"
    return f"{d.signed()}: {d.verdict}", d.verdict


def _not_there(by: dict[str, Row], names: tuple[str, ...]) -> list[str]:
    """'X failed' / 'X not run' for each of ``names`` without an AR in ``by``."""
    return [f"{m} failed" if m in by else f"{m} not run" for m in names if ar(by.get(m)) is None]


def versus_rivals(where: str, by: dict[str, Row], ours: str = OURS) -> str | None:
    """``ours`` against every rival of :data:`RIVALS`: met only when the paired verdict is 'ahead' of each;
    NOT met when any rival is not behind it; else not checked while a rival failed or did not run. None
    when the table has no row ``ours``."""
    mine = by.get(ours)
    if mine is None:
        return None
    if ar(mine) is None:
        return f"- {where}: {ours} → not checked: {ours} failed"
    rivals = sorted((by[m] for m in RIVALS if ar(by.get(m)) is not None), key=ar, reverse=True)
    comparisons = [(r, *paired(mine, r)) for r in rivals]
    missing = _not_there(by, RIVALS)
    if any(verdict != "ahead" for *_, verdict in comparisons):
        verdict = "NOT met"
    elif missing or not rivals:
        verdict = "not checked: " + (", ".join(missing) or "no rival")
    else:
        verdict = "met"
    detail = "; ".join(f"vs {r.method} {fmt(ar(r))}: {text}" for r, text, _ in comparisons)
    learned = [by[m] for m in LEARNED if ar(by.get(m)) is not None]
    top = f"; best learned: {max(learned, key=ar).method} {fmt(ar(max(learned, key=ar)))}" if learned else ""
    return (
        f"- {where}: {ours} AR {fmt(ar(mine))} ahead of every rival by the paired difference (95 % interval) "
        f"→ {verdict} ({detail}{top})"
    )


def network_adds(where: str, by: dict[str, Row]) -> str | None:
    """DCP-MN+ICP against the same hypotheses and verification without the network, by the paired verdict."""
    ours, bare = by.get(OURS), by.get(NO_NETWORK_ROW)
    if ar(ours) is None or ar(bare) is None:
        return None
    text, verdict = paired(ours, bare)
    says = {"ahead": "adds", "behind": "costs"}.get(verdict, "is not told apart from")
    return (
        f"- (not an issue target) {where}: DCP-MN+ICP AR {fmt(ar(ours))} vs the same hypotheses and "
        f"verification without the network ({NO_NETWORK_ROW}) {fmt(ar(bare))} → the network {says} "
        f"{fmt(ar(ours) - ar(bare))} (paired difference {text})"
    )


def floor_target(where: str, alone: Row | None) -> str | None:
    """The shipped network alone's AR against its floor: met when the low end of its 95 % interval over
    resampled images is at or above it (one image: no interval, not checked)."""
    floor = FLOORS.get(where.split()[0].lower().replace("-", ""))
    if alone is None or floor is None:
        return None
    head = f"- {where}: the shipped DCP-MN alone"
    if ar(alone) is None:
        return f"{head} (target ≥ {floor:.2f}) → not checked: {alone.method} failed"
    if alone.scores is None:
        return f"{head} AR {fmt(ar(alone))} (target ≥ {floor:.2f}) → not checked: no interval"
    iv = ar_interval(alone.scores)
    if iv.n_images < 2:
        verdict = "not checked: one image, no interval"
    else:
        verdict = "met" if iv.low >= floor else "NOT met"
    bounds = f"95 % interval [{iv.low:.3f}, {iv.high:.3f}]"
    return f"{head} AR {fmt(ar(alone))}, {bounds} (target ≥ {floor:.2f}) → {verdict}"


def speed_target(what: str, figures: dict | None, ours: str = OURS) -> str:
    """``ours`` against RANSAC+ICP on ``bench_speed.py --json``'s wall ms per instance of each alternating
    round: met only when ours is faster by more than :data:`TIE` in every round."""
    walls = (figures or {}).get("wall_ms_per_round", {})
    a, b = walls.get(ours), walls.get(SPEED_RIVAL)
    if not a or not b or len(a) != len(b):
        return f"- {what}: → not checked: no wall time per round (bench_speed.py failed or predates them)"
    ratios = [x / y for x, y in zip(a, b, strict=True)]
    faster = [r < 1.0 - TIE for r in ratios]
    slower = [r > 1.0 + TIE for r in ratios]
    verdict = "met" if all(faster) else "NOT met" + ("" if all(slower) else " (a tie)")
    return (
        f"- {what}: {statistics.median(a):.0f} ms vs {SPEED_RIVAL} {statistics.median(b):.0f} ms wall per "
        f"instance (medians of {len(a)} alternating rounds; the rounds' ratios "
        f"{', '.join(f'{r:.2f}' for r in ratios)}) → {verdict}"
    )


def targets_met(
    tables: dict[str, list[Row]],
    ablation: list[Row],
    timing: dict[str, float | None],
    speed: dict[str, dict],
) -> list[str]:
    """The issue's targets, checked on the numbers of this run; speed: the figures ``bench_speed.py --json``
    wrote, by section title (``timing``: the tables' one pass, shown only when those are missing)."""
    out: list[str | None] = []
    by_table = {name: {r.method: r for r in rows} for name, rows in tables.items()}
    real = {name: by for name, by in by_table.items() if "real" in name}
    out += [versus_rivals(name, by) for name, by in real.items()]
    out += [network_adds(name, by) for name, by in by_table.items()]
    for name, by in by_table.items():
        out.append(floor_target(name, by.get(SHIPPED)))
        if name in real:
            out.append(versus_rivals(name, by, f"{SHIPPED}+icp"))
    by = {r.method: r for r in ablation}
    mn, bn = by.get("dcp-mn"), by.get("dcp-bn")
    if mn and bn and mn.true_inliers is not None and bn.true_inliers is not None:
        ok = mn.true_inliers >= 2 * bn.true_inliers and mn.true_inliers > 0
        ratio = f"×{mn.true_inliers / bn.true_inliers:.2f}" if bn.true_inliers > 0 else "no-MN predicts none"
        out.append(
            f"- true-inlier matches per instance with MN {mn.true_inliers:.2f} vs without "
            f"{bn.true_inliers:.2f} ({ratio}; target ≥ 2×) → {'met' if ok else 'NOT met'}"
        )
    a, b = timing.get(OURS), timing.get(SPEED_RIVAL)
    one_pass = f" (the YCB-V table's one pass each: {a:.0f} vs {b:.0f} ms)" if a and b else ""
    if CPU_SPEED_TITLE in speed or one_pass:
        line = speed_target(
            "per-instance time on YCB-V, DCP-MN+ICP (`cpu` preset, 24 hypotheses)", speed.get(CPU_SPEED_TITLE)
        )
        out.append(line + one_pass)
    if SHIPPED_SPEED_TITLE in speed:
        out.append(
            speed_target(
                "per-instance time on YCB-V, the shipped DCP-MN+ICP (24 hypotheses)",
                speed[SHIPPED_SPEED_TITLE],
            )
        )
    for title, figures in speed.items():
        if title not in (CPU_SPEED_TITLE, SHIPPED_SPEED_TITLE):
            where = title.split(" — ")[1].split(" (")[0]
            out.append(
                speed_target(f"per-instance time, paper-size DCP-MN+ICP (1 hypothesis), {where}", figures)
            )
    return [line for line in out if line is not None]
