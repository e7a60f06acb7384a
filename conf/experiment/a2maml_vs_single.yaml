# @package _global_
# Collaboration check: A2MAML against the same model with every collaborator masked out,
# 3 scenarios x 4 seeds at p = 0.3.
#   python -m trainers.train +experiment=a2maml_vs_single [hydra/launcher=joblib trainer.num_threads=1]
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: a2maml,single_agent
      scenario: overtaking,left_turn,red_light
      seed: 0,1,2,3
corruption:
  p: 0.3
