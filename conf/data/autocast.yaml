# Frames converted from AutoCastSim recordings (the paper's data) by
#   python -m trainers.convert_autocast root=<recordings> out=<dir>
# then: python -m trainers.train data=autocast data.path=<dir>   (docs/autocast.md)
# data.path is required; the trail counts and the seed are unused (the recordings fix the trails,
# conversion has its own seed in conf/autocast.yaml; a converted val split is read when present).
defaults:
  - data_schema
  - _self_

source: autocast
train_trails: 0
test_trails: 0
