"""Gather a multirun's metrics into the paper's tables and figures: ``a2maml-report <dir> [--out DIR]``.

Reads every ``metrics.json`` under the directory, averages over seeds (mean and
std), and writes into ``--out`` (default: the directory itself):

* ``results.md``: Table 1 / Table 2 layouts with the paper's numbers beside
  ours, plus EIR, package size, ECE and selection diagnostics, the sensor-blind
  controls (AUROC / ADR with sensors=none, sensors=ego, shuffle_meta and the
  AUROC gain over the ``blind`` method; a run's ``controls.json`` fills in what
  its ``metrics.json`` lacks), and the list of runs that are missing or failed
  (expected grid from Hydra's ``multirun.yaml``);
* ``table1.tex``, ``table2.tex``;
* ``fig_noise.png``: ADR against p per scenario, with error bars (Figure 4), and the closed-loop
  collision rate under it once the runs drove; the single agent dashed where it has two p or more;
* ``fig_selection.png``: a qualitative example like Figure 3 from an A2MAML run.
* ``fig_filmstrip_<scenario>.png``: every method driving one test trail (runs with checkpoints).

A hand-written ``NOTES.md`` in the output directory (why a claim holds or not)
is copied into ``results.md`` under the computed claims.
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import re
import statistics
from collections import defaultdict
from pathlib import Path

from a2maml.data.controls import CONTROL_PREFIX
from a2maml.metrics import MATCHED_PREFIX, read_metrics
from a2maml.models.stages import BUDGET_RANKS
from a2maml.sim.scenarios import SCENARIOS as SCENARIO_CLASSES
from trainers.drive import POLICIES as DRIVE_POLICIES, REFERENCES as DRIVE_REFERENCES  # refs: one row per scenario

SCENARIOS = list(SCENARIO_CLASSES)  # the tables' column order: the registry's
SCENARIO_TITLES = {name: cls.title for name, cls in SCENARIO_CLASSES.items()}
TABLE1 = ["single_agent", "v2vnet", "who2com", "when2com", "v2x_vit", "a2maml", "blind"]
# Controls, not competitors: in the tables, never in the paper's claims (which compare the paper's methods).
CONTROL_METHODS = ("blind",)
PAPER_TABLE1 = [m for m in TABLE1 if m not in CONTROL_METHODS]
# The sensor-blind controls' metrics (a2maml/data/controls.py): <prefix>_<metric>
CONTROL_METRICS = [f"{prefix}_{metric}" for prefix in CONTROL_PREFIX.values() for metric in ("auroc", "adr")]
TABLE2 = ["a2maml", "a2maml_wo_selection", "a2maml_wo_bayesian", "a2maml_wo_both"]
# Diagnostics that read ground truth (a2maml.methods.ORACLE_METHODS): shown as upper bounds, never ranked
ORACLES = ["a2maml_oracle"]
# the uncertainty token's separation of corrupted from clean collaborator sensors (a2maml/metrics.py)
RHO_METRICS = ["rho_auroc_rgb", "rho_auroc_rgb_gaussian_noise", "rho_auroc_rgb_motion_blur", "rho_auroc_rgb_blackout",
               "rho_auroc_lidar", "rho_auroc_lidar_ray_drop", "rho_auroc_lidar_blackout"]
DRIVE_RULE = "drive_threshold_rule"  # a run's eval.drive_threshold, from its drive.json
# Closed loop (trainers/drive.py, docs/closed_loop.md): drive.json's <policy>_<metric>
DRIVE_METRICS = ("collision_rate", "success_rate", "goal_rate", "progress", "false_brake_rate", "brake_margin")
DRIVE_KEYS = [f"{pol}_{m}" for pol in DRIVE_POLICIES for m in DRIVE_METRICS]
ONSET_METRICS = ["adr_onset", "trail_detect", "detect_lead"]
# ADR again at the validation-matched brake rate (trainers/trainer.py evaluate_matched): equal brake
# rates for every method, so the column compares detection, not where the head's 0.5 sits
MATCHED_METRICS = [f"{MATCHED_PREFIX}_adr", f"{MATCHED_PREFIX}_adr_onset"]
# eval.budgets (trainers/trainer.py evaluate_budgets): budget<K>_<rank>_<metric>
BUDGET_KEY = re.compile(rf"budget(\d+)_({'|'.join(BUDGET_RANKS)})_(auroc|adr|package_size_kib)")
# eval.pose_errors (trainers/trainer.py evaluate_pose_errors): pose_error<sigma>_<metric>
POSE_ERROR_KEY = re.compile(r"pose_error([0-9.e+-]+)_(auroc|adr|accept_rate_message_fault)")
# Coopernaut (Cui et al., CVPR 2022, project page), CARLA closed loop, success / collision %:
# their world, not ours: a reference for the size of a collaboration gain, never a comparison
COOPERNAUT = {"Coopernaut's no-V2V": {"overtaking": (45, 36), "left_turn": (40, 56), "red_light": (47, 51)},
              "Coopernaut's voxel-GNN V2VNet": {"overtaking": (70, 16), "left_turn": (54, 33), "red_light": (64, 35)},
              "Coopernaut": {"overtaking": (91, 4.5), "left_turn": (81, 18), "red_light": (81, 18)}}
TITLES = {"single_agent": "Single-Agent", "v2vnet": "V2VNet", "who2com": "Who2com", "when2com": "When2com",
          "v2x_vit": "V2X-ViT", "a2maml": "A2MAML", "a2maml_wo_selection": "w/o Active selection",
          "a2maml_wo_bayesian": "w/o Bayesian fusion", "a2maml_wo_both": "w/o both", "blind": "Sensor-blind",
          "a2maml_oracle": "Oracle selection (diagnostic: reads the corruption flags)"}

# The paper's numbers (%, mean over 4 seeds), Tables 1 and 2: (ADR, EIR) per scenario, and PS (KB).
PAPER = {
    "single_agent": {"overtaking": (64.4, 67.2), "left_turn": (40.1, 57.4), "red_light": (39.5, 58.8), "ps": None},
    "v2vnet": {"overtaking": (66.8, 69.1), "left_turn": (42.5, 58.2), "red_light": (41.2, 61.5), "ps": 4.0},
    "who2com": {"overtaking": (67.2, 70.5), "left_turn": (44.3, 62.1), "red_light": (42.8, 63.2), "ps": 2.5},
    "when2com": {"overtaking": (68.1, 71.2), "left_turn": (45.0, 63.5), "red_light": (43.5, 64.8), "ps": 2.2},
    "v2x_vit": {"overtaking": (69.5, 72.8), "left_turn": (47.1, 64.8), "red_light": (44.1, 66.1), "ps": 4.2},
    "a2maml": {"overtaking": (81.4, 78.2), "left_turn": (58.8, 72.4), "red_light": (57.2, 74.1), "ps": 2.0},
    "a2maml_wo_selection": {"overtaking": (78.8, 75.1), "left_turn": (56.1, 70.2), "red_light": (54.8, 71.9)},
    "a2maml_wo_bayesian": {"overtaking": (72.5, 71.0), "left_turn": (49.4, 65.5), "red_light": (48.1, 67.2)},
    "a2maml_wo_both": {"overtaking": (65.8, 67.5), "left_turn": (41.5, 59.4), "red_light": (40.2, 60.8)},
}


def gather(root: Path) -> list[dict]:
    """Every run's metrics.json; control keys it lacks come from the run's controls.json (written by
    ``python -m trainers.evaluate`` for runs trained before the controls) when its fingerprint matches."""
    runs = []
    for path in sorted(root.rglob("metrics.json")):
        try:
            m = read_metrics(path.read_text())
        except json.JSONDecodeError:
            continue
        extra = path.with_name("controls.json")
        if extra.is_file():
            try:
                controls = read_metrics(extra.read_text())
            except json.JSONDecodeError:
                controls = {}
            if controls.get("fingerprint") == m.get("fingerprint"):
                # what trainers.evaluate adds: the controls, budgets, localisation errors and the
                # metrics at the validation-matched brake rate
                prefixes = tuple(f"{p}_" for p in CONTROL_PREFIX.values()) + ("budget", "pose_error",
                                                                                 f"{MATCHED_PREFIX}_")
                m.update({k: v for k, v in controls.items() if k.startswith(prefixes) and k not in m})
        m.update(drive_metrics(path.parent, m.get("fingerprint")))
        m["_dir"] = str(path.parent)
        runs.append(m)
    return runs


def drive_metrics(run_dir: Path, fingerprint: str | None) -> dict:
    """The closed-loop rows of a run's drive.json (trainers/drive.py): the model's only when the
    model that drove is the run's (same fingerprint), the model-free references always."""
    path = run_dir / "drive.json"
    if not path.is_file():
        return {}
    try:
        drive = json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}
    keep = [k for k in DRIVE_KEYS if k in drive and isinstance(drive[k], (int, float))]
    if drive.get("fingerprint") != fingerprint:
        return {k: float(drive[k]) for k in keep if not k.startswith("model_")}
    out = {k: float(drive[k]) for k in keep}
    if isinstance(drive.get("model_threshold_rule"), str):  # the brake rule the model drove with
        out[DRIVE_RULE] = drive["model_threshold_rule"]
    return out


