# @package _global_
# Paper Table 2: A2MAML and its three ablations x 3 scenarios x 4 seeds at p = 0.3.
#   python -m trainers.train +experiment=table2 [hydra/launcher=joblib trainer.num_threads=1]
defaults:
  # DAgger rounds while training and the closed loop after it (drive.json): the report's closed-loop table
  - override /loop: dagger

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: a2maml,a2maml_wo_selection,a2maml_wo_bayesian,a2maml_wo_both
      scenario: overtaking,left_turn,red_light
      seed: 0,1,2,3
corruption:
  p: 0.3
