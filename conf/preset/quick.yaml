# @package _global_
# CPU scale (default): small camera and encoders, 96 training trails seen 4 times
# (more trails and fewer epochs generalise better than the reverse at the same cost);
# about 1 min per run on one core (docs/benchmarks.md).
data:
  train_trails: 96
  test_trails: 96  # issue 11: brake frames come from few trails; 96 halves the variance of test AUROC
  val_trails: 32  # choices between variants are made here, never on test (docs/method.md)
trainer:
  class_balance: true  # brake frames weighted n_no_brake/n_brake: without it every method learns
                       # "never brake" on red light at this scale (docs/method.md)
  epochs: 4
  eval_every: 4   # evaluation does not change training; the last epoch is always evaluated