def drive_rules(runs: list[dict], p: float) -> str:
    """Which brake rules (``eval.drive_threshold``) the model rows of one p drove with, e.g.
    "val_rate (12 runs)"; the model rows of a table should not mix rules unnoticed."""
    counts: dict[str, int] = {}
    for r in runs:
        if DRIVE_RULE in r and round(float(r["p"]), 3) == p:
            counts[r[DRIVE_RULE]] = counts.get(r[DRIVE_RULE], 0) + 1
    return ", ".join(f"`{rule}` ({n} run{'s' if n > 1 else ''})" for rule, n in sorted(counts.items()))


def _sweeper_params(hydra_cfg) -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(hydra_cfg.sweeper.params) if hydra_cfg.sweeper.get("params") else {}


def _launch_grid(hydra_cfg, job_cfg) -> list[dict]:
    """The combinations of one Hydra launch: its sweeper params and comma overrides over the job config."""
    params = _sweeper_params(hydra_cfg)
    for override in hydra_cfg.overrides.task:
        key, _, value = override.partition("=")
        key = key.lstrip("+")
        # a comma list sweeps; a single value that names a sweeper axis narrows it (seed=0 on
        # +experiment=table1 runs one seed, not four: no phantom missing runs)
        if ("," in value or key in params) and not key.startswith("hydra"):
            params[key] = value
    base = {"method": job_cfg.method.name, "scenario": job_cfg.scenario.name, "corruption.p": job_cfg.corruption.p,
            "seed": job_cfg.seed}
    axes = {k: [v.strip() for v in str(vals).split(",")] for k, vals in params.items()}
    keys = list(axes)
    grid = []
    for combo in itertools.product(*(axes[k] for k in keys)):
        point = {**base, **dict(zip(keys, combo))}
        grid.append({"method": str(point["method"]), "scenario": str(point["scenario"]),
                     "p": float(point["corruption.p"]), "seed": int(point["seed"])})
    return grid


