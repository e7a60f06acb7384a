"""Dataset statistics: label balance and how often only collaborators see the hazard."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from .. import contract as C


def sees_hazard(td: TensorDictBase) -> torch.Tensor:
    """[N, A]: some sensor of the agent that it actually carries hits the hazard actor."""
    seen = torch.zeros(td.get(C.VALID).shape, dtype=torch.bool)
    for m in C.MODALITIES:
        key = C.hazard_visible_key(m)
        if key in td.keys(include_nested=True):
            seen |= td.get(key) & td.get(C.available_key(m))
    return seen & td.get(C.VALID) & td.get(C.IN_RANGE)


def occlusion_stats(td: TensorDictBase) -> dict[str, float]:
    """Over expert-brake frames: fraction where no ego sensor but >= 1 collaborator sensor sees the hazard."""
    brake = td.get(C.LABEL) > 0.5
    seen = sees_hazard(td)[brake]
    ego, collab = seen[:, 0], seen[:, 1:].any(dim=1)
    n = int(brake.sum())
    frac = lambda x: float(x.float().mean()) if n else float("nan")
    return {
        "brake_frames": n,
        "only_collaborators_see": frac(~ego & collab),
        "ego_sees": frac(ego),
        "nobody_sees": frac(~ego & ~collab),
    }


def onset_stats(td: TensorDictBase) -> dict[str, float]:
    """Over trails with any brake frame: how many are braking from their first frame already.

    A trail that starts mid-brake shows no onset: its brake frames can only be told
    from the later no-brake frames by the scene's timing, not by a hazard appearing.
    """
    trail, brake = td.get(C.TRAIL_ID), td.get(C.LABEL) > 0.5
    first = td.get(C.FRAME_ID) == 0
    with_brakes = set(torch.unique(trail[brake]).tolist())
    from_start = set(trail[first & brake].tolist())
    n = len(with_brakes)
    return {"trails_with_brakes": n, "braking_from_first_frame": len(from_start),
            "share_braking_from_first_frame": len(from_start) / n if n else float("nan")}
