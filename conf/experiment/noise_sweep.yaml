# @package _global_
# Paper Figure 4: A2MAML and V2X-ViT x p in {0.3, 0.5, 0.7} x 3 scenarios x 4 seeds,
# corruption during both training and testing.
#   python -m trainers.train +experiment=noise_sweep [hydra/launcher=joblib trainer.num_threads=1]
defaults:
  # DAgger rounds while training and the closed loop after it (drive.json): the report's closed-loop table
  - override /loop: dagger

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: a2maml,v2x_vit
      corruption.p: 0.3,0.5,0.7
      scenario: overtaking,left_turn,red_light
      seed: 0,1,2,3
