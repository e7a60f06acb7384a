# Paper encoders: ResNet-18 (512-d f and u) and the Coopernaut point transformer.
defaults:
  - encoder_schema
  - _self_

modalities: [rgb, lidar]
rgb_backbone: resnet18
rgb_widths: [64, 128, 256, 512]   # fixed by ResNet-18; kept for the schema
rgb_weights_path: null            # a local torchvision state_dict file for ImageNet weights
lidar_backbone: point_transformer
lidar_widths: [32, 64, 128]
lidar_points: [512, 128]          # 2048 -> 512 -> 128 points
lidar_k: 16
lidar_max_points: 2048        # returns kept per cloud (obstacles first, see encoders.prioritised_subsample)
lidar_ground_z: null        # metres in the sensor frame: returns below count as ground (null = no priority)
feature_dim: 512
log_var_bound: 6.0
point_scale: 50.0
lidar_ego_frame: true      # LiDAR returns moved into the ego frame with the pose before encoding (docs/method.md)
# spatial LiDAR encoder (lidar_backbone=bev, issue 15; docs/method.md "Spatial fusion"): one
# ego-frame grid covering the three scenarios' hazard zones (hazards 18-96 m ahead, up to 44 m
# to the side on brake frames), rasterised and encoded by a small CNN into f and u maps
lidar_bev_extent: [-16.0, 112.0, -48.0, 48.0]   # x_min, x_max (forward), y_min, y_max (left), metres
lidar_bev_cell: 2.0                              # metres per raster cell (64 x 48 cells)
lidar_bev_widths: [16, 32, 32]                   # CNN widths
lidar_bev_strides: [1, 2, 2]                     # stride per layer: 16 x 12 map cells of 8 m
lidar_bev_channels: 8                            # C of the f and u maps (8 x 16 x 12 values each)
norm: batch    # small_cnn and bev: batch (BatchNorm) | group (GroupNorm: per instance, docs/method.md)
