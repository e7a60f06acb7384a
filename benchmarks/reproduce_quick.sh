#!/usr/bin/env bash
# The whole quick reproduction (Table 1, Table 2, Figure 4) and its wall time per preset.
#   bash benchmarks/reproduce_quick.sh [sweep dir, default multirun/quick] [report dir, default <sweep dir>] [override ...]
# Overrides after the two directories go to every launch, e.g. a tiny form:
#   bash benchmarks/reproduce_quick.sh /tmp/sw /tmp/sw data.train_trails=3 data.test_trails=2 trainer.epochs=1
# Two joblib workers with one torch thread each (a 2-core machine); runs that two presets
# share are trained once (skip_done). Prints "<preset> new-or-reused runs, seconds" lines.
set -euo pipefail
cd "$(dirname "$0")/.."
sweep=${1:-multirun/quick}
out=${2:-$sweep}
shift $(( $# < 2 ? $# : 2 ))
extra=("$@")
total=0
mkdir -p "$sweep"
# each scenario's dataset first, two at a time: no sweep worker then waits on another's generation lock
start=$(date +%s)
for sc in overtaking left_turn red_light; do
  python -m trainers.generate scenario=$sc data.progress=false ${extra[@]+"${extra[@]}"} > /dev/null &
  if (( $(jobs -rp | wc -l) >= 2 )); then wait -n; fi
done
while (( $(jobs -rp | wc -l) > 0 )); do wait -n; done  # a failed generation stops the script (set -e)
took=$(( $(date +%s) - start ))
total=$(( total + took ))
echo "datasets: ${took} s" | tee -a "$sweep/timing.txt"
for e in table1 table2 noise_sweep; do
  start=$(date +%s)
  python -m trainers.train +experiment=$e hydra/launcher=local2 trainer.num_threads=1 \
    trainer.progress=false data.progress=false skip_done=true hydra.sweep.dir="$sweep" ${extra[@]+"${extra[@]}"}
  took=$(( $(date +%s) - start ))
  total=$(( total + took ))
  echo "$e: ${took} s" | tee -a "$sweep/timing.txt"
done
echo "all three presets: ${total} s" | tee -a "$sweep/timing.txt"
python -m trainers.report "$sweep" --out "$out"
