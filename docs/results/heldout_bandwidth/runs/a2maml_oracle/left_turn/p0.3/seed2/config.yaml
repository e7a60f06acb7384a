method:
  name: a2maml_oracle
  fusion_dim: 64
  head_hidden: 128
  head_dropout: 0.0
  head_ego_speed: true
  bytes_per_value: 4
  hazard_weight: 0.0
  hazard_map_weight: 1.0
  selection: true
  bayesian_fusion: true
  communicate: true
  policy_hidden: 16
  policy_per_modality: true
  gumbel_tau: 1.0
  sample_features: false
  uncertainty_weight: 0.01
  uncertainty_objective: feature_nll
  comm_weight: 0.001
  ego_skip: true
  pose_embedding: false
  selection_oracle: true
  policy_warmup_epochs: 1
  selection_supervision: 1.0
  clean_pass_norm: exact
  selection_supervision_balanced: false
  clean_pass_sources: needed
  selection_target: corrupted
  selection_error_threshold: 1.0
  train_budget: false
  train_budget_share: 1.0
  uncertainty_beta: 0.0
scenario:
  name: left_turn
  sim:
    num_background: 4
    min_collaborators: 1
    max_collaborators: 3
    comm_range: 150.0
    episode_length: 40
    dt: 0.1
    hazard_prob: 0.5
    p_missing_rgb: 0.25
    p_missing_lidar: 0.25
    expert_horizon: 3.0
    expert_knows: all
    behaviour:
      expert_share: 0.3
      brake_prob: 0.3
      segment_min: 3
      segment_max: 8
    record_every: 4
    start_extra: 0.0
    lookout: false
    lookout_always: false
    camera:
      height: 48
      width: 48
      fov_deg: 90.0
    lidar:
      channels: 16
      azimuth_steps: 64
      max_range: 60.0
      fov_up_deg: 5.0
      fov_down_deg: -25.0
encoder:
  modalities:
  - rgb
  - lidar
  feature_dim: 64
  log_var_bound: 6.0
  norm: batch
  dropout: 0.0
  rgb:
    backbone: small_cnn
    widths:
    - 16
    - 32
    - 64
    weights_path: null
    u_stats: true
    u_hidden: 0
  lidar:
    backbone: bev
    widths:
    - 16
    - 32
    - 32
    ego_frame: true
    point_scale: 50.0
    max_points: 256
    ground_z: -1.3
    points:
    - 512
    - 128
    k: 16
    extent:
    - -16.0
    - 112.0
    - -48.0
    - 48.0
    cell: 2.0
    strides:
    - 1
    - 2
    - 2
    channels: 8
corruption:
  p: 0.3
  mode: instance
  seed: 0
  rgb_types:
  - gaussian_noise
  - motion_blur
  - blackout
  lidar_types:
  - ray_drop
  - blackout
  noise_std:
  - 0.25
  - 0.6
  blur_length:
  - 7
  - 17
  drop_fraction:
  - 0.6
  - 0.95
  message_p: 0.0
  message_types:
  - pose
  - drop
  pose_std_m: 1.0
  pose_std_deg: 1.0
  severities:
  - 1
  - 2
  - 3
  - 4
  - 5
  train_noise_std: null
  train_blur_length: null
  train_drop_fraction: null
trainer:
  epochs: 4
  batch_size: 32
  lr: 0.001
  weight_decay: 0.0
  eval_every: 4
  grad_clip: 0.0
  device: auto
  amp: false
  num_threads: 1
  allocator: reuse
  progress: true
  compile: false
  compile_backend: inductor
  class_balance: true
  dagger_rounds: 0
  dagger_trails: 64
  dagger_frames: 100
  dagger_threshold: val_rate
logger:
  backend: csv
  project: a2maml
  kwargs: {}
data:
  source: sim
  cache_dir: .a2maml_cache
  train_trails: 384
  test_trails: 192
  val_trails: 64
  seed: 0
  path: null
  progress: true
  balance:
    mode: none
    speed_bin: 1.0
    zone_bin: 4.0
    seed: 0
eval:
  controls:
  - none
  - ego
  - shuffle_meta
  shuffle_seed: 0
  budgets: []
  budget_ranks:
  - policy
  - rho
  - random
  - oracle
  pose_errors: []
  byte_curve: true
  byte_curve_thresholds:
  - 0.0
  - 0.02
  - 0.05
  - 0.1
  - 0.2
  - 0.35
  - 0.5
  - 0.65
  - 0.8
  - 0.9
  - 0.95
  - 0.98
  - 1.0
  byte_curve_budgets:
  - 0
  - 1
  - 2
  byte_curve_bits:
  - 8
  - 4
  byte_curve_bits_thresholds:
  - 0.0
  - 0.2
  - 0.5
  - 0.8
  - 0.9
  health_gate: true
  health_gate_quantile: 0.95
  health_token: false
  mc_dropout_passes: 0
  consistency_gate: false
  consistency_gate_quantile: 0.05
  heldout: true
  clean: true
  heldout_val:
  - speckle_noise
  - defocus_blur
  - haze
  - contrast
  - pixelate
  - occlusion
  - fog_scatter
  - range_noise
  - wet_ground
  heldout_test:
  - shot_noise
  - impulse_noise
  - glass_blur
  - zoom_blur
  - snow
  - frost
  - brightness
  - jpeg
  - elastic
  - lens_dirt
  - snow_scatter
  - beam_missing
  - crosstalk
  - motion_distortion
  - incomplete_echo
  - sector_occlusion
  heldout_severities:
  - 1
  - 2
  - 3
  - 4
  - 5
  heldout_per_family: false
  heldout_messages:
  - stale
  - replay
  - latency
  heldout_message_p: 0.3
  heldout_message_lag: 2
  metadata_control: true
  drive: false
  drive_trails: 48
  drive_frames: 100
  drive_threshold: val_rate
  drive_select_trails: 24
  drive_select_factors:
  - 0.5
  - 0.7
  - 0.85
  - 1.0
  drive_select_objective: safe_success
seed: 2
resume: false
skip_done: false
run_dir: null
