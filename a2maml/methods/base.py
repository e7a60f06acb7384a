"""Method base class and registry: a method is a TensorDictSequential of stages.

A method registers ``(config dataclass, builder)`` under its name; the Hydra
group ``method/`` holds one yaml per method whose defaults list opts into that
dataclass (``<name>_schema``). Adding a baseline = one module file calling
``register_method`` + one yaml. No if/elif over method names anywhere.
"""
from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass, field, make_dataclass
from typing import Callable, Optional, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn

from .. import contract as C
from .. import objectives as O
from ..modalities import MODALITY_UNITS, modality
from ..models import equations as eq
from ..models import stages as S
from ..models.stages import collaborator_links  # noqa: F401  (the baselines import it from here)


@dataclass
class EncoderBase:
    """What every modality's encoder shares (conf/encoder/{small,paper}.yaml)."""

    modalities: list[str]
    feature_dim: int  # D of a vector f and u (a map backbone sets its own C x h x w)
    log_var_bound: float  # u in [-bound, bound] (docs/method.md)
    norm: str  # the CNN encoders' normalisation: batch | group (per instance; a2maml.models.encoders.conv_norm)
    # dropout on each backbone's output before the Gaussian head, in training; > 0 makes the model an
    # MC-dropout model whose feature variance over stochastic passes eval.mc_dropout_passes scores
    # (a2maml/mc_dropout.py, docs/method.md "MC dropout as the reference"); 0 = no dropout layer at all
    dropout: float = 0.0

    def settings(self, modality: str):
        """``encoder.<modality>``: that modality's backbone and settings (its unit's ``config_cls``)."""
        node = getattr(self, modality, None)
        if node is None:
            raise ValueError(f"encoder.modalities names {modality!r} but the encoder has no {modality} settings; "
                             f"choose a backbone with encoder/{modality}=<name> (conf/encoder/{modality}/)")
        return node


# Schema of the ``encoder`` group: the shared fields plus one optional node per registered modality,
# typed by the modality unit's own schema (a2maml/modalities), so a new modality adds no field here
EncoderConfig = make_dataclass("EncoderConfig", [(name, Optional[unit.config_cls], field(default=None))
                                                 for name, unit in MODALITY_UNITS.items()], bases=(EncoderBase,))
# importable by name, so pickling (a sweep's joblib workers get the composed config) sends a
# reference to this class rather than a copy that would not be this class in the worker
EncoderConfig.__module__ = __name__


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
    # its dense form (not in the paper, off by default): each source's LiDAR f map predicts which of
    # its cells hold that scan's returns off the hazard (the hazard_hit diagnostic; the map encoder only)
    hazard_map_weight: float = field(default=0.0, kw_only=True)  # kw_only: runs saved before it rebuild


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


def build_method(cfg, enc: EncoderConfig, num_agents: int, brake_weight=None) -> "Method":
    """The registered method ``cfg.name``; ``brake_weight`` goes to its task loss (None = 1)."""
    if cfg.name not in METHODS:
        raise ValueError(f"unknown method {cfg.name!r}; registered: {sorted(METHODS)}")
    return METHODS[cfg.name].build(cfg, enc, num_agents, brake_weight=brake_weight)


def build_encoders(enc: EncoderBase, sample: bool) -> list[S.GaussianEncoder]:
    """One GaussianEncoder stage per configured modality (Eq. 2), its backbone from the modality's unit."""
    unknown = [m for m in enc.modalities if m not in C.MODALITIES]
    if unknown or not enc.modalities:
        raise ValueError(f"encoder.modalities must be a non-empty subset of {list(C.MODALITIES)}, got {enc.modalities}")
    stages = []
    for m in enc.modalities:
        unit, settings = modality(m), enc.settings(m)
        backbone = unit.build_backbone(settings, enc.norm)
        stages.append(S.GaussianEncoder(m, backbone, enc.feature_dim, enc.log_var_bound, sample=sample,
                                        settings=settings, ego_frame=unit.ego_frame(settings),
                                        map_channels=getattr(settings, "channels", 8),
                                        dropout=getattr(enc, "dropout", 0.0)))
    return stages


def feature_layout(encoders: Sequence[S.GaussianEncoder]) -> dict[str, tuple]:
    """Each modality's feature shape: (D,) for a vector, (C, h, w) for a map (stored flattened)."""
    return {e.modality: e.map_shape or (e.feature_dim,) for e in encoders}


