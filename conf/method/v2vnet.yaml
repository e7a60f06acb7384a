# V2VNet (Wang et al., ECCV 2020): K rounds of GNN message passing over every agent in range,
# no selection. Shared encoders (mean feature), AgentEmbedding, head (docs/methods.md).
defaults:
  - v2vnet_schema
  - /shared/method_head@_here_
  - _self_

name: v2vnet
rounds: 2                # K; OpenCOOD uses 2, coperception 3
aggregation: mean        # masked mean over neighbours (V2VNet); max is an option
compression_ratio: 1     # message compressed to fusion_dim / r values; 1 = off (OpenCOOD default)
pose_scale: 50.0         # metres -> network units for the relative pose
fusion_dim: 128          # width E of the per-agent embedding and GNN state (A2MAML's head sees 2 x 64 + 2)