def expected_grid(root: Path) -> list[dict] | None:
    """The union of the sweeps' combinations (None when no launch left a record).

    Hydra keeps one ``multirun.yaml`` per sweep directory, so when several
    presets share a directory (table1, table2 and noise_sweep with
    ``skip_done=true``) only the last launch is there; every job's
    ``.hydra/hydra.yaml`` keeps its own launch's sweeper params, so those are
    read too.
    """
    from omegaconf import OmegaConf

    sources = [(cfg.hydra, cfg) for cfg in map(OmegaConf.load, sorted(root.rglob("multirun.yaml")))]
    seen_launches = set()
    for hydra_file in sorted(root.rglob(".hydra/hydra.yaml")):
        hydra_cfg = OmegaConf.load(hydra_file).hydra
        job_file = hydra_file.with_name("config.yaml")
        if not job_file.is_file():
            continue
        job_cfg = OmegaConf.load(job_file)
        params = _sweeper_params(hydra_cfg)
        fixed = {k: str(OmegaConf.select(job_cfg, k)) for k in ("method.name", "scenario.name", "corruption.p", "seed")
                 if k.split(".")[0] not in params and k not in params}
        launch = (json.dumps(params, sort_keys=True), json.dumps(fixed, sort_keys=True))
        if launch not in seen_launches:  # one grid per launch, not per job
            seen_launches.add(launch)
            sources.append((hydra_cfg, job_cfg))
    if not sources:
        return None
    grid = [point for hydra_cfg, job_cfg in sources for point in _launch_grid(hydra_cfg, job_cfg)]
    unique = {tuple(sorted(g.items())): g for g in grid}
    return list(unique.values())


def has_runs(agg, method: str, p: float) -> bool:
    """Whether the method has runs at probability p in any scenario."""
    return any((method, s, p) in agg for s in SCENARIOS)


def aggregate(runs: list[dict]) -> dict:
    groups = defaultdict(list)
    for r in runs:
        groups[(r["method"], r["scenario"], round(float(r["p"]), 3))].append(r)
    budget_keys = sorted({k for r in runs for k in r if BUDGET_KEY.fullmatch(k) or POSE_ERROR_KEY.fullmatch(k)})
    out = {}
    for key, rs in groups.items():
        stats = {"n": len(rs), "seeds": sorted(r["seed"] for r in rs)}
        for metric in ("adr", "eir", "ece", "package_size_kib", "auroc", "f1", "accept_rate_clean",
                       "accept_rate_corrupted", "wall_seconds", "adr_ego_sees", "adr_only_collaborators_see",
                       "adr_nobody_sees", "share_only_collaborators_see", "val_adr", "val_auroc", *CONTROL_METRICS,
                       *RHO_METRICS, *DRIVE_KEYS, *ONSET_METRICS, *MATCHED_METRICS, *budget_keys):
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


