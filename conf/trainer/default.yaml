# The common trainer of every method (paper Sec. 4.2): Adam, lr 1e-3, cosine annealing, batch 32.
# Every value is a2maml.config.TrainerConfig's default (the one place it is written).
defaults:
  - trainer_schema
  - _self_
