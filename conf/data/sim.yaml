# Frames from the built-in simulator, generated on first use and cached by config hash.
# Every value is a2maml.config.DataConfig's default (the one place it is written).
defaults:
  - data_schema
  - _self_
