# Sensor-blind control (a2maml/data/controls.py): the shared head over an agent-level fusion of what every
# agent broadcasts besides sensors (pose, speed, sensor availability flags; valid & in range as
# the attention mask). No encoders: no pixel, no LiDAR return is read. V2X-ViT's attention stack
# and sizes, so v2x_vit minus blind is what V2X-ViT's sensors are worth (docs/methods.md).
# On the wire: (3 pose + 1 speed + M flags) x 4 B = 24 B per link with M = 2.
defaults:
  - blind_schema
  - /shared/method_head@_here_
  - _self_

name: blind
layers: 3                # as v2x_vit
heads: 4                 # as v2x_vit: 4 heads of 32 for 128-d tokens
dropout: 0.3             # as v2x_vit
ffn_dim: 128             # as v2x_vit
pose_scale: 50.0         # metres -> network units for the pose
speed_scale: 10.0        # m/s -> network units for the speed
fusion_dim: 128          # width E of the metadata tokens (as v2x_vit's agent tokens)
