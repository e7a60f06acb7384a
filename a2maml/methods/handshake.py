"""The request/match handshake that Who2com and When2com share, and their selection bookkeeping.

Every agent compresses its embedding into a query and a key; the ego scores
each agent's key against its own query with general attention (Who2com's
"general" scoring). ``masked_softmax`` normalises the scores over the
agents allowed to take part; ``write_selection`` records, per modality,
whose message the ego used, so the common metrics report accept rates.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from .. import contract as C
from .base import Method

LINK_WEIGHT = (C.AGENTS, "link_weight")  # float [B, A]: weight of each agent's message in the fusion
LINK_USED = (C.AGENTS, "link_used")  # bool [B, A]: the ego used this collaborator's message (slot 0 False)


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
        td.set(C.select_key(m), (agent_used & td.get(C.available_key(m))).float())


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


def handshake_package_bytes(method: Method, td: TensorDictBase) -> torch.Tensor:
    """Received by the ego from each collaborator: its key (always, if linked) + its message if used.

    The ego's broadcast query is sent, not received, so it is not counted. The
    message is the agent's M x D features plus its M availability flags.
    """
    if LINK_USED not in td.keys(include_nested=True):
        raise KeyError(f"package_bytes needs {LINK_USED}: run the method's forward on the batch first")
    link = method.links(td).float()
    message = sum(method.feature_sizes.values()) + len(method.modalities)
    used = td.get(LINK_USED).float() * link
    return (link * method.cfg.key_dim + used * message) * method.cfg.bytes_per_value
