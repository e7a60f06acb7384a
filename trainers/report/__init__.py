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

``a2maml-report --headline docs/results [--readme README.md]`` prints the README's headline table
from the published folders (or rewrites the README's copy of it): trainers/report/headline.py.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from trainers.report import headline
from trainers.report.document import report

__all__ = ["main", "report"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--no-qualitative", action="store_true")
    parser.add_argument("--headline", action="store_true",
                        help="root is a results folder (docs/results): print the README's headline table")
    parser.add_argument("--readme", type=Path, default=None, help="with --headline: rewrite this README's table")
    args = parser.parse_args(argv)
    if not args.root.is_dir():
        raise SystemExit(f"a2maml-report: {args.root} is not a directory")
    if args.headline:
        return _headline(args.root, args.readme)
    if args.readme is not None:
        raise SystemExit("a2maml-report: --readme goes with --headline")
    print(report(args.root, args.out, qualitative=not args.no_qualitative))


def _headline(results: Path, readme: Path | None) -> None:
    table = headline.headline_table(results)
    if not table:
        raise SystemExit(f"a2maml-report: no runs under {results}/{{{','.join(headline.FOLDERS)}}}/runs")
    if readme is None:
        print("\n".join(table))
        return
    try:
        readme.write_text(headline.embed(readme.read_text(), table))
    except (OSError, ValueError) as err:
        raise SystemExit(f"a2maml-report: cannot update {readme}: {err}") from None
    print(f"{readme}: headline table rewritten ({len(table) - 2} rows)")
