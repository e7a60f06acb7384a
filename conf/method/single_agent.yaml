# Single-Agent: the ego's own sensors only. The same model as A2MAML (encoders, head,
# training) with every collaborator masked out; package size 0.
defaults:
  - a2maml
  - _self_

name: single_agent
selection: false
communicate: false
