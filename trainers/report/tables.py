"""The report's tables (markdown rows, and the LaTeX layout of Tables 1 and 2)."""
from __future__ import annotations

import statistics

from a2maml.data.controls import CONTROL_PREFIX
from a2maml.models.stages import BUDGET_RANKS
from a2maml.closed_loop.driver import REFERENCES as DRIVE_REFERENCES  # one reference row per scenario
from a2maml.identity import grouped_p
from trainers.report.aggregate import clearly_above_blind, has_runs, metadata_control, strongest_control
from trainers.report.paper import BUDGET_KEY, COOPERNAUT, METADATA_TITLES, ORACLES, PAPER, POSE_ERROR_KEY, \
    RHO_METRICS, SCENARIOS, SCENARIO_TITLES, TITLES


def pm(stat, scale=100.0, digits=1, n=2):
    """mean±std; a single-seed group shows its value alone (no spread was measured)."""
    if stat is None:
        return "n/a"
    if n < 2:
        return f"{stat[0] * scale:.{digits}f}"
    return f"{stat[0] * scale:.{digits}f}±{stat[1] * scale:.{digits}f}"


def cell(stat, scale, digits, n):
    """pm, with "–" where the runs lack the metric (runs from before the controls)."""
    return "–" if stat is None else pm(stat, scale, digits, n)


def method_table(agg, methods, p, with_paper=True) -> str:
    present = [m for m in methods if has_runs(agg, m, p)]
    if not present:
        return ""
    head = "| method | PS (KiB) | " + " | ".join(f"{SCENARIO_TITLES[s]} ADR | EIR | ECE" for s in SCENARIOS) + " |"
    lines = [head, "|" + "---|" * (2 + 3 * len(SCENARIOS))]
    for m in present:
        ps = [agg[(m, s, p)]["package_size_kib"] for s in SCENARIOS if (m, s, p) in agg]
        ps_txt = f"{statistics.mean(x[0] for x in ps if x):.2f}" if any(ps) else "n/a"
        cells = []
        for s in SCENARIOS:
            st = agg.get((m, s, p))
            cells += ([pm(st["adr"], n=st["n"]), pm(st["eir"], n=st["n"]), pm(st["ece"], 1.0, 3, n=st["n"])]
                      if st else ["missing"] * 3)
        lines.append(f"| {TITLES.get(m, m)} | {ps_txt} | " + " | ".join(cells) + " |")
        if with_paper and m in PAPER:
            paper = PAPER[m]
            pcells = []
            for s in SCENARIOS:
                pcells += [f"{paper[s][0]:.1f}", f"{paper[s][1]:.1f}", "-"]
            ps = paper.get("ps")
            lines.append(f"| *paper* | *{ps if ps is not None else '--'}* | " + " | ".join(f"*{c}*" for c in pcells) + " |")
    return "\n".join(lines)


def latex_table(agg, methods, p, caption) -> str:
    rows = []
    for m in methods:
        if not has_runs(agg, m, p):
            continue
        cells = []
        for s in SCENARIOS:
            st = agg.get((m, s, p))
            cells += ([pm(st["adr"], n=st["n"]).replace("±", "$\\pm$"), pm(st["eir"], n=st["n"]).replace("±", "$\\pm$")]
                      if st else ["--", "--"])
        ps = [agg[(m, s, p)]["package_size_kib"][0] for s in SCENARIOS if (m, s, p) in agg and agg[(m, s, p)]["package_size_kib"]]
        rows.append(f"{TITLES.get(m, m)} & {statistics.mean(ps):.2f} & " + " & ".join(cells) + r" \\" if ps else
                    f"{TITLES.get(m, m)} & -- & " + " & ".join(cells) + r" \\")
    return "\n".join([
        r"\begin{table*}[t]\centering", f"\\caption{{{caption}}}", r"\begin{tabular}{lccccccc}\toprule",
        r"Approach & PS (KiB) & \multicolumn{2}{c}{Overtaking} & \multicolumn{2}{c}{Left Turn} & \multicolumn{2}{c}{Red Light Violation} \\",
        r"& & ADR$\uparrow$ & EIR$\uparrow$ & ADR$\uparrow$ & EIR$\uparrow$ & ADR$\uparrow$ & EIR$\uparrow$ \\ \midrule",
        *rows, r"\bottomrule\end{tabular}\end{table*}", ""])


