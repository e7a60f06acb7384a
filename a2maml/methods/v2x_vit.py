"""V2X-ViT (Xu et al., ECCV 2022) as an agent-level baseline: a heterogeneous transformer over agent tokens.

Each agent i is a token: its embedding e_i (shared stages) plus an embedding of
its prior (pose in the ego frame and speed, the vector analogue of V2X-ViT's
spatial warping and velocity prior) plus the delay-aware positional encoding
of V2X-ViT (its delay-aware positional encoding), a sinusoid of the time delay passed through a linear layer:

    x_i = e_i + MLP(x_i/s, y_i/s, sin yaw_i, cos yaw_i, v_i/s_v) + W_t DTE(dt_i)

Then L layers of pre-norm residual blocks (HMSA, then a feed-forward block).
Heterogeneous multi-agent self-attention (V2X-ViT's HMSA) has type-dependent
projections and one W_att, W_msg per relation (t_i, t_j):

    att_ij = softmax_j( (Q_{t_i} x_i) W_att(t_i, t_j) (K_{t_j} x_j)^T / sqrt(d) ),  j present and in range
    out_i  = A_{t_i}( concat_heads sum_j att_ij W_msg(t_i, t_j) V_{t_j} x_j )

Types: ego and collaborator. V2X-ViT's types are vehicle and infrastructure;
our simulator has no roadside units, so that distinction does not exist here.
Type-indexed weights are applied with one-hot einsums (no loop over agents).
The ego's output token goes to the head.

Omitted: the multi-scale window attention with split-attention gating works
over the spatial positions of BEV maps; our per-agent features are vectors
without spatial positions, so it has nothing to attend over (docs/methods.md).
The delay is 0 in our synchronous simulator; the encoding is kept and reads
``("agents", "delay")`` (seconds) when a batch has it, else zeros.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn

from .. import contract as C
from ..models import stages as S
from .base import EncoderConfig, Method, MethodConfig, agent_level_stages, register_method

EGO, COLLABORATOR = 0, 1
NUM_TYPES = 2


@dataclass
class AttentionStackConfig(MethodConfig):
    """The agent-level attention stack that V2X-ViT and the sensor-blind control share."""

    layers: int
    heads: int
    dropout: float
    ffn_dim: int
    pose_scale: float  # metres -> network units
    speed_scale: float  # m/s -> network units


@dataclass
class V2XViTConfig(AttentionStackConfig):
    delay_scale: float  # seconds -> the sinusoid's time unit (V2X-ViT counts 100 ms steps)


def sinusoidal_encoding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """[...] -> [..., dim]: sin/cos of t / 10000^(2c/dim) on even/odd channels (V2X-ViT's delay encoding)."""
    half = torch.arange(0, dim, 2, device=t.device, dtype=t.dtype)
    angle = t[..., None] / torch.pow(10000.0, half / dim)
    return torch.stack([torch.sin(angle), torch.cos(angle)], dim=-1).flatten(-2)[..., :dim]


def typed_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, types: torch.Tensor) -> torch.Tensor:
    """x [B, A, I], weight [T, I, O], bias [T, O], types one-hot [B, A, T] -> [B, A, O]."""
    return torch.einsum("bai,tio,bat->bao", x, weight, types) + types @ bias