def _pm(stat, scale=100.0, digits=1, n=2):
    """mean±std; a single-seed group shows its value alone (no spread was measured)."""
    if stat is None:
        return "n/a"
    if n < 2:
        return f"{stat[0] * scale:.{digits}f}"
    return f"{stat[0] * scale:.{digits}f}±{stat[1] * scale:.{digits}f}"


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
            cells += ([_pm(st["adr"], n=st["n"]), _pm(st["eir"], n=st["n"]), _pm(st["ece"], 1.0, 3, n=st["n"])]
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
            cells += ([_pm(st["adr"], n=st["n"]).replace("±", "$\\pm$"), _pm(st["eir"], n=st["n"]).replace("±", "$\\pm$")]
                      if st else ["--", "--"])
        ps = [agg[(m, s, p)]["package_size_kib"][0] for s in SCENARIOS if (m, s, p) in agg and agg[(m, s, p)]["package_size_kib"]]
        rows.append(f"{TITLES.get(m, m)} & {statistics.mean(ps):.2f} & " + " & ".join(cells) + r" \\" if ps else
                    f"{TITLES.get(m, m)} & -- & " + " & ".join(cells) + r" \\")
    return "\n".join([
        r"\begin{table*}[t]\centering", f"\\caption{{{caption}}}", r"\begin{tabular}{lccccccc}\toprule",
        r"Approach & PS (KiB) & \multicolumn{2}{c}{Overtaking} & \multicolumn{2}{c}{Left Turn} & \multicolumn{2}{c}{Red Light Violation} \\",
        r"& & ADR$\uparrow$ & EIR$\uparrow$ & ADR$\uparrow$ & EIR$\uparrow$ & ADR$\uparrow$ & EIR$\uparrow$ \\ \midrule",
        *rows, r"\bottomrule\end{tabular}\end{table*}", ""])


NOISE_ROWS = (("adr", "ADR (%)"), ("model_collision_rate", "closed-loop collision (%)"))


def noise_figure(agg, path: Path, methods=("a2maml", "v2x_vit"), reference="single_agent") -> list[str]:
    """Figure 4: per scenario, each metric of ``NOISE_ROWS`` that the runs have (ADR; the closed-loop
    collision rate once they drove) against p, mean +- std over seeds, with the single agent dashed
    as the reference where it was run at two p or more. Returns the metrics drawn ([] = no figure:
    fewer than two p)."""
    ps = sorted({k[2] for k in agg if k[0] in methods})
    if len(ps) < 2:
        return []
    drawn = [(m, label) for m, label in NOISE_ROWS
             if any(agg.get((k, s, p), {}).get(m) for k in methods for s in SCENARIOS for p in ps)]
    if not drawn:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(drawn), 3, figsize=(12, 3.4 * len(drawn)), squeeze=False)
    lines = [*methods, reference]
    for (metric, label), row in zip(drawn, axes):
        for ax, s in zip(row, SCENARIOS):
            for m in lines:
                pts = [(p, agg[(m, s, p)][metric]) for p in ps if agg.get((m, s, p), {}).get(metric)]
                if len(pts) < (2 if m == reference else 1):
                    continue
                style = dict(linestyle="--", color="0.5") if m == reference else {}
                ax.errorbar([p for p, _ in pts], [a[0] * 100 for _, a in pts], yerr=[a[1] * 100 for _, a in pts],
                            marker="o", capsize=3, label=TITLES.get(m, m), **style)
            ax.set_title(SCENARIO_TITLES[s])
            ax.set_xlabel("corruption probability p")
            ax.set_ylabel(label)
            ax.set_xticks(ps)
            ax.grid(alpha=0.3)
        row[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [m for m, _ in drawn]


def _mean(agg, key, metric="adr"):
    st = agg.get(key)
    return st[metric][0] if st and st.get(metric) else None


def visibility_table(agg) -> list[str]:
    rows = [(k, st) for k, st in sorted(agg.items()) if st.get("adr_only_collaborators_see")]
    if not rows:
        return []
    out = ["| method | scenario | p | ADR ego sees | ADR only collaborators see | ADR nobody sees | share only collaborators |",
           "|---|---|---|---|---|---|---|"]
    for (m, s, p), st in rows:
        n = st["n"]
        out.append(f"| {m} | {s} | {p} | {_pm(st['adr_ego_sees'], n=n)} | {_pm(st['adr_only_collaborators_see'], n=n)} | "
                   f"{_pm(st['adr_nobody_sees'], n=n)} | {_pm(st['share_only_collaborators_see'], n=n)} |")
    return out


def clearly_above_blind(agg, method: str, scenario: str, p: float) -> bool:
    """Mean AUROC above the blind method's by more than the two seed stds together (one seed: any margin)."""
    mine, blind = (agg.get((m, scenario, p), {}).get("auroc") for m in (method, "blind"))
    return bool(mine and blind) and mine[0] - blind[0] > mine[1] + blind[1]


def _cell(stat, scale, digits, n):
    """_pm, with "–" where the runs lack the metric (runs from before the controls)."""
    return "–" if stat is None else _pm(stat, scale, digits, n)


def controls_table(agg, methods, p) -> list[str]:
    """Per method and scenario: AUROC / ADR with sensors, under each control, and the AUROC gain over blind."""
    rows = [(m, s) for m in methods for s in SCENARIOS if (m, s, p) in agg]
    if not rows:
        return []
    titles = {"sensors_none": "none", "sensors_ego": "ego", "shuffle_meta": "shuffle meta"}
    prefixes = list(CONTROL_PREFIX.values())
    out = ["| method | scenario | seeds | AUROC | ADR | " + " | ".join(
               f"{titles.get(pre, pre)} AUROC | {titles.get(pre, pre)} ADR" for pre in prefixes) + " | AUROC − blind |",
           "|---|---|---|" + "---|" * (3 + 2 * len(prefixes))]
    for m, s in rows:
        st = agg[(m, s, p)]
        n = st["n"]
        cells = [_cell(st["auroc"], 1.0, 3, n), _cell(st["adr"], 100.0, 1, n)]
        for pre in prefixes:
            cells += [_cell(st.get(f"{pre}_auroc"), 1.0, 3, n), _cell(st.get(f"{pre}_adr"), 100.0, 1, n)]
        blind = agg.get(("blind", s, p), {}).get("auroc")
        if m == "blind":
            gain = "(reference)"
        elif blind and st["auroc"]:
            gain = f"{st['auroc'][0] - blind[0]:+.3f}" + (" *" if clearly_above_blind(agg, m, s, p) else "")
        else:
            gain = "–"
        out.append(f"| {TITLES.get(m, m)} | {SCENARIO_TITLES[s]} | {n} | " + " | ".join(cells) + f" | {gain} |")
    return out


def uncertainty_table(agg) -> list[str]:
    """rho_auroc_* per method, scenario and p, for the runs that compute a token."""
    rows = [(k, st) for k, st in sorted(agg.items()) if st.get("rho_auroc_rgb") or st.get("rho_auroc_lidar")]
    if not rows:
        return []
    names = [m.removeprefix("rho_auroc_") for m in RHO_METRICS]
    out = ["| method | scenario | p | seeds | " + " | ".join(names) + " |", "|---|---|---|---|" + "---|" * len(names)]
    for (m, s, p), st in rows:
        out.append(f"| {m} | {s} | {p} | {st['n']} | " + " | ".join(_pm(st[k], 1, 3, st["n"]) if st[k] else "–"
                                                              for k in RHO_METRICS) + " |")
    return out


def paired_wins(runs: list[dict], method: str, ref: str, scenario: str, p: float, metric: str) -> tuple[int, int]:
    """(seeds where ``method``'s metric beats ``ref``'s, seeds both have), same seed = same init and data."""
    def by_seed(m):
        return {int(r["seed"]): float(r[metric]) for r in runs if r["method"] == m and r["scenario"] == scenario
                and round(float(r["p"]), 3) == p and metric in r and not math.isnan(float(r[metric]))}

    mine, theirs = by_seed(method), by_seed(ref)
    both = sorted(set(mine) & set(theirs))
    return sum(mine[k] > theirs[k] for k in both), len(both)


def uncertainty_checks(runs: list[dict], agg, method: str = "a2maml", p: float = 0.3) -> list[str]:
    """Issue 15's checks: does rho see broken sensors, does the policy act on it, does the gain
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
    """The paper's claims (issue 5's must-shows), each computed from these runs: holds / does not hold."""
    lines = []

    def verdict(ok):
        return "holds" if ok else "**does not hold**"

    p = 0.3
    collab = [m for m in PAPER_TABLE1 if m != "single_agent"]
    # ADR at the paper's 0.5 threshold, and at the threshold where each model brakes on validation as
    # often as the expert (matched_adr: a gain there is not a shifted threshold; runs from before
    # session 23 lack it and give no line)
    adr_kinds = (("adr", "ADR"), ("matched_adr", "ADR at the validation-matched brake rate"))
    for metric, how in adr_kinds:
        for s in SCENARIOS:
            adr = {m: _mean(agg, (m, s, p), metric) for m in PAPER_TABLE1 if _mean(agg, (m, s, p), metric) is not None}
            if "a2maml" in adr and len(adr) > 1:
                best = max(adr, key=adr.get)
                lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: A2MAML has the highest mean {how} of {len(adr)} "
                             f"methods: {verdict(best == 'a2maml')} (A2MAML {adr['a2maml'] * 100:.1f}, best "
                             f"{TITLES.get(best, best)} {adr[best] * 100:.1f})")
    for metric, how in adr_kinds:
        for s in SCENARIOS:  # issue 3: the same model with every collaborator masked out
            a2, single = _mean(agg, ("a2maml", s, p), metric), _mean(agg, ("single_agent", s, p), metric)
            if a2 is not None and single is not None:
                wins = agg[("a2maml", s, p)].get("paired_wins_over_single") if metric == "adr" else None
                paired = f"; higher on {wins[0]} of {wins[1]} paired seeds" if wins else ""
                lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: A2MAML beats the single-agent reference on mean "
                             f"{how}: {verdict(a2 > single)} ({a2 * 100:.1f} vs {single * 100:.1f}{paired})")
    ps = {}
    have = [m for m in collab if any(_mean(agg, (m, s, p)) is not None for s in SCENARIOS)]
    common = [s for s in SCENARIOS if all(_mean(agg, (m, s, p), "package_size_kib") is not None for m in have)]
    for m in have if common else []:  # the same scenarios for every method, or the mean is biased
        ps[m] = statistics.mean(_mean(agg, (m, s, p), "package_size_kib") for s in common)
    if "a2maml" in ps and len(ps) > 1:
        low = min(ps, key=ps.get)
        lines.append(f"- Lowest package size among the collaborative methods: {verdict(low == 'a2maml')} "
                     f"(A2MAML {ps['a2maml']:.3f} KiB, lowest {TITLES.get(low, low)} {ps[low]:.3f} KiB)")
    for s in SCENARIOS:
        adr = {m: _mean(agg, (m, s, p)) for m in TABLE2}
        if all(v is not None for v in adr.values()):
            full = adr["a2maml"] > max(adr[m] for m in TABLE2[1:])
            order = adr["a2maml_wo_bayesian"] > adr["a2maml_wo_both"]
            lines.append(f"- {SCENARIO_TITLES[s]}: full A2MAML beats each ablation: {verdict(full)}; "
                         f"w/o Bayesian fusion beats w/o both: {verdict(order)} (ADR "
                         + ", ".join(f"{TITLES[m]} {v * 100:.1f}" for m, v in adr.items()) + ")")
    for s in SCENARIOS:  # issue 11: a result counts only where the sensor-blind control is clearly below it
        blind = agg.get(("blind", s, p), {}).get("auroc")
        mine = agg.get(("a2maml", s, p), {}).get("auroc")
        if blind and mine:
            above = [TITLES.get(m, m) for m in PAPER_TABLE1 if clearly_above_blind(agg, m, s, p)]
            lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: A2MAML's AUROC is clearly above the sensor-blind "
                         f"control's: {verdict(clearly_above_blind(agg, 'a2maml', s, p))} (A2MAML "
                         f"{mine[0]:.3f}±{mine[1]:.3f}, blind {blind[0]:.3f}±{blind[1]:.3f}; clearly above it: "
                         f"{', '.join(above) or 'no method'})")
    for s in SCENARIOS:
        drop = {}
        for m in ("a2maml", "v2x_vit"):
            lo, hi = _mean(agg, (m, s, 0.3)), _mean(agg, (m, s, 0.7))
            if lo is not None and hi is not None:
                drop[m] = lo - hi
        if len(drop) == 2:
            lines.append(f"- {SCENARIO_TITLES[s]}: ADR falls less from p = 0.3 to 0.7 for A2MAML than for V2X-ViT: "
                         f"{verdict(drop['a2maml'] < drop['v2x_vit'])} (drop A2MAML {drop['a2maml'] * 100:.1f}, "
                         f"V2X-ViT {drop['v2x_vit'] * 100:.1f} points)")
    return lines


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
            out += [_pm(st.get(f"{pol}_collision_rate"), 100, 0, n), _pm(st.get(f"{pol}_success_rate"), 100, 0, n),
                    _pm(st.get(f"{pol}_progress"), 1, 2, n)]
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


def closed_loop_checks(agg, p: float = 0.3) -> list[str]:
    """Issue 16's claims: A2MAML has the lowest collision rate of the paper's methods; its success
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


