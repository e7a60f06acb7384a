# V2X-ViT (Xu et al., ECCV 2022): transformer over agent tokens with heterogeneous multi-agent
# self-attention (types: ego, collaborator), pose/speed prior and delay encodings, no selection.
# Multi-scale window attention is omitted: our per-agent features have no spatial positions.
defaults:
  - v2x_vit_schema
  - /shared/method_head@_here_
  - _self_

name: v2x_vit
layers: 3                # reference: 3
heads: 4                 # reference: 8 heads of 32 for 256-d; 4 heads of 32 for our 128-d tokens
dropout: 0.3             # reference: 0.3
ffn_dim: 128             # reference: mlp_dim = dim (256); here = fusion_dim
pose_scale: 50.0         # metres -> network units for the pose prior
speed_scale: 10.0        # m/s -> network units for the speed prior
delay_scale: 10.0        # seconds -> 100 ms steps for the sinusoidal delay encoding (delay is 0 here)
fusion_dim: 128          # width E of the agent tokens (A2MAML's head sees 2 x 64 + 2)
