"""The fault library: sensor fault families beyond the paper's five corruption types, 5 severities each.

Every family is a small vectorised torch function of one modality's data, registered here under a
name unique across modalities (``FAULT_FAMILIES``) and appended to its modality unit's
``corruption_types`` after the paper's types, so the ids of ``("agents", m, "corruption_type")``
the paper's types have stay what they were (docs/corruption.md, "The fault library"). The
camera's families are in ``camera_faults.py``, the LiDAR's in ``lidar_faults.py``; each docstring
names the published definition it follows.

Severity 1-5 sets a family's strength deterministically (a table per family, as ImageNet-C,
Hendrycks and Dietterich, ICLR 2019). The corruption stage draws one severity per instance from
``corruption.severities`` with the instance's strength uniform, and everything else a family
randomises (a noise field, a patch position, which returns) from ``InstanceDraws``: counter-based
hashes of (seed, stream, frame index, agent, modality, slot), so a frame is faulted identically
whatever its batch, its place in the batch or the device.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ..hashing import hashed_uniform

SEVERITIES = (1, 2, 3, 4, 5)
# hash slots of the library's draws: above the corruption stage's own slots (0-4)
_LIBRARY_SLOT = 32


@dataclass(frozen=True)
class FaultFamily:
    """One registered fault family of a modality."""

    name: str
    modality: str
    kind: str  # what it models: noise, blur, weather, digital, occlusion, geometry, loss, spurious
    apply: Callable  # (data, severity: int in 1..5, draws: InstanceDraws) -> data, for n instances
    source: str  # the published definition it follows


FAULT_FAMILIES: dict[str, FaultFamily] = {}


def register_fault(modality_name: str, kind: str, source: str):
    """Register the decorated function as the fault family of its name for ``modality_name``."""
    def decorate(fn):
        if fn.__name__ in FAULT_FAMILIES:
            raise ValueError(f"fault family {fn.__name__!r} registered twice")
        FAULT_FAMILIES[fn.__name__] = FaultFamily(fn.__name__, modality_name, kind, fn, source)
        return fn
    return decorate


def families(modality_name: str) -> tuple[str, ...]:
    """The registered families of a modality, in registration order (their corruption_type ids follow it)."""
    return tuple(n for n, f in FAULT_FAMILIES.items() if f.modality == modality_name)


def check_severities(severities, key: str = "corruption.severities") -> list[int]:
    """Severities as ints in 1..5, refused by name otherwise (an empty list too)."""
    values = list(severities)
    if not values or any(isinstance(s, bool) or not isinstance(s, int) or s not in SEVERITIES for s in values):
        raise ValueError(f"{key} must be a non-empty list of severities in 1-5, got {values}")
    return values


def by_severity(values, severity: int, like: torch.Tensor | None = None):
    """The entry of a 5-entry table (severity 1 first) for ``severity``."""
    if len(values) != len(SEVERITIES):
        raise ValueError(f"a severity table needs {len(SEVERITIES)} entries, got {len(values)}")
    return values[int(severity) - 1]


class InstanceDraws:
    """The random numbers of a family for n instances: a pure function of each instance's key
    (seed, stream, frame index, agent, modality) and a slot, through the counter-based hash.

    ``noise_bank`` (the corruption stage's bank of Gaussian fields of the image's shape, or None)
    serves per-pixel fields: one bank field per instance, picked by a hashed draw, as the paper's
    Gaussian noise picks its own (hashing every pixel would cost far more).
    """

    def __init__(self, seed: int, stream: int, frame: torch.Tensor, agent: torch.Tensor, modality_index: int,
                 noise_bank: Callable[[], torch.Tensor] | None = None):
        self.seed, self.stream, self.modality_index = int(seed), int(stream), int(modality_index)
        self.frame, self.agent = frame.long(), agent.long()
        self._bank = noise_bank

    def __len__(self) -> int:
        return self.frame.numel()

    def subset(self, rows: torch.Tensor) -> "InstanceDraws":
        return InstanceDraws(self.seed, self.stream, self.frame[rows], self.agent[rows], self.modality_index,
                             self._bank)

    def uniform(self, slot: int) -> torch.Tensor:
        """[n] uniforms in [0, 1), one per instance."""
        return hashed_uniform(self.seed, self.stream, self.frame, self.agent, self.modality_index,
                              _LIBRARY_SLOT + slot).to(self.frame.device)

    def elements(self, slot: int, count: int) -> torch.Tensor:
        """[n, count] uniforms in [0, 1), one per element of each instance (a LiDAR return)."""
        return hashed_uniform(self.seed, self.stream, self.frame.view(-1, 1), self.agent.view(-1, 1),
                              self.modality_index, _LIBRARY_SLOT + slot,
                              torch.arange(count, device=self.frame.device).view(1, -1)).to(self.frame.device)

    def gaussian_field(self, slot: int) -> torch.Tensor:
        """[n, *shape] standard Gaussian fields of the image's shape: a bank field per instance,
        rolled by a hashed offset so that two families of one instance differ."""
        if self._bank is None:
            raise ValueError("this modality has no noise bank: per-pixel fields are the camera's")
        bank = self._bank()
        pick = (self.uniform(slot) * bank.shape[0]).long().clamp_max(bank.shape[0] - 1)
        shift = int(hashed_uniform(self.seed, _LIBRARY_SLOT + slot) * bank.shape[-1])  # one roll per slot
        return bank[pick].roll(shift, dims=-1)

    def uniform_field(self, slot: int) -> torch.Tensor:
        """[n, *shape] uniforms in (0, 1): the Gaussian field through the normal CDF."""
        return torch.special.ndtr(self.gaussian_field(slot))


def apply_families(kind: torch.Tensor, severity: torch.Tensor, draws: InstanceDraws, type_names,
                   first_library_id: int, gather: Callable, scatter: Callable) -> None:
    """Apply each library family present in ``kind`` [N] (ids into ``type_names``; ids below
    ``first_library_id`` are the paper's types, left to the unit) at each instance's ``severity``
    [N]: ``gather(rows)`` returns the rows' data, ``scatter(rows, data)`` writes them back. Loops
    over the families and severities present (at most a few dozen groups), never over instances."""
    for family_id in kind.unique().tolist():
        if family_id < first_library_id:
            continue
        family = FAULT_FAMILIES[type_names[family_id]]
        of_family = kind == family_id
        for s in severity[of_family].unique().tolist():
            rows = (of_family & (severity == s)).nonzero().squeeze(1)
            scatter(rows, family.apply(gather(rows), int(s), draws.subset(rows)))


def library_draws(corruption, modality_name: str, modality_index: int, kind: torch.Tensor, u_strength: torch.Tensor,
                  index: torch.Tensor, stream: int, noise_bank: Callable[[], torch.Tensor] | None = None):
    """What ``apply_families`` needs for a [B, A] batch of the corruption stage: the flattened
    kinds [B*A], each instance's severity (``corruption.severities`` picked by its strength
    uniform) and the instances' ``InstanceDraws``."""
    severities = torch.tensor(list(corruption.config.severities), device=kind.device)
    pick = (u_strength.flatten().to(kind.device) * len(severities)).long().clamp_max(len(severities) - 1)
    b, a = kind.shape
    frame = index.view(-1, 1).expand(b, a).flatten()
    agent = torch.arange(a, device=index.device).view(1, -1).expand(b, a).flatten()
    return kind.flatten(), severities[pick], InstanceDraws(corruption.config.seed, stream, frame, agent, modality_index,
                                                          noise_bank)
