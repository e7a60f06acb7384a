# Frames from the built-in simulator, generated on first use and cached by config hash.
defaults:
  - data_schema
  - _self_

source: sim
cache_dir: ${oc.env:A2MAML_CACHE,.a2maml_cache}
train_trails: 32    # presets override: quick 96 (40-frame trails), paper 24 (180-frame trails, about 13K frames over the three scenarios)
test_trails: 16
val_trails: 0       # held-out trails for choices (variants, hyper-parameters): the quick preset sets 32
seed: 0
path: null
progress: true
