"""The claims the report checks on the runs, each line "holds" or "does not hold" with its numbers."""
from __future__ import annotations

import math
import statistics

from trainers.report.aggregate import clearly_above_blind, mean_of, metadata_control, paired_wins, \
    strongest_control
from trainers.report.paper import PAPER_TABLE1, RHO_METRICS, SCENARIOS, SCENARIO_TITLES, TABLE2, TITLES


def uncertainty_checks(runs: list[dict], agg, method: str = "a2maml", p: float = 0.3) -> list[str]:
    """Does rho see broken sensors, does the policy act on it, does the gain
    come from what the collaborators sense, and does selection pay at high corruption."""
    def verdict(ok):
        return "**holds**" if ok else "**does not hold**"

    def mean(m, s, key, q=p):
        st = agg.get((m, s, q), {}).get(key)
        return st[0] if st else None

    lines = []
    for s in SCENARIOS:
        if (method, s, p) not in agg:
            continue
        parts = []
        rho = {k: mean(method, s, k) for k in RHO_METRICS}
        if rho["rho_auroc_rgb"] is not None and rho["rho_auroc_lidar"] is not None:
            per_type = {k.removeprefix("rho_auroc_"): v for k, v in rho.items() if v is not None
                        and k not in ("rho_auroc_rgb", "rho_auroc_lidar")}
            ok = min(rho["rho_auroc_rgb"], rho["rho_auroc_lidar"]) >= 0.9 and min(per_type.values(), default=0) >= 0.8
            parts.append(f"rho AUROC >= 0.9 per modality and >= 0.8 per type: {verdict(ok)} (rgb "
                         f"{rho['rho_auroc_rgb']:.3f}, lidar {rho['rho_auroc_lidar']:.3f}; lowest type "
                         + (f"{min(per_type, key=per_type.get)} {min(per_type.values()):.3f})" if per_type else "n/a)"))
        clean, bad = mean(method, s, "accept_rate_clean"), mean(method, s, "accept_rate_corrupted")
        if clean is not None and bad is not None:
            parts.append(f"accepts corrupted at most half as often as clean: {verdict(bad <= 0.5 * clean and clean > 0)} "
                         f"({bad:.3f} vs {clean:.3f})")
        for ref in ("single_agent", "blind"):
            if (ref, s, p) in agg:
                wins = [paired_wins(runs, method, ref, s, p, k) for k in ("auroc", "adr")]
                ok = all(n and w >= math.ceil(0.75 * n) for w, n in wins)
                parts.append(f"AUROC and ADR above {TITLES.get(ref, ref)} on >= 3 of 4 paired seeds: {verdict(ok)} "
                             f"(AUROC {wins[0][0]}/{wins[0][1]}, ADR {wins[1][0]}/{wins[1][1]})")
                # the same check at equal brake rates: ADR at 0.5 moves with where each model's
                # threshold sits (the class-balanced loss), the matched rate does not
                w, n = paired_wins(runs, method, ref, s, p, "matched_adr")
                if n:
                    ok = wins[0][1] and wins[0][0] >= math.ceil(0.75 * wins[0][1]) and w >= math.ceil(0.75 * n)
                    parts.append(f"the same with ADR at the validation-matched brake rate: {verdict(ok)} "
                                 f"(AUROC {wins[0][0]}/{wins[0][1]}, matched ADR {w}/{n})")
        mine, ego = mean(method, s, "auroc"), mean(method, s, "sensors_ego_auroc")
        if mine is not None and ego is not None:
            parts.append(f"blacking out the collaborators' sensors lowers its AUROC: {verdict(ego < mine - 0.01)} "
                         f"({mine:.3f} -> {ego:.3f})")
        hi = 0.7
        full, wo, oracle = (mean(m, s, "auroc", hi) for m in (method, "a2maml_wo_selection", "a2maml_oracle"))
        if full is not None and wo is not None:
            parts.append(f"at p = {hi}, AUROC above w/o selection: {verdict(full > wo)} ({full:.3f} vs {wo:.3f})"
                         + (f"; oracle selection {oracle:.3f} (gap {oracle - full:+.3f})" if oracle is not None else ""))
        if parts:
            lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: " + "; ".join(parts))
    return lines


