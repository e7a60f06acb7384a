#!/usr/bin/env bash
# Mutation testing of the core with mutmut 3: every mutant of the modules listed in
# pyproject.toml's [tool.mutmut] runs the fast tests that reach the mutated function.
#   pip install -e ".[test,mutation]" && bash benchmarks/mutation.sh [max children, default 2] [mutant names]
# e.g. one module: bash benchmarks/mutation.sh 1 "a2maml.models.equations*"
# Slow (hours on 2 cores) and not in CI; the score and the survivors go to docs/testing.md.
set -euo pipefail
cd "$(dirname "$0")/.."
children=${1:-2}
names=("${@:2}")
# one OpenMP thread: mutmut forks a child per mutant from a process that has imported torch, and a
# child forked while torch's thread pool exists can hang (a "timed out" mutant once sat asleep at 0 % CPU)
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
start=$(date +%s)
mutmut run --max-children "$children" ${names[@]+"${names[@]}"} || true   # exits non-zero when mutants survive
echo "mutmut run: $(( $(date +%s) - start )) s"
mutmut results > mutmut-results.txt || true
python - <<'PY'
import re
from collections import Counter
text = open("mutmut-results.txt").read()
status = Counter(m.group(1) for m in re.finditer(r": (\w[\w ]*)$", text, re.M))
killed, survived = status.get("killed", 0), status.get("survived", 0)
print(dict(status))
print(f"score: {killed} killed of {killed + survived} (killed + survived) = {killed / max(killed + survived, 1):.1%}")
PY
