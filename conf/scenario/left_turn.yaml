# Built-in simulator scenario 'left_turn' (docs/simulator.md). Its simulator settings (scenario.sim.*)
# are the defaults of a2maml.sim.SimConfig, written once there; override any field here or on
# the command line, e.g. scenario.sim.hazard_prob=0.6.
defaults:
  - scenario_schema
  - _self_

name: left_turn
