# A2MAML w/o Bayesian fusion (Table 2): selection kept; fusion by projection and
# concatenation over agent slots (fixes the number of slots). Same as method.bayesian_fusion=false.
defaults:
  - a2maml
  - _self_

name: a2maml_wo_bayesian
bayesian_fusion: false
