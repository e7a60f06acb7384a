# @package _global_
# Open-loop training and evaluation (the default, and the main job): the model learns from the
# stored frames where the behaviour policy drove, and is scored per frame (docs/closed_loop.md).
# loop=dagger adds the DAgger rounds and the closed-loop evaluation.
