# @package _global_
# Closed loop (docs/closed_loop.md): before epochs 1, 2 and 3 of the quick preset's 4 the model
# drives 64 new trails and the expert labels what it visits (a2maml/closed_loop/dagger.py), and after
# training the model drives the test trails (drive.json). Chosen on 48 validation trails:
# mean closed-loop success of A2MAML and the single agent over the three scenarios 0.48,
# against 0.41 for 2 rounds of 48 trails and 0.33 without; open-loop AUROC unchanged. About 2-3x
# the wall time of a run (docs/benchmarks.md), so the main job trains open loop (loop=open).
# Set by the table1 / table2 / noise_sweep experiments; for one run: a2maml-train loop=dagger
trainer:
  dagger_rounds: 3
  dagger_trails: 64
eval:
  drive: true
