"""The tables of this folder's README from its runs (and the p = 0.3 flags arm of ../hazard_map).

    python docs/results/selection_target_hazard_map/tables.py
"""
import glob, json, statistics as st
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCENARIOS = ("overtaking", "left_turn", "red_light")
ARMS = ("corrupted", "balanced", "feature_error", "wo_selection", "oracle")
runs = {}
for f in glob.glob(f"{HERE}/runs/**/metrics.json", recursive=True):
    d = json.load(open(f))
    leaf = Path(f).parent.name
    arm = {"a2maml_wo_selection": "wo_selection", "a2maml_oracle": "oracle"}.get(d["method"]) or (
        "balanced" if "/runs/bal/" in f else "feature_error" if "feature_error" in leaf else "corrupted")
    runs[(d["p"], d["scenario"], arm, d["seed"])] = d
for f in glob.glob(f"{HERE.parent}/hazard_map/runs/**/metrics.json", recursive=True):
    d = json.load(open(f))
    if "hazard_map_weight=1.0" in f and d["method"] == "a2maml":  # the default's A2MAML at p = 0.3
        controls = Path(f).with_name("controls.json")  # its matched metrics, evaluated after the run
        d = {**d, **json.load(open(controls))} if controls.is_file() else d
        runs[(d["p"], d["scenario"], "corrupted", d["seed"])] = d
KEYS = [("val_auroc", "val AUROC"), ("val_adr", "val ADR"), ("auroc", "test AUROC"),
        ("sensors_ego_auroc", "test, collaborators' sensors off"), ("matched_adr", "matched ADR"),
        ("accept_rate_lidar_clean", "LiDAR accept clean"), ("accept_rate_lidar_corrupted", "LiDAR accept corrupted"),
        ("accept_rate_rgb_clean", "RGB accept clean"), ("accept_rate_rgb_corrupted", "RGB accept corrupted"),
        ("package_size_kib", "KiB per link")]
for p in (0.3, 0.7):
    print(f"\n### p = {p}\n")
    print("| scenario | arm | seeds | " + " | ".join(t for _, t in KEYS) + " |")
    print("|---|---|---|" + "---|" * len(KEYS))
    for sc in SCENARIOS:
        for arm in ARMS:
            rs = [runs[k] for k in sorted(runs) if k[:3] == (p, sc, arm)]
            if not rs:
                continue
            cells = []
            for k, _ in KEYS:  # accept-all has no selection: it accepts everything
                v = st.mean(r.get(k, 1.0 if k.startswith("accept") else float("nan")) for r in rs)
                cells.append("n/a" if v != v else f"{v:.2f}" if k == "package_size_kib" else f"{v:.3f}")
            print(f"| {sc} | {arm} | {len(rs)} | " + " | ".join(cells) + " |")
    print()
    for a, b in (("feature_error", "corrupted"), ("feature_error", "wo_selection"), ("corrupted", "wo_selection"),
                 ("oracle", "wo_selection")):
        for k in ("val_auroc", "auroc"):
            for sc in SCENARIOS:
                seeds = [s for s in range(8) if (p, sc, a, s) in runs and (p, sc, b, s) in runs]
                if seeds:
                    dd = [runs[(p, sc, a, s)][k] - runs[(p, sc, b, s)][k] for s in seeds]
                    print(f"- p = {p}, {sc}, {a} - {b}, {k}: {st.mean(dd):+.3f}, above on {sum(x > 0 for x in dd)}/"
                          f"{len(dd)} (" + " ".join(f"{x:+.3f}" for x in dd) + ")")
