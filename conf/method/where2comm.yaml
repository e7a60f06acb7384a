# Where2comm (Hu et al., NeurIPS 2022): spatial confidence maps choose which cells of each LiDAR map
# a collaborator sends (where it is confident and the ego asks); per-cell attention fuses them.
# Shared encoders (mean feature), modality fusion and head (a2maml/methods/where2comm.py, docs/methods.md).
defaults:
  - where2comm_schema
  - /shared/method_head@_here_
  - _self_

name: where2comm
confidence_threshold: 0.01  # tau on confidence x request; the reference code's 0.01
attention_dim: 16           # query and key width of the per-cell attention
ego_skip: true              # the head also sees the ego's own features (A2MAML's default)
fusion_dim: 64              # per-modality projection before concatenation (A2MAML's)