def agent_level_stages(cfg, enc: EncoderConfig, collaboration, head_in: int) -> list:
    """The agent-level baselines' pipeline: shared encoders (mean feature) -> AgentEmbedding ->
    the method's own collaboration stage (writes ("fused", "embedding")) -> the shared head."""
    encoders = build_encoders(enc, sample=False)
    return [*encoders,
            S.AgentEmbedding(list(enc.modalities), enc.feature_dim, cfg.fusion_dim, feature_layout(encoders)),
            collaboration,
            S.PredictionHead(head_in, cfg.head_hidden, cfg.head_dropout, in_key=(C.FUSED, "embedding"),
                             ego_speed=cfg.head_ego_speed)]


def validate_batch(td: TensorDictBase, modalities: Sequence[str], encoded: Sequence[str] | None = None) -> None:
    """Clear errors for batches that do not follow the data contract (docs/data.md): the agent
    group, the flags of ``modalities`` and the raw entries of the ``encoded`` ones (default: all;
    the sensor-blind control encodes none, so it reads no sensor data and needs none)."""
    encoded = list(modalities) if encoded is None else list(encoded)
    if C.AGENTS not in td.keys():
        raise ValueError(f"batch has no {C.AGENTS!r} group; see docs/data.md for the frame layout")
    agents = td.get(C.AGENTS)
    if agents.batch_dims != 2:
        raise ValueError(f"td['agents'] must have batch [B, A], got {tuple(agents.batch_size)}")
    if agents.batch_size[1] < 1:
        raise ValueError("the agents group is empty: the ego (agent 0) must be present")
    have = [m for m in C.MODALITIES if m in agents.keys()]
    missing = [m for m in encoded if m not in have]
    if missing:
        raise ValueError(f"this model reads the sensor data of {encoded} but the batch has only {have}; "
                         f"set encoder.modalities={have} or provide {missing}")
    for key in (C.VALID, C.IN_RANGE, *[C.available_key(m) for m in modalities]):
        if key not in td.keys(include_nested=True):
            raise ValueError(f"batch lacks {key}; see docs/data.md")
    b, a = agents.batch_size
    # the contract's shapes and dtypes (docs/data.md), so a wrong input fails here with its key
    # named rather than deep inside a convolution
    expect = {C.VALID: (torch.bool, 2), C.IN_RANGE: (torch.bool, 2), C.POSE: ("float", 3), C.SPEED: ("float", 2),
              **{C.available_key(m): (torch.bool, 2) for m in modalities}}
    if C.DELAY in td.keys(include_nested=True):  # optional (absent = no latency)
        expect[C.DELAY] = ("float", 2)
    for m in encoded:  # each modality's raw entries, as its unit declares them
        expect.update({key: (r.dtype or "float", r.dims) for key, r in zip(modality(m).raw_keys(), modality(m).raw)})
    for key, (dtype, dims) in expect.items():
        if key not in td.keys(include_nested=True):
            raise ValueError(f"batch lacks {key}; see docs/data.md")
        v = td.get(key)
        # float64 would reach layers of float32 weights and fail inside torch
        ok = v.is_floating_point() and v.dtype != torch.float64 if dtype == "float" else v.dtype == dtype
        if not ok or v.dim() != dims:
            want = "a floating dtype" if dtype == "float" else str(dtype)
            cast = " (float64 is refused: cast it to float32)" if v.dtype == torch.float64 else ""
            raise ValueError(f"{key}: expected {want} with {dims} dims [B={b}, A={a}, ...], got {v.dtype} "
                             f"{tuple(v.shape)}{cast}; see docs/data.md")
    if td.get(C.POSE).shape[-1] != 3:
        raise ValueError(f"{C.POSE}: the last dimension must be (x, y, yaw), got {tuple(td.get(C.POSE).shape)}")
    for m in encoded:
        modality(m).check(td)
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
    so one bad packet, even in a padded slot, cannot turn the ego's whole batch into NaN.
    The ego's own pose or speed broken is an input error. Other inputs are untouched."""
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
    which choosing the right sources matters even where the fusion down-weights broken ones.
    Only methods with a selection stage can be budgeted (ValueError otherwise)."""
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


@contextlib.contextmanager
def message_precision(method: nn.Module, bits: int):
    """Evaluate ``method`` with every collaborator's f and u quantised to ``bits`` bits per value
    (``eq.quantise``, per map or vector, the float32 minimum and maximum sent beside it) before the
    fusion, and counted so in the bytes; the ego's own features are not sent, so not quantised.
    Methods whose messages are f and u (A2MAML and its ablations) only (ValueError otherwise)."""
    stages = [m for m in method.modules() if isinstance(m, (S.BayesianAggregation, S.ConcatAggregation))]
    if not stages or not hasattr(method, "message_bits"):
        raise ValueError(f"{type(method).__name__} sends no f and u maps to quantise")
    eq.quantise(torch.zeros(1), bits)  # refuses a bit width outside 1-16 before anything runs

    def quantised(stage, td: TensorDictBase) -> TensorDictBase:
        td = td.copy()  # a shallow copy: the caller's batch keeps the float32 features
        for m in stage.modalities:
            for key in (C.feature_key(m), C.log_var_key(m)):
                if key in td.keys(include_nested=True):
                    x = td.get(key)
                    td.set(key, torch.cat([x[:, :1], eq.quantise(x[:, 1:].float(), bits).to(x.dtype)], 1))
        return td

    saved = method.message_bits
    try:
        method.message_bits = int(bits)
        with _inputs_rewritten(stages, quantised):
            yield method
    finally:
        method.message_bits = saved


@contextlib.contextmanager
def _inputs_rewritten(stages, rewrite: Callable[[nn.Module, TensorDictBase], TensorDictBase]):
    """Each of ``stages`` runs on ``rewrite(stage, td)`` instead of ``td`` until the context ends: an
    instance attribute shadows the class's forward until it is deleted."""
    try:
        for st in stages:
            st.forward = lambda td, st=st, forward=type(st).forward: forward(st, rewrite(st, td))
        yield
    finally:
        for st in stages:
            st.__dict__.pop("forward", None)