def budget_table(agg, runs, methods, p) -> list[str]:
    """Issue 15: test AUROC with at most K collaborators per modality and frame, by ranking, beside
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
            cells = [_pm(st.get(f"budget{k}_{r}_auroc"), 1, 3, n) for r in BUDGET_RANKS]
            lines.append(f"| {TITLES.get(m, m)} | {SCENARIO_TITLES[s]} | {n} | {_pm(st['auroc'], 1, 3, n)} | "
                         + " | ".join(cells) + f" | {_pm(st['package_size_kib'], 1, 2, n)} | "
                         f"{_pm(st.get(f'budget{k}_rho_package_size_kib'), 1, 2, n)} |")
        for m in methods:
            pairs = [(r[f"budget{k}_rho_auroc"], r[f"budget{k}_random_auroc"]) for r in runs
                     if r["method"] == m and round(float(r["p"]), 3) == p and f"budget{k}_rho_auroc" in r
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
        cells = [_pm(st.get(f"pose_error{x:g}_auroc"), 1, 3, n) for x in sigmas]
        lines.append(f"| {TITLES.get(m, m)} | {SCENARIO_TITLES[sc]} | {n} | {_pm(st['auroc'], 1, 3, n)} | "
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
        lines.append(f"| {TITLES.get(m, m)} | {SCENARIO_TITLES[s]} | {n} | {_pm(st['adr'], 100, 1, n)} | "
                     f"{_pm(st['adr_onset'], 100, 1, n)} | {_pm(st['trail_detect'], 100, 1, n)} | "
                     f"{_pm(st['detect_lead'], 1, 1, n)} | {_pm(st.get('matched_adr'), 100, 1, n)} | "
                     f"{_pm(st.get('matched_adr_onset'), 100, 1, n)} |")
    return lines


def benchmark_checks(agg, p: float = 0.3) -> list[str]:
    """Issue 11's validity checks of the benchmark itself, on mean test AUROC over seeds: the
    sensor-blind control at most 0.70; the single agent at least 0.05 above it; some
    collaborative method at least 0.03 above the single agent; and, per collaborative
    method with a gain over the single agent, blacking out only the collaborators' sensors
    removes at least half of that gain (the gain comes from what collaborators sense)."""
    lines = []

    def verdict(ok):
        return "holds" if ok else "**does not hold**"

    def auroc(m, s, key="auroc"):
        st = agg.get((m, s, p), {}).get(key)
        return None if not st else st[0]

    collab = [m for m in PAPER_TABLE1 if m != "single_agent"]
    for s in SCENARIOS:
        blind, single = auroc("blind", s), auroc("single_agent", s)
        if blind is None or single is None:
            continue
        best = max((m for m in collab if auroc(m, s) is not None), key=lambda m: auroc(m, s), default=None)
        parts = [f"blind {blind:.3f} <= 0.70: {verdict(blind <= 0.70)}",
                 f"single agent {single:.3f} >= blind + 0.05: {verdict(single >= blind + 0.05)}"]
        if best is not None:
            parts.append(f"best collaborative ({TITLES.get(best, best)}) {auroc(best, s):.3f} >= single + 0.03: "
                         f"{verdict(auroc(best, s) >= single + 0.03)}")
        for m in collab:
            mine, ego_only = auroc(m, s), auroc(m, s, "sensors_ego_auroc")
            if mine is not None and ego_only is not None and mine > single:
                parts.append(f"{TITLES.get(m, m)}'s gain over the single agent ({mine - single:+.3f}) is at least "
                             f"half removed without the collaborators' sensors ({ego_only:.3f}): "
                             f"{verdict(mine - ego_only >= (mine - single) / 2)}")
        lines.append(f"- {SCENARIO_TITLES[s]}, p = {p}: " + "; ".join(parts))
    return lines


def _grid_key(point: dict) -> tuple:
    return (str(point["method"]), str(point["scenario"]), round(float(point["p"]), 3), int(point["seed"]))


def unfinished_jobs(root: Path) -> dict:
    """The run directories under ``root`` whose job started (``job.json``, trainers/cluster.py) but
    wrote no ``metrics.json``, keyed like the expected grid; the newest record wins."""
    jobs = {}
    for path in sorted(root.rglob("job.json"), key=lambda p: p.stat().st_mtime):
        if (path.parent / "metrics.json").is_file():
            continue
        try:
            job = json.loads(path.read_text())
            jobs[_grid_key(job)] = {**job, "_dir": str(path.parent)}
        except (ValueError, KeyError, TypeError):  # a torn or foreign job.json: not a record of ours
            continue
    return jobs


def describe_job(job: dict | None) -> str:
    """One line on why a run of the grid has no metrics: never started, failed (with its error
    and logs), or started and never finished (killed: time limit, memory, pre-emption)."""
    if job is None:
        return "never started (no run directory with a job.json)"
    logs = [job.get("log")] + [job.get("scheduler_log", {}).get(k) for k in ("stdout", "stderr")]
    where = "; log: " + ", ".join(f"`{p}`" for p in logs if p)
    if job.get("status") == "failed":
        return f"**failed** ({job.get('error', 'unknown error')}){where}"
    if job.get("status") == "done":
        return f"finished, but its metrics.json is gone (deleted or moved from `{job.get('_dir')}`)"
    slurm = f", SLURM job {job['slurm_job_id']}" if job.get("slurm_job_id") else ""
    return (f"**unfinished**: started {job.get('started', '?')} on {job.get('host', '?')}{slurm} and wrote no "
            f"metrics.json (killed, timed out or still running; `skip_done=true` reruns it){where}")


def report(root: Path, out: Path | None = None, qualitative: bool = True) -> Path:
    """results.md (and the LaTeX tables) of the sweep under ``root``, written to ``out`` (default: root)."""
    out = out or root
    out.mkdir(parents=True, exist_ok=True)
    runs = gather(root)
    agg = aggregate(runs)
    lines = [*_header_sections(root, out, runs, agg), *_per_p_sections(agg, runs), *_diagnostic_sections(agg),
             *_figure_sections(out, runs, agg, qualitative), *_missing_section(root, runs)]
    (out / "results.md").write_text("\n".join(lines))
    _write_latex_tables(out, agg)
    return out / "results.md"


def _header_sections(root: Path, out: Path, runs: list, agg: dict) -> list[str]:
    """Title, code commits, issue 11's and 15's checks, the paper's claims, the sweep's NOTES.md."""
    lines = [f"# Results from `{root}`", "",
             f"{len(runs)} finished runs; mean ± std over seeds (a value without ± comes from one seed); ADR, EIR in %; ECE in [0, 1]; "
             "PS = KiB received by the ego per in-range collaborator per frame (mean over scenarios). "
             "Rows in *italics* are the paper's numbers (AutoCastSim, 200 epochs, their hardware).", ""]
    commits = sorted({str(r.get("commit", "unknown")) for r in runs})
    lines += [f"Code: commit{'s' if len(commits) > 1 else ''} {', '.join(commits)}.", ""]
    validity = benchmark_checks(agg)
    if validity:
        lines += ["## Does the benchmark need the sensors? (issue 11's checks, mean test AUROC)", "", *validity, ""]
    claims = check_claims(agg)
    if claims:
        lines += ["## The paper's claims, checked on these runs", "", *claims, ""]
    spatial = uncertainty_checks(runs, agg)
    if spatial:
        lines += ["## Does the uncertainty measure sensor reliability, and does collaboration pay? (issue 15's "
                  "checks, test split)", "", *spatial, ""]
    notes = out / "NOTES.md"  # hand-written reading of the runs (why a claim does or does not hold)
    if notes.is_file():
        lines += ["## Notes by the people who ran this sweep (from NOTES.md)", "", notes.read_text().strip(), ""]
    return lines


def _per_p_sections(agg: dict, runs: list) -> list[str]:
    """For every corruption probability: Tables 1 and 2, AUROC, the sensor-blind controls, the
    closed loop, the bandwidth budget and the brake onset."""
    lines = []
    ps_all = sorted({k[2] for k in agg})
    for p in ps_all:
        t1 = method_table(agg, TABLE1, p)
        if t1:
            lines += [f"## Table 1 layout, p = {p}", "", t1, ""]
        t2 = method_table(agg, TABLE2, p)
        if t2 and any(m != "a2maml" and (m, s, p) in agg for m in TABLE2 for s in SCENARIOS):
            lines += [f"## Table 2 layout (ablations), p = {p}", "", t2, ""]
    for p in ps_all:
        rows = [m for m in TABLE1 + TABLE2[1:] + ORACLES if has_runs(agg, m, p)]
        if rows:
            lines += [f"## AUROC (threshold-free), p = {p}", "",
                      "ADR and EIR threshold the brake probability at 0.5, so a model that is a little more or "
                      "less confident moves them a lot; AUROC ranks frames without a threshold.", "",
                      "| method | " + " | ".join(SCENARIO_TITLES[sc] for sc in SCENARIOS) + " |",
                      "|---|" + "---|" * len(SCENARIOS)]
            for m in rows:
                cells = [_pm(agg[(m, sc, p)]["auroc"], 1.0, 3, agg[(m, sc, p)]["n"]) if (m, sc, p) in agg else "missing"
                         for sc in SCENARIOS]
                lines.append(f"| {TITLES.get(m, m)} | " + " | ".join(cells) + " |")
            lines.append("")
    shown = TABLE1 + TABLE2[1:] + ORACLES
    for p in ps_all:
        lines += _section(
            f"Sensor-blind controls, p = {p}",
            "The test metrics again with the sensors taken away at test time, on top of the same test "
            "corruption (a2maml/data/controls.py): *none* = every agent's RGB and LiDAR blacked out, "
            "*ego* = only the collaborators' sensors blacked out, *shuffle meta* = the collaborators' "
            "poses and speeds taken from other test frames. *AUROC − blind* = the method's mean AUROC "
            "minus the mean AUROC of the `blind` method (pose, speed and sensor flags only, no sensor "
            "data) in the same scenario; * = clearly above it (by more than the two seed stds together). "
            "A result says something about the sensors only where blind is clearly below it and "
            "*none* falls; – = the runs predate the controls (`python -m trainers.evaluate run=<dir>` "
            "adds them).", controls_table(agg, shown, p))
    for p in ps_all:
        loop = _section(
            f"Closed loop, p = {p} (eval.drive; docs/closed_loop.md)",
            "The run's model brakes the ego on held-out test trails of 100 frames, with the run's sensor "
            "corruption applied online; collision and success in % of trails (success = no collision "
            "and at least 80 % of the expert's distance), progress = distance / the expert's. The rows "
            "in italics need no model; Coopernaut's rows are its CARLA closed-loop figures "
            "(success / collision % from its project page), another world than ours: a reference for "
            "the size of a collaboration gain, not a comparison."
            + (f" Brake threshold (eval.drive_threshold): {drive_rules(runs, p)}." if drive_rules(runs, p) else ""),
            closed_loop_table(agg, shown, p))
        checks = closed_loop_checks(agg, p) if loop else []
        lines += loop + (["Claims, closed loop:", "", *checks, ""] if checks else [])
        lines += _section(
            f"Selection under a bandwidth budget, p = {p} (eval.budgets; issue 15)",
            "The same models evaluated with at most K collaborators per modality and frame reaching the "
            "fusion, chosen among those the selection accepted by: *policy* = the policy's accept "
            "probability, *rho* = lowest uncertainty token first, *random* = a fixed random order (the "
            "control), *oracle* = clean before corrupted by the ground-truth flags (a diagnostic that "
            "reads them). Every ranking spends the same bytes. Without a budget the fusion's "
            "inverse-variance weights already discount a broken source, so rejecting it buys little; "
            "under a binding budget the choice itself decides what the ego sees.", budget_table(agg, runs, shown, p))
        lines += _section(
            f"Localisation error at test time, p = {p} (eval.pose_errors; docs/corruption.md)",
            "The same models, test AUROC again with every linked collaborator's broadcast pose off by "
            "N(0, sigma) m in x and y and N(0, sigma) deg in yaw (the same draws for every method), "
            "sensors as usual. The single agent reads no collaborator: its row is the reference that "
            "a method falls to when what it takes from collaborators is worth nothing.", pose_error_table(agg, shown, p))
        lines += _section(
            f"Brake onset, open loop, p = {p}",
            "ADR onset = recall on the first 3 frames of every brake episode (before the ego's speed "
            "says it brakes); trail detect = share of braking trails where the model fires within 3 "
            "frames of the expert's first brake or earlier; detect lead = frames by which the "
            "model's first brake precedes the expert's (negative: later). Matched rate: the same ADRs at "
            "the threshold where the model brakes on the validation split as often as the expert "
            "(equal brake rates for every method; docs/closed_loop.md).", onset_table(agg, shown, p))
    return lines


def _section(title: str, text: str, rows: list[str]) -> list[str]:
    """A titled report section (its explanation, then its rows), or nothing when it has no rows."""
    return [f"## {title}", "", text, "", *rows, ""] if rows else []


def _diagnostic_sections(agg: dict) -> list[str]:
    """The validation split, the selection diagnostics, rho's AUROC and the hazard visibility."""
    lines = []
    val_rows = [(k, st) for k, st in sorted(agg.items()) if st["val_adr"] is not None]
    if val_rows:
        lines += ["## Validation split (where choices between variants are made; not a result)", "",
                  "The same metrics on held-out validation trails (`data.val_trails`), under their own "
                  "corruption draws. Compare variants here, report the tables above.", "",
                  "| method | scenario | p | seeds | val ADR | val AUROC |", "|---|---|---|---|---|---|"]
        lines += [f"| {m} | {s} | {p} | {st['n']} | {_pm(st['val_adr'], 100, 1, st['n'])} | "
                  f"{_pm(st['val_auroc'], 1, 3, st['n'])} |" for (m, s, p), st in val_rows] + [""]
    diag = ["| method | scenario | p | seeds | accept rate clean | accept rate corrupted | wall s/run |",
            "|---|---|---|---|---|---|---|"]
    for (m, s, p), st in sorted(agg.items()):
        n = st["n"]
        diag.append(f"| {m} | {s} | {p} | {n} | {_pm(st['accept_rate_clean'], 1, 3, n)} | "
                    f"{_pm(st['accept_rate_corrupted'], 1, 3, n)} | {_pm(st['wall_seconds'], 1, 0, n)} |")
    lines += ["## Selection diagnostics (ground-truth corruption flags; no model reads them)", "", *diag, ""]
    rho = uncertainty_table(agg)
    if rho:
        lines += ["## Does the uncertainty token see broken sensors? (issue 15)", "",
                  "AUROC of rho for telling corrupted from clean collaborator sensors on the test split, over every "
                  "corruption and per type (1 = every broken sensor has a higher token than every clean one, "
                  "0.5 = chance).", "", *rho, ""]
    vis = visibility_table(agg)
    if vis:
        lines += ["## Where collaboration can help (ground-truth hazard visibility; no model reads it)", "",
                  "ADR on the brake frames split by whose sensors hit the hazard actor: the ego's, only a linked "
                  "collaborator's, or nobody's. Only the middle group needs collaboration; a high single-agent ADR "
                  "there means the label is predictable from the ego's own state (its speed, the scene layout).", "",
                  *vis, ""]
    return lines


