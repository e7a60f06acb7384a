# A2MAML w/o active selection and w/o Bayesian fusion (Table 2): accept all, projection and
# concatenation over agent slots (fixes the number of slots).
defaults:
  - a2maml
  - _self_

name: a2maml_wo_both
selection: false
bayesian_fusion: false
