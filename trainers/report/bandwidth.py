"""Accuracy per byte (docs/method.md "What a message costs"): ``fig_bandwidth.png`` and its table.

Test AUROC and matched-rate ADR against log2 of the bytes the ego receives per frame, per scenario
and p. A2MAML is a curve (its ``curve_*`` points, ``eval.byte_curve``, on one trained model per
seed); accept-all and the agent-level baselines are points (their own test metrics); the single
agent is a flat line; the oracle selection a dashed reference. The table gives, per method, the
bytes of the cheapest operating point that reaches 95 % and 98 % of accept-all's AUROC gain over the
single agent, and the area under the AUROC curve over a fixed range of log2 bytes.
"""
from __future__ import annotations

import math
import re
import statistics
from collections import defaultdict
from pathlib import Path

from a2maml.identity import grouped_p
from a2maml.metrics import BYTES_PER_FRAME
from trainers.report.paper import SCENARIOS, SCENARIO_TITLES, TITLES

CURVE_METHOD, ACCEPT_ALL, SINGLE, ORACLE = "a2maml", "a2maml_wo_selection", "single_agent", "a2maml_oracle"
BUDGET_TRAINED = "a2maml_budget"  # A2MAML trained under sampled budgets (method.train_budget): a second curve
CURVE_METHODS = (CURVE_METHOD, BUDGET_TRAINED)
POINT_METHODS = (ACCEPT_ALL, "v2vnet", "v2x_vit", "who2com", "when2com", "where2comm")
TABLE_METHODS = (*CURVE_METHODS, *POINT_METHODS, ORACLE)
BUDGET_SETTING = re.compile(r"budget(\d+)")
GAIN_LEVELS = (0.95, 0.98)  # shares of accept-all's AUROC gain over the single agent
LOG2_RANGE = (4.0, 16.0)  # the fixed byte range of the area under the curve: 16 B to 64 KiB per frame
OWN = "own"  # a run's own operating point (its test metrics)
CURVE_KEY = re.compile(r"curve_((?:threshold|budget|bits)[0-9.e+-]+(?:_threshold[0-9.e+-]+)?)_"
                       r"(val_auroc|val_bytes|auroc|matched_adr|bytes)")
WIDTH = re.compile(r"bits(\d+)")  # a quantised point at the model's own selection
QUANTISED = "bits"  # the settings of quantised messages: points beside the curve, not on it


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(float(x))


def run_points(run: dict) -> dict[str, dict]:
    """One run's operating points, setting -> {"bytes", "auroc", "matched_adr"} (and a curve point's
    "val_auroc" and "val_bytes" where it has them): its own (where it has bytes_per_frame) and each
    point of its byte curve."""
    points: dict[str, dict] = defaultdict(dict)
    for key, value in run.items():
        match = CURVE_KEY.fullmatch(key)
        if match and _finite(value):
            points[match.group(1)][match.group(2)] = float(value)
    if _finite(run.get(BYTES_PER_FRAME)):
        points[OWN] = {"bytes": float(run[BYTES_PER_FRAME]), "auroc": run.get("auroc"),
                       "matched_adr": run.get("matched_adr")}
    return {k: v for k, v in points.items() if _finite(v.get("bytes")) and _finite(v.get("auroc"))}


def bandwidth_aggregate(runs: list[dict]) -> dict:
    """(method, scenario, p) -> {"n": seeds, "auroc": mean test AUROC, "points": [(setting, mean bytes
    per frame, mean AUROC, mean matched ADR or None), ...]}: each setting averaged over the seeds
    that have it (bytes as a mean, then log2 for the axis)."""
    groups = defaultdict(list)
    for r in runs:
        groups[(r["method"], r["scenario"], grouped_p(r["p"]))].append(r)
    out = {}
    for key, rs in groups.items():
        by_setting = defaultdict(list)
        for r in rs:
            for setting, point in run_points(r).items():
                by_setting[setting].append(point)
        points = []
        for setting, pts in sorted(by_setting.items()):
            adr = [float(p["matched_adr"]) for p in pts if _finite(p.get("matched_adr"))]
            points.append((setting, statistics.mean(p["bytes"] for p in pts), statistics.mean(p["auroc"] for p in pts),
                           statistics.mean(adr) if adr else None))
        aurocs = [float(r["auroc"]) for r in rs if _finite(r.get("auroc"))]
        out[key] = {"n": len(rs), "auroc": statistics.mean(aurocs) if aurocs else None, "points": points}
    return out


