"""Held-out check of ``eval.drive_threshold=val_drive`` against ``val_rate`` (docs/closed_loop.md).

    python benchmarks/drive_threshold.py RUN_DIR [RUN_DIR ...] [--select-trails 24] [--check-trails 40]
                                         [--test-trails 48] [--factors 0.5 0.7 1.0] [--frames 100] [--out FILE.json]

For each trained run: every candidate threshold of ``val_drive`` (the model brakes f times as
often as the expert on the validation frames, f in ``--factors``; f = 1 is ``val_rate``) drives
the validation trails 0 .. select+check-1 (validation corruption stream) and the test trails. The
choice is made as ``val_drive`` makes it, under each ``eval.drive_select_objective``, on the first
``--select-trails`` validation trails (``a2maml.closed_loop.thresholds.best_factor``); the next ``--check-trails`` validation trails, which the choice
never saw, say whether it generalises, and the test rows are reported beside. Prints one markdown
row per run and writes every candidate's rows to ``--out``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from a2maml.data.generate import trail_seed  # noqa: E402
from a2maml.data.sources import load_data  # noqa: E402
from a2maml.sim import SimConfig  # noqa: E402
from a2maml.closed_loop.driver import drive, summarize  # noqa: E402
from a2maml.closed_loop.references import reference_logs  # noqa: E402
from a2maml.closed_loop.thresholds import SELECT_OBJECTIVES, best_factor, candidate_thresholds  # noqa: E402
from a2maml.config import typed  # noqa: E402
from a2maml.evaluation import TEST_STREAM, VAL_STREAM  # noqa: E402
from trainers.experiment import load_run  # noqa: E402

KEYS = ("success_rate", "collision_rate", "progress", "false_brake_rate")


def check_run(run_dir: Path, factors=None, select: int | None = None, check: int = 40, test: int | None = None,
              frames: int | None = None) -> dict:
    """Every candidate's rows on the selection, check and test trails; unset arguments take the run's
    ``eval`` settings (``drive_select_factors``, ``drive_select_trails``, ``drive_trails``, ``drive_frames``),
    so the selection rows are those ``select_threshold`` computes for the run."""
    run = load_run(run_dir, "last.pt", ())
    cfg, model, corruption = run.cfg, run.model, run.corruption
    factors = [float(f) for f in (cfg.eval.drive_select_factors if factors is None else factors)]
    if 1.0 not in factors:
        raise ValueError("the factors must include 1.0 (val_rate, the reference)")
    select = int(cfg.eval.drive_select_trails if select is None else select)
    test = int(cfg.eval.drive_trails if test is None else test)
    frames = int(cfg.eval.drive_frames if frames is None else frames)
    val = load_data(cfg.data, cfg.scenario).val
    cuts = dict(zip(factors, candidate_thresholds(model, val, corruption, factors)))
    sim_cfg = typed(cfg.scenario.sim, SimConfig)
    sim_cfg.episode_length = frames
    scenario, seed, cache = cfg.scenario.name, int(cfg.data.seed), cfg.data.get("cache_dir")
    val_seeds = [trail_seed(seed, "val", k) for k in range(select + check)]
    test_seeds = [trail_seed(seed, "test", k) for k in range(test)]
    val_expert = reference_logs(scenario, sim_cfg, val_seeds, "expert", cache)
    test_expert = reference_logs(scenario, sim_cfg, test_seeds, "expert", cache)
    rows = {}
    for f, cut in cuts.items():
        # the selection trails in one batch of their own, exactly as select_threshold drives them
        # (a batch of other size could move a probability near the threshold by float rounding)
        v = drive(scenario, sim_cfg, val_seeds[:select], "model", model, corruption, threshold=cut, stream=VAL_STREAM)
        c = drive(scenario, sim_cfg, val_seeds[select:], "model", model, corruption, threshold=cut, stream=VAL_STREAM,
                  first_trail=select)
        t = drive(scenario, sim_cfg, test_seeds, "model", model, corruption, threshold=cut, stream=TEST_STREAM)
        rows[f] = {"threshold": cut, "select": summarize(v, val_expert[:select]),
                   "check": summarize(c, val_expert[select:]), "test": summarize(t, test_expert)}
    chosen = {o: best_factor({f: r["select"] for f, r in rows.items()}, o) for o in SELECT_OBJECTIVES}
    return {"run": str(run_dir), "method": cfg.method.name, "scenario": scenario, "seed": int(cfg.seed),
            "chosen_factor": chosen, "rows": {f"{f:g}": r for f, r in rows.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--factors", nargs="+", type=float, help="default: the run's eval.drive_select_factors")
    ap.add_argument("--select-trails", type=int, help="default: the run's eval.drive_select_trails")
    ap.add_argument("--check-trails", type=int, default=40)
    ap.add_argument("--test-trails", type=int, help="default: the run's eval.drive_trails")
    ap.add_argument("--frames", type=int, help="default: the run's eval.drive_frames")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.factors is not None and 1.0 not in args.factors:
        ap.error("--factors must include 1.0 (val_rate, the reference)")
    results = []
    print("| run | objective | chosen f | check success val_rate -> val_drive | check collision | test success | test collision |")
    print("|---|---|---|---|---|---|---|")
    for run_dir in args.runs:
        r = check_run(run_dir, args.factors, args.select_trails, args.check_trails, args.test_trails, args.frames)
        results.append(r)
        base = r["rows"]["1"]
        for objective, factor in r["chosen_factor"].items():
            pick = r["rows"][f"{factor:g}"]
            print(f"| {r['method']} {r['scenario']} s{r['seed']} | {objective} | {factor:g} "
                  f"| {base['check']['success_rate']:.2f} -> {pick['check']['success_rate']:.2f} "
                  f"| {base['check']['collision_rate']:.2f} -> {pick['check']['collision_rate']:.2f} "
                  f"| {base['test']['success_rate']:.2f} -> {pick['test']['success_rate']:.2f} "
                  f"| {base['test']['collision_rate']:.2f} -> {pick['test']['collision_rate']:.2f} |", flush=True)
        if args.out:
            args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
