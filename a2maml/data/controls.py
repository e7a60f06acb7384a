"""Sensor-blind controls: test-time interventions that tell whether a model uses its sensors.

A model can score well without its sensors when the labels are predictable
from what every agent broadcasts besides them (pose, speed, which sensors it
carries): it then scores the same AUROC with every sensor blacked out at test
time. A result counts only if such a control is clearly below it
(docs/results/README.md). Three interventions, each applied to a test batch
after the usual test corruption, so that the control is the only difference
to the reported metrics:

* ``none``: every agent's RGB and LiDAR blacked out (the corruption stage's
  own blackout: pixels 0, no LiDAR return); availability flags, poses,
  speeds and ranges kept. Metrics prefixed ``sensors_none_``.
* ``ego``: only the collaborators' (agent index >= 1) sensors blacked out,
  the ego's kept: what collaboration adds beyond the ego's own view.
  Prefixed ``sensors_ego_``.
* ``shuffle_meta``: the collaborators' poses and speeds replaced by those of
  another frame of the same split, sensors kept: how much a model leans on
  the metadata rather than on what the sensors show. Prefixed ``shuffle_meta_``.

Beside them, not a sensor-blind control but a robustness axis of the same kind:
``pose_error(sigma)`` (``eval.pose_errors``) offsets every collaborator's pose by
a localisation error of std sigma (m and deg), prefixed ``pose_error<sigma>_``.

Blacked-out instances are also flagged as blackout corruption in the
diagnostic keys (``corrupted`` / ``corruption_type``, which no model reads),
so the selection diagnostics count them as corrupted, not as clean.
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDictBase

from .. import contract as C
from .corruption import CORRUPTION_TYPES, blackout
from .messages import apply_message_faults

CONTROLS = ("none", "ego", "shuffle_meta")
# the metrics.json prefix of each control: ``<prefix>_<metric>``
CONTROL_PREFIX = {"none": "sensors_none", "ego": "sensors_ego", "shuffle_meta": "shuffle_meta"}
_BLACKOUT_TYPE = {m: types.index("blackout") for m, types in CORRUPTION_TYPES.items()}  # every unit has one


def check_controls(names) -> list[str]:
    """The control names, refused with the valid choices when one is unknown (before any training)."""
    names = list(names)
    bad = [n for n in names if n not in CONTROLS]
    if bad:
        raise ValueError(f"eval.controls: unknown {bad}; choose from {list(CONTROLS)}")
    return names


def blackout_agents(td: TensorDictBase, agents: torch.Tensor) -> TensorDictBase:
    """Black out every modality of the agent slots where ``agents`` [A] (or [B, A]) is True, in place.

    The data of every selected slot is emptied; the diagnostic corruption flags
    are set where the slot holds that sensor (valid and available), as the
    corruption stage flags its own blackouts.
    """
    group = td.get(C.AGENTS)
    valid = group.get(C.VALID[1:])
    which = agents.to(valid.device).expand_as(valid)
    for m in C.MODALITIES:
        if m not in group.keys():
            continue
        blackout(group, m, which)
        hit = which & valid & group.get(C.available_key(m)[1:])
        flag, kind = C.corrupted_key(m)[1:], C.corruption_type_key(m)[1:]
        before = group.get(flag) if flag in group.keys(include_nested=True) else torch.zeros_like(hit)
        kinds = group.get(kind) if kind in group.keys(include_nested=True) else torch.full(
            hit.shape, -1, dtype=torch.int8, device=hit.device)
        group.set(flag, before | hit)
        group.set(kind, torch.where(hit, torch.full_like(kinds, _BLACKOUT_TYPE[m]), kinds))
    return td


def sensors_none(td: TensorDictBase) -> TensorDictBase:
    """Every agent's sensors blacked out (in place); everything else as it was."""
    return blackout_agents(td, torch.ones(td.get(C.VALID).shape[1], dtype=torch.bool))


def sensors_ego(td: TensorDictBase) -> TensorDictBase:
    """The collaborators' sensors blacked out (in place); the ego's (slot 0) kept."""
    collaborators = torch.ones(td.get(C.VALID).shape[1], dtype=torch.bool)
    collaborators[0] = False
    return blackout_agents(td, collaborators)


