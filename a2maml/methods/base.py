"""Method base class and registry: a method is a TensorDictSequential of stages.

A method registers ``(config dataclass, builder)`` under its name; the Hydra
group ``method/`` holds one yaml per method whose defaults list opts into that
dataclass (``<name>_schema``). Adding a baseline = one module file calling
``register_method`` + one yaml. No if/elif over method names anywhere.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn

from .. import contract as C
from ..models import encoders as E
from ..models import stages as S


@dataclass
class EncoderConfig:
    """Schema of the ``encoder/`` group (defaults in conf/encoder/*.yaml)."""

    modalities: list[str]
    rgb_backbone: str
    rgb_widths: list[int]
    rgb_weights_path: str | None
    lidar_backbone: str
    lidar_widths: list[int]
    lidar_points: list[int]
    lidar_k: int
    lidar_max_points: int
    lidar_ground_z: float | None
    feature_dim: int
    log_var_bound: float
    point_scale: float
    lidar_ego_frame: bool  # encode LiDAR returns in the ego frame (via pose) rather than the sensor's
    # the spatial LiDAR encoder (lidar_backbone=bev, issue 15): grid [x_min, x_max, y_min, y_max] in
    # metres in the ego frame, cell size, CNN widths and strides, and C of the f and u maps
    lidar_bev_extent: list[float]
    lidar_bev_cell: float
    lidar_bev_widths: list[int]
    lidar_bev_strides: list[int]
    lidar_bev_channels: int
    norm: str  # the CNN encoders' normalisation: batch | group (per instance; a2maml.models.encoders.conv_norm)


@dataclass
class MethodConfig:
    """Fields every method has (defaults in conf/method/*.yaml)."""

    name: str
    fusion_dim: int
    head_hidden: int
    head_dropout: float
    head_ego_speed: bool  # the ego's speed as an extra head input (Coopernaut's control head has it)
    bytes_per_value: int
    # auxiliary loss (not in the paper, off by default): each source's feature predicts whether its
    # own sensor hits the hazard (the hazard_visible diagnostic), supervising perception (docs/method.md)
    hazard_weight: float


@dataclass
class MethodEntry:
    config_cls: type
    build: Callable[..., "Method"]


METHODS: dict[str, MethodEntry] = {}


def register_method(name: str, config_cls: type):
    def deco(build):
        if name in METHODS:
            raise ValueError(f"method {name!r} registered twice")
        METHODS[name] = MethodEntry(config_cls, build)
        return build

    return deco


def build_method(cfg, enc: EncoderConfig, num_agents: int) -> "Method":
    if cfg.name not in METHODS:
        raise ValueError(f"unknown method {cfg.name!r}; registered: {sorted(METHODS)}")
    return METHODS[cfg.name].build(cfg, enc, num_agents)


def build_encoders(enc: EncoderConfig, sample: bool) -> list[S.GaussianEncoder]:
    """One GaussianEncoder stage per configured modality (Eq. 2)."""
    unknown = [m for m in enc.modalities if m not in C.MODALITIES]
    if unknown or not enc.modalities:
        raise ValueError(f"encoder.modalities must be a non-empty subset of {list(C.MODALITIES)}, got {enc.modalities}")
    tables = {"rgb": (E.RGB_BACKBONES, enc.rgb_backbone, dict(widths=enc.rgb_widths, weights_path=enc.rgb_weights_path,
                                                                   norm=enc.norm)),
              "lidar": (E.LIDAR_BACKBONES, enc.lidar_backbone,
                        dict(widths=enc.lidar_widths, points=enc.lidar_points, k=enc.lidar_k,
                             max_points=enc.lidar_max_points,
                             ground_z=None if enc.lidar_ground_z is None else enc.lidar_ground_z / enc.point_scale,
                             bev_extent=enc.lidar_bev_extent, bev_cell=enc.lidar_bev_cell,
                             bev_widths=enc.lidar_bev_widths, bev_strides=enc.lidar_bev_strides,
                             scale=enc.point_scale, norm=enc.norm))}
    stages = []
    for m in enc.modalities:
        table, name, kwargs = tables[m]
        if name not in table:
            raise ValueError(f"unknown {m} backbone {name!r}; choose from {sorted(table)}")
        if m == "lidar" and len(enc.lidar_bev_extent) != 4:
            raise ValueError(f"encoder.lidar_bev_extent must be [x_min, x_max, y_min, y_max], got "
                             f"{list(enc.lidar_bev_extent)}")
        stages.append(S.GaussianEncoder(m, table[name](**kwargs), enc.feature_dim, enc.log_var_bound,
                                        sample=sample, point_scale=enc.point_scale,
                                        ego_frame=enc.lidar_ego_frame and m == "lidar",
                                        map_channels=enc.lidar_bev_channels))
    return stages


def feature_layout(encoders: Sequence[S.GaussianEncoder]) -> dict[str, tuple]:
    """Each modality's feature shape: (D,) for a vector, (C, h, w) for a map (stored flattened)."""
    return {e.modality: e.map_shape or (e.feature_dim,) for e in encoders}


def collaborator_links(td: TensorDictBase) -> torch.Tensor:
    """[B, A] bool: the collaborators the ego can talk to (valid, in range, not the ego)."""
    link = td.get(C.VALID) & td.get(C.IN_RANGE)
    return torch.cat([torch.zeros_like(link[:, :1]), link[:, 1:]], dim=1)


def agent_level_stages(cfg, enc: EncoderConfig, collaboration, head_in: int) -> list:
    """The agent-level baselines' pipeline: shared encoders (mean feature) -> AgentEmbedding ->
    the method's own collaboration stage (writes ("fused", "embedding")) -> the shared head."""
    encoders = build_encoders(enc, sample=False)
    return [*encoders,
            S.AgentEmbedding(list(enc.modalities), enc.feature_dim, cfg.fusion_dim, feature_layout(encoders)),
            collaboration,
            S.PredictionHead(head_in, cfg.head_hidden, cfg.head_dropout, in_key=(S.FUSED, "embedding"),
                             ego_speed=cfg.head_ego_speed)]


def validate_batch(td: TensorDictBase, modalities: Sequence[str]) -> None:
    """Clear errors for batches that do not follow the data contract (docs/data.md)."""
    if C.AGENTS not in td.keys():
        raise ValueError(f"batch has no {C.AGENTS!r} group; see docs/data.md for the frame layout")
    agents = td.get(C.AGENTS)
    if agents.batch_dims != 2:
        raise ValueError(f"td['agents'] must have batch [B, A], got {tuple(agents.batch_size)}")
    if agents.batch_size[1] < 1:
        raise ValueError("the agents group is empty: the ego (agent 0) must be present")
    have = [m for m in C.MODALITIES if m in agents.keys()]
    missing = [m for m in modalities if m not in have]
    if missing:
        raise ValueError(f"this model uses modalities {list(modalities)} but the batch has only {have}; "
                         f"set encoder.modalities={have} or provide {missing}")
    for key in (C.VALID, C.IN_RANGE, *[C.available_key(m) for m in modalities]):
        if key not in td.keys(include_nested=True):
            raise ValueError(f"batch lacks {key}; see docs/data.md")
    b, a = agents.batch_size
    # the contract's shapes and dtypes (docs/data.md), so a wrong input fails here with its key
    # named rather than deep inside a convolution (issue 12, M9)
    expect = {C.VALID: (torch.bool, 2), C.IN_RANGE: (torch.bool, 2), C.POSE: ("float", 3), C.SPEED: ("float", 2),
              **{C.available_key(m): (torch.bool, 2) for m in modalities}}
    if "rgb" in modalities:
        expect[C.RGB_PIXELS] = (torch.uint8, 5)
    if "lidar" in modalities:
        expect[C.LIDAR_POINTS], expect[C.LIDAR_MASK] = ("float", 4), (torch.bool, 3)
    for key, (dtype, dims) in expect.items():
        if key not in td.keys(include_nested=True):
            raise ValueError(f"batch lacks {key}; see docs/data.md")
        v = td.get(key)
        ok = v.is_floating_point() if dtype == "float" else v.dtype == dtype
        if not ok or v.dim() != dims:
            want = "a floating dtype" if dtype == "float" else str(dtype)
            raise ValueError(f"{key}: expected {want} with {dims} dims [B={b}, A={a}, ...], got {v.dtype} "
                             f"{tuple(v.shape)}; see docs/data.md")
    if C.POSE in expect and td.get(C.POSE).shape[-1] != 3:
        raise ValueError(f"{C.POSE}: the last dimension must be (x, y, yaw), got {tuple(td.get(C.POSE).shape)}")
    if "rgb" in modalities and td.get(C.RGB_PIXELS).shape[2] != 3:
        raise ValueError(f"{C.RGB_PIXELS}: expected 3 colour channels [B, A, 3, H, W], got "
                         f"{tuple(td.get(C.RGB_PIXELS).shape)}")
    if "lidar" in modalities:
        pts, mask = td.get(C.LIDAR_POINTS), td.get(C.LIDAR_MASK)
        if pts.shape[-1] != 3 or pts.shape[:3] != mask.shape:
            raise ValueError(f"{C.LIDAR_POINTS} {tuple(pts.shape)} and {C.LIDAR_MASK} {tuple(mask.shape)} must be "
                             "[B, A, P, 3] and [B, A, P]")
    if b == 0:
        raise ValueError("the batch holds no frame")
    if not bool(td.get(C.VALID)[:, 0].all()):
        raise ValueError("agent slot 0 must be the ego and valid in every frame")


# a broadcast value beyond these is a broken message, not a vehicle: metres of a pose (x, y; yaw
# is an angle), m/s of a speed, seconds of a delay. Far above anything a 150 m link can carry,
# far below what overflows attention (1e30 turned V2X-ViT's logits into NaN)
PLAUSIBLE = {C.POSE: 1.0e4, C.SPEED: 1.0e3, C.DELAY: 1.0e3}


def drop_broken_messages(td: TensorDictBase) -> TensorDictBase:
    """A collaborator whose broadcast pose, speed or delay is NaN, Inf or beyond ``PLAUSIBLE`` is a
    faulty message: its link is dropped for that frame (``in_range`` False) and the values zeroed,
    so one bad packet, even in a padded slot, cannot turn the ego's whole batch into NaN (issue 12,
    M3-M5). The ego's own pose or speed broken is an input error. Other inputs are untouched."""
    keys = [k for k in (C.POSE, C.SPEED, C.DELAY) if k in td.keys(include_nested=True)]
    ok = torch.ones_like(td.get(C.VALID))
    for k in keys:
        v = td.get(k)
        good = torch.isfinite(v) & (v.abs() <= PLAUSIBLE[k])
        ok &= good.all(-1) if v.dim() == 3 else good
    if bool(ok.all()):
        return td
    if not bool(ok[:, 0].all()):
        raise ValueError(f"the ego's (agent 0) pose, speed or delay is NaN, Inf or implausible in "
                         f"{int((~ok[:, 0]).sum())} frame(s); see docs/data.md")
    for k in keys:
        v = td.get(k)
        bad = ~ok[..., None] if v.dim() == 3 else ~ok
        td.set(k, torch.where(bad, torch.zeros_like(v), v))
    td.set(C.IN_RANGE, td.get(C.IN_RANGE) & ok)
    return td


@contextlib.contextmanager
def selection_budget(method: nn.Module, budget: int, rank: str = "policy"):
    """Evaluate ``method`` with at most ``budget`` collaborators per modality and frame, kept in the
    order ``rank`` gives (stages.BUDGET_RANKS; eq.budget_top_k): a binding bandwidth budget, under
    which choosing the right sources matters even where the fusion down-weights broken ones
    (issue 15). Only methods with a selection stage can be budgeted (ValueError otherwise)."""
    if rank not in S.BUDGET_RANKS:
        raise ValueError(f"unknown budget rank {rank!r}; choose from {list(S.BUDGET_RANKS)}")
    if int(budget) < 0:
        raise ValueError(f"a budget is a number of collaborator modalities >= 0, got {budget}")
    stages = [m for m in method.modules() if isinstance(m, S._SelectionBase)]
    if not stages:
        raise ValueError(f"{type(method).__name__} has no selection stage to put a budget on")
    saved = [(st.budget, st.budget_rank) for st in stages]
    try:
        for st in stages:
            st.budget, st.budget_rank = int(budget), rank
        yield method
    finally:
        for st, (b, r) in zip(stages, saved):
            st.budget, st.budget_rank = b, r


def has_selection_stage(method: nn.Module) -> bool:
    return any(isinstance(m, S._SelectionBase) for m in method.modules())


class Method(nn.Module):
    """A collaboration method: stages in a TensorDictSequential, its loss and its package size."""

    def __init__(self, cfg, enc: EncoderConfig, num_agents: int, stages: list):
        super().__init__()
        self.cfg = cfg
        self.modalities = list(enc.modalities)
        self.num_agents = num_agents
        self.feature_dim = enc.feature_dim
        self.pipeline = TensorDictSequential(*stages)
        layout = feature_layout([s for s in stages if isinstance(s, S.GaussianEncoder)])
        # values per modality's feature: D for a vector, C*h*w for a map (what a package carries)
        self.feature_sizes = {m: int(torch.tensor(shape).prod()) for m, shape in layout.items()}
        hazard_weight = float(getattr(cfg, "hazard_weight", 0.0))
        if not (hazard_weight >= 0.0 and math.isfinite(hazard_weight)):
            raise ValueError(f"method.hazard_weight must be a finite number >= 0, got {hazard_weight!r}")
        self.hazard_weight = hazard_weight
        # built after the pipeline, and only when on: the pipeline's initial weights stay those of
        # a model without it (same seed, same weights)
        self.hazard_probe = (nn.ModuleDict({m: nn.Linear(d, 1) for m, d in self.feature_sizes.items()})
                             if hazard_weight > 0 and self.feature_sizes else None)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """The pipeline, then the accounting as its last step, so the batch flows one way
        (storage -> corruption -> forward -> loss and metrics; issue 14)."""
        validate_batch(td, self.modalities)
        td = self.pipeline(drop_broken_messages(td))
        td.set(C.PACKAGE_BYTES, self.package_bytes(td).float())
        td.set(C.LINK, self.links(td))
        return td

    # weight of brake frames in the task BCE (None = 1): fixed when the model is assembled
    # (trainers.experiment.build_model, trainer.class_balance), never saved (the fingerprint covers it)
    brake_weight: torch.Tensor | None = None

    def losses(self, td: TensorDictBase) -> TensorDict:
        """``loss_*`` entries (TorchRL convention); the trainer sums them."""
        logit = td.get(C.LOGIT).float()
        w = None if self.brake_weight is None else self.brake_weight.to(logit.device)
        task = F.binary_cross_entropy_with_logits(logit, td.get(C.LABEL).float(), pos_weight=w)
        out = TensorDict({"loss_task": task}, batch_size=[])
        if getattr(self, "hazard_probe", None) is not None:  # (a Method built without stages has none)
            out["loss_hazard"] = self.hazard_weight * self.hazard_loss(td)
        return out

    def hazard_loss(self, td: TensorDictBase) -> torch.Tensor:
        """Mean BCE of a linear probe per modality, over the sources that hold the modality and are
        not corrupted: does this source's feature f_{i,m} say that its sensor hits the hazard?
        (target: the ``hazard_visible`` diagnostic; a corrupted sensor's flag describes the clean
        scan, so those sources are left out). Read only by the loss, never by the forward pass."""
        total, count = 0.0, 0.0
        for m, probe in self.hazard_probe.items():  # M <= 2, and the feature sizes differ (a vector, a map)
            key = C.hazard_visible_key(m)
            if key not in td.keys(include_nested=True):
                raise KeyError(f"method.hazard_weight > 0 trains on {key!r}, which this batch lacks (the simulator "
                               "writes it; recorded data without it cannot use the auxiliary loss)")
            use = (td.get(C.available_key(m)) & td.get(C.VALID)).float()
            if C.corrupted_key(m) in td.keys(include_nested=True):
                use = use * (~td.get(C.corrupted_key(m))).float()
            logit = probe(td.get(S.feature_key(m)).float()).squeeze(-1)  # [B, A]
            bce = F.binary_cross_entropy_with_logits(logit, td.get(key).float(), reduction="none")
            total = total + (bce * use).sum()
            count = count + use.sum()
        return total / max(float(count), 1.0)

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        """Bytes the ego receives from each agent slot in each frame, [B, A] (slot 0 = 0)."""
        raise NotImplementedError

    def links(self, td: TensorDictBase) -> torch.Tensor:
        """[B, A] collaborators the ego can talk to (valid, in range, not the ego)."""
        return collaborator_links(td)