def _figure_sections(out: Path, runs: list, agg: dict, qualitative: bool) -> list[str]:
    """The noise figure and, with ``qualitative``, the selection and uncertainty figures of an A2MAML run."""
    lines = []
    drawn = noise_figure(agg, out / "fig_noise.png")
    if drawn:
        title = "ADR" + (" and closed-loop collisions" if "model_collision_rate" in drawn else "")
        lines += [f"## {title} against corruption probability", "", "![noise](fig_noise.png)", ""]
    if qualitative:
        a2 = [r for r in runs if r["method"] == "a2maml"]
        if a2:
            try:
                from trainers.qualitative import selection_figure

                selection_figure(Path(a2[0]["_dir"]), out / "fig_selection.png")
                lines += ["## Qualitative example of active selection", "", "![selection](fig_selection.png)", ""]
            except Exception as err:  # the tables matter more than the picture
                lines += [f"(qualitative figure failed: {err})", ""]
            try:
                from trainers.qualitative import uncertainty_figure

                if uncertainty_figure(Path(a2[0]["_dir"]), out / "fig_uncertainty.png"):
                    lines += ["## The uncertainty token and the u maps (issue 15)", "",
                              "Left: rho of clean and corrupted sensors by corruption type on the test split. Right: "
                              "for one test frame, the LiDAR u map of the ego, of a collaborator and after the "
                              "per-cell fusion, on the ego-centred grid (the ego at the triangle, forward up).", "",
                              "![uncertainty](fig_uncertainty.png)", ""]
            except Exception as err:
                lines += [f"(uncertainty figure failed: {err})", ""]
        try:  # closed loop, one test trail per scenario, from the runs that kept their checkpoints
            from trainers.filmstrip import sweep_filmstrips

            for path in sweep_filmstrips(runs, out):
                scenario = path.stem.removeprefix("fig_filmstrip_")
                lines += [f"## Closed loop on one test trail: {scenario} (trainers/filmstrip.py)", "",
                          "Each method's ego on the same dangerous test trail (the expert finishes it, never_brake "
                          "collides), one seed, under the run's own corruption and brake threshold.", "",
                          f"![filmstrip {scenario}]({path.name})", ""]
        except Exception as err:
            lines += [f"(filmstrip failed: {err})", ""]
    return lines


