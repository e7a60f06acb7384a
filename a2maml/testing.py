"""Synthetic frame batches that follow the data contract, for tests and benchmarks."""
from __future__ import annotations

import torch
from tensordict import TensorDict

from . import contract as C
from .modalities import modality


def random_batch(batch: int = 4, agents: int = 4, height: int = 32, width: int = 32, points: int = 256,
                 modalities=C.MODALITIES, seed: int = 0, p_missing: float = 0.25, clean_copy: bool = True) -> TensorDict:
    """Random frames [batch] with ``agents`` slots; ego (slot 0) always valid with all modalities.

    ``clean_copy`` adds ``C.CLEAN``, the uncorrupted sensors (here: the same data), as the trainer
    does before corrupting a training batch, so the batch trains every uncertainty objective."""
    g = torch.Generator().manual_seed(seed)
    valid = torch.rand(batch, agents, generator=g) < 0.85
    valid[:, 0] = True
    group = {
        C.VALID[1]: valid,
        C.IN_RANGE[1]: valid.clone(),
        C.POSE[1]: torch.randn(batch, agents, 3, generator=g) * 20,
        C.SPEED[1]: torch.rand(batch, agents, generator=g) * 10,
    }
    for m in modalities:  # each modality's unit draws its own raw entries
        avail = valid & (torch.rand(batch, agents, generator=g) > p_missing)
        avail[:, 0] = True
        group[m] = modality(m).random(g, avail, height, width, points)
    agents_td = TensorDict(group, batch_size=[batch, agents])
    extra = {C.CLEAN: agents_td.select(*modalities).clone()} if clean_copy else {}
    return TensorDict(
        {
            **extra,
            C.AGENTS: agents_td,
            C.LABEL: (torch.rand(batch, generator=g) > 0.5).float(),
            C.INDEX: torch.arange(batch),
            C.SCENARIO_ID: torch.zeros(batch, dtype=torch.int64),
            C.TRAIL_ID: torch.zeros(batch, dtype=torch.int64),
            C.FRAME_ID: torch.arange(batch),
        },
        batch_size=[batch],
    )


def nested_leaves(d: dict, prefix: tuple = ()):
    """(key path, value) of every leaf of a nested dict (a simulator observation), depth first."""
    for k, v in d.items():
        if isinstance(v, dict):
            yield from nested_leaves(v, prefix + (k,))
        else:
            yield prefix + (k,), v
