"""The tables of this folder's README: selection at p = 0.7 with and without Bayesian fusion.

    python docs/results/p07_selection_concat/tables.py

Pairs w/o Bayesian fusion (selection, then the agent slots concatenated and projected per cell)
with w/o both (every source concatenated) by seed, from runs/ (session 26); and, for context, the full A2MAML and accept-all
(w/o selection) at p = 0.7 from ../selection_target_hazard_map/runs (session 24, another VM).
"""
import glob, json, statistics as st
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
SOURCES = {"a2maml_wo_bayesian": HERE / "runs", "a2maml_wo_both": HERE / "runs",
           "a2maml": HERE.parent / "selection_target_hazard_map" / "runs" / "p07",
           "a2maml_wo_selection": HERE.parent / "selection_target_hazard_map" / "runs" / "p07fe"}
SCENARIOS = ("left_turn", "overtaking", "red_light")
KEYS = ("val_auroc", "auroc", "sensors_ego_auroc", "package_size_kib", "accept_rate_clean", "accept_rate_corrupted")

runs = defaultdict(dict)  # (scenario, method) -> seed -> metrics
for method, root in SOURCES.items():
    for f in glob.glob(f"{root}/{method}/*/p0.7/seed*/**/metrics.json", recursive=True):
        d = json.load(open(f))
        if d["method"] == method and d["seed"] in (0, 1):
            runs[(d["scenario"], method)][d["seed"]] = d

print("| scenario | method | seeds | " + " | ".join(KEYS) + " |")
print("|---|---|---|" + "---|" * len(KEYS))
for sc in SCENARIOS:
    for m in SOURCES:
        r = runs[(sc, m)]
        cells = [f"{st.mean(r[s][k] for s in r):.3f}" if r and all(k in r[s] for s in r) else "-" for k in KEYS]
        print(f"| {sc} | {m} | {len(r)} | " + " | ".join(cells) + " |")
print()
for a, b in (("a2maml_wo_bayesian", "a2maml_wo_both"), ("a2maml", "a2maml_wo_selection")):
    for sc in SCENARIOS:
        ra, rb = runs[(sc, a)], runs[(sc, b)]
        seeds = sorted(set(ra) & set(rb))
        for k in ("val_auroc", "auroc"):
            g = [ra[s][k] - rb[s][k] for s in seeds]
            if g:
                print(f"- {sc}: {a} - {b}, {k}: {st.mean(g):+.3f} per seed {', '.join(f'{x:+.3f}' for x in g)}")