@contextlib.contextmanager
def raised_uncertainty(method: nn.Module, shift: Callable[[TensorDictBase, torch.Tensor, list], torch.Tensor]):
    """Evaluate ``method`` with each source's log-variance u raised by ``shift(td, rho, modalities)``
    (rho [B, A, M], the paper's token; the result [B, A, M] >= 0, added to every element of that
    source's u) just before the token is taken (Sec. 3.2), so rho, the selection (Eq. 3-5) and the
    inverse-variance weights exp(-u) (Eq. 6-7) all see the raised u; rho stays the mean of u.
    Methods with an uncertainty token (A2MAML and its ablations) only (ValueError otherwise)."""
    stages = [m for m in method.modules() if isinstance(m, S.UncertaintyToken)]
    if not stages:
        raise ValueError(f"{type(method).__name__} has no uncertainty token to raise")

    def raised(stage, td: TensorDictBase) -> TensorDictBase:
        us = [td.get(k) for k in stage.in_keys]
        rho = torch.stack([eq.uncertainty_token(u.float()) for u in us], -1)
        delta = shift(td, rho, stage.modalities).clamp_min(0.0)
        for j, (key, u) in enumerate(zip(stage.in_keys, us)):
            td.set(key, u + delta[..., j, None].to(u.dtype))
        return td

    with _inputs_rewritten(stages, raised):
        yield method


def has_token_stage(method: nn.Module) -> bool:
    return _has_stage(method, S.UncertaintyToken)


def has_selection_stage(method: nn.Module) -> bool:
    return _has_stage(method, S._SelectionBase)


def _has_stage(method: nn.Module, kind: type) -> bool:
    return any(isinstance(m, kind) for m in method.modules())


