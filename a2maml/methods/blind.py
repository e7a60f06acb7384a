"""Sensor-blind control (``blind``): everything a collaborative method gets except the sensors.

A benchmark whose labels are predictable from what agents broadcast besides
sensors can be solved without them (a2maml.data.controls).
This method makes that predictability a number in every table: it reads
every agent's pose, speed and sensor availability flags (and which agents
are valid and in range, as a mask), never a pixel or a LiDAR return, and
goes through the same prediction head (with the ego's speed) and the same
trainer as every other method. A method's result means something about its
sensors only where it is clearly above this control (docs/results/README.md).

Each agent i is a metadata token (no sensor feature exists to add it to)

    x_i = MLP(x_i/s, y_i/s, sin yaw_i, cos yaw_i, v_i/s_v, avail_{i,m} for m in the modalities)

and the tokens go through V2X-ViT's attention stack (its ``V2XViTLayer``:
heterogeneous self-attention with ego and collaborator types, then a
feed-forward block), masked to the ego and the collaborators present and in
range; the ego's output token goes to the shared head. So ``v2x_vit`` and
``blind`` differ in one thing, the sensor features in the tokens, and their
AUROC gap is what V2X-ViT's sensors are worth.

No encoders: ``build_encoders`` is not called and no stage reads
``("agents", m, "pixels" | "points" | "mask")`` or a diagnostic key
(tests/test_controls.py checks both, on the stages and on the outputs).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from .. import contract as C
from ..models import stages as S
from .base import EncoderConfig, Method, register_method
from .v2x_vit import AttentionStackConfig, V2XViTLayer, attend_to_ego, pose_speed_code


@dataclass
class BlindConfig(AttentionStackConfig):
    """V2X-ViT's attention stack over what agents broadcast; no delay encoding (no sensor message)."""


class MetadataTokens(S.Stage):
    """Per-agent token from the broadcast metadata: pose, speed, sensor availability flags."""

    def __init__(self, modalities: Sequence[str], dim: int, pose_scale: float = 50.0, speed_scale: float = 10.0):
        super().__init__()
        self.modalities = list(modalities)
        self.pose_scale, self.speed_scale = pose_scale, speed_scale
        self.net = nn.Sequential(nn.Linear(5 + len(self.modalities), dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
        self.in_keys = [C.POSE, C.SPEED, *[C.available_key(m) for m in self.modalities]]
        self.out_keys = [C.AGENT_EMBEDDING]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        pose, speed = td.get(C.POSE).float(), td.get(C.SPEED).float()
        avail = S.stack_keys(td, [C.available_key(m) for m in self.modalities]).float()  # [B, A, M]
        meta = pose_speed_code(pose, speed, self.pose_scale, self.speed_scale)
        td.set(C.AGENT_EMBEDDING, self.net(torch.nan_to_num(torch.cat([meta, avail], dim=-1))))
        return td


class MetadataAttention(S.Stage):
    """L V2X-ViT layers over the metadata tokens of the agents in range -> the ego's token."""

    def __init__(self, dim: int, layers: int, heads: int, ffn_dim: int, dropout: float):  # conf/method/blind.yaml
        super().__init__()
        self.layers = nn.ModuleList(V2XViTLayer(dim, heads, ffn_dim, dropout) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)
        self.in_keys = [C.AGENT_EMBEDDING, C.VALID, C.IN_RANGE]
        self.out_keys = [C.FUSED_EMBEDDING]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set(C.FUSED_EMBEDDING, attend_to_ego(self.layers, self.norm, td, td.get(C.AGENT_EMBEDDING)))
        return td


class Blind(Method):
    def __init__(self, cfg: BlindConfig, enc: EncoderConfig, num_agents: int, brake_weight=None):
        stages = [MetadataTokens(enc.modalities, cfg.fusion_dim, cfg.pose_scale, cfg.speed_scale),
                  MetadataAttention(cfg.fusion_dim, cfg.layers, cfg.heads, cfg.ffn_dim, cfg.dropout),
                  S.PredictionHead(cfg.fusion_dim, cfg.head_hidden, cfg.head_dropout, in_key=C.FUSED_EMBEDDING,
                                   ego_speed=cfg.head_ego_speed)]
        super().__init__(cfg, enc, num_agents, stages, brake_weight=brake_weight)

    def message_values(self) -> int:
        """What a linked collaborator sends: pose (3), speed (1) and one availability flag per modality (M).

        Validity and range are not sent: they are whether the link exists.
        """
        return 3 + 1 + len(self.modalities)

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        """Every collaborator in range sends its metadata; no sensor data."""
        return self.links(td).float() * (self.message_values() * self.cfg.bytes_per_value)


register_method("blind", BlindConfig)(Blind)
