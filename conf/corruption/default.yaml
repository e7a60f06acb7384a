# Sensor corruption on the fly (docs/corruption.md), train and test.
defaults:
  - corruption_schema
  - _self_

p: 0.3                 # probability of corrupting an instance
mode: instance         # instance: per (frame, agent, modality); frame: all vehicles of a frame at once
seed: 0                # the corrupted test set is a function of (seed, p) only
rgb_types: [gaussian_noise, motion_blur, blackout]
lidar_types: [ray_drop, blackout]
noise_std: [0.25, 0.6]     # Gaussian noise std, fraction of 255, drawn per instance
blur_length: [7, 17]       # motion-blur kernel length (pixels), drawn per instance
drop_fraction: [0.6, 0.95] # LiDAR ray-drop fraction, drawn per instance
