# Diagnostic only, never a competitor: A2MAML whose selection reads the ground-truth
# corruption flags (accepts exactly the clean collaborator modalities). The upper bound of what
# selection can give; the report marks it as an oracle.
defaults:
  - a2maml
  - _self_

name: a2maml_oracle
selection_oracle: true
