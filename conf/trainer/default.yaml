# The common trainer of every method (paper Sec. 4.2): Adam, lr 1e-3, cosine annealing, batch 32.
defaults:
  - trainer_schema
  - _self_

epochs: 10           # paper: 200 (preset=paper)
batch_size: 32
lr: 1.0e-3
weight_decay: 0.0
eval_every: 1        # evaluate on the test split every N epochs (and always after the last)
grad_clip: 0.0       # 0 = off
device: auto         # auto | cpu | cuda | cuda:N
amp: false           # bf16 autocast on GPU
num_threads: 0       # 0 = torch default
progress: true       # tqdm bar with loss and metrics
compile: false
class_balance: false  # true: BCE weights brake frames by n_no_brake / n_brake of the train split (docs/method.md)
