"""A sensor modality as one registered unit.

A ``Modality`` holds everything the library knows about one sensor kind, so no stage, check,
corruption or test helper branches on a modality's name:

* its raw keys under ``("agents", name)`` with dtype and rank (the data contract, docs/data.md),
  and the shape checks a batch must pass (``check``);
* its encoder settings (``config_cls``, the schema of the ``encoder/<name>/`` Hydra group) and
  backbone registry (``backbones``), and how a backbone is built from those settings;
* how a batch's raw entries become the backbone's input (``prepare``);
* its corruption types, what "blacked out" means for it, and the corruption itself;
* a random-batch generator for tests and benchmarks.

Adding a modality is one module that registers a ``Modality`` (imported in
``a2maml/modalities/__init__.py``), its name in ``contract.MODALITIES`` (the contract lists the key
groups a batch may carry) and one yaml per backbone in ``conf/encoder/<name>/``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from torch import nn

from .. import contract as C


@dataclass(frozen=True)
class Raw:
    """One raw entry of a modality: ``("agents", modality, leaf)``, its dtype (None = any floating
    dtype) and its number of dims including the batch [B, A]."""

    leaf: str
    dtype: torch.dtype | None
    dims: int


class Modality:
    """Base of the modality units; subclasses set the class attributes and implement the methods."""

    name: str
    raw: tuple[Raw, ...]
    paper_types: tuple[str, ...]  # the paper's corruption types of this modality (ids 0, 1, ...)
    corruption_types: tuple[str, ...]  # paper_types, then the fault library's families (a2maml/modalities/faults.py)
    config_cls: type  # schema of the encoder/<name>/ group
    backbones: dict[str, Callable[..., nn.Module]]
    reprojectable = False  # its raw data can be moved into the ego frame with the pose (points can)

    # ---------------------------------------------------------------- contract
    def raw_keys(self) -> list[tuple[str, str, str]]:
        return [(C.AGENTS, self.name, r.leaf) for r in self.raw]

    def check(self, td: TensorDictBase) -> None:
        """Shape checks beyond dtype and rank (``validate_batch`` has checked those); ValueError."""

    # ---------------------------------------------------------------- encoder
    def ego_frame(self, cfg) -> bool:
        """Whether this modality's inputs are moved into the ego frame with the pose before encoding."""
        return False

    def backbone_kwargs(self, cfg, norm: str) -> dict[str, Any]:
        raise NotImplementedError

    def build_backbone(self, cfg, norm: str) -> nn.Module:
        if cfg.backbone not in self.backbones:
            raise ValueError(f"unknown {self.name} backbone {cfg.backbone!r}; choose from {sorted(self.backbones)} "
                             f"(encoder/{self.name}=<backbone>)")
        return self.backbones[cfg.backbone](**self.backbone_kwargs(cfg, norm))

    def prepare(self, td: TensorDictBase, cfg, ego_frame: bool, rows: torch.Tensor | None = None):
        """The backbone's input over all (frame, agent) instances: (x [B*A, ...], mask or None,
        finite [B*A] bool: the instance's input holds no NaN or Inf). ``rows`` (indices into the
        flattened B*A instances): prepare only those, in that order (R instead of B*A rows), so an
        encoder pays nothing for padded slots or sources it does not encode."""
        raise NotImplementedError

    # ------------------------------------------------------------- corruption
    def blackout(self, agents: TensorDictBase, which: torch.Tensor) -> TensorDictBase:
        """In place on the ``agents`` group: where ``which`` [B, A] is True the sensor sends nothing."""
        raise NotImplementedError

    def corrupt(self, corruption, agents: TensorDictBase, kind: torch.Tensor, u_strength: torch.Tensor,
                u_aux: torch.Tensor, index: torch.Tensor, stream: int) -> None:
        """Apply corruption type ``kind`` [B, A] (-1 = none; an index into ``corruption_types``) in place;
        ``corruption`` is the SensorCorruption stage (its config, its noise bank)."""
        raise NotImplementedError

    # --------------------------------------------------------------- testing
    def random(self, g: torch.Generator, avail: torch.Tensor, height: int, width: int, points: int) -> dict:
        """Random raw entries for ``avail`` [B, A] (zero where unavailable), plus ``available``."""
        raise NotImplementedError


MODALITY_UNITS: dict[str, Modality] = {}


def register_modality(cls: type) -> type:
    unit = cls()
    if unit.name in MODALITY_UNITS:
        raise ValueError(f"modality {unit.name!r} registered twice")
    if unit.name not in C.MODALITIES:
        raise ValueError(f"modality {unit.name!r} is not in the data contract's MODALITIES {C.MODALITIES}")
    MODALITY_UNITS[unit.name] = unit
    return cls


def modality(name: str) -> Modality:
    if name not in MODALITY_UNITS:
        raise ValueError(f"unknown modality {name!r}; the contract has {list(C.MODALITIES)}")
    return MODALITY_UNITS[name]
