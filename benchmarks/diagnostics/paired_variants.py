"""Paired differences of a method's variants against its default, seed by seed, over finished runs.

    python benchmarks/diagnostics/paired_variants.py --base <runs>/a2maml \
        --variant augment=<runs>/augment --variant beta0.5=<runs>/beta0.5 [--p 0.3] [--seeds 0 1 2 3] \
        [--keys val_auroc heldout_test_mcdrop_rho_auroc_lidar ...]

Each root holds ``<scenario>/p<p>/seed<s>/`` run directories (metrics.json, and controls.json for
the keys an evaluation added afterwards; a controls.json of another fingerprint is ignored). Prints,
per key and scenario, the default's mean and each variant's mean paired difference with the number
of seeds on which the variant is ahead; a key only the variant has (an evaluation the default
lacks, such as MC dropout's ``mcdrop_*``) shows the variant's own mean, marked ``(own)``. The
report cannot split these rows itself: every variant is the same method under another override.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path

SCENARIOS = ("overtaking", "left_turn", "red_light")
KEYS = ("val_auroc", "heldout_val_auroc", "heldout_val_rho_auroc_rgb", "heldout_val_rho_auroc_lidar",
        "heldout_val_accept_rate_corrupted", "heldout_val_accept_rate_clean", "auroc", "rho_auroc_rgb",
        "rho_auroc_lidar", "heldout_test_auroc", "heldout_test_rho_auroc_rgb", "heldout_test_rho_auroc_lidar",
        "message_replay_auroc")


def load(run_dir: Path) -> dict:
    """The numbers of a run: metrics.json, with controls.json's keys where its fingerprint is the run's."""
    metrics_file = run_dir / "metrics.json"
    if not metrics_file.is_file():
        return {}
    out = json.loads(metrics_file.read_text())
    controls = run_dir / "controls.json"
    if controls.is_file():
        extra = json.loads(controls.read_text())
        if extra.get("fingerprint") == out.get("fingerprint"):
            out = {**extra, **out}
    return {k: float(v) for k, v in out.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
            and math.isfinite(float(v))}


def table(base: Path, variants: dict[str, Path], p: str, seeds: list[int], keys=KEYS) -> list[str]:
    head = ["key", *(f"{sc}: default, {', '.join(variants)}" for sc in SCENARIOS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key in keys:
        cells = [key]
        for sc in SCENARIOS:
            ref = [load(base / sc / f"p{p}" / f"seed{s}") for s in seeds]
            have = [r[key] for r in ref if key in r]
            cell = [f"{statistics.mean(have):.3f}" if have else "–"]
            for root in variants.values():
                runs = [load(root / sc / f"p{p}" / f"seed{s}") for s in seeds]
                diffs = [r[key] - b[key] for r, b in zip(runs, ref) if key in r and key in b]
                own = [r[key] for r in runs if key in r]
                cell.append(f"{statistics.mean(diffs):+.3f} ({sum(d > 0 for d in diffs)}/{len(diffs)})" if diffs else
                            f"{statistics.mean(own):.3f} (own)" if own and not have else "–")
            cells.append(", ".join(cell))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", type=Path, required=True, help="the default's runs: <scenario>/p<p>/seed<s>/")
    parser.add_argument("--variant", action="append", default=[], required=True, help="name=<runs root>")
    parser.add_argument("--p", default="0.3")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--keys", nargs="+", default=list(KEYS), help="the rows (default: the accuracy and token keys)")
    args = parser.parse_args()
    variants = {}
    for v in args.variant:
        name, sep, root = v.partition("=")
        if not sep or not Path(root).is_dir():
            parser.error(f"--variant {v!r}: give name=<an existing runs root>")
        variants[name] = Path(root)
    if not args.base.is_dir():
        parser.error(f"--base {args.base} is not a directory")
    print("\n".join(table(args.base, variants, args.p, args.seeds, args.keys)))


if __name__ == "__main__":
    main()
