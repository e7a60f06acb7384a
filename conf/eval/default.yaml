# Sensor-blind controls on the test split after training (a2maml/data/controls.py,
# docs/results/README.md): each writes the test metrics again under its prefix in metrics.json,
#   none         -> sensors_none_*   every agent's RGB and LiDAR blacked out
#   ego          -> sensors_ego_*    the collaborators' sensors blacked out, the ego's kept
#   shuffle_meta -> shuffle_meta_*   the collaborators' poses and speeds from other test frames
# eval.metadata_control (default true): gradient-boosted trees on the non-sensor inputs, once per
# dataset (a2maml/data/metadata_control.py) -> metadata_fleet_auroc, metadata_ego_auroc, ...
# eval.heldout=true adds the held-out fault protocol (a2maml/heldout.py, docs/corruption.md "Held-out
# faults"): heldout_val_*, heldout_test_*, message_<kind>_*.
# Evaluation only: not in the checkpoint fingerprint (a2maml/identity.py). eval.controls=[] skips them;
# `python -m trainers.evaluate run=<run dir>` adds them to a finished run (controls.json).
# Every value is a2maml.config.EvalConfig's default (the one place it is written).
defaults:
  - eval_schema
  - _self_
