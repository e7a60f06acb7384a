"""The closed-loop table of this folder's README: collision / success in %, mean over the seeds
each method has, per scenario, and the model-free reference rows (every value they take).

    python docs/results/closed_loop_hazard_map/tables.py
"""
import collections
import glob
import json
import statistics as st
from pathlib import Path

root = Path(__file__).resolve().parent / "runs"
SC = ("overtaking", "left_turn", "red_light")
NAMES = {"single_agent": "single agent", "a2maml": "A2MAML", "who2com": "Who2com", "when2com": "When2com",
         "v2vnet": "V2VNet", "v2x_vit": "V2X-ViT", "a2maml_wo_selection": "A2MAML w/o selection",
         "a2maml_wo_bayesian": "A2MAML w/o Bayesian fusion", "a2maml_wo_both": "A2MAML w/o both",
         "blind": "sensor-blind"}  # the table's row order
rows = collections.defaultdict(list)
refs = collections.defaultdict(list)
for f in glob.glob(f"{root}/*/*/p0.3/seed*/drive.json"):
    parts = f.split("/"); m, s, seed = parts[-5], parts[-4], parts[-2]
    d = json.load(open(f))
    rows[(m, s)].append((int(seed[4:]), d["model_collision_rate"], d["model_success_rate"]))
    for ref in ("expert", "never_brake", "always_brake"):
        refs[(ref, s)].append((d[f"{ref}_collision_rate"], d[f"{ref}_success_rate"]))
print("| policy | " + " | ".join(s.replace("_", " ") for s in SC) + " |")
print("|---|---|---|---|")
for ref in ("expert", "never_brake", "always_brake"):
    cells = []
    for s in SC:
        v = set((round(c * 100), round(x * 100)) for c, x in refs[(ref, s)])
        cells.append(" or ".join(f"{c} / {x}" for c, x in sorted(v)))
    print(f"| {ref.replace('_', ' ')} (no model) | " + " | ".join(cells) + " |")
for m in NAMES:
    if not any((m, s) in rows for s in SC):  # an ablation not driven yet
        continue
    cells = []
    for s in SC:
        r = rows.get((m, s), [])
        if not r:
            cells.append("–"); continue
        seeds = sorted(x[0] for x in r)
        cells.append(f"{st.mean(x[1] for x in r)*100:.0f} / {st.mean(x[2] for x in r)*100:.0f} (seeds {','.join(map(str, seeds))})")
    print(f"| {NAMES[m]} | " + " | ".join(cells) + " |")
