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

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from .. import contract as C

RGB_TYPES = ("gaussian_noise", "motion_blur", "blackout")
LIDAR_TYPES = ("ray_drop", "blackout")
_M32 = 0xFFFFFFFF
_NOISE_BANK_SIZE = 61  # Gaussian noise images; an instance picks one and rolls it


def hash32(x: torch.Tensor) -> torch.Tensor:
    """Integer hash on int64 tensors holding 32-bit values (no overflow: multiplier < 2**27)."""
    x = x & _M32
    x = (((x >> 16) ^ x) * 0x45D9F3B) & _M32
    x = (((x >> 16) ^ x) * 0x45D9F3B) & _M32
    return (x >> 16) ^ x


def hashed_uniform(*keys: torch.Tensor | int) -> torch.Tensor:
    """Uniform [0, 1) numbers, a deterministic function of the broadcast integer keys."""
    h = None
    for k in keys:
        k = torch.as_tensor(k, dtype=torch.int64)
        if h is not None:
            k = k.to(h.device)
        k = hash32(k ^ 0x5BD1E995)  # hash each key before mixing so neighbouring keys decorrelate
        h = k if h is None else hash32(h ^ ((k + 0x7F4A7C15 + (h << 6) + (h >> 2)) & _M32))
    return h.double().div(2.0**32).float()


@dataclass
class CorruptionConfig:
    p: float = 0.3
    mode: str = "instance"  # "instance" | "frame"
    seed: int = 0
    rgb_types: list[str] = field(default_factory=lambda: list(RGB_TYPES))
    lidar_types: list[str] = field(default_factory=lambda: list(LIDAR_TYPES))
    noise_std: list[float] = field(default_factory=lambda: [0.25, 0.6])  # fraction of the 0..255 range
    blur_length: list[int] = field(default_factory=lambda: [7, 17])  # kernel length in pixels (odd after rounding)
    drop_fraction: list[float] = field(default_factory=lambda: [0.6, 0.95])

    def validate(self) -> None:
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"corruption.p must be in [0, 1], got {self.p}")
        if self.mode not in ("instance", "frame"):
            raise ValueError(f"corruption.mode must be 'instance' or 'frame', got {self.mode!r}")
        for name, allowed in (("rgb_types", RGB_TYPES), ("lidar_types", LIDAR_TYPES)):
            bad = [t for t in getattr(self, name) if t not in allowed]
            if bad:
                raise ValueError(f"corruption.{name}: unknown {bad}; choose from {list(allowed)}")
        # [lo, hi] ranges: exactly two numbers, ordered, inside what the corruption can do (issue 12)
        for name, low, high in (("noise_std", 0.0, None), ("blur_length", 1, None), ("drop_fraction", 0.0, 1.0)):
            rng = list(getattr(self, name))
            if len(rng) != 2:
                raise ValueError(f"corruption.{name} must be a range [lo, hi] of two numbers, got {rng}")
            lo, hi = rng
            if not (low <= lo <= hi and (high is None or hi <= high)):
                bound = f"{low} <= lo <= hi" + (f" <= {high}" if high is not None else "")
                raise ValueError(f"corruption.{name} must satisfy {bound}, got {rng}")


def blackout(agents: TensorDictBase, modality: str, which: torch.Tensor) -> TensorDictBase:
    """The blackout corruption, in place on the ``agents`` group: where ``which`` [B, A] is True,
    RGB pixels become 0 and LiDAR has no return (mask False, points 0).

    The one definition of "a sensor that sends nothing": the corruption stage
    uses it for its blackout type, and the sensor-blind controls
    (a2maml/data/controls.py) for ``sensors=none|ego``. Availability flags are
    left alone: the sensor is there, its data is empty.
    """
    if modality == "rgb":
        pixels = agents["rgb", "pixels"]
        agents["rgb", "pixels"] = pixels.masked_fill(which.view(*which.shape, 1, 1, 1), 0)
    elif modality == "lidar":
        gone = which[..., None]
        agents["lidar", "mask"] = agents["lidar", "mask"] & ~gone
        agents["lidar", "points"] = agents["lidar", "points"].masked_fill(gone[..., None], 0.0)
    else:
        raise ValueError(f"unknown modality {modality!r}; the contract has {C.MODALITIES}")
    return agents


# stream slots so that no two draws share a key
_SLOT_FLAG, _SLOT_TYPE, _SLOT_STRENGTH, _SLOT_AUX, _SLOT_POINT = range(5)


