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
The handshake itself (shared with When2com) is in ``handshake.py``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase

from .. import contract as C
from ..models import stages as S
from .base import EncoderConfig, Method, MethodConfig, agent_level_stages, collaborator_links, register_method
from .handshake import LINK_USED, LINK_WEIGHT, Handshake, handshake_package_bytes, masked_softmax, write_selection


@dataclass
class Who2comConfig(MethodConfig):
    query_dim: int
    key_dim: int
    handshake_hidden: int  # hidden width of the query and key generators


class Who2comFusion(S.Stage):
    """Soft attention over supporters while training, argmax (exactly one supporter) at evaluation."""

    def __init__(self, modalities: Sequence[str], embed_dim: int, query_dim: int, key_dim: int, hidden: int):
        super().__init__()
        self.modalities = list(modalities)
        self.handshake = Handshake(embed_dim, query_dim, key_dim, hidden)
        self.out_dim = 2 * embed_dim
        self.in_keys = [C.AGENT_EMBEDDING, C.VALID, C.IN_RANGE] + [C.available_key(m) for m in self.modalities]
        self.out_keys = [C.FUSED_EMBEDDING, LINK_WEIGHT, LINK_USED] + [C.select_key(m) for m in self.modalities]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        embedding = td.get(C.AGENT_EMBEDDING)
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
        td.set(C.FUSED_EMBEDDING, torch.cat([embedding[:, 0], support], dim=-1))
        td.set(LINK_WEIGHT, weight)
        td.set(LINK_USED, used)
        write_selection(td, self.modalities, used)
        return td


class Who2com(Method):
    def __init__(self, cfg: Who2comConfig, enc: EncoderConfig, num_agents: int, brake_weight=None):
        fusion = Who2comFusion(list(enc.modalities), cfg.fusion_dim, cfg.query_dim, cfg.key_dim, cfg.handshake_hidden)
        super().__init__(cfg, enc, num_agents, agent_level_stages(cfg, enc, fusion, fusion.out_dim), brake_weight=brake_weight)
        self.fusion = fusion

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        return handshake_package_bytes(self, td)


register_method("who2com", Who2comConfig)(Who2com)