def log2_bytes(b: float) -> float:
    """The figure's x: log2 bytes per frame (-inf for nothing received)."""
    return math.log2(b) if b > 0 else -math.inf


def bytes_to_reach(points, target: float) -> float | None:
    """The bytes per frame of the cheapest point whose AUROC reaches ``target`` (None: none does)."""
    reached = [b for _, b, auroc, _ in points if auroc >= target]
    return min(reached) if reached else None


def area_under_curve(points, floor: float, lo: float = LOG2_RANGE[0], hi: float = LOG2_RANGE[1]) -> float:
    """Mean over x in [lo, hi] (log2 bytes per frame) of the best AUROC reachable with at most 2^x
    bytes, ``floor`` (the single agent's AUROC) below the cheapest point: the area under the step
    envelope divided by hi - lo."""
    steps = sorted((min(max(log2_bytes(b), lo), hi), auroc) for _, b, auroc, _ in points)
    area, best, x = 0.0, floor, lo
    for at, auroc in steps:
        area += best * (at - x)
        best, x = max(best, auroc), at
    return (area + best * (hi - x)) / (hi - lo)


def bandwidth_rows(bw: dict, scenario: str, p: float) -> list[dict]:
    """Per method of TABLE_METHODS with points at (scenario, p): its bytes to each gain level, its
    share of accept-all's bytes, and its area; [] without the single agent and accept-all."""
    single, accept = bw.get((SINGLE, scenario, p)), bw.get((ACCEPT_ALL, scenario, p))
    own = dict((s, (b, a)) for s, b, a, _ in accept["points"]) if accept else {}
    if not single or single["auroc"] is None or OWN not in own:
        return []
    base, (accept_bytes, accept_auroc) = single["auroc"], own[OWN]
    gain = accept_auroc - base
    rows = []
    for m in TABLE_METHODS:
        st = bw.get((m, scenario, p))
        if not st or not st["points"]:
            continue
        reach = {level: bytes_to_reach(st["points"], base + level * gain) if gain > 0 else None
                 for level in GAIN_LEVELS}
        rows.append({"method": m, "n": st["n"], "points": len(st["points"]), "reach": reach,
                     "share": {lv: b / accept_bytes if b is not None and accept_bytes > 0 else None
                               for lv, b in reach.items()},
                     "area": area_under_curve(st["points"], base), "gain": gain})
    return rows


LEVEL = 5e-4  # AUROC differences below this are read as level (a few frames of a test split)


def best_within(points, budget: float) -> float | None:
    """The best AUROC among ``points`` that cost at most ``budget`` bytes per frame (None: none does)."""
    within = [auroc for _, b, auroc, _ in points if b <= budget]
    return max(within) if within else None


def equal_bytes_table(bw: dict, p: float, method: str = CURVE_METHOD) -> list[str]:
    """Per scenario and baseline point (its own operating point): the baseline's bytes and AUROC, and
    the best AUROC ``method``'s mean curve reaches with at most as many bytes; says plainly where the
    curve is below the point or has nothing that cheap."""
    lines = []
    for s in SCENARIOS:
        curve = bw.get((method, s, p))
        if not curve or not curve["points"]:
            continue
        for m in (*POINT_METHODS, ORACLE):
            own = [pt for pt in bw.get((m, s, p), {}).get("points", []) if pt[0] == OWN]
            if not own:
                continue
            _, nbytes, auroc, _ = own[0]
            best = best_within(curve["points"], nbytes)
            verdict = ("no point of the curve is that cheap" if best is None else
                       "level (within 0.0005)" if abs(best - auroc) < LEVEL else "above" if best > auroc else "**below**")
            cells = "–" if best is None else f"{best:.3f} ({best - auroc:+.3f})"
            lines.append(f"| {SCENARIO_TITLES[s]} | {TITLES.get(m, m)} | {nbytes:,.0f} | {auroc:.3f} | {cells} | {verdict} |")
    if not lines:
        return []
    return [f"| scenario | point | its bytes/frame | its AUROC | {TITLES.get(method, method)}'s best AUROC within those bytes "
            "(difference) | A2MAML is |", "|---|---|---|---|---|---|", *lines]


def _bytes_cell(b, share) -> str:
    if b is None:
        return "not reached"
    return f"{b:,.0f} B ({share * 100:.0f} %)" if share is not None else f"{b:,.0f} B"


