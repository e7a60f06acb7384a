# @package _global_
# Paper scale: 224x224 RGB with ResNet-18, the point transformer on 2048 points,
# 30 background vehicles, 200 epochs, batch 32. Needs a GPU for reasonable times.
defaults:
  - override /encoder: paper

scenario:
  sim:
    num_background: 30
    episode_length: 180
    camera: {height: 224, width: 224, fov_deg: 90.0}
    lidar: {channels: 32, azimuth_steps: 64}
data:
  train_trails: 24
  test_trails: 24
method:
  hazard_map_weight: 0.0  # the point transformer gives a vector, no map to supervise (docs/method.md)
trainer:
  epochs: 200
  batch_size: 32
