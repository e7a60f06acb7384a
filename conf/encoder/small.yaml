# CPU default encoders: small CNN (RGB) and the spatial BEV encoder (LiDAR; docs/method.md).
# Each modality's backbone is a group of its own: encoder/rgb=<backbone>, encoder/lidar=<backbone>
# (conf/encoder/<modality>/<backbone>.yaml, schema: the modality unit's config, a2maml/modalities).
defaults:
  - encoder_schema
  - rgb: small_cnn
  - lidar: bev            # f and u maps on one ego-centred grid (chosen on validation, docs/method.md); pointnet: a vector encoder
  - _self_

modalities: [rgb, lidar]
feature_dim: 64            # f and u per modality (a vector encoder's D)
log_var_bound: 6.0         # u in [-6, 6] (docs/method.md)
norm: batch    # small_cnn and bev: batch (BatchNorm) | group (GroupNorm: per instance, docs/method.md)
