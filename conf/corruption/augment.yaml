# The default corruption, with the training split drawing the paper's types from mild to heavy
# (not in the paper): the token then learns a graded answer to how far a sensor moved, not only
# the heavy faults that validation and test draw. Validation and test are the default's.
defaults:
  - default
  - _self_

train_noise_std: [0.02, 0.6]
train_blur_length: [3, 17]
train_drop_fraction: [0.1, 0.95]
