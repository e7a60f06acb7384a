"""A2MAML (paper Sec. 3) and its ablations, and the single-agent reference.

``selection`` (bool): the learned pairwise policy (Eq. 3-5); False = accept all.
``bayesian_fusion`` (bool): inverse-variance aggregation (Eq. 6-7); False =
projection and concatenation over agent slots. ``communicate`` False masks every
collaborator out (the single-agent reference: same encoders, head, training).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from .. import contract as C
from .. import objectives as O
from ..models import equations as eq
from ..models import stages as S
from .base import EncoderConfig, Method, MethodConfig, build_encoders, feature_layout, register_method


@dataclass
class A2MAMLConfig(MethodConfig):
    selection: bool
    bayesian_fusion: bool
    communicate: bool
    policy_hidden: int
    policy_per_modality: bool
    gumbel_tau: float
    sample_features: bool
    uncertainty_weight: float  # lambda of Eq. 8
    uncertainty_objective: str  # "eq8": u + exp(-u) - 1 (Eq. 8 made well-posed); "evidence": per-source VIB
    comm_weight: float  # lambda_c: cost per expected KiB received per link (not in the paper)
    ego_skip: bool  # also give the head the ego's own features (not in the paper)
    pose_embedding: bool  # add a learned embedding of each agent's pose to its features (not in the paper)
    selection_oracle: bool  # diagnostic: select by the ground-truth corruption flags (method=a2maml_oracle)
    policy_warmup_epochs: int  # training epochs that accept every eligible modality before pi_theta decides
    # The fields below have defaults: they are absent from run directories written before each key
    # existed, and each default reproduces those runs' behaviour (at that value the run fingerprint
    # leaves the key out).
    # weight of the policy's supervision by the corruption flags (not in the paper; 0 = off)
    selection_supervision: float = 0.0
    # feature_nll's clean pass: its "own" BatchNorm statistics or the training pass's "shared"
    # ones (objectives.SharedBatchStats)
    clean_pass_norm: str = "own"
    # the supervision's two classes (clean, corrupted) weigh half each, whatever p
    selection_supervision_balanced: bool = False
    # feature_nll's clean pass encodes every source ("all") or those whose target it gives ("needed")
    clean_pass_sources: str = "all"
    # what the selection supervision teaches to reject: the corruption flags ("corrupted") or a feature
    # moved by the corruption beyond selection_error_threshold x the clean spread ("feature_error")
    selection_target: str = "corrupted"
    selection_error_threshold: float = 1.0
    # train under sampled bandwidth budgets: each training frame keeps at most K collaborators per
    # modality, K drawn uniformly from 0 .. A-1, by a Gumbel top-k sample of pi_theta
    # (eq.gumbel_top_k_select), so one model serves every budget of the byte curve; without a
    # learned policy (accept-all, the oracle, the single agent) there is nothing to budget
    train_budget: bool = False
    # the share of training frames that draw a budget (the others have none), with train_budget
    train_budget_share: float = 1.0
    # beta-NLL (Seitzer et al., ICLR 2022) for feature_nll: each element's NLL weighted by its
    # detached variance^beta (0: the plain NLL)
    uncertainty_beta: float = 0.0


class A2MAML(Method):
    def __init__(self, cfg: A2MAMLConfig, enc: EncoderConfig, num_agents: int, brake_weight=None):
        if cfg.uncertainty_objective not in O.UNCERTAINTY_OBJECTIVES:
            raise ValueError(f"method.uncertainty_objective={cfg.uncertainty_objective!r}; "
                             f"choose from {list(O.UNCERTAINTY_OBJECTIVES)}")
        mods = list(enc.modalities)
        encoders = build_encoders(enc, sample=cfg.sample_features)
        layout = feature_layout(encoders)
        maps = [m for m, shape in layout.items() if len(shape) > 1]
        if cfg.pose_embedding and maps:
            raise ValueError(f"method.pose_embedding=true adds a pose code to vector features, but {maps} are "
                             "maps on the ego-centred grid (encoder/lidar=bev), already placed by pose")
        # Common random numbers: the stages that differ between A2MAML, its ablations and the
        # single-agent reference draw their initial weights aside, so for one seed every variant
        # starts from the same encoders, fusion and head (and sees the same batches): a paired
        # comparison whose differences come from the method, not from the initialisation.
        with torch.random.fork_rng(devices=[]):
            if not cfg.communicate:
                selector = S.EgoOnly(mods)
            elif cfg.selection_oracle:
                selector = S.OracleSelection(mods)
            elif cfg.selection:
                selector = S.SelectionPolicy(mods, cfg.policy_hidden, cfg.gumbel_tau, cfg.policy_per_modality,
                                             train_budget=cfg.train_budget, train_budget_share=cfg.train_budget_share)
            else:
                selector = S.AcceptAll(mods)
            aggregate = (S.BayesianAggregation(mods, enc.log_var_bound) if cfg.bayesian_fusion
                         else S.ConcatAggregation(mods, num_agents, enc.feature_dim, layout))
            pose = [S.PoseEmbedding(mods, enc.feature_dim)] if cfg.pose_embedding else []
        fusion = S.ModalityFusion(mods, enc.feature_dim, cfg.fusion_dim, ego_skip=cfg.ego_skip, layout=layout)
        stages = [*encoders, *pose, S.UncertaintyToken(mods), selector,
                  aggregate, fusion, S.PredictionHead(fusion.out_dim, cfg.head_hidden, cfg.head_dropout, ego_speed=cfg.head_ego_speed)]
        super().__init__(cfg, enc, num_agents, stages, brake_weight=brake_weight)
        self.uses_tokens = cfg.communicate and cfg.selection and not cfg.selection_oracle
        # bits per value of the f and u sent, where an evaluation quantises them (methods.base.message_precision);
        # None: float32 (method.bytes_per_value)
        self.message_bits: int | None = None
        self.log_var_bound = enc.log_var_bound
        # the objective's A2MAML terms (a2maml/objectives.py): the uncertainty term of
        # ``uncertainty_objective`` and, with a learned policy, the bandwidth price
        weight = O.check_weight("method.uncertainty_weight", cfg.uncertainty_weight)
        extra = {"eq8": {}, "evidence": {"feature_sizes": self.feature_sizes}, "feature_nll": {"encoders": encoders, "clean_pass_norm": cfg.clean_pass_norm,
                                                            "clean_pass_sources": cfg.clean_pass_sources,
                                                            "beta": cfg.uncertainty_beta}}
        if cfg.uncertainty_beta and cfg.uncertainty_objective != "feature_nll":
            raise ValueError(f"method.uncertainty_beta={cfg.uncertainty_beta} weighs feature_nll's terms; it needs "
                             f"method.uncertainty_objective=feature_nll (got {cfg.uncertainty_objective!r})")
        term = O.UNCERTAINTY_OBJECTIVES[cfg.uncertainty_objective]
        self.objective.add("uncertainty", term(mods, weight, **extra[cfg.uncertainty_objective]))
        comm_weight = O.check_weight("method.comm_weight", cfg.comm_weight)
        if self.uses_tokens and comm_weight > 0:
            self.objective.add("communication", O.CommunicationLoss(mods, comm_weight, self._bytes_per_modality()))
        supervision = O.check_weight("method.selection_supervision", cfg.selection_supervision)
        if self.uses_tokens and supervision > 0:  # like the bandwidth term: only a learned policy has it to learn
            if cfg.selection_target == "feature_error" and cfg.uncertainty_objective != "feature_nll":
                raise ValueError("method.selection_target=feature_error learns from feature_nll's feature error; "
                                 f"it needs method.uncertainty_objective=feature_nll (got {cfg.uncertainty_objective!r})")
            self.objective.add("selection", O.SelectionSupervisionLoss(
                mods, supervision, self.policy, cfg.selection_supervision_balanced,
                target=cfg.selection_target, error_threshold=cfg.selection_error_threshold))

    @property
    def policy(self) -> S.SelectionPolicy | None:
        """The learned selection stage, if this variant has one (derived from the pipeline, not stored:
        a second attribute would register the module twice in the state dict)."""
        return next((s for s in self.pipeline if isinstance(s, S.SelectionPolicy)), None)

    def set_epoch(self, epoch: int) -> None:
        """Called by the trainer before each training epoch: during the first
        ``policy_warmup_epochs`` the policy accepts every eligible modality (and pays no
        bandwidth), so the fusion learns to use collaborators before pi_theta judges them;
        without it a policy that rejects early never sees what a source is worth (docs/method.md)."""
        if self.policy is not None:
            warming_up = epoch < self.cfg.policy_warmup_epochs
            self.policy.accept_all_while_training = warming_up
            if "communication" in self.objective.terms:
                self.objective.terms["communication"].active = not warming_up

    def _bytes_per_modality(self) -> torch.Tensor:
        """[M] bytes of one accepted modality: f (+ u with Bayesian fusion), D values or a C*h*w map."""
        sent = 2 if self.cfg.bayesian_fusion else 1
        if self.message_bits is not None:
            return torch.tensor([float(sent * eq.quantised_bytes(self.feature_sizes[m], self.message_bits))
                                 for m in self.modalities])
        values = torch.tensor([float(self.feature_sizes[m]) for m in self.modalities])
        return sent * values * self.cfg.bytes_per_value

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        """Tokens (one scalar per modality, when the policy needs them) + f and u of each accepted modality."""
        bpv = self.cfg.bytes_per_value
        link = self.links(td).float()
        if not self.cfg.communicate:
            return torch.zeros_like(link)
        accepted = S.stack_keys(td, [C.select_key(m) for m in self.modalities]).detach()  # [B, A, M]
        received = (accepted * self._bytes_per_modality().to(accepted.device)).sum(2)
        tokens = len(self.modalities) * bpv if self.uses_tokens else 0
        return link * (tokens + received)


for _name in ("a2maml", "single_agent", "a2maml_wo_selection", "a2maml_wo_bayesian", "a2maml_wo_both",
              "a2maml_oracle", "a2maml_budget"):
    register_method(_name, A2MAMLConfig)(A2MAML)
