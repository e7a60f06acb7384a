# Frames converted from AutoCastSim recordings (the paper's data) by
#   python -m trainers.convert_autocast root=<recordings> out=<dir>
# then: python -m trainers.train data=autocast data.path=<dir>   (docs/autocast.md)
defaults:
  - data_schema
  - _self_

source: autocast
cache_dir: ${oc.env:A2MAML_CACHE,.a2maml_cache}   # unused by this source
train_trails: 0     # unused: the recordings fix the trails
test_trails: 0      # unused
val_trails: 0       # unused: a converted val split (splits.val=<folder>) is read when present
seed: 0             # unused: conversion has its own seed (conf/autocast.yaml)
path: null          # required: the converted directory
progress: true