def check_claims(agg) -> list[str]:
    """The paper's claims, each computed from these runs: holds / does not hold."""
    p = 0.3
    # a result counts only where the sensor-blind control is clearly below it: checked at every p
    every_p = [line for q in sorted({key[2] for key in agg}) for line in _blind_claims(agg, q)]
    return [*_adr_claims(agg, p), *_package_size_claim(agg, p), *_ablation_claims(agg, p), *every_p,
            *_noise_claims(agg, p)]


def verdict(ok) -> str:
    return "holds" if ok else "**does not hold**"


def _adr_claims(agg, p: float) -> list[str]:
    """A2MAML has the highest ADR, and beats the single agent, per scenario."""
    lines = []
    # ADR at the paper's 0.5 threshold, and at the threshold where each model brakes on validation as
    # often as the expert (matched_adr: a gain there is not a shifted threshold; runs without the
    # key give no line)
    adr_kinds = (("adr", "ADR"), ("matched_adr", "ADR at the validation-matched brake rate"))
    for metric, how in adr_kinds:
        for s in SCENARIOS:
            adr = {m: mean_of(agg, (m, s, p), metric) for m in PAPER_TABLE1 if mean_of(agg, (m, s, p), metric) is not None}
            if "a2maml" in adr and len(adr) > 1:
                best = max(adr, key=adr.get)
                lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: A2MAML has the highest mean {how} of {len(adr)} "
                             f"methods: {verdict(best == 'a2maml')} (A2MAML {adr['a2maml'] * 100:.1f}, best "
                             f"{TITLES.get(best, best)} {adr[best] * 100:.1f})")
    for metric, how in adr_kinds:
        for s in SCENARIOS:  # the single agent: the same model with every collaborator masked out
            a2, single = mean_of(agg, ("a2maml", s, p), metric), mean_of(agg, ("single_agent", s, p), metric)
            if a2 is not None and single is not None:
                wins = agg[("a2maml", s, p)].get("paired_wins_over_single") if metric == "adr" else None
                paired = f"; higher on {wins[0]} of {wins[1]} paired seeds" if wins else ""
                lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: A2MAML beats the single-agent reference on mean "
                             f"{how}: {verdict(a2 > single)} ({a2 * 100:.1f} vs {single * 100:.1f}{paired})")
    return lines


def _package_size_claim(agg, p: float) -> list[str]:
    """A2MAML sends the smallest packages of the collaborative methods."""
    lines = []
    collab = [m for m in PAPER_TABLE1 if m != "single_agent"]
    ps = {}
    have = [m for m in collab if any(mean_of(agg, (m, s, p)) is not None for s in SCENARIOS)]
    common = [s for s in SCENARIOS if all(mean_of(agg, (m, s, p), "package_size_kib") is not None for m in have)]
    for m in have if common else []:  # the same scenarios for every method, or the mean is biased
        ps[m] = statistics.mean(mean_of(agg, (m, s, p), "package_size_kib") for s in common)
    if "a2maml" in ps and len(ps) > 1:
        low = min(ps, key=ps.get)
        lines.append(f"- Lowest package size among the collaborative methods: {verdict(low == 'a2maml')} "
                     f"(A2MAML {ps['a2maml']:.3f} KiB, lowest {TITLES.get(low, low)} {ps[low]:.3f} KiB)")
    return lines


def _ablation_claims(agg, p: float) -> list[str]:
    """Table 2's order: the full method above each ablation."""
    lines = []
    for s in SCENARIOS:
        adr = {m: mean_of(agg, (m, s, p)) for m in TABLE2}
        if all(v is not None for v in adr.values()):
            full = adr["a2maml"] > max(adr[m] for m in TABLE2[1:])
            order = adr["a2maml_wo_bayesian"] > adr["a2maml_wo_both"]
            lines.append(f"- {SCENARIO_TITLES[s]}: full A2MAML beats each ablation: {verdict(full)}; "
                         f"w/o Bayesian fusion beats w/o both: {verdict(order)} (ADR "
                         + ", ".join(f"{TITLES[m]} {v * 100:.1f}" for m, v in adr.items()) + ")")
    return lines


