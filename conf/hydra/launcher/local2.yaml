# Two local workers (joblib), for 2-core machines: pair with trainer.num_threads=1.
defaults:
  - joblib

n_jobs: 2
