"""Sensor corruption applied on the fly to frame batches (torch, vectorised, CPU or GPU).

The paper corrupts observations with probability p: RGB by Gaussian noise,
motion blur or blackout; LiDAR by ray dropping or blackout. Two readings of
"at each frame, with probability p, we corrupt the RGB and LiDAR observations
of all vehicles" are offered (docs/corruption.md):

* ``mode="instance"`` (default): every (frame, agent, modality) is corrupted
  independently with probability p. This is what makes modality-level
  selection meaningful, and the setting in which the paper's Figure 3 example
  (one collaborator's RGB corrupted, the rest clean) occurs.
* ``mode="frame"``: one draw per frame; when it fires, every modality of
  every vehicle in that frame is corrupted.

Type and strength are drawn per instance. All random numbers are a pure
function of ``(seed, stream, frame index, agent, modality)`` through a
counter-based integer hash, so a frame is corrupted identically whatever the
batch it lands in, its position in the batch, or the device: every method sees
the same corrupted test set for a given seed and p. The trainer uses stream 0
for the test split, ``1 + epoch`` for training (fresh corruption per epoch) and
0x7FFFFFFF for the validation split.

Ground-truth flags are written to ``("agents", m, "corrupted")`` and
``("agents", m, "corruption_type")``; models never read them.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from tensordict import TensorDictBase

from .. import contract as C
from ..hashing import hash_fold, hashed_uniform, to_uniform
from ..modalities import MODALITY_UNITS, modality
from ..modalities.faults import SEVERITIES, check_severities
from .messages import MESSAGE_FAULT_TYPES, apply_message_faults, check_message_faults

# each modality's corruption types are its unit's (a2maml/modalities): the paper's, then the fault
# library's families (a2maml/modalities/faults.py); the paper's are the default, named here for the config
CORRUPTION_TYPES = {name: unit.corruption_types for name, unit in MODALITY_UNITS.items()}
PAPER_TYPES = {name: unit.paper_types for name, unit in MODALITY_UNITS.items()}
RGB_TYPES = PAPER_TYPES["rgb"]
LIDAR_TYPES = PAPER_TYPES["lidar"]

# the per-instance strength ranges of the paper's types: (field, lowest lo, highest hi or None)
RANGES = (("noise_std", 0.0, None), ("blur_length", 1, None), ("drop_fraction", 0.0, 1.0))


@dataclass
class CorruptionConfig:
    p: float = 0.3  # probability of corrupting an instance
    mode: str = "instance"  # instance: per (frame, agent, modality); frame: all vehicles of a frame at once
    seed: int = 0  # the corrupted test set is a function of (seed, p) only
    rgb_types: list[str] = field(default_factory=lambda: list(RGB_TYPES))
    lidar_types: list[str] = field(default_factory=lambda: list(LIDAR_TYPES))
    noise_std: list[float] = field(default_factory=lambda: [0.25, 0.6])  # Gaussian noise std, fraction of 255, per instance
    blur_length: list[int] = field(default_factory=lambda: [7, 17])  # motion-blur kernel length in pixels, per instance
    drop_fraction: list[float] = field(default_factory=lambda: [0.6, 0.95])  # LiDAR ray-drop fraction, per instance
    # faults in the messages (a2maml/data/messages.py, docs/corruption.md): each linked collaborator's
    # message of a frame is faulted with probability message_p (0: the paper's setting), its type
    # drawn from message_types; a pose fault adds N(0, pose_std_m) m to x and y, N(0, pose_std_deg) deg to yaw
    message_p: float = 0.0
    message_types: list[str] = field(default_factory=lambda: list(MESSAGE_FAULT_TYPES))
    pose_std_m: float = 1.0
    pose_std_deg: float = 1.0
    # the severities (1-5, ImageNet-C's convention) a fault library family is applied at, one drawn
    # per instance; the paper's types keep their own ranges above (docs/corruption.md)
    severities: list[int] = field(default_factory=lambda: list(SEVERITIES))
    # training-time augmentation (not in the paper; conf/corruption/augment.yaml): the training split
    # draws the same types at these [lo, hi] strength ranges, validation and test keep the ones above;
    # None: training uses them too
    train_noise_std: list[float] | None = None
    train_blur_length: list[int] | None = None
    train_drop_fraction: list[float] | None = None

    def types(self, modality_name: str) -> list[str]:
        """The corruption types drawn for a modality: ``<modality>_types``, or all of its unit's
        types for a modality this config has no field for."""
        return list(getattr(self, f"{modality_name}_types", CORRUPTION_TYPES[modality_name]))

    def validate(self) -> None:
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"corruption.p must be in [0, 1], got {self.p}")
        if self.mode not in ("instance", "frame"):
            raise ValueError(f"corruption.mode must be 'instance' or 'frame', got {self.mode!r}")
        for m, allowed in CORRUPTION_TYPES.items():
            bad = [t for t in self.types(m) if t not in allowed]
            if bad:
                raise ValueError(f"corruption.{m}_types: unknown {bad}; choose from {list(allowed)}")
        # [lo, hi] ranges: exactly two numbers, ordered, inside what the corruption can do
        for name, low, high in [(prefix + n, low, high) for n, low, high in RANGES for prefix in ("", "train_")]:
            if getattr(self, name) is None and name.startswith("train_"):
                continue  # the training split draws at the evaluation range
            rng = list(getattr(self, name))
            if len(rng) != 2:
                raise ValueError(f"corruption.{name} must be a range [lo, hi] of two numbers, got {rng}")
            lo, hi = rng
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in rng):
                raise ValueError(f"corruption.{name} must be a range [lo, hi] of two numbers, got {rng}")
            if not (low <= lo <= hi and (high is None or hi <= high)):
                bound = f"{low} <= lo <= hi" + (f" <= {high}" if high is not None else "")
                raise ValueError(f"corruption.{name} must satisfy {bound}, got {rng}")
        check_severities(self.severities)
        check_message_faults(self.message_p, list(self.message_types), self.pose_std_m, self.pose_std_deg)

    def for_training(self) -> "CorruptionConfig":
        """This config as the training split draws it: the ``train_*`` ranges where set."""
        return replace(self, **{n: list(getattr(self, "train_" + n)) for n, _, _ in RANGES
                                if getattr(self, "train_" + n) is not None})



def blackout(agents: TensorDictBase, modality_name: str, which: torch.Tensor) -> TensorDictBase:
    """The blackout corruption, in place on the ``agents`` group: where ``which`` [B, A] is True the
    sensor sends nothing (RGB pixels 0; LiDAR no return: mask False, points 0), as the modality's
    unit defines it.

    The one definition of "a sensor that sends nothing": the corruption stage
    uses it for its blackout type, and the sensor-blind controls
    (a2maml/data/controls.py) for ``sensors=none|ego``. Availability flags are
    left alone: the sensor is there, its data is empty.
    """
    return modality(modality_name).blackout(agents, which)


# stream slots so that no two draws share a key
_SLOT_FLAG, _SLOT_TYPE, _SLOT_STRENGTH, _SLOT_AUX, _SLOT_POINT = range(5)


class SensorCorruption(torch.nn.Module):
    """Corrupt a frame batch in place of its sensor entries; returns the same TensorDict."""

    def __init__(self, config: CorruptionConfig):
        super().__init__()
        config.validate()
        self.config = config
        self._bank: torch.Tensor | None = None

    def for_training(self) -> "SensorCorruption":
        """The corruption of the training split: this one, or, with ``corruption.train_*`` ranges set,
        one that draws the same types, flags and instances at those strengths (the same streams)."""
        config = self.config.for_training()
        return self if config == self.config else SensorCorruption(config)

    def noise_bank(self, shape: torch.Size, device: torch.device, size: int) -> torch.Tensor:
        """``size`` fixed Gaussian noise images of ``shape`` (the camera's noise picks and scales one)."""
        if self._bank is None or self._bank.shape != (size, *shape) or self._bank.device != device:
            gen = torch.Generator().manual_seed(int(self.config.seed) + 7919)
            self._bank = torch.randn((size, *shape), generator=gen).to(device)
        return self._bank

    def _draws(self, index: torch.Tensor, num_agents: int, modality: int, stream: int):
        """Per-instance uniforms [B, A] for each slot."""
        agent = torch.arange(num_agents, device=index.device).view(1, -1)
        frame = index.view(-1, 1)
        seed = int(self.config.seed)

        instance = hash_fold(seed, stream, frame, agent, modality)  # the keys every slot's draw shares

        def u(slot):  # = hashed_uniform(seed, stream, frame, agent, modality, slot)
            return to_uniform(hash_fold(slot, h=instance)).to(index.device)

        if self.config.mode == "frame":  # one decision per frame for all agents and modalities
            fire = hashed_uniform(seed, stream, frame, torch.zeros_like(agent), 99, _SLOT_FLAG).to(index.device)
        else:
            fire = u(_SLOT_FLAG)
        return fire.expand(-1, num_agents) < self.config.p, u(_SLOT_TYPE), u(_SLOT_STRENGTH), u(_SLOT_AUX)

    def element_draws(self, index: torch.Tensor, stream: int, modality_index: int, num_agents: int,
                      num_elements: int) -> torch.Tensor:
        """Uniforms [B, A, N], one per element of an instance (a LiDAR return), a pure function of
        (seed, stream, frame index, agent, modality, element) like every other draw."""
        return hashed_uniform(
            int(self.config.seed), stream, index.view(-1, 1, 1),
            torch.arange(num_agents, device=index.device).view(1, -1, 1), modality_index, _SLOT_POINT,
            torch.arange(num_elements, device=index.device).view(1, 1, -1))

    @torch.no_grad()
    def forward(self, td: TensorDictBase, stream: int = 0) -> TensorDictBase:
        if C.INDEX not in td.keys():
            raise KeyError(f"corruption needs the {C.INDEX!r} key (global frame index) in the batch")
        index = td[C.INDEX]
        agents = td[C.AGENTS]
        present = agents[C.VALID[1:]]
        for m, name in enumerate(C.MODALITIES):  # M <= a few: each modality's unit corrupts its own data
            if name not in agents.keys():
                continue
            unit, types = modality(name), self.config.types(name)
            fire, u_type, u_strength, u_aux = self._draws(index, present.shape[-1], m, stream)
            fire = fire & present & agents[C.available_key(name)[1:]]
            if not types:
                fire = torch.zeros_like(fire)
            type_ids = torch.tensor([unit.corruption_types.index(t) for t in types] or [0], device=index.device)
            kind = type_ids[(u_type * len(type_ids)).long().clamp_max(len(type_ids) - 1)]
            kind = torch.where(fire, kind, torch.full_like(kind, -1))
            unit.corrupt(self, agents, kind, u_strength, u_aux, index, stream)
            agents.set(C.corrupted_key(name)[1:], fire)
            agents.set(C.corruption_type_key(name)[1:], kind.to(torch.int8))
        if self.config.message_p > 0:  # after the sensors: its draws are its own, the sensors' stay as they were
            apply_message_faults(td, self.config.seed, stream, self.config.message_p, self.config.message_types,
                                 self.config.pose_std_m, self.config.pose_std_deg,
                                 per_frame=self.config.mode == "frame")
        return td