def control_title(name: str) -> str:
    """How the checks name a sensor-blind control: ``blind`` (the method) or the metadata trees."""
    return {"blind": "blind", "metadata_fleet": "metadata trees (fleet)",
            "metadata_ego": "metadata trees (ego only)"}.get(name, name)


def _blind_claims(agg, p: float) -> list[str]:
    """A2MAML clearly above the strongest sensor-blind control (blind or the metadata trees)."""
    lines = []
    for s in SCENARIOS:  # a result counts only where the sensor-blind control is clearly below it
        control = strongest_control(agg, s, p)
        mine = agg.get(("a2maml", s, p), {}).get("auroc")
        if control and mine:
            name, ctrl = control
            above = [TITLES.get(m, m) for m in PAPER_TABLE1 if clearly_above_blind(agg, m, s, p)]
            lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: A2MAML's AUROC is clearly above the sensor-blind "
                         f"control's: {verdict(clearly_above_blind(agg, 'a2maml', s, p))} (A2MAML "
                         f"{mine[0]:.3f}±{mine[1]:.3f}, {control_title(name)} {ctrl[0]:.3f}±{ctrl[1]:.3f}; "
                         f"clearly above it: {', '.join(above) or 'no method'})")
    return lines


def _noise_claims(agg, p: float) -> list[str]:
    """ADR falls less with p for A2MAML than for V2X-ViT."""
    lines = []
    for s in SCENARIOS:
        drop = {}
        for m in ("a2maml", "v2x_vit"):
            lo, hi = mean_of(agg, (m, s, 0.3)), mean_of(agg, (m, s, 0.7))
            if lo is not None and hi is not None:
                drop[m] = lo - hi
        if len(drop) == 2:
            lines.append(f"- {SCENARIO_TITLES[s]}: ADR falls less from p = 0.3 to 0.7 for A2MAML than for V2X-ViT: "
                         f"{verdict(drop['a2maml'] < drop['v2x_vit'])} (drop A2MAML {drop['a2maml'] * 100:.1f}, "
                         f"V2X-ViT {drop['v2x_vit'] * 100:.1f} points)")
    return lines


def closed_loop_checks(agg, p: float = 0.3) -> list[str]:
    """The closed-loop claims: A2MAML has the lowest collision rate of the paper's methods; its success
    is at least 35 points above the single agent's (Coopernaut's gain over no V2V); and Table 2's
    in closed loop: full A2MAML collides less often than each of its ablations."""
    def verdict(ok):
        return "holds" if ok else "**does not hold**"

    lines = []
    for s in SCENARIOS:
        coll = {m: agg[(m, s, p)]["model_collision_rate"][0] for m in PAPER_TABLE1
                if (m, s, p) in agg and agg[(m, s, p)].get("model_collision_rate") is not None}
        if "a2maml" in coll and len(coll) > 1:
            low = min((m for m in coll if m != "a2maml"), key=coll.get)  # the best of the others: a tie is named
            tie = ", tied" if coll["a2maml"] == coll[low] else ""
            lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: A2MAML has the lowest collision rate of {len(coll)} "
                         f"methods: {verdict(coll['a2maml'] <= coll[low])} (A2MAML {coll['a2maml'] * 100:.1f} %, "
                         f"lowest of the others {TITLES.get(low, low)} {coll[low] * 100:.1f} %{tie})")
        succ = {m: agg[(m, s, p)]["model_success_rate"][0] for m in ("a2maml", "single_agent")
                if (m, s, p) in agg and agg[(m, s, p)].get("model_success_rate") is not None}
        if len(succ) == 2:
            gain = succ["a2maml"] - succ["single_agent"]
            lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: A2MAML's closed-loop success is at least 35 points above "
                         f"the single agent's: {verdict(gain >= 0.35)} ({succ['a2maml'] * 100:.1f} vs "
                         f"{succ['single_agent'] * 100:.1f} %)")
    for s in SCENARIOS:  # Table 2 in closed loop: every ablation must have driven, or the line is left out
        coll = {m: agg.get((m, s, p), {}).get("model_collision_rate") for m in TABLE2}
        if all(v is not None for v in coll.values()):
            worst_gap = min(coll[m][0] - coll["a2maml"][0] for m in TABLE2[1:])
            lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: full A2MAML collides less often than each ablation: "
                         f"{verdict(worst_gap > 0)} (collision % "
                         + ", ".join(f"{TITLES[m]} {v[0] * 100:.1f}" for m, v in coll.items()) + ")")
    return lines


