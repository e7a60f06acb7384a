# A2MAML trained for the bandwidth trade-off (not in the paper; docs/method.md "A policy trained
# for the budget"): every training frame keeps at most K collaborators per modality, K drawn
# uniformly from 0 .. A-1, chosen by a Gumbel top-k sample of pi_theta, so one trained model serves
# every budget K of the byte curve (eval.byte_curve) instead of meeting them first at test time.
defaults:
  - a2maml
  - _self_

name: a2maml_budget
train_budget: true
