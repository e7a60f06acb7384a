"""Aggregation over seeds: mean and std per (method, scenario, p), and paired comparisons by seed."""
from __future__ import annotations

import math
import statistics
from collections import defaultdict
from pathlib import Path

from a2maml.identity import RunKey, grouped_p
from trainers.report.paper import BUDGET_KEY, CONTROL_METRICS, DRIVE_KEYS, DRIVE_RULE, MATCHED_METRICS, \
    METADATA_METRICS, ONSET_METRICS, POSE_ERROR_KEY, RHO_METRICS, SCENARIOS


def has_runs(agg, method: str, p: float) -> bool:
    """Whether the method has runs at probability p in any scenario."""
    return any((method, s, p) in agg for s in SCENARIOS)


def aggregate(runs: list[dict]) -> dict:
    groups = defaultdict(list)
    for r in runs:
        groups[RunKey.of(r).group].append(r)
    budget_keys = sorted({k for r in runs for k in r if BUDGET_KEY.fullmatch(k) or POSE_ERROR_KEY.fullmatch(k)})
    out = {}
    for key, rs in groups.items():
        stats = {"n": len(rs), "seeds": sorted(r["seed"] for r in rs)}
        for metric in ("adr", "eir", "ece", "package_size_kib", "auroc", "f1", "accept_rate_clean",
                       "accept_rate_corrupted", "wall_seconds", "adr_ego_sees", "adr_only_collaborators_see",
                       "adr_nobody_sees", "share_only_collaborators_see", "val_adr", "val_auroc", *CONTROL_METRICS,
                       *METADATA_METRICS, *RHO_METRICS, *DRIVE_KEYS, *ONSET_METRICS, *MATCHED_METRICS, *budget_keys):
            vals = [float(r[metric]) for r in rs if metric in r and not math.isnan(float(r[metric]))]
            stats[metric] = (statistics.mean(vals), statistics.stdev(vals) if len(vals) > 1 else 0.0) if vals else None
        out[key] = stats
    for (m, s, p), stats in out.items():  # seed-by-seed against the single agent (same seeds, same init)
        if m != "single_agent" and ("single_agent", s, p) in out:
            mine = {r["seed"]: r["adr"] for r in groups[(m, s, p)]}
            ref = {r["seed"]: r["adr"] for r in groups[("single_agent", s, p)]}
            # a seed whose ADR is undefined (no brake frame on its split: NaN) is no win and no loss
            both = sorted(k for k in set(mine) & set(ref) if not (math.isnan(mine[k]) or math.isnan(ref[k])))
            if both:
                stats["paired_wins_over_single"] = (sum(mine[k] > ref[k] for k in both), len(both))
    return out


def run_variant(run: dict, root: Path) -> str:
    """The part of a run's directory below its ``seed<k>`` level: the overrides Hydra put in the path
    beyond method, scenario, p and seed ("" for a run of the group's plain config)."""
    parts = Path(run["_dir"]).resolve().relative_to(Path(root).resolve()).parts if "_dir" in run else ()
    seed_level = [i for i, part in enumerate(parts) if part == f"seed{run.get('seed')}"]
    return "/".join(parts[seed_level[-1] + 1:]) if seed_level else ""


def mixed_groups(runs: list[dict], root: Path) -> list[str]:
    """One line per (method, scenario, p) whose runs come from different configs (other overrides
    in their paths, or two runs of one seed): the tables average them together, so say so."""
    groups = defaultdict(list)
    for r in runs:
        groups[RunKey.of(r).group].append(r)
    lines = []
    for (m, s, p), rs in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0]))):
        variants = sorted({run_variant(r, root) or "(no other override)" for r in rs})
        seeds = [r["seed"] for r in rs]
        if len(variants) > 1 or len(seeds) != len(set(seeds)):
            lines.append(f"- {m}, {s}, p = {p}: {len(rs)} runs of {len(variants)} configs ({'; '.join(variants)}) "
                         "are averaged together; report each config's directory on its own")
    return lines


def mean_of(agg, key, metric="adr"):
    st = agg.get(key)
    return st[metric][0] if st and st.get(metric) else None


def metadata_control(agg, scenario: str, p: float, variant: str = "fleet"):
    """(mean, 0.0) test AUROC of the metadata control ``variant`` on the scenario's dataset, or None.

    One value per dataset (a2maml/data/metadata_control.py), the same in every run on it: read
    from any method's runs at p, else at any other p (corruption does not reach it); the largest
    where runs on several datasets disagree."""
    key = f"metadata_{variant}_auroc"
    for same_p in (True, False):
        values = [st[key][0] for (m, s, q), st in agg.items() if s == scenario and (q == p) == same_p
                  and st.get(key) is not None]
        if values:
            return max(values), 0.0
    return None


def strongest_control(agg, scenario: str, p: float) -> tuple[str, tuple] | None:
    """(name, (mean, std)) of the stronger sensor-blind control of the fleet's inputs: the ``blind``
    method's test AUROC or the metadata control's (a tie goes to blind); None where neither exists."""
    found = [(name, st) for name, st in (("blind", agg.get(("blind", scenario, p), {}).get("auroc")),
                                         ("metadata_fleet", metadata_control(agg, scenario, p))) if st]
    return max(found, key=lambda item: item[1][0]) if found else None


def clearly_above_blind(agg, method: str, scenario: str, p: float) -> bool:
    """Mean AUROC above the strongest sensor-blind control's (the blind method or the metadata
    control) by more than the two seed stds together (one seed: any margin)."""
    mine, control = agg.get((method, scenario, p), {}).get("auroc"), strongest_control(agg, scenario, p)
    return bool(mine and control) and mine[0] - control[1][0] > mine[1] + control[1][1]


def paired_wins(runs: list[dict], method: str, ref: str, scenario: str, p: float, metric: str) -> tuple[int, int]:
    """(seeds where ``method``'s metric beats ``ref``'s, seeds both have), same seed = same init and data."""
    def by_seed(m):
        return {int(r["seed"]): float(r[metric]) for r in runs if r["method"] == m and r["scenario"] == scenario
                and grouped_p(r["p"]) == p and metric in r and not math.isnan(float(r[metric]))}

    mine, theirs = by_seed(method), by_seed(ref)
    both = sorted(set(mine) & set(theirs))
    return sum(mine[k] > theirs[k] for k in both), len(both)


def drive_rules(runs: list[dict], p: float) -> str:
    """Which brake rules (``eval.drive_threshold``) the model rows of one p drove with, e.g.
    "val_rate (12 runs)"; the model rows of a table should not mix rules unnoticed."""
    counts: dict[str, int] = {}
    for r in runs:
        if DRIVE_RULE in r and grouped_p(r["p"]) == p:
            counts[r[DRIVE_RULE]] = counts.get(r[DRIVE_RULE], 0) + 1
    return ", ".join(f"`{rule}` ({n} run{'s' if n > 1 else ''})" for rule, n in sorted(counts.items()))