def bandwidth_table(bw: dict, p: float) -> list[str]:
    """Markdown rows of every scenario at p that has the single agent and accept-all."""
    lines = []
    for s in SCENARIOS:
        rows = bandwidth_rows(bw, s, p)
        if not rows:
            continue
        lines += [f"{SCENARIO_TITLES[s]} (accept-all's AUROC gain over the single agent: {rows[0]['gain']:+.3f}):", "",
                  "| method | seeds | points | bytes/frame to 95 % of the gain (% of accept-all's) | to 98 % | "
                  f"AUROC area, log2 bytes {LOG2_RANGE[0]:g}-{LOG2_RANGE[1]:g} |", "|---|---|---|---|---|---|"]
        for r in rows:
            name = TITLES.get(r["method"], r["method"]) + (" (oracle)" if r["method"] == ORACLE else "")
            cells = [_bytes_cell(r["reach"][lv], r["share"][lv]) for lv in GAIN_LEVELS]
            lines.append(f"| {name} | {r['n']} | {r['points']} | " + " | ".join(cells) + f" | {r['area']:.3f} |")
        lines.append("")
    return lines


def bandwidth_figure(bw: dict, path: Path) -> bool:
    """fig_bandwidth.png: per p two rows (test AUROC, matched-rate ADR) by scenario against log2 bytes
    per frame; False (no figure) where no A2MAML curve exists."""
    panels = sorted({(s, p) for (m, s, p), st in bw.items() if m in CURVE_METHODS and len(st["points"]) > 1},
                    key=lambda sp: (sp[1], SCENARIOS.index(sp[0]) if sp[0] in SCENARIOS else 99))
    if not panels:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ps = sorted({p for _, p in panels})
    scenarios = [s for s in SCENARIOS if any(s == sc for sc, _ in panels)]
    fig, axes = plt.subplots(2 * len(ps), len(scenarios), figsize=(4.2 * len(scenarios), 3.3 * 2 * len(ps)),
                             squeeze=False)
    for i, p in enumerate(ps):
        for j, s in enumerate(scenarios):
            for k, label in enumerate(("test AUROC", "ADR, matched rate (%)")):
                _panel(axes[2 * i + k][j], bw, s, p, k + 2, label)
                axes[2 * i + k][j].set_title(f"{SCENARIO_TITLES.get(s, s)}, p = {p}")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _panel(ax, bw: dict, s: str, p: float, column: int, label: str) -> None:
    """One metric (column 2: AUROC, 3: matched ADR of the point tuples) against log2 bytes."""
    scale = 1.0 if column == 2 else 100.0

    def xy(points):
        pts = sorted((log2_bytes(pt[1]), pt[column] * scale) for pt in points if pt[column] is not None and pt[1] > 0)
        return [x for x, _ in pts], [y for _, y in pts]

    for style, method in zip(("-", "-."), CURVE_METHODS):
        curve = bw.get((method, s, p))
        if not curve:
            continue
        swept = [pt for pt in curve["points"] if not pt[0].startswith(QUANTISED)]
        line, = ax.plot(*xy(swept), marker=".", linestyle=style, label=f"{TITLES.get(method, method)} (curve)")
        quantised = [pt for pt in curve["points"] if pt[0].startswith(QUANTISED)]
        if quantised:
            ax.plot(*xy(quantised), marker="x", linestyle="none", color=line.get_color(),
                    label=f"{TITLES.get(method, method)}, 8- and 4-bit f and u")
    for m in POINT_METHODS:
        points = bw.get((m, s, p), {}).get("points", [])
        own = [pt for pt in points if pt[0] == OWN]
        swept = [pt for pt in points if pt[0].startswith("threshold")]  # Where2comm's confidence threshold
        if swept:
            ax.plot(*xy(swept), marker=".", linestyle=":", label=f"{TITLES.get(m, m)} (threshold)")
        if own:
            ax.plot(*xy(own), marker="o", linestyle="none", label=TITLES.get(m, m))
    oracle = [pt for pt in bw.get((ORACLE, s, p), {}).get("points", []) if pt[0] == OWN]
    if oracle and oracle[0][column] is not None:
        ax.axhline(oracle[0][column] * scale, linestyle="--", color="0.3", label="oracle selection")
        ax.plot(*xy(oracle), marker="*", color="0.3", linestyle="none")
    single = bw.get((SINGLE, s, p))
    value = _single_value(single, column)
    if value is not None:
        ax.axhline(value * scale, color="0.6", label="single agent")
    ax.set_xlabel("log2 bytes received per frame")
    ax.set_ylabel(label)
    ax.grid(alpha=0.3)


