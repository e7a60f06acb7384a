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

Faults of a message's *content* need other frames of the split, which a batch of stored frames
does not hold: ``ContentFaults`` is built on a split (as the ``shuffle_meta`` control,
a2maml/data/controls.py) and applied to its batches at evaluation time (``eval.heldout``,
docs/corruption.md). Three types, ids after ``MESSAGE_FAULT_TYPES`` in ``C.MESSAGE_FAULT``:

* ``stale``: the collaborator's sensor buffer froze: it sends the sensors of ``lag`` stored frames
  earlier of the same trail with its current pose (a confident, out-of-date view);
* ``replay`` (spoofed content): it sends the sensors of that slot in another trail's frame, a
  recorded view replayed as this one (ROBOSAC's and the V2X-attack literature's spoofed message);
* ``latency``: the whole message arrives ``lag`` stored frames late: the earlier frame's sensors
  and pose, with ``C.DELAY`` = lag x ``frame_seconds`` (what V2X-ViT's delay encoding reads).

A slot of an earlier frame is the same slot, not necessarily the same vehicle (collaborators are
ordered nearest first); a frame without an earlier one ``lag`` frames back in its trail, or whose
donor slot holds no vehicle, is left alone. Not modelled: faults of the ego's own localisation.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from .. import contract as C
from ..hashing import hashed_uniform

MESSAGE_FAULT_TYPES = ("pose", "drop")
CONTENT_FAULT_TYPES = ("stale", "replay", "latency")  # C.MESSAGE_FAULT ids 2, 3, 4 (after MESSAGE_FAULT_TYPES)
_CONTENT_KEY = 101  # the hash key of content-fault draws (above _MESSAGE_KEY)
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


def check_content_faults(types, p: float, lag: int, prefix: str = "eval") -> list[str]:
    """Refuse a content-fault setting that cannot be applied, naming the key."""
    types = list(types)
    bad = [t for t in types if t not in CONTENT_FAULT_TYPES]
    if bad:
        raise ValueError(f"{prefix}.heldout_messages: unknown {bad}; choose from {list(CONTENT_FAULT_TYPES)}")
    if isinstance(p, bool) or not (isinstance(p, (int, float)) and 0.0 <= float(p) <= 1.0):
        raise ValueError(f"{prefix}.heldout_message_p must be in [0, 1], got {p!r}")
    if isinstance(lag, bool) or not isinstance(lag, int) or lag < 1:
        raise ValueError(f"{prefix}.heldout_message_lag must be a whole number of stored frames >= 1, got {lag!r}")
    return types


def content_donors(split: TensorDictBase, kind: str, lag: int, seed: int) -> torch.Tensor:
    """[N] row of the frame whose content each frame of ``split`` receives under fault ``kind``
    (its own row where there is none: the fault then changes nothing and is not flagged).

    ``stale``/``latency``: the frame ``lag`` stored frames earlier in the same trail (by frame id);
    ``replay``: the frame at the same place of another trail (trails paired along one cycle of a
    seeded random order, the place clamped to the donor trail's length)."""
    trail, frame = split.get(C.TRAIL_ID).long(), split.get(C.FRAME_ID).long()
    n = trail.numel()
    order = torch.argsort(trail * (int(frame.max()) + 1 if n else 1) + frame)  # by (trail, frame)
    sorted_trail = trail[order]
    starts = torch.ones(n, dtype=torch.bool)
    starts[1:] = sorted_trail[1:] != sorted_trail[:-1]
    first = torch.cummax(torch.where(starts, torch.arange(n), torch.zeros(n, dtype=torch.long)), 0).values
    place = torch.arange(n) - first  # each frame's place in its trail (sorted positions)
    donors = torch.arange(n)
    if kind in ("stale", "latency"):
        donor_sorted = torch.where(place >= lag, torch.arange(n) - lag, torch.arange(n))
        donors[order] = order[donor_sorted]
        return donors
    trails = sorted_trail.unique()
    if trails.numel() < 2:
        return donors
    gen = torch.Generator().manual_seed(int(seed))
    cycle = trails[torch.randperm(trails.numel(), generator=gen)]
    partner = torch.empty(int(trails.max()) + 1, dtype=torch.long)
    partner[cycle] = cycle.roll(-1)
    first_of = torch.zeros(int(trails.max()) + 1, dtype=torch.long)
    length = torch.zeros(int(trails.max()) + 1, dtype=torch.long)
    first_of[sorted_trail[starts]] = torch.arange(n)[starts]
    length.index_add_(0, sorted_trail, torch.ones(n, dtype=torch.long))
    other = partner[sorted_trail]
    donor_sorted = first_of[other] + torch.minimum(place, length[other] - 1)
    donors[order] = order[donor_sorted]
    return donors


class ContentFaults:
    """Faults of the messages' content (module docstring) over one split: each linked
    collaborator's message of a frame is faulted with probability ``p`` by ``kind``, its content
    taken from the donor frame of ``content_donors``; looked up by the frame index key. The draws
    are hashed from (seed, stream, frame index, agent) under their own key, so every method meets
    the same faults. Applied after the sensor corruption: a faulted slot carries the donor's
    clean sensors (its corruption flags cleared: the sensors are clean, the message is not)."""

    def __init__(self, split: TensorDictBase, kind: str, p: float, seed: int = 0, stream: int = 0, lag: int = 2,
                 frame_seconds: float = 0.4):
        check_content_faults([kind], p, lag)
        self.split, self.kind, self.p, self.seed, self.stream = split, kind, float(p), int(seed), int(stream)
        self.lag, self.frame_seconds = int(lag), float(frame_seconds)
        index = split.get(C.INDEX).long()
        self.donor = content_donors(split, kind, self.lag, self.seed)
        self.row = torch.full((int(index.max()) + 1 if index.numel() else 0,), -1, dtype=torch.long)
        self.row[index] = torch.arange(index.numel())
        self.donor_valid = split.get(C.VALID)[self.donor]

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        index = td.get(C.INDEX).long().cpu()
        if index.numel() and (int(index.max()) >= self.row.numel() or (self.row[index] < 0).any()):
            raise KeyError(f"{self.kind} message faults: the batch holds frame indices that are not in the split "
                           "they were built on")
        agents = td.get(C.AGENTS)
        valid, in_range = agents.get(C.VALID[1:]), agents.get(C.IN_RANGE[1:])
        rows = self.row[index]
        donors = self.donor[rows]
        slot = torch.arange(valid.shape[1]).view(1, -1)
        u = hashed_uniform(self.seed, self.stream, index.view(-1, 1), slot, _CONTENT_KEY, 0)
        fire = (u < self.p) & (slot >= 1) & (donors != rows).view(-1, 1) & self.donor_valid[rows]
        fire = fire.to(valid.device) & valid & in_range
        b, a = fire.nonzero(as_tuple=True)
        if b.numel():
            src = donors.to(b.device)[b]
            for m in C.MODALITIES:  # each modality's raw data and its hazard diagnostics move with the content
                if m not in agents.keys():
                    continue
                for leaf in agents.get(m).keys():
                    if leaf in ("available", "corrupted", "corruption_type"):
                        continue
                    key = (C.AGENTS, m, leaf)
                    if key in self.split.keys(include_nested=True):
                        value = agents.get((m, leaf)).clone()
                        value[b, a] = self.split.get(key)[src.cpu(), a.cpu()].to(value)
                        agents.set((m, leaf), value)
                for leaf, clean in (("corrupted", False), ("corruption_type", -1)):
                    if leaf in agents.get(m).keys():
                        value = agents.get((m, leaf)).clone()
                        value[b, a] = clean
                        agents.set((m, leaf), value)
            if self.kind == "latency":
                pose = agents.get(C.POSE[1:]).clone()
                pose[b, a] = self.split.get(C.POSE)[src.cpu(), a.cpu()].to(pose)
                agents.set(C.POSE[1:], pose)
                delay = agents.get(C.DELAY[1:]).clone() if C.DELAY[1:] in agents.keys(include_nested=True) \
                    else torch.zeros_like(pose[..., 0])
                delay[b, a] = delay[b, a] + self.lag * self.frame_seconds
                agents.set(C.DELAY[1:], delay)
        kind_id = len(MESSAGE_FAULT_TYPES) + CONTENT_FAULT_TYPES.index(self.kind)
        kind = torch.where(fire, torch.full_like(valid, kind_id, dtype=torch.int8), torch.full_like(valid, -1, dtype=torch.int8))
        if C.MESSAGE_FAULT[1:] in agents.keys(include_nested=True):
            kind = torch.where(fire, kind, agents.get(C.MESSAGE_FAULT[1:]).to(kind))
        agents.set(C.MESSAGE_FAULT[1:], kind)
        return td
