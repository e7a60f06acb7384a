"""V2VNet (Wang et al., ECCV 2020) as an agent-level baseline: a GNN over every agent in range.

The shared stages (Gaussian encoders used at their mean, ``AgentEmbedding``)
give each agent i an embedding e_i; the ego receives every collaborator's
message and runs K rounds of message passing over the fully connected graph
of agents in range (V2VNet's spatially aware GNN: message, aggregation and
ConvGRU update equations, here on vectors), all on the receiver:

    h_i^0     = e_i                                      (optionally compressed to E/r and back)
    m_ij^k    = ReLU(W_e [h_i^k, h_j^k, T(pose_j -> i)])  combine neighbour j's message with i's state
    a_i^k     = mean_{j in N(i)} m_ij^k                   (masked mean over neighbours; max as option)
    h_i^{k+1} = GRUCell([a_i^k, h_i^k], h_i^k)            hidden state kept across rounds

T(pose_j -> i) is j's pose in i's frame (dx, dy scaled, sin and cos of the
relative yaw): our vector analogue of V2VNet's spatial warping of BEV maps.
The ego's final state h_0^K goes to the shared prediction head.

Differences from the references (docs/methods.md): OpenCOOD's ConvGRU gets no
hidden state each round (a gated layer); here the GRU keeps a real hidden
state, the faithful vector version. The K rounds are the only Python loop.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn

from .. import contract as C
from ..models import stages as S
from .base import EncoderConfig, Method, MethodConfig, agent_level_stages, register_method



@dataclass
class V2VNetConfig(MethodConfig):
    rounds: int  # K message-passing rounds
    aggregation: str  # mean | max over neighbours
    compression_ratio: int  # r: the message is compressed to E / r values; 1 = off
    pose_scale: float  # metres -> network units for the relative pose


def relative_pose_features(pose: torch.Tensor, scale: float) -> torch.Tensor:
    """[B, A, 3] poses (x, y, yaw in the ego frame) -> [B, A, A, 4]: agent j in agent i's frame.

    Entry [b, i, j] = (dx / scale, dy / scale, sin(dyaw), cos(dyaw)) where (dx, dy)
    is j's position minus i's, rotated into i's heading, and dyaw = yaw_j - yaw_i.
    """
    xy, yaw = pose[..., :2], pose[..., 2]
    delta = xy[:, None, :, :] - xy[:, :, None, :]  # [B, i, j, 2]
    cos_i, sin_i = torch.cos(yaw)[:, :, None], torch.sin(yaw)[:, :, None]
    dx = cos_i * delta[..., 0] + sin_i * delta[..., 1]
    dy = -sin_i * delta[..., 0] + cos_i * delta[..., 1]
    dyaw = yaw[:, None, :] - yaw[:, :, None]
    return torch.stack([dx / scale, dy / scale, torch.sin(dyaw), torch.cos(dyaw)], dim=-1)


class V2VGraphFusion(S.Stage):
    """K rounds of V2VNet message passing over agents in range; writes the ego's final state."""

    def __init__(self, embed_dim: int, rounds: int = 2, aggregation: str = "mean", compression_ratio: int = 1,
                 pose_scale: float = 50.0):
        super().__init__()
        if aggregation not in ("mean", "max"):
            raise ValueError(f"v2vnet aggregation must be 'mean' or 'max', got {aggregation!r}")
        if rounds < 1:
            raise ValueError(f"v2vnet needs at least one round, got rounds={rounds}")
        if compression_ratio < 1 or embed_dim % compression_ratio:
            raise ValueError(f"compression_ratio must be >= 1 and divide the embedding width {embed_dim}")
        self.rounds, self.aggregation, self.pose_scale = rounds, aggregation, pose_scale
        self.compressed_dim = embed_dim // compression_ratio
        if compression_ratio > 1:  # sender-side compression, receiver-side decompression
            self.compress = nn.Linear(embed_dim, self.compressed_dim)
            self.decompress = nn.Linear(self.compressed_dim, embed_dim)
        else:
            self.compress = self.decompress = None
        self.edge = nn.Linear(2 * embed_dim + 4, embed_dim)  # [h_i, h_j, T(pose_j -> i)] -> E
        self.gru = nn.GRUCell(2 * embed_dim, embed_dim)
        self.embed_dim = embed_dim
        self.in_keys = [C.AGENT_EMBEDDING, C.POSE, C.VALID, C.IN_RANGE]
        self.out_keys = [C.FUSED_EMBEDDING]

    def _aggregate(self, messages: torch.Tensor, edge: torch.Tensor) -> torch.Tensor:
        """messages [B, i, j, E], edge [B, i, j] -> [B, i, E]; nodes without neighbours get 0."""
        if self.aggregation == "mean":
            weight = edge.to(messages.dtype)[..., None]
            return (messages * weight).sum(2) / weight.sum(2).clamp_min(1.0)
        masked = messages.masked_fill(~edge[..., None], float("-inf")).amax(2)
        return torch.where(edge.any(2)[..., None], masked, torch.zeros_like(masked))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        h = td.get(C.AGENT_EMBEDDING)
        b, a, e = h.shape
        if self.compress is not None:
            h = self.decompress(self.compress(h))
        node = td.get(C.VALID) & td.get(C.IN_RANGE)
        node = torch.cat([torch.ones_like(node[:, :1]), node[:, 1:]], dim=1)  # the ego is always a node
        not_self = ~torch.eye(a, dtype=torch.bool, device=h.device)
        edge = node[:, :, None] & node[:, None, :] & not_self  # [B, i receives, j sends]
        pose = relative_pose_features(td.get(C.POSE).to(h.dtype), self.pose_scale)
        h = h * node[..., None]
        for _ in range(self.rounds):  # the only loop: message-passing rounds
            pair = torch.cat([h[:, :, None].expand(b, a, a, e), h[:, None].expand(b, a, a, e), pose], dim=-1)
            messages = torch.relu(self.edge(pair))
            aggregated = self._aggregate(messages, edge)
            h = self.gru(torch.cat([aggregated, h], dim=-1).reshape(b * a, 2 * e), h.reshape(b * a, e)).view(b, a, e)
            h = h * node[..., None]  # absent agents hold no state
        td.set(C.FUSED_EMBEDDING, h[:, 0])
        return td


class V2VNet(Method):
    def __init__(self, cfg: V2VNetConfig, enc: EncoderConfig, num_agents: int, brake_weight=None):
        graph = V2VGraphFusion(cfg.fusion_dim, cfg.rounds, cfg.aggregation, cfg.compression_ratio, cfg.pose_scale)
        super().__init__(cfg, enc, num_agents, agent_level_stages(cfg, enc, graph, cfg.fusion_dim), brake_weight=brake_weight)
        self.graph = graph

    def message_values(self) -> int:
        """Values one collaborator sends: its message (features + availability flags, or the
        compressed embedding) plus its pose (x, y, yaw)."""
        if self.cfg.compression_ratio > 1:
            return self.graph.compressed_dim + 3
        return sum(self.feature_sizes.values()) + len(self.modalities) + 3

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        """Every collaborator in range sends one message; the K rounds run on the receiver."""
        return self.links(td).float() * (self.message_values() * self.cfg.bytes_per_value)


register_method("v2vnet", V2VNetConfig)(V2VNet)

__all__ = ["V2VNet", "V2VNetConfig", "V2VGraphFusion", "relative_pose_features"]