def visibility_table(agg) -> list[str]:
    rows = [(k, st) for k, st in sorted(agg.items()) if st.get("adr_only_collaborators_see")]
    if not rows:
        return []
    out = ["| method | scenario | p | ADR ego sees | ADR only collaborators see | ADR nobody sees | share only collaborators |",
           "|---|---|---|---|---|---|---|"]
    for (m, s, p), st in rows:
        n = st["n"]
        out.append(f"| {m} | {s} | {p} | {pm(st['adr_ego_sees'], n=n)} | {pm(st['adr_only_collaborators_see'], n=n)} | "
                   f"{pm(st['adr_nobody_sees'], n=n)} | {pm(st['share_only_collaborators_see'], n=n)} |")
    return out


def controls_table(agg, methods, p) -> list[str]:
    """Per method and scenario: AUROC / ADR with sensors, under each control, and the AUROC gain over
    the strongest sensor-blind control (the blind method or the metadata trees); then the metadata
    trees' rows (one value per dataset) and a note on them."""
    rows = [(m, s) for m in methods for s in SCENARIOS if (m, s, p) in agg]
    if not rows:
        return []
    titles = {"sensors_none": "none", "sensors_ego": "ego", "shuffle_meta": "shuffle meta"}
    prefixes = list(CONTROL_PREFIX.values())
    width = 2 + 2 * len(prefixes)
    meta = [(v, s, metadata_control(agg, s, p, v)) for v in ("fleet", "ego", "fleet_frame") for s in SCENARIOS]
    # without the metadata trees the strongest control is blind: the column keeps its name
    reference = "strongest blind control" if any(st is not None for _, _, st in meta) else "blind"
    out = ["| method | scenario | seeds | AUROC | ADR | " + " | ".join(
               f"{titles.get(pre, pre)} AUROC | {titles.get(pre, pre)} ADR" for pre in prefixes)
           + f" | AUROC − {reference} |", "|---|---|---|" + "---|" * (1 + width)]

    def gain(name, auroc, s):
        control = strongest_control(agg, s, p)
        if control is None or not auroc:
            return "–"
        if control[0] == name:
            return "(reference)"
        above = clearly_above_blind(agg, name, s, p) if (name, s, p) in agg else False
        return f"{auroc[0] - control[1][0]:+.3f}" + (" *" if above else "")

    for m, s in rows:
        st = agg[(m, s, p)]
        n = st["n"]
        cells = [cell(st["auroc"], 1.0, 3, n), cell(st["adr"], 100.0, 1, n)]
        for pre in prefixes:
            cells += [cell(st.get(f"{pre}_auroc"), 1.0, 3, n), cell(st.get(f"{pre}_adr"), 100.0, 1, n)]
        out.append(f"| {TITLES.get(m, m)} | {SCENARIO_TITLES[s]} | {n} | " + " | ".join(cells)
                   + f" | {gain(m, st['auroc'], s)} |")
    for v, s, st in (row for row in meta if row[2] is not None):
        shown = "(not a reference)" if v == "fleet_frame" else gain(f"metadata_{v}", st, s)
        out.append(f"| {METADATA_TITLES[f'metadata_{v}']} | {SCENARIO_TITLES[s]} | dataset | "
                   + " | ".join([f"{st[0]:.3f}"] + ["–"] * (width - 1)) + f" | {shown} |")
    if reference != "blind":
        out += ["", "*Metadata trees*: gradient-boosted trees on every non-sensor input (poses, speeds, sensor "
                "flags, validity and range of the fleet's slots, or of the ego's alone), fitted on the train split, "
                "chosen on validation, scored on test (a2maml/data/metadata_control.py); one value per dataset, so "
                "no seed spread. *AUROC − strongest blind control*: the method's mean AUROC minus the larger of "
                "`blind`'s and the fleet's metadata trees'; * = clearly above it. The single agent is checked "
                "against the ego-only trees; the frame index, which no model reads, is shown for information."]
    return out