def meta_donors(linked: torch.Tensor, seed: int) -> torch.Tensor:
    """[N, A] row of the frame whose pose and speed each (frame, collaborator slot) receives.

    Per collaborator slot j, the frames where j is linked (valid and in range
    of the ego) pass their slot-j pose and speed on along one cycle of a
    seeded random order (frame order[k] receives from order[k + 1]), so every
    such frame gets another frame's metadata (a permutation without fixed
    points once two frames have slot j linked) and never a padded slot's.
    The ego's slot and unlinked slots keep their own row (no model reads the
    metadata of an agent it is not linked to). A function of ``linked`` and
    ``seed`` only: the same donors for every method and run.
    """
    n, a = linked.shape
    donors = torch.arange(n).view(n, 1).repeat(1, a)
    gen = torch.Generator().manual_seed(int(seed))
    for j in range(1, a):  # slots, not agents of a frame: a preprocessing table, not a forward pass
        rows = linked[:, j].nonzero().squeeze(1)
        order = rows[torch.randperm(rows.numel(), generator=gen)]
        donors[order, j] = order.roll(-1)
    return donors


class ShuffleMeta:
    """The ``shuffle_meta`` control over one split: batches get the collaborators' poses and
    speeds of other frames of that split (``meta_donors``), looked up by the frame index key."""

    def __init__(self, split: TensorDictBase, seed: int = 0):
        index = split.get(C.INDEX).long()
        pose, speed = split.get(C.POSE).clone(), split.get(C.SPEED).clone()
        donors = meta_donors(split.get(C.VALID) & split.get(C.IN_RANGE), seed)
        slot = torch.arange(pose.shape[1]).view(1, -1)
        self.pose, self.speed = pose[donors, slot], speed[donors, slot]
        self.row = torch.full((int(index.max()) + 1 if index.numel() else 0,), -1, dtype=torch.long)
        self.row[index] = torch.arange(index.numel())

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        index = td.get(C.INDEX).long().cpu()
        if index.numel() and (int(index.max()) >= self.row.numel() or (self.row[index] < 0).any()):
            raise KeyError("shuffle_meta: the batch holds frame indices that are not in the split it was built on")
        rows = self.row[index]
        pose, speed = td.get(C.POSE), td.get(C.SPEED)
        td.set(C.POSE, torch.cat([pose[:, :1], self.pose[rows][:, 1:].to(pose)], dim=1))
        td.set(C.SPEED, torch.cat([speed[:, :1], self.speed[rows][:, 1:].to(speed)], dim=1))
        return td


def shuffle_meta(td: TensorDictBase, split: TensorDictBase, seed: int = 0) -> TensorDictBase:
    """``td`` (frames of ``split``) with the collaborators' poses and speeds of other frames of
    ``split``; sensors, validity, range and the ego's row kept. In place."""
    return ShuffleMeta(split, seed)(td)


# control name -> (split, seed) -> batch transform
_BUILDERS: dict[str, Callable[[TensorDictBase, int], Callable[[TensorDictBase], TensorDictBase]]] = {
    "none": lambda split, seed: sensors_none,
    "ego": lambda split, seed: sensors_ego,
    "shuffle_meta": lambda split, seed: ShuffleMeta(split, seed),
}
assert tuple(_BUILDERS) == CONTROLS and tuple(CONTROL_PREFIX) == CONTROLS


# the corruption stream of the test-time pose errors: neither the test (0), a training epoch
# (1 + e) nor the validation split (0x7FFFFFFF) reaches it, so the errors are their own draws
POSE_ERROR_STREAM = 0x7FFFFFFE


def check_pose_errors(sigmas) -> list[float]:
    """``eval.pose_errors`` (std of the test-time localisation error, m and deg) checked before training."""
    out = []
    for s in list(sigmas):
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not (float(s) >= 0 and float(s) < float("inf")):
            raise ValueError(f"eval.pose_errors must be finite numbers >= 0 (the error's std in m and deg), got {s!r}")
        out.append(float(s))
    return out


def pose_error_prefix(sigma: float) -> str:
    """The metrics.json prefix of the test-time pose error of std ``sigma``: ``pose_error<sigma>``."""
    return f"pose_error{float(sigma):g}"


def pose_error(sigma: float, seed: int = 0) -> Callable[[TensorDictBase], TensorDictBase]:
    """The test-time localisation error: every linked collaborator's pose off by N(0, sigma) m in x
    and y and N(0, sigma) deg in yaw (a2maml/data/messages.py), sensors kept; how much a method
    leans on collaborators being where they say they are (V2X-ViT's and CoAlign's robustness axis)."""
    check_pose_errors([sigma])

    def control(td: TensorDictBase) -> TensorDictBase:
        return apply_message_faults(td, seed, POSE_ERROR_STREAM, 1.0, ["pose"], sigma, sigma)

    return control


def make_control(name: str, split: TensorDictBase, seed: int = 0) -> Callable[[TensorDictBase], TensorDictBase]:
    """The batch transform of control ``name`` for frames of ``split`` (applied after corruption)."""
    check_controls([name])
    return _BUILDERS[name](split, seed)
