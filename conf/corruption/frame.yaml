# The paper's other reading: one draw per frame corrupts every vehicle's RGB and LiDAR.
defaults:
  - default
  - _self_

mode: frame