def uncertainty_table(agg) -> list[str]:
    """rho_auroc_* per method, scenario and p, for the runs that compute a token."""
    rows = [(k, st) for k, st in sorted(agg.items()) if st.get("rho_auroc_rgb") or st.get("rho_auroc_lidar")]
    if not rows:
        return []
    names = [m.removeprefix("rho_auroc_") for m in RHO_METRICS]
    out = ["| method | scenario | p | seeds | " + " | ".join(names) + " |", "|---|---|---|---|" + "---|" * len(names)]
    for (m, s, p), st in rows:
        out.append(f"| {m} | {s} | {p} | {st['n']} | " + " | ".join(pm(st[k], 1, 3, st["n"]) if st[k] else "–"
                                                              for k in RHO_METRICS) + " |")
    return out


def closed_loop_table(agg, methods, p) -> list[str]:
    """Closed-loop rows (every method that drove, mean +- std over seeds) under the model-free
    reference rows of each scenario, then Coopernaut's CARLA figures as a reference."""
    drove = [m for m in methods if any(agg.get((m, s, p), {}).get("model_collision_rate") is not None
                                       for s in SCENARIOS)]
    if not drove:
        return []
    head = ("| policy | " + " | ".join(f"{SCENARIO_TITLES[s]} collision ↓ | success ↑ | progress" for s in SCENARIOS)
            + " |")
    lines = [head, "|---|" + "---|" * 3 * len(SCENARIOS)]

    def cells(stats_of):
        out = []
        for s in SCENARIOS:
            st = stats_of(s)
            if st is None:
                out += ["–"] * 3
                continue
            n, pol = st["n"], st["_pol"]
            out += [pm(st.get(f"{pol}_collision_rate"), 100, 0, n), pm(st.get(f"{pol}_success_rate"), 100, 0, n),
                    pm(st.get(f"{pol}_progress"), 1, 2, n)]
        return out

    for ref in DRIVE_REFERENCES:  # the same on every run of a scenario (same trails): the first run's value
        def ref_stats(s, ref=ref):
            for m in methods:
                st = agg.get((m, s, p))
                if st and st.get(f"{ref}_collision_rate") is not None:
                    return {**st, "_pol": ref, "n": 1}
            return None
        row = cells(ref_stats)
        if any(c != "–" for c in row):
            lines.append(f"| *{ref} (no model)* | " + " | ".join(row) + " |")
    for m in drove:
        def model_stats(s, m=m):
            st = agg.get((m, s, p))
            return {**st, "_pol": "model"} if st and st.get("model_collision_rate") is not None else None
        label = TITLES.get(m, m) + (" (oracle)" if m in ORACLES else "")
        lines.append(f"| {label} | " + " | ".join(cells(model_stats)) + " |")
    for name, by_scenario in COOPERNAUT.items():
        row = []
        for s in SCENARIOS:
            success, collision = by_scenario[s]
            row += [f"*{collision:g}*", f"*{success:g}*", "*–*"]
        lines.append(f"| *{name} (CARLA)* | " + " | ".join(row) + " |")
    return lines