class SensorCorruption(torch.nn.Module):
    """Corrupt a frame batch in place of its sensor entries; returns the same TensorDict."""

    def __init__(self, config: CorruptionConfig):
        super().__init__()
        config.validate()
        self.config = config
        self._bank: torch.Tensor | None = None

    def _noise_bank(self, shape: torch.Size, device: torch.device) -> torch.Tensor:
        if self._bank is None or self._bank.shape[1:] != shape or self._bank.device != device:
            gen = torch.Generator().manual_seed(int(self.config.seed) + 7919)
            self._bank = torch.randn((_NOISE_BANK_SIZE, *shape), generator=gen).to(device)
        return self._bank

    def _draws(self, index: torch.Tensor, num_agents: int, modality: int, stream: int):
        """Per-instance uniforms [B, A] for each slot."""
        agent = torch.arange(num_agents, device=index.device).view(1, -1)
        frame = index.view(-1, 1)
        seed = int(self.config.seed)

        def u(slot, agent_key=agent, mod=modality):
            return hashed_uniform(seed, stream, frame, agent_key, mod, slot).to(index.device)

        if self.config.mode == "frame":  # one decision per frame for all agents and modalities
            fire = u(_SLOT_FLAG, agent_key=torch.zeros_like(agent), mod=99)
        else:
            fire = u(_SLOT_FLAG)
        return fire.expand(-1, num_agents) < self.config.p, u(_SLOT_TYPE), u(_SLOT_STRENGTH), u(_SLOT_AUX)

    @torch.no_grad()
    def forward(self, td: TensorDictBase, stream: int = 0) -> TensorDictBase:
        if C.INDEX not in td.keys():
            raise KeyError(f"corruption needs the {C.INDEX!r} key (global frame index) in the batch")
        index = td[C.INDEX]
        agents = td[C.AGENTS]
        present = agents["valid"]
        for m, modality in enumerate(C.MODALITIES):
            if modality not in agents.keys():
                continue
            types = self.config.rgb_types if modality == "rgb" else self.config.lidar_types
            fire, u_type, u_strength, u_aux = self._draws(index, present.shape[-1], m, stream)
            fire = fire & present & agents[modality, "available"]
            if not types:
                fire = torch.zeros_like(fire)
            allowed = RGB_TYPES if modality == "rgb" else LIDAR_TYPES
            type_ids = torch.tensor([allowed.index(t) for t in types] or [0], device=index.device)
            kind = type_ids[(u_type * len(type_ids)).long().clamp_max(len(type_ids) - 1)]
            kind = torch.where(fire, kind, torch.full_like(kind, -1))
            if modality == "rgb":
                self._corrupt_rgb(agents, kind, u_strength, u_aux)
            else:
                self._corrupt_lidar(agents, kind, u_strength, index, stream)
            agents.set(C.corrupted_key(modality)[1:], fire)
            agents.set(C.corruption_type_key(modality)[1:], kind.to(torch.int8))
        return td

    def _corrupt_rgb(self, agents, kind, u_strength, u_aux):
        """Only the selected instances are touched (gathered, corrupted, written back)."""
        pixels = agents["rgb", "pixels"]
        if not (kind >= 0).any():
            return
        cfg = self.config
        shape = pixels.shape
        img = pixels.flatten(0, 1).float()  # [B*A, 3, H, W]
        kind, u_strength, u_aux = kind.flatten(), u_strength.flatten(), u_aux.flatten()
        # Gaussian noise: a bank image picked per instance, scaled per instance.
        sel = (kind == RGB_TYPES.index("gaussian_noise")).nonzero().squeeze(1)
        if sel.numel():
            bank = self._noise_bank(img.shape[-3:], img.device)
            pick = (u_aux[sel] * _NOISE_BANK_SIZE).long().clamp_max(_NOISE_BANK_SIZE - 1)
            std = (cfg.noise_std[0] + (cfg.noise_std[1] - cfg.noise_std[0]) * u_strength[sel]) * 255.0
            img[sel] = img[sel] + bank[pick] * std[:, None, None, None]
        # Motion blur: horizontal box filter of per-instance length, via a cumulative sum.
        sel = (kind == RGB_TYPES.index("motion_blur")).nonzero().squeeze(1)
        if sel.numel():
            lo, hi = cfg.blur_length
            half = ((lo + (hi - lo) * u_strength[sel]) / 2).long().clamp_min(1)[:, None]  # [n, 1]
            w = img.shape[-1]
            padded = torch.nn.functional.pad(img[sel], (w, w, 0, 0), mode="replicate")
            cs = torch.nn.functional.pad(padded.cumsum(-1), (1, 0))
            x = torch.arange(w, device=img.device)[None] + w
            right = (x + half + 1).clamp_max(cs.shape[-1] - 1)
            left = (x - half).clamp_min(0)
            gather = lambda idx: cs.gather(-1, idx[:, None, None, :].expand(*cs.shape[:-1], w))
            img[sel] = (gather(right) - gather(left)) / (2 * half + 1)[:, None, None, :].float()
        agents["rgb", "pixels"] = img.round_().clamp_(0, 255).to(torch.uint8).view(shape)
        blackout(agents, "rgb", kind.view(shape[:2]) == RGB_TYPES.index("blackout"))

    def _corrupt_lidar(self, agents, kind, u_strength, index, stream):
        if not (kind >= 0).any():
            return
        mask = agents["lidar", "mask"]
        points = agents["lidar", "points"]
        cfg = self.config
        drop_sel = kind == LIDAR_TYPES.index("ray_drop")
        lo, hi = cfg.drop_fraction
        frac = lo + (hi - lo) * u_strength  # [B, A]
        n_agents, n_points = mask.shape[-2], mask.shape[-1]
        u_point = hashed_uniform(
            int(cfg.seed), stream, index.view(-1, 1, 1),
            torch.arange(n_agents, device=index.device).view(1, -1, 1), 1, _SLOT_POINT,
            torch.arange(n_points, device=index.device).view(1, 1, -1),
        ).to(mask.device)
        dropped = drop_sel[..., None] & (u_point < frac[..., None])
        agents["lidar", "mask"] = mask & ~dropped
        agents["lidar", "points"] = points.masked_fill(dropped[..., None], 0.0)
        blackout(agents, "lidar", kind == LIDAR_TYPES.index("blackout"))
