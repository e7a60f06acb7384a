defaults:
  - default
  - _self_

p: 0.0
