"""When2com (Liu et al., CVPR 2020) as an agent-level baseline: learn when and whom to talk to.

The handshake of Who2com (query/key generators, general attention) but the
ego's own key is scored too (When2com's attention with self-attention
included), over the ego and its links L:

    s_j = k_j^T W_g q_0,   alpha = softmax_{j in {0} u L}(s)   (+ optional diagonal bias on alpha_0)

Training (soft):        fused = sum_{j in {0} u L} alpha_j e_j
Evaluation (activated): keep the links with alpha_j > threshold, WITHOUT renormalising:
                        fused = sum_j 1[alpha_j > threshold] alpha_j e_j     (the ego included)

"When": if only the ego's weight passes the threshold, nothing is requested
(no communication); "who": several collaborators can pass it. As in the
reference, the ego's own term is also subject to the threshold. coperception
adds 0.001 to the ego's (diagonal) weight; ``ego_bias`` reproduces it (0 = off).

Writes ``("agents", "link_weight")`` (the weights used), ``("agents", "link_used")``
and per-modality ``select`` keys, like Who2com.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase

from .. import contract as C
from ..models import stages as S
from .base import EncoderConfig, Method, MethodConfig, agent_level_stages, register_method
from .base import collaborator_links
from .handshake import LINK_USED, LINK_WEIGHT, Handshake, handshake_package_bytes, masked_softmax, write_selection


@dataclass
class When2comConfig(MethodConfig):
    query_dim: int
    key_dim: int
    handshake_hidden: int
    threshold: float  # activated-mode link threshold at evaluation
    ego_bias: float  # added to the ego's attention weight (coperception: 0.001)


class When2comFusion(S.Stage):
    """Soft attention over the ego and its links while training; thresholded links at evaluation."""

    def __init__(self, modalities: Sequence[str], embed_dim: int, query_dim: int, key_dim: int, hidden: int,
                 threshold: float = 0.2, ego_bias: float = 0.0):
        super().__init__()
        self.modalities = list(modalities)
        self.handshake = Handshake(embed_dim, query_dim, key_dim, hidden)
        self.threshold, self.ego_bias = threshold, ego_bias
        self.out_dim = embed_dim
        self.in_keys = [C.AGENT_EMBEDDING, C.VALID, C.IN_RANGE] + [C.available_key(m) for m in self.modalities]
        self.out_keys = [C.FUSED_EMBEDDING, LINK_WEIGHT, LINK_USED] + [C.select_key(m) for m in self.modalities]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        embedding = td.get(C.AGENT_EMBEDDING)
        link = collaborator_links(td)
        participants = link.clone()
        participants[:, 0] = True  # the ego scores its own key
        weight = masked_softmax(self.handshake(embedding), participants)
        if self.ego_bias:
            ego = torch.zeros_like(weight)
            ego[:, 0] = self.ego_bias
            weight = weight + ego
        if self.training:
            used = link
        else:
            weight = weight * (weight > self.threshold)
            used = link & (weight > 0)
        td.set(C.FUSED_EMBEDDING, torch.einsum("ba,bae->be", weight, embedding))
        td.set(LINK_WEIGHT, weight)
        td.set(LINK_USED, used)
        write_selection(td, self.modalities, used)
        return td


class When2com(Method):
    def __init__(self, cfg: When2comConfig, enc: EncoderConfig, num_agents: int, brake_weight=None):
        fusion = When2comFusion(list(enc.modalities), cfg.fusion_dim, cfg.query_dim, cfg.key_dim,
                                cfg.handshake_hidden, cfg.threshold, cfg.ego_bias)
        super().__init__(cfg, enc, num_agents, agent_level_stages(cfg, enc, fusion, fusion.out_dim), brake_weight=brake_weight)
        self.fusion = fusion

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        """Each linked collaborator's key, plus the message of every kept link (all of them while training)."""
        return handshake_package_bytes(self, td)


register_method("when2com", When2comConfig)(When2com)
