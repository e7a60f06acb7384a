# A2MAML (paper Sec. 3): Gaussian encoders, token-based pairwise selection, Bayesian fusion.
defaults:
  - a2maml_schema
  - /shared/method_head@_here_
  - _self_

name: a2maml
selection: true            # learned pairwise policy pi_theta (Eq. 3-5); false = accept all (ablation)
bayesian_fusion: true      # inverse-variance aggregation (Eq. 6-7); false = projection + concat (ablation)
communicate: true          # false masks every collaborator out (single-agent reference)
policy_hidden: 16          # width of pi_theta's hidden layer
policy_per_modality: true  # separate pi_theta weights per modality (u scales differ)
gumbel_tau: 1.0            # Gumbel-softmax temperature of Eq. 4
sample_features: false     # train on f + exp(u/2) * eps, the "stochastic estimate" (off: see docs/method.md)
uncertainty_weight: 0.01   # lambda of Eq. 8 (regulariser u + exp(-u) - 1, see docs/method.md)
uncertainty_objective: feature_nll  # feature_nll: u predicts how far corruption moved f; eq8: u + exp(-u) - 1; evidence: per-source bottleneck (docs/method.md)
comm_weight: 0.001         # bandwidth term: lambda_c x expected KiB received per link (selection only; chosen on validation with the BEV maps, docs/method.md)
ego_skip: true             # the head also sees the ego's own features next to the fused ones (docs/method.md)
pose_embedding: false      # add a learned embedding of each agent's pose to its features before fusion (not in the paper; docs/method.md)
policy_warmup_epochs: 1    # training epochs that accept everything before pi_theta decides (docs/method.md)
selection_supervision: 1.0 # pi_theta also learns the oracle's choice (accept the uncorrupted) from the tokens; 0 = the paper (not in the paper; chosen on validation, docs/method.md)
clean_pass_norm: exact     # feature_nll's clean pass: "exact" (own BatchNorm statistics; untouched sources are their own target, chosen on validation), "own", or "shared" with the training pass (docs/method.md)
clean_pass_sources: needed  # the clean pass encodes only the sources whose target it gives: with exact, those the corruption touched (a third of the step at p = 0.3, same validation AUROC); "all" encodes every source (docs/method.md)
selection_target: corrupted  # what the supervision teaches to reject: "corrupted" (the corruption flags) or "feature_error" (the corruption moved f beyond selection_error_threshold x the clean spread; docs/method.md)
selection_error_threshold: 1.0  # feature_error's threshold, in units of the clean features' spread
selection_supervision_balanced: false  # the supervision's clean and corrupted sources weigh half each, whatever p (docs/method.md)
train_budget: false        # train under budgets: each frame keeps at most K collaborators per modality, K uniform in 0 .. A-1, by a Gumbel top-k sample of pi_theta (not in the paper; method=a2maml_budget, docs/method.md)
train_budget_share: 1.0    # with train_budget: the share of training frames that draw a budget (the others have none)
uncertainty_beta: 0.0      # beta-NLL for feature_nll: each element weighted by its detached variance^beta, 0 = the plain NLL (not in the paper; docs/method.md)
selection_oracle: false    # diagnostic only: select by the ground-truth corruption flags (method=a2maml_oracle)
fusion_dim: 64             # per-modality projection before concatenation into F
