# @package _global_
# CPU scale (default): small camera and encoders, few epochs; about a minute per run on 2 cores.
trainer:
  epochs: 24
