# Sensor corruption on the fly (docs/corruption.md), train and test.
# Every value is a2maml.data.corruption.CorruptionConfig's default (the one place it is written);
# each modality's types are its unit's (a2maml/modalities).
defaults:
  - corruption_schema
  - _self_
