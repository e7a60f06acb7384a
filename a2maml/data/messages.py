"""Faults in the messages: what a collaborator broadcasts besides its sensor data can be wrong.

The paper corrupts only the sensors. A deployed fleet also meets faulty messages, and these are
the classic robustness axes of collaborative perception (V2X-ViT and OpenCOOD evaluate under
localisation error; packet loss is the everyday V2V fault). Two types, per (frame, collaborator):

* ``pose`` (localisation error): the collaborator's broadcast pose is off by a Gaussian error,
  std ``pose_std_m`` metres in x and y and ``pose_std_deg`` degrees in yaw (the convention of
  OpenCOOD's noise setting and of CoAlign's robustness curves, which vary both together). Every
  stage that places the collaborator's data in the ego frame (the BEV LiDAR raster, the pose
  features of V2VNet, V2X-ViT and ``blind``) then places it wrongly: unlike a blacked-out sensor,
  this source is confident and wrong, the fault that selection would have to reject.
* ``drop`` (packet loss): the ego receives nothing from that collaborator in that frame (its link
  is down: ``in_range`` False), which every method already handles as an absent collaborator.

The ego's own pose is the origin of the ego frame and never faulted. Ground truth goes to
``C.MESSAGE_FAULT`` (int8, -1 = none, else the index in ``MESSAGE_FAULT_TYPES``), a diagnostic
key no model reads; ``a2maml.models.stages.corrupted_sources`` counts a mis-posed collaborator's
sources as corrupted (for the oracle and the selection supervision), and the metrics report the
acceptance rate of faulted messages. Random numbers are hashed from (seed, stream, frame index,
agent) like the sensor corruption's (a2maml/data/corruption.py), under their own modality key,
so turning message faults on leaves the sensor corruption of every frame as it was.

What is not modelled: latency (a stale message needs the collaborator's earlier frames, which a
batch of stored frames does not hold; ``C.DELAY`` is passed through for V2X-ViT), spoofed
sensor content, and faults of the ego's own localisation.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from .. import contract as C
from ..hashing import hashed_uniform

MESSAGE_FAULT_TYPES = ("pose", "drop")
# the hash key of message draws: above the modality indices (0, 1) and the frame mode's 99
_MESSAGE_KEY = 100
_SLOT_FLAG, _SLOT_TYPE, _SLOT_X, _SLOT_Y, _SLOT_YAW = range(5)


def gaussian(u: torch.Tensor) -> torch.Tensor:
    """Standard normal numbers from uniforms in [0, 1) (inverse CDF, the tails clamped at ~5 sigma)."""
    return torch.special.ndtri(u.double().clamp(1e-7, 1.0 - 1e-7)).float()


def check_message_faults(p: float, types, pose_std_m: float, pose_std_deg: float, prefix: str = "corruption") -> None:
    """Refuse a message-fault setting that cannot be applied, naming the key."""
    if not (isinstance(p, (int, float)) and 0.0 <= float(p) <= 1.0):
        raise ValueError(f"{prefix}.message_p must be in [0, 1], got {p!r}")
    bad = [t for t in types if t not in MESSAGE_FAULT_TYPES]
    if bad:
        raise ValueError(f"{prefix}.message_types: unknown {bad}; choose from {list(MESSAGE_FAULT_TYPES)}")
    for name, value in (("pose_std_m", pose_std_m), ("pose_std_deg", pose_std_deg)):
        if not (isinstance(value, (int, float)) and math.isfinite(float(value)) and float(value) >= 0):
            raise ValueError(f"{prefix}.{name} must be a finite number >= 0, got {value!r}")


def apply_message_faults(td: TensorDictBase, seed: int, stream: int, p: float, types, pose_std_m: float,
                         pose_std_deg: float, per_frame: bool = False) -> TensorDictBase:
    """Fault the collaborators' messages of a frame batch in place (module docstring); returns ``td``.

    Each linked collaborator (valid, in range, slot >= 1) of each frame is faulted with
    probability ``p`` (``per_frame``: one draw per frame faults all its collaborators at once, as
    the corruption's frame mode does), with a type drawn uniformly from ``types``.
    """
    types = list(types)
    check_message_faults(p, types, pose_std_m, pose_std_deg)
    if C.INDEX not in td.keys():
        raise KeyError(f"message faults need the {C.INDEX!r} key (global frame index) in the batch")
    agents = td.get(C.AGENTS)
    valid, in_range = agents.get(C.VALID[1:]), agents.get(C.IN_RANGE[1:])
    index = td.get(C.INDEX).view(-1, 1)
    slot = torch.arange(valid.shape[1], device=index.device).view(1, -1)

    def u(key, agent=slot):
        return hashed_uniform(int(seed), stream, index, agent, _MESSAGE_KEY, key).to(valid.device)

    fire = u(_SLOT_FLAG, torch.zeros_like(slot) if per_frame else slot).expand_as(valid) < float(p)
    collaborator = torch.ones_like(valid)
    collaborator[:, 0] = False
    fire = fire & valid & in_range & collaborator & bool(types)
    ids = torch.tensor([MESSAGE_FAULT_TYPES.index(t) for t in types] or [0], device=valid.device)
    kind = ids[(u(_SLOT_TYPE) * len(ids)).long().clamp_max(len(ids) - 1)]
    kind = torch.where(fire, kind, torch.full_like(kind, -1))
    mis_posed = kind == MESSAGE_FAULT_TYPES.index("pose")
    if bool(mis_posed.any()):
        pose = agents.get(C.POSE[1:])
        error = torch.stack([gaussian(u(_SLOT_X)) * float(pose_std_m), gaussian(u(_SLOT_Y)) * float(pose_std_m),
                             gaussian(u(_SLOT_YAW)) * math.radians(float(pose_std_deg))], dim=-1).to(pose)
        # the yaw is not wrapped: every stage reads it through sin and cos, and an error of 0 changes nothing
        agents.set(C.POSE[1:], torch.where(mis_posed[..., None], pose + error, pose))  # the others bit-identical
    dropped = kind == MESSAGE_FAULT_TYPES.index("drop")
    agents.set(C.IN_RANGE[1:], in_range & ~dropped)
    if C.MESSAGE_FAULT[1:] in agents.keys(include_nested=True):  # faulted before (training faults, then a test control)
        kind = torch.where(fire, kind, agents.get(C.MESSAGE_FAULT[1:]).to(kind))
    agents.set(C.MESSAGE_FAULT[1:], kind.to(torch.int8))
    return td