def benchmark_checks(agg, p: float = 0.3) -> list[str]:
    """The validity checks of the benchmark itself, on mean test AUROC over seeds, each against the
    strongest sensor-blind control there is (trainers/report/aggregate.py ``strongest_control``: the
    ``blind`` method or the metadata trees on the fleet's inputs): that control at most 0.70; the
    single agent at least 0.05 above the control of the ego's own inputs (the metadata trees on the
    ego's inputs; the fleet's control where the runs lack it); some collaborative method at least 0.03
    above the single agent and at least 0.05 above the fleet's control; and, per collaborative method
    with a gain over the single agent, blacking out only the collaborators' sensors removes at least
    half of that gain (the gain comes from what collaborators sense)."""
    lines = []

    def verdict(ok):
        return "holds" if ok else "**does not hold**"

    def auroc(m, s, key="auroc"):
        st = agg.get((m, s, p), {}).get(key)
        return None if not st else st[0]

    collab = [m for m in PAPER_TABLE1 if m != "single_agent"]
    for s in SCENARIOS:
        control, single = strongest_control(agg, s, p), auroc("single_agent", s)
        if control is None or single is None:
            continue
        name, value = control[0], control[1][0]
        meta, ego = metadata_control(agg, s, p), metadata_control(agg, s, p, "ego")
        blind = agg.get(("blind", s, p), {}).get("auroc")
        ego_name, ego_value = ("metadata_ego", ego[0]) if ego else (name, value)
        best = max((m for m in collab if auroc(m, s) is not None), key=lambda m: auroc(m, s), default=None)
        if meta is None:  # the blind method alone
            parts = [f"blind {value:.3f} <= 0.70: {verdict(value <= 0.70)}"]
        else:
            both = (f"blind {blind[0]:.3f}, " if blind else "") + f"metadata trees (fleet) {meta[0]:.3f}"
            parts = [f"strongest sensor-blind control ({control_title(name)}) {value:.3f} <= 0.70: "
                     f"{verdict(value <= 0.70)} ({both})"]
        ok = single >= ego_value + 0.05
        parts.append(f"single agent {single:.3f} >= {control_title(ego_name)} + 0.05: {verdict(ok)}"
                     + ("" if ok else " (its sensors add less than 0.05 AUROC to what a sensor-blind model "
                                      "of those inputs scores)"))
        if best is not None:
            parts.append(f"best collaborative ({TITLES.get(best, best)}) {auroc(best, s):.3f} >= single + 0.03: "
                         f"{verdict(auroc(best, s) >= single + 0.03)}")
            if meta is not None:  # the fleet's metadata floor, as the ego's one for the single agent
                ok = auroc(best, s) >= value + 0.05
                parts.append(f"best collaborative {auroc(best, s):.3f} >= {control_title(name)} + 0.05: {verdict(ok)}"
                             + ("" if ok else " (collaboration's result is within 0.05 AUROC of what the fleet's "
                                              "non-sensor inputs alone give)"))
        for m in collab:
            mine, ego_only = auroc(m, s), auroc(m, s, "sensors_ego_auroc")
            if mine is not None and ego_only is not None and mine > single:
                parts.append(f"{TITLES.get(m, m)}'s gain over the single agent ({mine - single:+.3f}) is at least "
                             f"half removed without the collaborators' sensors ({ego_only:.3f}): "
                             f"{verdict(mine - ego_only >= (mine - single) / 2)}")
        lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: " + "; ".join(parts))
    return lines

