# A2MAML w/o active selection (Table 2): every modality of every agent in range is sent;
# Bayesian fusion kept. Same as method=a2maml method.selection=false, under its own name.
defaults:
  - a2maml
  - _self_

name: a2maml_wo_selection
selection: false
