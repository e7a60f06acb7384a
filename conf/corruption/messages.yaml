# The sensor corruption of default.yaml plus faults in the messages (docs/corruption.md): 30 % of
# the collaborators' messages per frame carry a localisation error or are lost. Not in the paper.
defaults:
  - default
  - _self_

message_p: 0.3
