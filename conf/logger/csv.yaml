# TorchRL logger (torchrl.record.loggers.get_logger); writes into the run directory.
defaults:
  - logger_schema
  - _self_

backend: csv
project: a2maml
kwargs: {}
