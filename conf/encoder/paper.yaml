# Paper encoders: ResNet-18 (512-d f and u) and the Coopernaut point transformer.
defaults:
  - encoder_schema
  - rgb: resnet18
  - lidar: point_transformer
  - _self_

modalities: [rgb, lidar]
feature_dim: 512
log_var_bound: 6.0
norm: batch    # small_cnn and bev: batch (BatchNorm) | group (GroupNorm: per instance, docs/method.md)
