hydra:
  run:
    dir: outputs/${method.name}/${scenario.name}/p${corruption.p}/seed${seed}
  sweep:
    dir: /work/sweep5/repro
    subdir: ${method.name}/${scenario.name}/p${corruption.p}/seed${seed}
  launcher:
    _target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
    n_jobs: 2
    backend: null
    prefer: processes
    require: null
    verbose: 0
    timeout: null
    pre_dispatch: 2*n_jobs
    batch_size: auto
    temp_folder: null
    max_nbytes: null
    mmap_mode: r
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params:
      method: a2maml,v2x_vit
      corruption.p: 0.3,0.5,0.7
      scenario: overtaking,left_turn,red_light
      seed: 0,1,2,3
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks: {}
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra/launcher=local2
    - hydra.sweep.dir=/work/sweep5/repro
    task:
    - +experiment=noise_sweep
    - seed=0,1
    - trainer.num_threads=1
    - trainer.progress=false
    - data.progress=false
    - skip_done=true
  job:
    name: train
    chdir: false
    override_dirname: +experiment=noise_sweep,data.progress=false,seed=0,1,skip_done=true,trainer.num_threads=1,trainer.progress=false
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/main/conf
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      experiment: noise_sweep
      preset: quick
      eval: default
      data: sim
      logger: csv
      trainer: default
      corruption: default
      encoder: small
      scenario: overtaking
      method: a2maml
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: local2
      hydra/output: default
  verbose: false
method:
  name: a2maml
  fusion_dim: 64
  head_hidden: 128
  head_dropout: 0.0
  head_ego_speed: true
  bytes_per_value: 4
  selection: true
  bayesian_fusion: true
  communicate: true
  policy_hidden: 16
  policy_per_modality: true
  gumbel_tau: 1.0
  sample_features: false
  uncertainty_weight: 0.01
  uncertainty_objective: eq8
  comm_weight: 0.01
  ego_skip: true
  pose_embedding: false
scenario:
  name: overtaking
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
    expert_knows: fleet
    behaviour:
      expert_share: 0.3
      brake_prob: 0.3
      segment_min: 3
      segment_max: 8
    record_every: 4
    start_extra: 0.0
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
  rgb_backbone: small_cnn
  rgb_widths:
  - 16
  - 32
  - 64
  rgb_weights_path: null
  lidar_backbone: pointnet
  lidar_widths:
  - 32
  - 64
  - 128
  lidar_points:
  - 512
  - 128
  lidar_k: 16
  lidar_max_points: 256
  lidar_ground_z: -1.3
  feature_dim: 64
  log_var_bound: 6.0
  point_scale: 50.0
  lidar_ego_frame: true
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
  progress: false
  compile: false
  class_balance: true
logger:
  backend: csv
  project: a2maml
  kwargs: {}
data:
  source: sim
  cache_dir: ${oc.env:A2MAML_CACHE,.a2maml_cache}
  train_trails: 384
  test_trails: 192
  val_trails: 64
  seed: 0
  path: null
  progress: false
eval:
  controls:
  - none
  - ego
  - shuffle_meta
  shuffle_seed: 0
seed: 0
resume: false
skip_done: true
run_dir: null
