# @package _global_
# CPU scale (default): small camera and encoders; about 1.5 min per run on 2 cores.
trainer:
  epochs: 24
  eval_every: 6   # evaluation does not change training; the last epoch is always evaluated
