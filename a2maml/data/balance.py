"""Kinematic balancing: frames chosen so that the ego's own motion carries no label information.

The label is the expert's brake decision; it depends on where the ego is and how fast
it drives (the expert brakes only within reach of a commit zone, and waits at a stop line). So
even with a behaviour policy that is not the expert, the ego's speed and its distance to the
decision point predict the label without any sensor (measured: a small classifier on the ego's
zone distance and speed scores test AUROC 0.71 in left turn, 0.72 in overtaking; a sensor-blind
model 0.765 in left turn). Balancing removes that at the level of the data:

* every frame falls into a cell: its ego speed in bins of ``speed_bin`` m/s and, where the split
  carries ``zone_distance`` (the built-in simulator), its distance to the commit zone in bins of
  ``zone_bin`` m;
* in each cell, all frames of the rarer label are kept and as many of the other label, drawn
  without replacement with a fixed seed; a cell that holds only one label is dropped.

Every kept cell then holds as many brake as no-brake frames, so a classifier of the ego's
kinematics alone scores AUROC about 0.5 (up to the variation inside a cell) and the label is
balanced 50/50. The same rule runs on train, val and test, so every method and control is
trained and scored on the same frames. ``mode=none`` keeps every frame (the raw recording).
The frames keep their ``index`` (the corruption key), so corruption is unchanged by balancing.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from .. import contract as C

BALANCE_MODES = ("kinematics", "none")


@dataclass
class BalanceConfig:
    # none (default) | kinematics. Not the default yet: on the quick preset balancing removes the
    # kinematic prior, but no sensor model then learns (single agent 0.51-0.56 test AUROC; docs/data.md)
    mode: str = "none"
    speed_bin: float = 1.0  # m/s per cell along the ego's speed
    zone_bin: float = 4.0  # metres per cell along the ego's distance to its commit zone
    seed: int = 0  # which frames of the commoner label a cell keeps

    def validate(self) -> "BalanceConfig":
        if self.mode not in BALANCE_MODES:
            raise ValueError(f"data.balance.mode must be one of {BALANCE_MODES}, got {self.mode!r}")
        for name in ("speed_bin", "zone_bin"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"data.balance.{name} must be a finite number > 0, got {v!r}")
        return self


def kinematic_cells(td: TensorDictBase, cfg: BalanceConfig) -> np.ndarray:
    """int64 [N]: the cell of every frame (ego speed bin, and zone-distance bin where present)."""
    speed = td.get(C.SPEED)[:, 0].double().numpy()
    keys = [np.floor(speed / cfg.speed_bin)]
    if C.ZONE_DISTANCE in td.keys():
        zone = td.get(C.ZONE_DISTANCE).double().numpy()
        if np.isfinite(zone).all():
            keys.append(np.floor(zone / cfg.zone_bin))
    if not all(np.isfinite(k).all() for k in keys):
        raise ValueError("kinematic balancing: the ego's speed holds NaN or Inf; the dataset is damaged")
    _, cells = np.unique(np.stack(keys, 1), axis=0, return_inverse=True)
    return cells.reshape(-1).astype(np.int64)


def balanced_indices(td: TensorDictBase, cfg: BalanceConfig) -> torch.Tensor:
    """Sorted int64 indices of the frames kinematic balancing keeps (module docstring)."""
    label = td.get(C.LABEL).numpy() > 0.5
    cells = kinematic_cells(td, cfg)
    rng = np.random.default_rng(cfg.seed)
    keep = []
    for c in range(int(cells.max()) + 1 if len(cells) else 0):  # cells of a split, not agents
        idx = np.flatnonzero(cells == c)
        pos, neg = idx[label[idx]], idx[~label[idx]]
        k = min(len(pos), len(neg))
        if k:
            keep += [pos if len(pos) == k else rng.choice(pos, k, replace=False),
                     neg if len(neg) == k else rng.choice(neg, k, replace=False)]
    return torch.as_tensor(np.sort(np.concatenate(keep)) if keep else np.zeros(0, np.int64))


def balance_split(td: TensorDictBase, cfg: BalanceConfig, name: str = "split") -> TensorDictBase:
    """The kept frames of one split (``mode=none``: the split itself)."""
    cfg.validate()
    if cfg.mode == "none":
        return td
    idx = balanced_indices(td, cfg)
    if len(idx) == 0:
        raise ValueError(f"kinematic balancing kept no frame of the {name} split ({td.batch_size[0]} frames): "
                         "no cell holds both brake and no-brake frames; use more trails or data.balance.mode=none")
    return td[idx]
