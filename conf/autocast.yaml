# Primary config of `python -m trainers.convert_autocast` (schema: a2maml.data.autocast.AutocastConfig).
#   python -m trainers.convert_autocast root=/data/AutoCastSim out=/data/a2maml-autocast
#   python -m trainers.train data=autocast data.path=/data/a2maml-autocast
# See docs/autocast.md for the layout that is read and the frame conventions.
defaults:
  - autocast_schema
  - override hydra/job_logging: stdout
  - _self_

root: ???                 # holds Train/ and Val/ (AutoCastSim / Coopernaut layout)
out: ???                  # dataset directory to write (memmap format of a2maml.data.storage)
splits:                   # contract split -> folder under root; e.g. splits.test=Test, or null to leave one out
  train: Train
  test: Val
lidar_sensor: LIDAR       # <actorId>_LIDAR/<frame>.npy (LIDARFused, the shared cloud, is not read)
rgb_sensor: RGB           # <actorId>_RGB = the logger's camera (what Coopernaut reads); Left / Right = front stereo
image_size: [224, 224]    # [H, W] after PIL bilinear resize (paper: 224x224)
max_collaborators: 3      # agent slots A = 1 + max_collaborators (paper: up to three)
comm_range: 150.0         # metres, 2D distance to the ego (paper: 150 m; Coopernaut: 40 m)
vehicles_only: true       # other_actors whose type does not start with "vehicle" are never collaborators
brake_threshold: 0.0      # label = expert brake > brake_threshold
hazard_present: label     # label (copy of the label) | none (all False); the recordings have no hazard truth
scenario_name: null       # overtaking | left_turn | red_light -> scenario_id 0/1/2; null -> -1
seed: 0                   # LiDAR subsampling / padding generator (per frame and actor)
on_error: skip            # skip (count the bad frame, go on) | raise (stop at the first bad frame)
missing_file: error       # a sensor folder lacks this frame's file: error (bad frame) | unavailable (mask it)
resume: true              # continue an interrupted conversion in <out>.converting/; false = start over
progress: true
chunk_frames: 64          # frames held in memory per write
lidar:                    # Coopernaut's preprocessing, in this order
  npoints: 2048           # P
  negate_z: true          # the logger stores -z
  roof_offset: true       # z += 2 * extent_z + roof_margin (height above the vehicle's ground origin)
  roof_margin: 0.5
  alignment: [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]   # car alignment; the crop and voxels live in this frame
  range_min: [-70.0, -70.0, -2.5]                  # aligned frame: x, y within +-70 m, z in [-2.5, -0.3]
  range_max: [70.0, 70.0, -0.3]
  voxel_size: 0.5         # metres; 0 = keep raw points (exact duplicates merged)
  pad: mask               # mask: padding slots have mask False | repeat: Coopernaut's random duplicates
  nonfinite: error        # NaN/inf points: error (bad frame) | drop (remove those points)

hydra:
  run:
    dir: .
  output_subdir: null