def _missing_section(root: Path, runs: list) -> list[str]:
    """The runs the sweep asked for (its multirun.yaml) that did not finish, with what is known of each."""
    grid = expected_grid(root)
    done = {(r["method"], r["scenario"], round(float(r["p"]), 3), int(r["seed"])) for r in runs}
    missing = [g for g in (grid or []) if (g["method"], g["scenario"], round(g["p"], 3), g["seed"]) not in done]
    lines = []
    if grid is None:
        lines += ["No multirun.yaml found: the expected grid is unknown, so missing runs cannot be listed.", ""]
    elif missing:
        jobs = unfinished_jobs(root)
        lines += [f"## Missing or failed runs ({len(missing)})", ""]
        lines += [f"- {g['method']} / {g['scenario']} / p={g['p']} / seed={g['seed']}: "
                  + describe_job(jobs.get(_grid_key(g))) for g in missing] + [""]
    else:
        lines += ["All runs of the sweep finished.", ""]
    return lines


def _write_latex_tables(out: Path, agg: dict) -> None:
    ps_all = sorted({k[2] for k in agg})
    for p in ps_all:
        suffix = "" if p == 0.3 else f"_p{p}"
        for name, methods, caption in (("table1", TABLE1, "Performance"), ("table2", TABLE2, "Ablations")):
            if sum(has_runs(agg, m, p) for m in methods) >= 2:  # a comparison, not one row
                (out / f"{name}{suffix}.tex").write_text(latex_table(agg, methods, p, f"{caption} (\\%) at p={p}"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--no-qualitative", action="store_true")
    args = parser.parse_args()
    if not args.root.is_dir():
        raise SystemExit(f"a2maml-report: {args.root} is not a directory")
    print(report(args.root, args.out, qualitative=not args.no_qualitative))


if __name__ == "__main__":
    main()
