# @package _global_
# CPU scale (default): small camera and encoders, 384 training trails of which every 4th
# frame is stored (3,840 frames, seen 4 times): consecutive 10 Hz frames are near copies, and
# with 96 trails x 40 frames no model learns to use its sensors
# (single agent 0.626 AUROC with and without them, overtaking seed 0;
# 384 x 10: 0.656 with, 0.585 without). About 1 min per run on one core (docs/benchmarks.md).
data:
  train_trails: 384
  test_trails: 192  # brake frames come from few trails: more test trails, steadier test AUROC
  val_trails: 64  # choices between variants are made here, never on test (docs/method.md)
scenario:
  sim:
    record_every: 4
trainer:
  class_balance: true  # brake frames weighted n_no_brake/n_brake: without it every method learns
                       # "never brake" on red light at this scale (docs/method.md)
  epochs: 4
  eval_every: 4   # evaluation does not change training; the last epoch is always evaluated
