"""The tables of this folder's README: per method and corruption probability p, test AUROC and
closed-loop collision / success in %, mean over the seeds each cell has, per scenario.

    python docs/results/noise_sweep_closed_loop/tables.py
"""
import collections
import glob
import json
import statistics as st
from pathlib import Path

root = Path(__file__).resolve().parent / "runs"
SC = ("overtaking", "left_turn", "red_light")
NAMES = {"a2maml": "A2MAML", "v2x_vit": "V2X-ViT", "single_agent": "single agent", "blind": "sensor-blind"}
cells = collections.defaultdict(list)
for f in glob.glob(f"{root}/*/*/p*/seed*/metrics.json"):
    run = Path(f).parent
    m, s, p, seed = run.parts[-4], run.parts[-3], run.parts[-2], run.parts[-1]
    if not (run / "drive.json").exists():
        continue
    metrics, drive = json.load(open(f)), json.load(open(run / "drive.json"))
    cells[(m, float(p[1:]), s)].append((int(seed[4:]), metrics["auroc"], drive["model_collision_rate"],
                                        drive["model_success_rate"]))
ps = sorted({k[1] for k in cells})
head = "| method | p | " + " | ".join(s.replace("_", " ") for s in SC) + " |\n|---|---|---|---|---|"
for title, fmt in (("Test AUROC (per frame, on the recorded test split)", lambda r: f"{st.mean(x[1] for x in r):.3f}"),
                   ("Collision / success in % (48 test trails, closed loop)",
                    lambda r: f"{st.mean(x[2] for x in r)*100:.0f} / {st.mean(x[3] for x in r)*100:.0f}")):
    print(f"{title}:\n\n{head}")
    for m in NAMES:
        for p in ps:
            row = [cells.get((m, p, s), []) for s in SC]
            if not any(row):
                continue
            seeds = sorted({x[0] for r in row for x in r})
            out = [(fmt(r) + ("" if sorted(x[0] for x in r) == seeds else f" (seeds {','.join(str(x[0]) for x in sorted(r))})")) if r else "–" for r in row]
            label = f"{NAMES[m]} ({'seed' if len(seeds) == 1 else 'seeds'} {','.join(map(str, seeds))})"
            # blind reads no sensor, so the corruption cannot reach it: one row, any p
            print(f"| {label} | {'any' if m == 'blind' else f'{p:g}'} | " + " | ".join(out) + " |")
    print()
