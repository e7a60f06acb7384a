# TorchRL's tensorboard logger (torchrl.record.loggers.get_logger); writes into the run directory.
# The other values are a2maml.config.LoggerConfig's defaults.
defaults:
  - logger_schema
  - _self_

backend: tensorboard
