"""Where2comm (Hu et al., NeurIPS 2022) as a map-level baseline: what to send, cell by cell.

Where2comm's idea is spatial: each agent's detection head gives a confidence map over the
shared BEV grid, the ego broadcasts a request map (where it is itself unsure), and a collaborator
sends only the cells where its confidence and the ego's request are both high, as a sparse map
with the cells' indices; the ego fuses each cell by attention over the agents that sent it.
Here, on the shared encoders (Gaussian encoders used at their mean):

    c_i      = sigmoid(probe(f_i))              per cell of agent i's LiDAR f map [C, h, w]
    r_0      = 1 - c_0                          the ego's request map
    send_i   = c_i * r_0 > tau                  cells collaborator i sends (tau = confidence_threshold)
    a_i(x)   = softmax_i(q(f_0(x)) . k(f_i(x)) / sqrt(d))  over the ego and the senders of cell x
    f(x)     = sum_i a_i(x) f_i(x)

The confidence map c is the hazard map loss's probe (``method.hazard_map_weight``, on by default):
it is trained to say which cells hold returns off the hazard, as Where2comm's confidence is its
detector's heatmap, so the selection is not learned through the task loss (Where2comm's is not
either). A camera feature is a vector, with no cells: it is sent whole by every linked
collaborator and fused by the same attention over agents (Where2comm has no camera selection).
The ego's request is broadcast, so it is sent, not received, and not counted (as Who2com's query);
a collaborator's message is its sent cells' values and a bitmask of which cells they are.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn

from .. import contract as C
from ..models import stages as S
from .base import EncoderConfig, Method, MethodConfig, build_encoders, feature_layout, register_method


@dataclass
class Where2commConfig(MethodConfig):
    confidence_threshold: float  # tau: a cell is sent where confidence x the ego's request exceeds it
    attention_dim: int  # d: width of the per-cell attention's query and key
    ego_skip: bool  # the head also sees the ego's own features (as A2MAML's default)


class SpatialConfidenceFusion(S.Stage):
    """Where2comm's selection and per-cell attention fusion; writes the fused keys ModalityFusion reads
    and, per agent and modality, the share of its cells it sends (``C.select_key``: 1 for a whole
    vector, 0 for nothing)."""

    def __init__(self, modalities, layout: dict[str, tuple], attention_dim: int, threshold: float):
        super().__init__()
        if not 0.0 <= threshold < 1.0:
            raise ValueError(f"method.confidence_threshold must be in [0, 1), got {threshold}")
        self.modalities, self.layout, self.threshold = list(modalities), dict(layout), float(threshold)
        self.__dict__["confidence"] = None  # attach_confidence
        # evaluation only: another threshold for one point of the byte curve (a2maml/byte_curve.py)
        self.accept_threshold: float | None = None
        width = {m: self.layout[m][0] for m in self.modalities}  # channels of a map, D of a vector
        self.query = nn.ModuleDict({m: nn.Linear(width[m], attention_dim, bias=False) for m in self.modalities})
        self.key = nn.ModuleDict({m: nn.Linear(width[m], attention_dim, bias=False) for m in self.modalities})
        self.in_keys = [k for m in self.modalities for k in (C.feature_key(m), C.available_key(m))] + [C.VALID, C.IN_RANGE]
        self.out_keys = [C.fused_key(m, leaf) for m in self.modalities for leaf in (C.FUSED_FEATURE, C.FUSED_PRESENT)] \
            + [C.select_key(m) for m in self.modalities]

    def attach_confidence(self, probe: nn.Module | None) -> None:
        """The confidence map's 1x1 convolution: the objective's hazard map probe, held without
        registering it a second time in the state dict."""
        maps = [m for m in self.modalities if len(self.layout[m]) > 1]
        if maps and probe is None:
            raise ValueError(f"where2comm selects cells of the {maps} maps by their confidence, the hazard map "
                             "probe: it needs method.hazard_map_weight > 0 (simulator data)")
        self.__dict__["confidence"] = probe

    def _cells(self, td: TensorDictBase, m: str):
        """(tokens [B, cells, A, width], sources [B, cells, A] bool, sent share [B, A]) of modality m."""
        f = td.get(C.feature_key(m))
        b, a = f.shape[:2]
        link = S.collaborator_links(td)
        source = S.eligible_sources(td, [m])[..., 0] & torch.cat([torch.ones_like(link[:, :1]), link[:, 1:]], 1)
        if len(self.layout[m]) == 1:  # a vector: one "cell", sent whole
            return f[:, None], source[:, None], source.float()
        c, h, w = self.layout[m]
        fm = f.view(b, a, c, h, w)
        with torch.no_grad():  # the selection takes no gradient (the probe learns from the hazard map loss)
            conf = torch.sigmoid(self.confidence(fm.flatten(0, 1).float())).view(b, a, h, w)
        threshold = self.threshold if self.accept_threshold is None or self.training else self.accept_threshold
        send = (conf * (1.0 - conf[:, :1]) > threshold) & source[..., None, None]
        send[:, 0] = source[:, 0, None, None]  # the ego holds its own map whole
        share = send.flatten(2).float().mean(-1)
        return fm.permute(0, 3, 4, 1, 2).reshape(b, h * w, a, c), send.permute(0, 2, 3, 1).reshape(b, h * w, a), share

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        for m in self.modalities:  # M <= 2: a vector and a map differ in shape, each is batched over cells and agents
            tokens, sources, share = self._cells(td, m)
            q = self.query[m](tokens[:, :, :1])  # the ego's cell asks [B, X, 1, d]
            score = (q * self.key[m](tokens)).sum(-1) / math.sqrt(q.shape[-1])  # [B, X, A]
            score = score.masked_fill(~sources, float("-inf"))
            anyone = sources.any(-1, keepdim=True)
            weight = torch.where(anyone, torch.softmax(torch.where(anyone, score, torch.zeros_like(score)), -1),
                                 torch.zeros_like(score))
            fused = (weight[..., None] * tokens).sum(2)  # [B, X, width]
            if len(self.layout[m]) > 1:
                c, h, w = self.layout[m]
                fused = fused.view(-1, h, w, c).permute(0, 3, 1, 2).reshape(fused.shape[0], -1)
            else:
                fused = fused[:, 0]
            td.set(C.fused_key(m, C.FUSED_FEATURE), fused)
            td.set(C.fused_key(m, C.FUSED_PRESENT), anyone.any(1)[:, 0])
            td.set(C.select_key(m), share)
        return td


class Where2comm(Method):
    def __init__(self, cfg: Where2commConfig, enc: EncoderConfig, num_agents: int, brake_weight=None):
        encoders = build_encoders(enc, sample=False)
        layout = feature_layout(encoders)
        mods = list(enc.modalities)
        fusion = S.ModalityFusion(mods, enc.feature_dim, cfg.fusion_dim, ego_skip=cfg.ego_skip, layout=layout)
        head = S.PredictionHead(fusion.out_dim, cfg.head_hidden, cfg.head_dropout, ego_speed=cfg.head_ego_speed)
        spatial = SpatialConfidenceFusion(mods, layout, cfg.attention_dim, cfg.confidence_threshold)
        super().__init__(cfg, enc, num_agents, [*encoders, spatial, fusion, head], brake_weight=brake_weight)
        # Method builds the objective, whose hazard map probe is the confidence map
        spatial.attach_confidence(self.objective.terms["hazard_map"].probe if "hazard_map" in self.objective.terms
                                  else None)
        self.layout = layout

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        """Per linked collaborator and modality: a vector's D values; a map's sent cells x C values and
        a bitmask of its h x w cells."""
        link = self.links(td).float()
        total = torch.zeros_like(link)
        bpv = self.cfg.bytes_per_value
        for m in self.modalities:  # M <= 2 sizes
            share = td.get(C.select_key(m)).float()
            shape = self.layout[m]
            if len(shape) == 1:
                total = total + share * shape[0] * bpv
            else:
                c, h, w = shape
                cells = share * (h * w)
                total = total + cells * c * bpv + (cells > 0).float() * math.ceil(h * w / 8)
        return link * total


register_method("where2comm", Where2commConfig)(Where2comm)

__all__ = ["Where2comm", "Where2commConfig", "SpatialConfidenceFusion"]
