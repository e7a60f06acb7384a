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
from pathlib import Path

from trainers.report.document import report

__all__ = ["main", "report"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--no-qualitative", action="store_true")
    args = parser.parse_args(argv)
    if not args.root.is_dir():
        raise SystemExit(f"a2maml-report: {args.root} is not a directory")
    print(report(args.root, args.out, qualitative=not args.no_qualitative))
