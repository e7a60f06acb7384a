# TorchRL logger (torchrl.record.loggers.get_logger); writes into the run directory.
# Every value is a2maml.config.LoggerConfig's default (the one place it is written).
defaults:
  - logger_schema
  - _self_
