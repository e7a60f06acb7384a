"""The Table-2 comparison of this folder's README, paired by the seeds the ablations have.

    python docs/results/hazard_map_presets/tables.py
"""
import glob, json, os, statistics as st
from collections import defaultdict
from pathlib import Path

D = Path(__file__).resolve().parent / "runs"
runs = defaultdict(dict)
for f in glob.glob(f'{D}/**/metrics.json', recursive=True):
    d = json.load(open(f)); c = f.replace('metrics.json', 'controls.json')
    if os.path.isfile(c):
        cc = json.load(open(c))
        if cc.get('fingerprint') == d.get('fingerprint'):
            d = {**{k: v for k, v in cc.items() if k.startswith(('matched_', 'sensors_'))}, **d}
    runs[(d['scenario'], d['method'])][d['seed']] = d
meths = ['a2maml', 'a2maml_wo_selection', 'a2maml_wo_bayesian', 'a2maml_wo_both', 'single_agent', 'blind']
seeds = sorted({s for m in ('a2maml_wo_both',) for sc in ('left_turn',) for s in runs[(sc, m)]})
print('seeds', seeds)
keys = ['val_auroc', 'auroc', 'sensors_ego_auroc', 'matched_adr', 'adr', 'package_size_kib', 'accept_rate_clean', 'accept_rate_corrupted']
print('| scenario | method | ' + ' | '.join(keys) + ' |'); print('|---|---|' + '---|' * len(keys))
for sc in ('left_turn', 'overtaking', 'red_light'):
    for m in meths:
        r = runs[(sc, m)]; ss = [s for s in seeds if s in r]
        def mean(k):
            v = [r[s][k] for s in ss if r[s].get(k) is not None]
            return f'{st.mean(v):.3f}' if len(v) == len(ss) and v else '-'
        print(f'| {sc} | {m} | ' + ' | '.join(mean(k) for k in keys) + ' |')
print()
for sc in ('left_turn', 'overtaking', 'red_light'):
    a = runs[(sc, 'a2maml')]
    for m in meths[1:4]:
        r = runs[(sc, m)]; ss = [s for s in seeds if s in r]
        for k in ('val_auroc', 'auroc'):
            g = [a[s][k] - r[s][k] for s in ss]
            print(f'- {sc}: A2MAML - {m}, {k}: {st.mean(g):+.3f} (A2MAML above on {sum(x > 0 for x in g)} of {len(g)})')