def budget_table(agg, runs, methods, p) -> list[str]:
    """Test AUROC with at most K collaborators per modality and frame, by ranking, beside
    the method without a budget; the paired count says on how many (scenario, seed) runs ranking by
    the uncertainty token beats a random choice of the same size."""
    budgets = sorted({int(BUDGET_KEY.fullmatch(k).group(1)) for st in agg.values() for k in st
                      if BUDGET_KEY.fullmatch(k) and st[k] is not None})
    lines = []
    for k in budgets:
        rows = [(m, s) for m in methods for s in SCENARIOS
                if agg.get((m, s, p), {}).get(f"budget{k}_rho_auroc") is not None]
        if not rows:
            continue
        lines += [f"Budget K = {k} collaborator(s) per modality and frame (test AUROC; KiB = received per link):", "",
                  "| method | scenario | seeds | no budget | " + " | ".join(BUDGET_RANKS) + " | KiB no budget | KiB at K |",
                  "|---|---|---|---|" + "---|" * len(BUDGET_RANKS) + "---|---|"]
        for m, s in rows:
            st = agg[(m, s, p)]
            n = st["n"]
            cells = [pm(st.get(f"budget{k}_{r}_auroc"), 1, 3, n) for r in BUDGET_RANKS]
            lines.append(f"| {TITLES.get(m, m)} | {SCENARIO_TITLES[s]} | {n} | {pm(st['auroc'], 1, 3, n)} | "
                         + " | ".join(cells) + f" | {pm(st['package_size_kib'], 1, 2, n)} | "
                         f"{pm(st.get(f'budget{k}_rho_package_size_kib'), 1, 2, n)} |")
        for m in methods:
            pairs = [(r[f"budget{k}_rho_auroc"], r[f"budget{k}_random_auroc"]) for r in runs
                     if r["method"] == m and grouped_p(r["p"]) == p and f"budget{k}_rho_auroc" in r
                     and f"budget{k}_random_auroc" in r]
            if pairs:
                wins = sum(a > b for a, b in pairs)
                gain = statistics.mean(a - b for a, b in pairs)
                lines.append(f"- {TITLES.get(m, m)}, K = {k}: ranking by rho beats a random choice on {wins} of "
                             f"{len(pairs)} runs (mean AUROC gain {gain:+.3f})")
        lines.append("")
    return lines


def pose_error_table(agg, methods, p) -> list[str]:
    """Test AUROC under each test-time localisation error (eval.pose_errors), every method and scenario,
    beside its AUROC without one: how much of a method's result rests on collaborators being where
    they say they are."""
    sigmas = sorted({float(POSE_ERROR_KEY.fullmatch(k).group(1)) for st in agg.values() for k in st
                     if POSE_ERROR_KEY.fullmatch(k) and st[k] is not None})
    rows = [(m, sc) for m in methods for sc in SCENARIOS
            if any(agg.get((m, sc, p), {}).get(f"pose_error{x:g}_auroc") is not None for x in sigmas)]
    if not rows:
        return []
    lines = ["| method | scenario | seeds | no error | " + " | ".join(f"{x:g} m/deg" for x in sigmas) + " |",
             "|---|---|---|---|" + "---|" * len(sigmas)]
    for m, sc in rows:
        st = agg[(m, sc, p)]
        n = st["n"]
        cells = [pm(st.get(f"pose_error{x:g}_auroc"), 1, 3, n) for x in sigmas]
        lines.append(f"| {TITLES.get(m, m)} | {SCENARIO_TITLES[sc]} | {n} | {pm(st['auroc'], 1, 3, n)} | "
                     + " | ".join(cells) + " |")
    return lines


def onset_table(agg, methods, p) -> list[str]:
    """Open-loop onset metrics (a2maml/metrics.py onset_metrics) beside ADR."""
    rows = [(m, s) for m in methods for s in SCENARIOS
            if (m, s, p) in agg and agg[(m, s, p)].get("adr_onset") is not None]
    if not rows:
        return []
    lines = ["| method | scenario | seeds | ADR | ADR onset | trail detect | detect lead (frames) | ADR, matched rate | "
             "ADR onset, matched rate |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m, s in rows:
        st = agg[(m, s, p)]
        n = st["n"]
        lines.append(f"| {TITLES.get(m, m)} | {SCENARIO_TITLES[s]} | {n} | {pm(st['adr'], 100, 1, n)} | "
                     f"{pm(st['adr_onset'], 100, 1, n)} | {pm(st['trail_detect'], 100, 1, n)} | "
                     f"{pm(st['detect_lead'], 1, 1, n)} | {pm(st.get('matched_adr'), 100, 1, n)} | "
                     f"{pm(st.get('matched_adr_onset'), 100, 1, n)} |")
    return lines
