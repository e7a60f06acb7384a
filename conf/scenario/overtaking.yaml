# Built-in simulator scenario 'overtaking' (docs/simulator.md). sim.* are a2maml.sim.SimConfig fields.
defaults:
  - scenario_schema
  - _self_

name: overtaking
sim:
  num_background: 4       # paper: 30
  min_collaborators: 1
  max_collaborators: 3    # agent slots A = 1 + max_collaborators
  comm_range: 150.0       # metres
  episode_length: 40      # frames per trail
  dt: 0.1
  hazard_prob: 0.5       # conflicting hazards; the rest: harmless or none, half and half
  p_missing_rgb: 0.25     # asymmetric fleets: a collaborator lacks RGB ...
  p_missing_lidar: 0.25   # ... or LiDAR (never both)
  expert_horizon: 3.0
  expert_knows: fleet     # fleet = reacts only to what a connected sensor has seen; all = omniscient
  camera: {height: 48, width: 48, fov_deg: 90.0}
  lidar: {channels: 16, azimuth_steps: 64, max_range: 60.0, fov_up_deg: 5.0, fov_down_deg: -25.0}
