"""A filmstrip of one test trail per scenario: every method's ego driving it.

    python -m trainers.filmstrip <sweep dir> [--out DIR] [--seed 0] [--p 0.3]

For each scenario of the sweep, the trained runs of one seed and corruption probability drive the
same test trail in closed loop (``a2maml.closed_loop.drive``, each under its run's sensor corruption
and brake threshold), beside the reference policies ``expert`` and ``never_brake``. The trail is
the first test trail that is dangerous and solvable: the expert finishes it and ``never_brake``
collides. Each panel is the top-down world (north up, metres) at one moment: roads, buildings,
the other vehicles and the hazard (red) where they are then; each policy's ego as a coloured
trajectory up to that moment (the paths drawn 0.5 m apart so that equal ones stay visible), a
filled marker while it brakes, a star where it first braked and
a cross where it collided. Every vehicle but the ego moves at constant speed whatever the ego
does, so one world serves every policy. ``trainers.report`` draws it for runs with checkpoints.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from trainers.report.filmstrip import filmstrip, sweep_filmstrips  # noqa: F401  (filmstrip: the figure of chosen runs)
from trainers.report.gather import gather


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep", type=Path, help="a multirun directory (or one run directory)")
    parser.add_argument("--out", type=Path, default=None, help="where the PNGs go (default: the sweep)")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--p", type=float, default=None)
    args = parser.parse_args(argv)
    if not args.sweep.is_dir():
        raise SystemExit(f"a2maml-filmstrip: {args.sweep} is not a directory")
    runs = gather(args.sweep)
    paths = sweep_filmstrips(runs, args.out or args.sweep, args.seed, args.p)
    kept = [r for r in runs if (Path(r["_dir"]) / "checkpoints" / "last.pt").is_file()]
    if not paths and kept:
        raise SystemExit(f"a2maml-filmstrip: no run with --seed {args.seed} --p {args.p} under {args.sweep}; runs that "
                         f"kept checkpoints/last.pt have seeds {sorted({int(r['seed']) for r in kept})} and p "
                         f"{sorted({float(r['p']) for r in kept})}")
    if not paths:
        raise SystemExit(f"a2maml-filmstrip: no run under {args.sweep} kept its checkpoints/last.pt")
    for path in paths:
        print(path)


if __name__ == "__main__":
    main()