def attention_inputs(td: TensorDictBase, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For tokens x [B, A, E]: the agents that may be attended [B, A] (the ego, and every
    collaborator present and in range) and the one-hot agent types [B, A, T] (ego, collaborator)."""
    b, a = x.shape[:2]
    present = td.get(C.VALID) & td.get(C.IN_RANGE)
    present = torch.cat([torch.ones_like(present[:, :1]), present[:, 1:]], dim=1)
    agent_type = torch.full((a,), COLLABORATOR, dtype=torch.long, device=x.device)
    agent_type[0] = EGO
    types = nn.functional.one_hot(agent_type, NUM_TYPES).to(x.dtype).expand(b, a, NUM_TYPES)
    return present, types


def pose_speed_code(pose: torch.Tensor, speed: torch.Tensor, pose_scale: float, speed_scale: float) -> torch.Tensor:
    """[B, A, 5]: x / s, y / s, sin yaw, cos yaw, v / s_v: V2X-ViT's pose and speed prior input."""
    return torch.stack([pose[..., 0] / pose_scale, pose[..., 1] / pose_scale, torch.sin(pose[..., 2]),
                        torch.cos(pose[..., 2]), speed / speed_scale], dim=-1)


def attend_to_ego(layers, norm: nn.Module, td: TensorDictBase, x: torch.Tensor) -> torch.Tensor:
    """The V2X-ViT layers over agent tokens x [B, A, E], masked to the agents present; the ego's
    normalised output token [B, E]."""
    present, types = attention_inputs(td, x)
    for layer in layers:  # depth, not agents
        x = layer(x, types, present)
    return norm(x[:, 0])


class HeterogeneousAttention(nn.Module):
    """HMSA: type-dependent Q, K, V and output projections, relation-dependent W_att and W_msg."""

    def __init__(self, dim: int, heads: int, dropout: float):
        super().__init__()
        if dim % heads:
            raise ValueError(f"v2x_vit: heads={heads} must divide the embedding width {dim}")
        self.heads, self.head_dim = heads, dim // heads
        t, h, d = NUM_TYPES, heads, self.head_dim
        self.qkv_weight = nn.Parameter(torch.randn(t, dim, 3 * dim) / dim ** 0.5)
        self.qkv_bias = nn.Parameter(torch.zeros(t, 3 * dim))
        # identity plus noise: at initialisation HMSA is ordinary multi-head attention
        self.w_att = nn.Parameter(torch.eye(d).expand(t, t, h, d, d) + 0.02 * torch.randn(t, t, h, d, d))
        self.w_msg = nn.Parameter(torch.eye(d).expand(t, t, h, d, d) + 0.02 * torch.randn(t, t, h, d, d))
        self.out_weight = nn.Parameter(torch.randn(t, dim, dim) / dim ** 0.5)
        self.out_bias = nn.Parameter(torch.zeros(t, dim))
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, types: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """x [B, A, E], types one-hot [B, A, T], present [B, A] bool (keys that may be attended)."""
        b, a, _ = x.shape
        q, k, v = typed_linear(x, self.qkv_weight, self.qkv_bias, types).view(b, a, 3, self.heads, -1).unbind(2)
        # q_i W_att(t_i, t) for every sender type t, then pick t = t_j inside the score
        q_att = torch.einsum("bihd,sthde,bis->bithe", q, self.w_att, types)
        scores = torch.einsum("bithe,bjhe,bjt->bhij", q_att, k, types) / math.sqrt(self.head_dim)
        scores = scores.masked_fill(~present[:, None, None, :], float("-inf"))
        att = self.dropout(scores.softmax(-1))
        # W_msg(s, t_j) v_j for every receiver type s, then pick s = t_i
        messages = torch.einsum("bjhd,sthde,bjt->bjshe", v, self.w_msg, types)
        out = torch.einsum("bhij,bjshe,bis->bihe", att, messages, types).reshape(b, a, -1)
        return typed_linear(out, self.out_weight, self.out_bias, types)


class V2XViTLayer(nn.Module):
    """Pre-norm residual HMSA then a feed-forward block (window attention omitted: vector features)."""

    def __init__(self, dim: int, heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.attention_norm = nn.LayerNorm(dim)
        self.attention = HeterogeneousAttention(dim, heads, dropout)
        self.ffn_norm = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_dim, dim))
        self.dropout = nn.Dropout(dropout)

    def forward(self, x, types, present):
        x = x + self.dropout(self.attention(self.attention_norm(x), types, present))
        return x + self.dropout(self.ffn(self.ffn_norm(x)))


class V2XViTFusion(S.Stage):
    """Agent tokens with prior and delay embeddings -> L HMSA layers -> the ego's token."""

    def __init__(self, dim: int, layers: int, heads: int, ffn_dim: int, dropout: float,
                 pose_scale: float, speed_scale: float, delay_scale: float):  # defaults: conf/method/v2x_vit.yaml
        super().__init__()
        self.dim = dim
        self.pose_scale, self.speed_scale, self.delay_scale = pose_scale, speed_scale, delay_scale
        self.prior = nn.Sequential(nn.Linear(5, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
        self.delay = nn.Linear(dim, dim)
        self.layers = nn.ModuleList(V2XViTLayer(dim, heads, ffn_dim, dropout) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)
        self.in_keys = [C.AGENT_EMBEDDING, C.POSE, C.SPEED, C.VALID, C.IN_RANGE]
        # also reads C.DELAY where the batch holds it (zero delay otherwise)
        self.out_keys = [C.FUSED_EMBEDDING]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        x = td.get(C.AGENT_EMBEDDING)
        b, a, _ = x.shape
        pose, speed = td.get(C.POSE).to(x.dtype), td.get(C.SPEED).to(x.dtype)
        prior = pose_speed_code(pose, speed, self.pose_scale, self.speed_scale)
        delay = td.get(C.DELAY, None)
        delay = torch.zeros(b, a, dtype=x.dtype, device=x.device) if delay is None else delay.to(x.dtype)
        x = x + self.prior(prior) + self.delay(sinusoidal_encoding(delay * self.delay_scale, self.dim))
        td.set(C.FUSED_EMBEDDING, attend_to_ego(self.layers, self.norm, td, x))
        return td


class V2XViT(Method):
    def __init__(self, cfg: V2XViTConfig, enc: EncoderConfig, num_agents: int, brake_weight=None):
        fusion = V2XViTFusion(cfg.fusion_dim, cfg.layers, cfg.heads, cfg.ffn_dim, cfg.dropout, cfg.pose_scale,
                              cfg.speed_scale, cfg.delay_scale)
        super().__init__(cfg, enc, num_agents, agent_level_stages(cfg, enc, fusion, cfg.fusion_dim), brake_weight=brake_weight)

    def message_values(self) -> int:
        """Features + availability flags (M x D + M), pose (3), speed (1) and a timestamp for the delay (1)."""
        return sum(self.feature_sizes.values()) + len(self.modalities) + 5

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        """No selection: every collaborator in range sends its full message."""
        return self.links(td).float() * (self.message_values() * self.cfg.bytes_per_value)


register_method("v2x_vit", V2XViTConfig)(V2XViT)