class Method(nn.Module):
    """A collaboration method: stages in a TensorDictSequential, its objective and its package size.

    ``brake_weight`` (None = 1): the task BCE's weight of brake frames (``trainer.class_balance``),
    fixed with the objective when the model is built (trainers.experiment.build_model)."""

    def __init__(self, cfg, enc: EncoderConfig, num_agents: int, stages: list, brake_weight=None):
        super().__init__()
        self.cfg = cfg
        self.modalities = list(enc.modalities)
        self.num_agents = num_agents
        self.feature_dim = enc.feature_dim
        self.pipeline = TensorDictSequential(*stages)
        encoders = [s for s in stages if isinstance(s, S.GaussianEncoder)]
        self.encoded = [e.modality for e in encoders]  # the modalities whose sensor data it reads
        layout = feature_layout(encoders)
        # values per modality's feature: D for a vector, C*h*w for a map (what a package carries)
        self.feature_sizes = {m: int(torch.tensor(shape).prod()) for m, shape in layout.items()}
        hazard_weight = O.check_weight("method.hazard_weight", getattr(cfg, "hazard_weight", 0.0))
        # built after the pipeline, and a probe only when on: the pipeline's initial weights stay
        # those of a model without it (same seed, same weights)
        self.objective = O.Objective({"task": O.TaskLoss(brake_weight)})
        if hazard_weight > 0 and self.feature_sizes:
            self.objective.add("hazard", O.HazardProbeLoss(self.feature_sizes, hazard_weight))
        elif hazard_weight > 0:  # a sweep may set it for every method; say so rather than ignore it
            warnings.warn(f"method.hazard_weight={hazard_weight} has no effect on method {getattr(cfg, 'name', '?')!r}: "
                          "it encodes no sensor, so there is no feature to probe")
        map_weight = O.check_weight("method.hazard_map_weight", getattr(cfg, "hazard_map_weight", 0.0))
        lidar_maps = [e for e in encoders if e.modality == "lidar" and e.map_shape is not None]
        if map_weight > 0 and lidar_maps:
            self.objective.add("hazard_map", O.HazardMapLoss(lidar_maps[0].map_shape, lidar_maps[0].backbone.extent,
                                                             map_weight))
        elif map_weight > 0 and any(e.modality == "lidar" for e in encoders):  # on by default: say so, do not refuse
            warnings.warn(f"method.hazard_map_weight={map_weight} has no effect with encoder.lidar.backbone="
                          f"{next(e for e in encoders if e.modality == 'lidar').settings.backbone!r}: it supervises the "
                          "cells of a LiDAR map, which only the map encoder (encoder/lidar=bev) has; set "
                          "method.hazard_map_weight=0 to silence this")
        elif map_weight > 0 and encoders:  # a camera-only model: nothing to supervise (blind, which reads no
            # sensor at all, is sensor-free by construction: the default weight is moot there, no warning)
            warnings.warn(f"method.hazard_map_weight={map_weight} has no effect on method "
                          f"{getattr(cfg, 'name', '?')!r}: it encodes no LiDAR, so there is no map to probe")
        self._register_load_state_dict_pre_hook(_rename_pre_objective_keys)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """The pipeline, then the accounting as its last step, so the batch flows one way
        (storage -> corruption -> forward -> objective and metrics)."""
        validate_batch(td, self.modalities, self.encoded)
        td = self.pipeline(drop_broken_messages(td))
        td.set(C.PACKAGE_BYTES, self.package_bytes(td).float())
        td.set(C.LINK, self.links(td))
        return td

    def losses(self, td: TensorDictBase) -> TensorDict:
        """``loss_*`` entries of the objective's terms (TorchRL convention); the trainer sums them."""
        return self.objective(td)

    @property
    def needs_clean_inputs(self) -> bool:
        """Whether training batches must carry the clean sensor copy ``C.CLEAN`` (feature_nll)."""
        return self.objective.needs_clean_inputs

    def package_bytes(self, td: TensorDictBase) -> torch.Tensor:
        """Bytes the ego receives from each agent slot in each frame, [B, A] (slot 0 = 0)."""
        raise NotImplementedError

    def links(self, td: TensorDictBase) -> torch.Tensor:
        """[B, A] collaborators the ego can talk to (valid, in range, not the ego)."""
        return collaborator_links(td)


# checkpoints that hold these parameters on the method itself, not on its objective module: renamed on load
_OLD_OBJECTIVE_KEYS = {"hazard_probe.": "objective.terms.hazard.probe.",
                       "evidence_weight.": "objective.terms.uncertainty.readout.",
                       "evidence_bias": "objective.terms.uncertainty.bias"}


def _rename_pre_objective_keys(state_dict, prefix, *args):
    for key in [k for k in state_dict if k.startswith(prefix)]:
        rest = key[len(prefix):]
        for old, new in _OLD_OBJECTIVE_KEYS.items():
            if rest.startswith(old):
                state_dict[prefix + new + rest[len(old):]] = state_dict.pop(key)
                break
