"""The issue's targets, checked on one benchmark run's rows and on the speed sections' JSON figures."""

from __future__ import annotations

from bench.methods import Row, fmt
from bench.modes import CLASSICAL_ROWS, NO_NETWORK_ROW, SHIPPED
from bench.sections import CPU_SPEED_TITLE, SHIPPED_SPEED_TITLE
from posereg.errors import PoseregError
from posereg.metrics.bootstrap import ar_difference


def _totals(figures: dict | None) -> tuple[float, float] | None:
    """(DCP-MN+ICP, RANSAC+ICP) median total ms per instance of one ``bench_speed.py --json`` file."""
    totals = (figures or {}).get("median_total_ms", {})
    ours, theirs = totals.get("dcp-mn+icp"), totals.get("ransac+icp")
    return None if ours is None or theirs is None else (float(ours), float(theirs))


def targets_met(
    tables: dict[str, list[Row]],
    ablation: list[Row],
    timing: dict[str, float | None],
    speed: dict[str, dict],
) -> list[str]:
    """The issue's targets, checked on the numbers of this run; speed: the figures ``bench_speed.py --json``
    wrote, by section title."""
    out = []

    def ar(r: Row | None) -> float | None:
        return None if r is None else r.overall.get("ar")

    def versus(where: str, by: dict[str, Row], classical: list[str]) -> None:
        ours = by.get("dcp-mn+icp")
        rivals = [by[m] for m in classical if ar(by.get(m)) is not None]
        if ar(ours) is None or not rivals:
            return
        best = max(rivals, key=ar)
        learned = [by[m] for m in ("dcp-mn+icp", "idam-mn+icp", "idam-fpfh+icp") if ar(by.get(m)) is not None]
        top = max(learned, key=ar)
        out.append(
            f"- {where}: DCP-MN+ICP AR {fmt(ar(ours))} vs best classical {best.method} {fmt(ar(best))} → "
            f"{'met' if ar(ours) > ar(best) else 'NOT met'} (best learned: {top.method} {fmt(ar(top))}; "
            f"{paired(ours, best)})"
        )

    def paired(a: Row, b: Row) -> str:
        """a − b in AR with its 95 % interval over resampled images (metrics/bootstrap.py)."""
        if a.scores is None or b.scores is None:
            return "no paired interval"
        try:
            d = ar_difference(a.scores, b.scores)
        except PoseregError as e:
            return f"no paired interval: {e}"
        return f"paired difference {d.value:+.3f}, 95 % interval {d.signed(bounds_only=True)}: {d.verdict}"

    def network_adds(where: str, by: dict[str, Row]) -> None:
        ours, bare = by.get("dcp-mn+icp"), by.get(NO_NETWORK_ROW)
        if ar(ours) is not None and ar(bare) is not None:
            out.append(
                f"- (not an issue target) {where}: DCP-MN+ICP AR {fmt(ar(ours))} vs the same hypotheses and "
                f"verification without the network ({NO_NETWORK_ROW}) {fmt(ar(bare))} → the network "
                f"{'adds' if ar(ours) > ar(bare) else 'does not add'} {fmt(ar(ours) - ar(bare))} "
                f"({paired(ours, bare)})"
            )

    for name, rows in tables.items():
        if "real" in name:
            versus(name, {r.method: r for r in rows}, list(CLASSICAL_ROWS))
    for name, rows in tables.items():
        network_adds(name, {r.method: r for r in rows})
    for name, rows in tables.items():
        by_name = {r.method: r for r in rows}
        alone, full = by_name.get(SHIPPED), by_name.get(f"{SHIPPED}+icp")
        floor = {"ycbv": 0.45, "lmo": 0.60}.get(name.split()[0].lower().replace("-", ""))
        if alone is not None and floor is not None and ar(alone) is not None:
            out.append(
                f"- {name}: the shipped DCP-MN alone AR {fmt(ar(alone))} (target ≥ {floor:.2f}) → "
                f"{'met' if ar(alone) >= floor else 'NOT met'}"
            )
        for rival in (NO_NETWORK_ROW, "ppf+icp"):
            other = by_name.get(rival)
            if full is not None and other is not None and "real" in name:
                out.append(
                    f"- {name}: {SHIPPED}+icp {fmt(ar(full))} vs {rival} {fmt(ar(other))} "
                    f"({paired(full, other)})"
                )
    by = {r.method: r for r in ablation}
    mn, bn = by.get("dcp-mn"), by.get("dcp-bn")
    if mn and bn and mn.true_inliers is not None and bn.true_inliers is not None:
        ok = mn.true_inliers >= 2 * bn.true_inliers and mn.true_inliers > 0
        ratio = f"×{mn.true_inliers / bn.true_inliers:.2f}" if bn.true_inliers > 0 else "no-MN predicts none"
        out.append(
            f"- true-inlier matches per instance with MN {mn.true_inliers:.2f} vs without "
            f"{bn.true_inliers:.2f} ({ratio}; target ≥ 2×) → {'met' if ok else 'NOT met'}"
        )
    a, b = timing.get("dcp-mn+icp"), timing.get("ransac+icp")
    rounds = _totals(speed.get(CPU_SPEED_TITLE))
    table_text = f"{a:.0f} vs {b:.0f} ms (ratio {a / b:.2f})" if a and b else None
    if rounds:
        ours, theirs = rounds
        seen = f"; in the YCB-V table, one pass each: {table_text}" if table_text else ""
        out.append(
            f"- per-instance time on YCB-V, DCP-MN+ICP (`cpu` preset, 24 hypotheses) {ours:.0f} ms vs "
            f"RANSAC+ICP {theirs:.0f} ms (ratio {ours / theirs:.2f}, medians of alternating rounds{seen}) → "
            f"{'met' if ours < theirs else 'NOT met'}"
        )
    elif a and b:
        out.append(
            f"- per-instance time on YCB-V, DCP-MN+ICP (`cpu` preset, 24 hypotheses) vs RANSAC+ICP: "
            f"{table_text} → {'met' if a < b else 'NOT met'}"
        )
    shipped_rounds = _totals(speed.get(SHIPPED_SPEED_TITLE))
    if shipped_rounds:
        ours, theirs = shipped_rounds
        out.append(
            f"- per-instance time on YCB-V, the shipped DCP-MN+ICP (24 hypotheses) {ours:.0f} ms vs "
            f"RANSAC+ICP {theirs:.0f} ms (ratio {ours / theirs:.2f}, alternating rounds) → "
            f"{'met' if ours <= theirs else 'NOT met'}"
        )
    for title, figures in speed.items():
        if title in (CPU_SPEED_TITLE, SHIPPED_SPEED_TITLE):
            continue
        m = _totals(figures)
        if m:
            ours, theirs = m
            out.append(
                f"- per-instance time, paper-size DCP-MN+ICP (1 hypothesis) vs RANSAC+ICP, "
                f"{title.split(' — ')[1].split(' (')[0]}: {ours:.0f} vs {theirs:.0f} ms (median total) → "
                f"{'met' if ours < theirs else 'NOT met'}"
            )
    return out
