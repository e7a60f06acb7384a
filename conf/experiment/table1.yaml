# @package _global_
# Paper Table 1: six methods and the sensor-blind control (blind) x 3 scenarios x 4 seeds at p = 0.3
# (quick scale; add preset=paper). Every run also writes the sensor-blind controls (conf/eval/).
#   python -m trainers.train +experiment=table1 [hydra/launcher=joblib trainer.num_threads=1]
defaults:
  # DAgger rounds while training and the closed loop after it (drive.json): the report's closed-loop table
  - override /loop: dagger

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: single_agent,v2vnet,who2com,when2com,v2x_vit,a2maml,blind
      scenario: overtaking,left_turn,red_light
      seed: 0,1,2,3
corruption:
  p: 0.3
eval:
  # the test metrics again under a localisation error of the collaborators (docs/corruption.md
  # "Faults in the messages"): the report's "Localisation error at test time"; evaluation only
  pose_errors: [1, 4]
