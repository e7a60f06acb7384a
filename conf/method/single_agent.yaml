# Single-Agent: the ego's own sensors only. The same model as A2MAML (encoders, head,
# training) with every collaborator masked out; package size 0.
defaults:
  - single_agent_schema
  - _self_

name: single_agent
selection: false
bayesian_fusion: true
communicate: false
policy_hidden: 16
policy_per_modality: true
gumbel_tau: 1.0
sample_features: false
uncertainty_weight: 0.01
uncertainty_objective: eq8  # eq8: u + exp(-u) - 1; evidence: per-source information bottleneck (docs/method.md)
comm_weight: 0.01          # bandwidth term: lambda_c x expected KiB received per link (selection only; docs/method.md)
ego_skip: true             # the head also sees the ego's own features next to the fused ones (docs/method.md)
pose_embedding: false      # add a learned embedding of each agent's pose to its features before fusion (not in the paper; docs/method.md)
fusion_dim: 64
head_hidden: 128
head_dropout: 0.0
head_ego_speed: true      # ego speed into the head, shared by every method (docs/method.md)
bytes_per_value: 4
