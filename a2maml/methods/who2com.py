"""Who2com (Liu et al., ICRA 2020) as an agent-level baseline: a handshake picks ONE supporter.

Every agent compresses its embedding e_i into a small query q_i and a key k_i.
The ego (requester) broadcasts q_0; each linked collaborator j (supporter)
answers with k_j; the ego scores them with general (bilinear) attention,
Who2com's handshake communication (general attention):

    s_j = k_j^T W_g q_0,      alpha = softmax_{j in links}(s)       (the ego's own key is NOT scored)

Training (soft):   fused = [e_0, sum_j alpha_j e_j]
Evaluation (hard): j* = argmax_j s_j; only j* sends its message:  fused = [e_0, e_{j*}]
                   (no supporter term when nobody is linked).

Selection is per agent: a chosen supporter sends all its modalities (its whole
message), an unchosen one none. The stage writes ``("agents", "link_weight")``
(alpha, or the one-hot choice at evaluation), ``("agents", "link_used")``
(whose message the ego used) and, per modality, ``("agents", m, "select")`` so
the common metrics report accept rates.

Sizes: the reference has query 8 and key 1024 for a 256 x 16 x 16 feature
map; we keep the query at 8 and scale the key to 64 = the per-modality
feature width D, so a key stays smaller than the message (M x D + M values).
This module also holds the handshake and masked softmax When2com reuses.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from .. import contract as C
from ..models import stages as S
from .base import EncoderConfig, Method, MethodConfig, agent_level_stages, collaborator_links, register_method

FUSED_EMBEDDING = (S.FUSED, "embedding")
AGENT_EMBEDDING = (C.AGENTS, "embedding")
LINK_WEIGHT = (C.AGENTS, "link_weight")  # float [B, A]: weight of each agent's message in the fusion
LINK_USED = (C.AGENTS, "link_used")  # bool [B, A]: the ego used this collaborator's message (slot 0 False)


@dataclass
class Who2comConfig(MethodConfig):
    query_dim: int
    key_dim: int
    handshake_hidden: int  # hidden width of the query and key generators


def masked_softmax(scores: torch.Tensor, mask: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Softmax over the entries where ``mask`` is True; 0 elsewhere and on all-False rows (no NaN)."""
    filled = scores.masked_fill(~mask, float("-inf"))
    filled = torch.where(mask.any(dim, keepdim=True), filled, torch.zeros_like(filled))
    return filled.softmax(dim) * mask


def write_selection(td: TensorDictBase, modalities: Sequence[str], used: torch.Tensor) -> None:
    """Per-modality ``select`` keys of an agent-level choice: all modalities of a used agent, the ego's own."""
    agent_used = used.clone()
    agent_used[:, 0] = True
    for m in modalities:  # M <= 2 key writes, no compute loop
        td.set(S.select_key(m), (agent_used & td.get(C.available_key(m))).float())


class Handshake(nn.Module):
    """Query and key generators and the general-attention score s_j = k_j^T W_g q_0 (Who2com)."""

    def __init__(self, embed_dim: int, query_dim: int, key_dim: int, hidden: int):
        super().__init__()
        self.query_net = nn.Sequential(nn.Linear(embed_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, query_dim))
        self.key_net = nn.Sequential(nn.Linear(embed_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, key_dim))
        self.w_general = nn.Parameter(torch.randn(key_dim, query_dim) / (key_dim * query_dim) ** 0.5)

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        """[B, A, E] -> [B, A] score of every agent's key against the ego's query."""
        query = self.query_net(embedding[:, 0])  # [B, Q], broadcast by the ego
        keys = self.key_net(embedding)  # [B, A, K], one per agent
        return torch.einsum("bak,kq,bq->ba", keys, self.w_general, query)


class Who2comFusion(S.Stage):
    """Soft attention over supporters while training, argmax (exactly one supporter) at evaluation."""

    def __init__(self, modalities: Sequence[str], embed_dim: int, query_dim: int, key_dim: int, hidden: int):
        super().__init__()
        self.modalities = list(modalities)
        self.handshake = Handshake(embed_dim, query_dim, key_dim, hidden)
        self.out_dim = 2 * embed_dim
        self.in_keys = [AGENT_EMBEDDING, C.VALID, C.IN_RANGE] + [C.available_key(m) for m in self.modalities]
        self.out_keys = [FUSED_EMBEDDING, LINK_WEIGHT, LINK_USED] + [S.select_key(m) for m in self.modalities]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        embedding = td.get(AGENT_EMBEDDING)
        link = collaborator_links(td)
        scores = self.handshake(embedding)
        if self.training:
            weight = masked_softmax(scores, link)
            used = link
        else:
            best = scores.masked_fill(~link, float("-inf")).argmax(dim=1)
            weight = torch.nn.functional.one_hot(best, link.shape[1]).to(embedding.dtype) * link
            used = weight > 0
        support = torch.einsum("ba,bae->be", weight, embedding)
        td.set(FUSED_EMBEDDING, torch.cat([embedding[:, 0], support], dim=-1))
        td.set(LINK_WEIGHT, weight)
        td.set(LINK_USED, used)
        write_selection(td, self.modalities, used)
        return td


def handshake_package_bytes(method: Method, td: TensorDictBase) -> torch.Tensor:
    """Received by the ego from each collaborator: its key (always, if linked) + its message if used.

    The ego's broadcast query is sent, not received, so it is not counted. The
    message is the agent's M x D features plus its M availability flags.
    """
    if LINK_USED not in td.keys(include_nested=True):
        raise KeyError(f"package_bytes needs {LINK_USED}: run the method's forward on the batch first")
    link = method.links(td).float()
    message = len(method.modalities) * (method.feature_dim + 1)
    used = td.get(LINK_USED).float() * link
    return (link * method.cfg.key_dim + used * message) * method.cfg.bytes_per_value


class Who2com(Method):
    def __init__(self, cfg: Who2comConfig, enc: EncoderConfig, num_agents: int):
        fusion = Who2comFusion(list(enc.modalities), cfg.fusion_dim, cfg.query_dim, cfg.key_dim, cfg.handshake_hidden)
        super().__init__(cfg, enc, num_agents, agent_level_stages(cfg, enc, fusion, fusion.out_dim))
        self.fusion = fusion

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        return handshake_package_bytes(self, td)


register_method("who2com", Who2comConfig)(Who2com)