def _single_value(single, column: int):
    if not single:
        return None
    if column == 2:
        return single["auroc"]
    own = [pt for pt in single["points"] if pt[0] == OWN]
    return own[0][3] if own else None


def quantisation_table(bw: dict, p: float) -> list[str]:
    """Per scenario, each method with quantised points: its float32 AUROC and bytes, and each bit
    width's AUROC change and share of the float32 bytes."""
    widths = sorted({int(WIDTH.fullmatch(pt[0]).group(1)) for st in bw.values() for pt in st["points"]
                     if WIDTH.fullmatch(pt[0])}, reverse=True)
    if not widths:
        return []
    head = ["scenario", "method", "float32 AUROC", "float32 bytes/frame",
            *(f"{b}-bit: AUROC change, bytes (% of float32)" for b in widths)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in SCENARIOS:
        for m in (*CURVE_METHODS, *POINT_METHODS):
            points = {pt[0]: pt for pt in bw.get((m, s, p), {}).get("points", [])}
            own = points.get(OWN)
            if own is None or not any(f"{QUANTISED}{b}" in points for b in widths):
                continue
            cells = []
            for b in widths:
                pt = points.get(f"{QUANTISED}{b}")
                cells.append("–" if pt is None else f"{pt[2] - own[2]:+.4f}, {pt[1]:,.0f} ({pt[1] / own[1] * 100:.0f} %)")
            lines.append(f"| {SCENARIO_TITLES[s]} | {TITLES.get(m, m)} | {own[2]:.3f} | {own[1]:,.0f} | " + " | ".join(cells) + " |")
    return lines if len(lines) > 2 else []


def _scenario_order(scenario: str) -> tuple:
    return (SCENARIOS.index(scenario), "") if scenario in SCENARIOS else (len(SCENARIOS), str(scenario))


UNBUDGETED = "threshold0.5"  # Eq. 5's argmax with no budget: the budget curve's last point


def budget_curve(run: dict) -> list[tuple]:
    """A run's budget curve as (setting, bytes, AUROC, matched ADR) points: each ``budget<K>`` and the
    unbudgeted argmax (``threshold0.5``)."""
    return [(k, v["bytes"], v["auroc"], v.get("matched_adr")) for k, v in run_points(run).items()
            if BUDGET_SETTING.fullmatch(k) or k == UNBUDGETED]


def budget_training_rows(runs: list[dict]) -> list[dict]:
    """Per (scenario, p) with both, A2MAML trained as usual (its budgets met first at evaluation) against
    A2MAML trained under budgets, paired by seed: the area under each one's budget curve (K = 0, 1, ..
    and unbudgeted) over the fixed byte range, the single agent of the same seed as the floor
    (the seeds' mean single agent where that seed's is missing), and the AUROC at each setting."""
    by = defaultdict(dict)
    for r in runs:
        by[(r["method"], r["scenario"], grouped_p(r["p"]))][r.get("seed")] = r
    rows = []
    for (m, s, p), trained in sorted(by.items(), key=lambda kv: (kv[0][2], _scenario_order(kv[0][1]))):
        if m != BUDGET_TRAINED or (CURVE_METHOD, s, p) not in by:
            continue
        usual, single = by[(CURVE_METHOD, s, p)], by.get((SINGLE, s, p), {})
        singles = [float(r["auroc"]) for r in single.values() if _finite(r.get("auroc"))]
        pairs = []
        for seed in sorted(set(usual) & set(trained), key=str):
            a, b = budget_curve(usual[seed]), budget_curve(trained[seed])
            floor = single.get(seed, {}).get("auroc")
            floor = float(floor) if _finite(floor) else (statistics.mean(singles) if singles else None)
            if len(a) < 2 or len(b) < 2 or floor is None:
                continue
            pairs.append({"seed": seed, "usual": area_under_curve(a, floor), "trained": area_under_curve(b, floor),
                          "auroc": {"usual": {k: au for k, _, au, _ in a}, "trained": {k: au for k, _, au, _ in b}}})
        if pairs:
            rows.append({"scenario": s, "p": p, "pairs": pairs})
    return rows


def _setting_order(setting: str) -> tuple:
    match = BUDGET_SETTING.fullmatch(setting)
    return (0, int(match.group(1))) if match else (1, 0)


def budget_training_table(runs: list[dict]) -> list[str]:
    """The markdown of ``budget_training_rows`` ([] where no sweep has both)."""
    rows = budget_training_rows(runs)
    if not rows:
        return []
    settings = sorted({k for r in rows for pr in r["pairs"] for k in pr["auroc"]["usual"]}, key=_setting_order)
    names = [f"K = {BUDGET_SETTING.fullmatch(k).group(1)}" if BUDGET_SETTING.fullmatch(k) else "no budget"
             for k in settings]
    lines = ["| scenario | p | seeds | area: usual / trained under budgets (paired difference) | trained >= usual | "
             + " | ".join(f"AUROC {n}: usual / trained" for n in names) + " |", "|" + "---|" * (5 + len(names))]
    for r in rows:
        pairs = r["pairs"]
        usual, trained = (statistics.mean(pr[k] for pr in pairs) for k in ("usual", "trained"))
        wins = sum(pr["trained"] >= pr["usual"] for pr in pairs)
        cells = []
        for k in settings:
            vals = [[pr["auroc"][w].get(k) for pr in pairs if pr["auroc"][w].get(k) is not None] for w in ("usual", "trained")]
            cells.append(" / ".join(f"{statistics.mean(v):.3f}" if v else "–" for v in vals))
        lines.append(f"| {SCENARIO_TITLES.get(r['scenario'], r['scenario'])} | {r['p']} | {len(pairs)} | "
                     f"{usual:.4f} / {trained:.4f} ({trained - usual:+.4f}) | {wins} of {len(pairs)} | " + " | ".join(cells) + " |")
    return lines


def chosen_on_validation(runs: list[dict], level: float = GAIN_LEVELS[-1]) -> list[dict]:
    """Per curve method, scenario, p and seed: the operating point chosen on the validation split,
    the one with the fewest validation bytes per frame whose validation AUROC reaches ``level`` of
    accept-all's validation gain over the single agent (both of the same seed), and what it scores
    on the test split: its share of accept-all's test gain and of accept-all's test bytes. A seed
    where no point reaches the level on validation chooses nothing (``setting`` None)."""
    by = defaultdict(dict)
    for r in runs:
        by[(r["method"], r["scenario"], grouped_p(r["p"]))][r.get("seed")] = r
    rows = []
    for (m, s, p), seeds in sorted(by.items(), key=lambda kv: (kv[0][2], _scenario_order(kv[0][1]), kv[0][0])):
        if m not in CURVE_METHODS:
            continue
        single, accept = by.get((SINGLE, s, p), {}), by.get((ACCEPT_ALL, s, p), {})
        for seed, run in sorted(seeds.items(), key=lambda kv: str(kv[0])):
            ref_single, ref_accept = single.get(seed, {}), accept.get(seed, {})
            need = ("val_auroc", "auroc")
            if not all(_finite(ref.get(k)) for ref in (ref_single, ref_accept) for k in need) \
                    or not _finite(ref_accept.get(BYTES_PER_FRAME)):
                continue
            val_gain = float(ref_accept["val_auroc"]) - float(ref_single["val_auroc"])
            test_gain = float(ref_accept["auroc"]) - float(ref_single["auroc"])
            if val_gain <= 0 or test_gain <= 0:
                rows.append({"method": m, "scenario": s, "p": p, "seed": seed, "setting": None, "no_gain": True})
                continue
            target = float(ref_single["val_auroc"]) + level * val_gain
            candidates = [(pt["val_bytes"], k, pt) for k, pt in run_points(run).items()
                          if k != OWN and _finite(pt.get("val_auroc")) and _finite(pt.get("val_bytes"))
                          and pt["val_auroc"] >= target]
            row = {"method": m, "scenario": s, "p": p, "seed": seed, "setting": None, "no_gain": False}
            if candidates:
                _, setting, pt = min(candidates, key=lambda c: (c[0], c[1]))
                row.update(setting=setting, gain_share=(pt["auroc"] - float(ref_single["auroc"])) / test_gain,
                           bytes_share=pt["bytes"] / float(ref_accept[BYTES_PER_FRAME]), auroc=pt["auroc"])
            rows.append(row)
    return rows


def chosen_on_validation_table(runs: list[dict], level: float = GAIN_LEVELS[-1], max_share: float = 0.3) -> list[str]:
    """The markdown of ``chosen_on_validation``: per method, scenario and p, the seeds whose chosen
    point reaches ``level`` of the test gain at ``max_share`` of accept-all's bytes or less, and each
    seed's choice."""
    groups = defaultdict(list)
    for r in chosen_on_validation(runs, level):
        groups[(r["method"], r["scenario"], r["p"])].append(r)
    if not groups:
        return []
    lines = [f"| method | scenario | p | seeds at >= {level * 100:.0f} % of the test gain with <= {max_share * 100:.0f} % "
             "of accept-all's bytes | each seed: point chosen on validation, share of the test gain, share of the bytes |",
             "|---|---|---|---|---|"]
    for (m, s, p), rows in groups.items():
        ok = sum(1 for r in rows if r["setting"] and r["gain_share"] >= level and r["bytes_share"] <= max_share)
        cells = []
        for r in rows:
            if r["no_gain"]:
                cells.append(f"seed {r['seed']}: accept-all gains nothing")
            elif r["setting"] is None:
                cells.append(f"seed {r['seed']}: none reaches it on validation")
            else:
                cells.append(f"seed {r['seed']}: {r['setting']}, {r['gain_share'] * 100:.0f} %, {r['bytes_share'] * 100:.0f} %")
        lines.append(f"| {TITLES.get(m, m)} | {SCENARIO_TITLES.get(s, s)} | {p} | {ok} of {len(rows)} | " + "; ".join(cells) + " |")
    return lines


def _subsection(heading: str, intro: str | None, table: list[str]) -> list[str]:
    """A ``###`` subsection of the table with its introduction ([] without a table)."""
    if not table:
        return []
    return [f"### {heading}", "", *([intro, ""] if intro else []), *table, ""]


def bandwidth_sections(runs: list[dict], out: Path) -> list[str]:
    """The report's accuracy-per-byte section: the figure and, per p, the table ([] without a curve)."""
    bw = bandwidth_aggregate(runs)
    if not bandwidth_figure(bw, out / "fig_bandwidth.png"):
        return []
    lines = ["## Accuracy per byte (eval.byte_curve; docs/method.md \"What a message costs\")", "",
             "Test AUROC and ADR at the validation-matched brake rate against log2 of the bytes the ego receives "
             "per frame (summed over its collaborators and modalities, float32 values). A2MAML is one trained model "
             "per seed swept over its policy's accept threshold and the budget K; the other methods are points, the "
             "single agent a flat line, the oracle selection dashed. The table: the bytes per frame of the cheapest "
             "point that reaches 95 % and 98 % of accept-all's AUROC gain over the single agent (in brackets, as a "
             "share of accept-all's bytes), and the mean over the byte range of the best AUROC reachable with at most "
             "that many bytes (the single agent's below a method's cheapest point).", "",
             "![bandwidth](fig_bandwidth.png)", ""]
    for p in sorted({k[2] for k in bw}):
        lines += _subsection(f"Bytes to accept-all's gain, p = {p}", None, bandwidth_table(bw, p))
        lines += _subsection(f"At a baseline's bytes, p = {p}", "Each other method's own operating point against the "
                             "best test AUROC of A2MAML's mean curve (every threshold, budget and bit width) with at "
                             "most as many bytes per frame.", equal_bytes_table(bw, p))
        lines += _subsection(f"Quantised messages, p = {p}", "f and u of every received source quantised per map "
                             "(its float32 minimum and maximum sent beside it), at each method's own selection; "
                             "means over seeds.", quantisation_table(bw, p))
    lines += _subsection("The operating point chosen on validation",
                         "The table above reads the cheapest point that reaches a share of the gain off the test "
                         "split. Here each seed's point is chosen on the validation split instead (the fewest "
                         f"validation bytes whose validation AUROC reaches {GAIN_LEVELS[-1] * 100:.0f} % of accept-all's "
                         "validation gain over the single agent, among every threshold, budget and bit width of its "
                         "curve) and only then scored on the test split, against accept-all's float32 test bytes.",
                         chosen_on_validation_table(runs))
    lines += _subsection("A policy trained for the budget",
                         "A2MAML as usually trained, whose budgets K are first met at evaluation, against A2MAML "
                         "trained under budgets (`method=a2maml_budget`: every training frame keeps at most K "
                         "collaborators per modality, K uniform in 0 .. A-1, by a Gumbel top-k sample of the "
                         "policy), paired by seed: the area under each one's budget curve (K = 0, 1, .. and no "
                         f"budget; test AUROC over log2 bytes {LOG2_RANGE[0]:g}-{LOG2_RANGE[1]:g}, the same seed's "
                         "single agent as the floor) and the test AUROC at each budget (means over the seeds).",
                         budget_training_table(runs))
    return lines
