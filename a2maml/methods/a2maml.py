"""A2MAML (paper Sec. 3) and its ablations, and the single-agent reference.

``selection`` (bool): the learned pairwise policy (Eq. 3-5); False = accept all.
``bayesian_fusion`` (bool): inverse-variance aggregation (Eq. 6-7); False =
projection and concatenation over agent slots. ``communicate`` False masks every
collaborator out (the single-agent reference: same encoders, head, training).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from .. import contract as C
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
    selection_oracle: bool  # diagnostic: select by the ground-truth corruption flags (a2maml_oracle, issue 15)
    policy_warmup_epochs: int  # training epochs that accept every eligible modality before pi_theta decides


class A2MAML(Method):
    def __init__(self, cfg: A2MAMLConfig, enc: EncoderConfig, num_agents: int):
        if cfg.uncertainty_objective not in UNCERTAINTY_OBJECTIVES:
            raise ValueError(f"method.uncertainty_objective={cfg.uncertainty_objective!r}; "
                             f"choose from {UNCERTAINTY_OBJECTIVES}")
        mods = list(enc.modalities)
        encoders = build_encoders(enc, sample=cfg.sample_features)
        layout = feature_layout(encoders)
        maps = [m for m, shape in layout.items() if len(shape) > 1]
        if cfg.pose_embedding and maps:
            raise ValueError(f"method.pose_embedding=true adds a pose code to vector features, but {maps} are "
                             "maps on the ego-centred grid (encoder.lidar_backbone=bev), already placed by pose")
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
                selector = S.SelectionPolicy(mods, cfg.policy_hidden, cfg.gumbel_tau, cfg.policy_per_modality)
            else:
                selector = S.AcceptAll(mods)
            aggregate = (S.BayesianAggregation(mods, enc.log_var_bound) if cfg.bayesian_fusion
                         else S.ConcatAggregation(mods, num_agents, enc.feature_dim, layout))
            pose = [S.PoseEmbedding(mods, enc.feature_dim)] if cfg.pose_embedding else []
        fusion = S.ModalityFusion(mods, enc.feature_dim, cfg.fusion_dim, ego_skip=cfg.ego_skip, layout=layout)
        stages = [*encoders, *pose, S.UncertaintyToken(mods), selector,
                  aggregate, fusion, S.PredictionHead(fusion.out_dim, cfg.head_hidden, cfg.head_dropout, ego_speed=cfg.head_ego_speed)]
        super().__init__(cfg, enc, num_agents, stages)
        self.encoders = encoders  # also the pipeline's first stages: the feature_nll target re-runs them
        # the trainer then keeps a clean copy of the sensors (trainers.trainer.clean_sensor_copy)
        self.needs_clean_inputs = cfg.uncertainty_objective == "feature_nll"
        self.uses_tokens = cfg.communicate and cfg.selection and not cfg.selection_oracle
        self.log_var_bound = enc.log_var_bound
        if cfg.uncertainty_objective == "evidence":
            # one linear read-out per modality: what a single source's feature says about the ego's brake
            self.evidence_weight = nn.ParameterList([nn.Parameter(torch.zeros(self.feature_sizes[m])) for m in mods])
            self.evidence_bias = nn.Parameter(torch.zeros(len(mods)))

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
            self.policy.accept_all_while_training = epoch < self.cfg.policy_warmup_epochs

    def losses(self, td: TensorDictBase):
        """Eq. 8 plus, with selection, the bandwidth term; the uncertainty term has two forms.

        ``eq8``: BCE + lambda * mean(u + exp(-u) - 1) over available (agent, modality).
        The paper's sum of u alone is unbounded below; adding the precision exp(-u)
        gives a regulariser with its minimum at u = 0 that still grows like u for
        large u (docs/method.md).

        ``evidence``: BCE + loss_evidence + lambda * KL. Each available source
        (agent, modality) predicts the ego's brake on its own from a sample
        f + exp(u/2) eps through a linear read-out, and pays
        KL(N(f, e^u) || N(0, 1)) = 0.5 (f^2 + e^u - u - 1): a variational
        information bottleneck per source. A source whose input carries nothing
        about the decision (a blacked-out camera) costs least at the prior,
        u = 0; an informative one buys a lower u. That makes rho = mean(u) an
        estimate of how much a source can be trusted, which is what the policy
        (Eq. 3) and the weights exp(-u) (Eq. 6) assume (docs/method.md).
        """
        out = super().losses(td)
        fs = [td.get(S.feature_key(m)).float() for m in self.modalities]  # [B, A, D_m] each
        us = [td.get(S.log_var_key(m)).float() for m in self.modalities]
        avail = S.eligible_sources(td, self.modalities).float()  # [B, A, M]
        count = avail.sum().clamp_min(1.0)
        objective = self.cfg.uncertainty_objective
        if objective == "evidence":
            per_source = torch.stack([0.5 * (f.square() + torch.exp(u) - u - 1).mean(-1) for f, u in zip(fs, us)], -1)
            samples = [f + torch.exp(0.5 * u) * torch.randn_like(f) if self.training else f for f, u in zip(fs, us)]
            logit = torch.stack([x @ w for x, w in zip(samples, self.evidence_weight)], -1) + self.evidence_bias
            target = td.get(C.LABEL).float()[:, None, None].expand_as(logit)
            bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
            out["loss_evidence"] = (bce * avail).sum() / count
        elif objective == "feature_nll":
            have = [avail[..., i] > 0 for i in range(len(fs))]
            per_source = torch.stack([eq.feature_nll(u, f, f_clean, clean_spread(f_clean, h)) for f, u, f_clean, h in
                                      zip(fs, us, self.clean_features(td), have)], -1)
        else:
            per_source = torch.stack([(u + torch.exp(-u) - 1).mean(-1) for u in us], -1)
        out["loss_uncertainty"] = self.cfg.uncertainty_weight * (per_source * avail).sum() / count
        policy = self.policy
        warming_up = policy is not None and policy.accept_all_while_training
        if self.uses_tokens and self.cfg.comm_weight > 0 and not warming_up:
            out["loss_communication"] = self.cfg.comm_weight * self.expected_kib_per_link(td)
        return out

    def clean_features(self, td: TensorDictBase) -> list[torch.Tensor]:
        """f of every agent per modality on the uncorrupted input (``C.CLEAN``), without gradient.

        Outside training there is no clean copy and no target: the error is then 0 (the term
        reduces to mean(u)); while training a batch without the copy is refused."""
        if C.CLEAN not in td.keys():
            if self.training:
                raise KeyError(f"method.uncertainty_objective=feature_nll trains on the batch's clean sensor copy "
                               f"{C.CLEAN!r} (trainers.trainer.clean_sensor_copy), which this batch lacks")
            return [td.get(S.feature_key(m)).detach() for m in self.modalities]
        agents = td.get(C.AGENTS).copy()  # shallow: only the sensor subtrees are replaced
        agents.update(td.get(C.CLEAN))
        clean = td.exclude(C.CLEAN, C.AGENTS)
        clean.set(C.AGENTS, agents)
        with torch.no_grad():
            for encoder in self.encoders:
                clean = encoder(clean)
        return [clean.get(S.feature_key(m)) for m in self.modalities]

    def expected_kib_per_link(self, td: TensorDictBase) -> torch.Tensor:
        """E[KiB received per link] under the policy's accept probabilities (differentiable in theta).

        The paper's Eq. 8 has no bandwidth term, and without one nothing asks
        the policy to reject: trained policies accepted every modality
        (docs/method.md). This prices each accepted modality at its bytes.
        """
        link = self.links(td)
        eligible = S.eligible(td, self.modalities) & link[..., None]  # [B, A, M]
        prob = S.stack_keys(td, [S.accept_prob_key(m) for m in self.modalities])
        kib = (prob * eligible * self._bytes_per_modality().to(prob.device)).sum(-1) / 1024
        return kib.sum() / link.sum().clamp_min(1)

    def _bytes_per_modality(self) -> torch.Tensor:
        """[M] bytes of one accepted modality: f (+ u with Bayesian fusion), D values or a C*h*w map."""
        values = torch.tensor([float(self.feature_sizes[m]) for m in self.modalities])
        return (2 if self.cfg.bayesian_fusion else 1) * values * self.cfg.bytes_per_value

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        """Tokens (one scalar per modality, when the policy needs them) + f and u of each accepted modality."""
        bpv = self.cfg.bytes_per_value
        link = self.links(td).float()
        if not self.cfg.communicate:
            return torch.zeros_like(link)
        accepted = S.stack_keys(td, [S.select_key(m) for m in self.modalities]).detach()  # [B, A, M]
        received = (accepted * self._bytes_per_modality().to(accepted.device)).sum(2)
        tokens = len(self.modalities) * bpv if self.uses_tokens else 0
        return link * (tokens + received)


def clean_spread(f_clean: torch.Tensor, have: torch.Tensor) -> torch.Tensor:
    """The feature_nll scale: the variance of the clean features over the batch's sources holding
    the modality (mean over channels), detached; 1 when fewer than two sources hold it."""
    x = f_clean[have]
    if x.shape[0] < 2:
        return torch.ones((), device=f_clean.device)
    return x.var(0).mean().detach().clamp_min(1e-8)


UNCERTAINTY_OBJECTIVES = ("eq8", "evidence", "feature_nll")

for _name in ("a2maml", "single_agent", "a2maml_wo_selection", "a2maml_wo_bayesian", "a2maml_wo_both",
              "a2maml_oracle"):
    register_method(_name, A2MAMLConfig)(A2MAML)
