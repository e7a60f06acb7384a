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
from ..models import stages as S
from .base import EncoderConfig, Method, MethodConfig, build_encoders, register_method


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
    comm_weight: float  # lambda_c: cost per expected KiB received per link (not in the paper)
    ego_skip: bool  # also give the head the ego's own features (not in the paper)


class A2MAML(Method):
    def __init__(self, cfg: A2MAMLConfig, enc: EncoderConfig, num_agents: int):
        mods = list(enc.modalities)
        if not cfg.communicate:
            selector = S.EgoOnly(mods)
        elif cfg.selection:
            selector = S.SelectionPolicy(mods, cfg.policy_hidden, cfg.gumbel_tau, cfg.policy_per_modality)
        else:
            selector = S.AcceptAll(mods)
        aggregate = (S.BayesianAggregation(mods, enc.log_var_bound) if cfg.bayesian_fusion
                     else S.ConcatAggregation(mods, num_agents, enc.feature_dim))
        fusion = S.ModalityFusion(mods, enc.feature_dim, cfg.fusion_dim, ego_skip=cfg.ego_skip)
        stages = [*build_encoders(enc, sample=cfg.sample_features), S.UncertaintyToken(mods), selector,
                  aggregate, fusion, S.PredictionHead(fusion.out_dim, cfg.head_hidden, cfg.head_dropout, ego_speed=cfg.head_ego_speed)]
        super().__init__(cfg, enc, num_agents, stages)
        self.uses_tokens = cfg.communicate and cfg.selection
        self.log_var_bound = enc.log_var_bound

    def losses(self, td: TensorDictBase):
        """Eq. 8 made well-posed: BCE + lambda * mean(u + exp(-u) - 1) over available (agent, modality).

        The paper's sum of u alone is unbounded below; adding the precision
        exp(-u) gives a regulariser with its minimum at u = 0 that still grows
        like u for large u (docs/method.md).
        """
        out = super().losses(td)
        reg, count = 0.0, 0.0
        for m in self.modalities:
            u = td.get(S.log_var_key(m))
            avail = (td.get(C.available_key(m)) & td.get(C.VALID)).float()
            reg = reg + ((u + torch.exp(-u) - 1).mean(-1) * avail).sum()
            count = count + avail.sum()
        out["loss_uncertainty"] = self.cfg.uncertainty_weight * reg / max(float(count), 1.0)
        if self.uses_tokens and self.cfg.comm_weight > 0:
            out["loss_communication"] = self.cfg.comm_weight * self.expected_kib_per_link(td)
        return out

    def expected_kib_per_link(self, td: TensorDictBase) -> torch.Tensor:
        """E[KiB received per link] under the policy's accept probabilities (differentiable in theta).

        The paper's Eq. 8 has no bandwidth term, and without one nothing asks
        the policy to reject: trained policies accepted every modality
        (docs/method.md). This prices each accepted modality at its bytes.
        """
        link = self.links(td)
        eligible = S.eligible(td, self.modalities) & link[..., None]  # [B, A, M]
        prob = torch.stack([td.get(S.accept_prob_key(m)) for m in self.modalities], dim=-1)
        kib = (prob * eligible).sum(-1) * self._bytes_per_modality() / 1024
        return kib.sum() / link.sum().clamp_min(1)

    def _bytes_per_modality(self) -> int:
        return (2 if self.cfg.bayesian_fusion else 1) * self.feature_dim * self.cfg.bytes_per_value  # f (+ u)

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        """Tokens (one scalar per modality, when the policy needs them) + f and u of each accepted modality."""
        bpv = self.cfg.bytes_per_value
        link = self.links(td).float()
        if not self.cfg.communicate:
            return torch.zeros_like(link)
        accepted = torch.stack([td.get(S.select_key(m)).detach() for m in self.modalities], dim=-1).sum(-1)
        per_modality = self._bytes_per_modality()
        tokens = len(self.modalities) * bpv if self.uses_tokens else 0
        return link * (tokens + accepted * per_modality)


for _name in ("a2maml", "single_agent", "a2maml_wo_selection", "a2maml_wo_bayesian", "a2maml_wo_both"):
    register_method(_name, A2MAMLConfig)(A2MAML)
