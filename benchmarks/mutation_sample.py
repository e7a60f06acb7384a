"""A mutation score of the whole core from a random sample of its mutants.

The full set (about 6,000 mutants of the modules in pyproject.toml's [tool.mutmut]) takes days on
2 cores; a uniform random sample of n mutants gives the score with a binomial confidence interval
(Wilson, 95 %), which is what "the score is 85 % or more" needs. Usage, from the repository root:

    pip install -e ".[test,mutation]"
    OMP_NUM_THREADS=1 mutmut run --max-children 2 "a2maml.hashing.x_hash32__mutmut_1"   # generates the mutants
    OMP_NUM_THREADS=1 python benchmarks/mutation_sample.py --n 80 --seed 0 [--children 2]

It runs the sampled mutants with mutmut (a fresh test map, the clean run, then the mutants; the
log goes to mutation-sample.log), then prints every status, the score over killed +
survived (timeouts and suspicious ones are listed apart) and each survivor's name for triage
(``mutmut show <name>``); survivors are then killed by a test or explained as equivalent in
docs/testing.md.
"""
from __future__ import annotations

import argparse
import math
import os
import random
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

EMOJI = {"🎉": "killed", "🫥": "no tests", "⏰": "timeout", "🤔": "suspicious", "🙁": "survived", "🔇": "skipped",
         "🧙": "caught by type check"}


def mutmut() -> str:
    """The mutmut of this interpreter's environment (it may not be on PATH), else PATH's."""
    here = Path(sys.executable).parent / "mutmut"
    return str(here) if here.is_file() else "mutmut"


def all_mutants() -> dict[str, str]:
    out = subprocess.run([mutmut(), "results", "--all", "true"], capture_output=True, text=True).stdout
    return {m.group(1): m.group(2).strip() for m in re.finditer(r"^\s*([\w.]+__mutmut_\d+): (.+)$", out, re.M)}


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=80)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--children", type=int, default=2)
    parser.add_argument("--dry-run", action="store_true", help="only print the sample")
    args = parser.parse_args()
    mutants = all_mutants()
    if not mutants:
        raise SystemExit("no mutants listed by `mutmut results --all true`: generate them first (see the docstring)")
    names = sorted(mutants)
    sample = sorted(random.Random(args.seed).sample(names, min(args.n, len(names))))
    modules = Counter(re.split(r"\.x[_ǁ]", n)[0] for n in sample)  # a2maml.models.stages.xǁClassǁmethod__mutmut_3
    print(f"{len(names)} mutants; sample of {len(sample)} (seed {args.seed}) by module: {dict(sorted(modules.items()))}")
    if args.dry_run:
        print("\n".join(sample))
        return
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    # a fresh test map: mutmut 3.10's incremental stats forgot every test after other commands
    # (print-time-estimates), and a mutant without tests is reported as "no tests"
    stats = Path("mutants") / "mutmut-stats.json"
    if stats.is_file():
        stats.unlink()
    run = subprocess.run([mutmut(), "run", "--max-children", str(args.children), *sample], env=env,
                         capture_output=True, text=True)
    Path("mutation-sample.log").write_text(run.stdout + run.stderr)
    # the run's own summary, "<emoji> <mutant name>" per mutant, is the record of this run
    printed = {m.group(2): EMOJI.get(m.group(1), m.group(1)) for m in
               re.finditer(r"^(\S+) ([\w.ǁ]+__mutmut_\d+)$", run.stdout.replace("\r", "\n"), re.M)}
    status = {**all_mutants(), **printed}
    got = {n: status.get(n, "?") for n in sample}
    counts = Counter(got.values())
    killed, survived = counts.get("killed", 0), counts.get("survived", 0)
    lo, hi = wilson(killed, killed + survived)
    print(f"statuses: {dict(counts)}")
    print(f"score: {killed} killed of {killed + survived} killed + survived = {killed / max(killed + survived, 1):.1%} "
          f"(95 % interval {lo:.1%} to {hi:.1%})")
    for n, st in sorted(got.items()):
        if st != "killed":
            print(f"  {st}: {n}")


if __name__ == "__main__":
    main()
