"""Simulator observations as contract frames (the layout of a2maml.data.generate's frames)."""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from .. import contract as C


def frames_from_obs(observations, trail_ids, frames, scenario_id: int, episode_length: int) -> TensorDict:
    """One contract frame per env, stacked [N] (the layout of a2maml.data.generate's frames)."""
    def stack(path):
        out = []
        for obs in observations:
            x = obs
            for k in path:
                x = x[k]
            out.append(torch.as_tensor(np.asarray(x)))
        return torch.stack(out)

    agents = TensorDict({
        "rgb": {"pixels": stack(("agents", "rgb", "pixels")).to(torch.uint8),
                "available": stack(("agents", "rgb", "available")).bool()},
        "lidar": {"points": stack(("agents", "lidar", "points")).float(),
                  "mask": stack(("agents", "lidar", "mask")).bool(),
                  "available": stack(("agents", "lidar", "available")).bool()},
        "valid": stack(("agents", "valid")).bool(),
        "in_range": stack(("agents", "in_range")).bool(),
        "pose": stack(("agents", "pose")).float(),
        "speed": stack(("agents", "speed")).float(),
    }, batch_size=[len(observations), len(observations[0]["agents"]["valid"])])
    trail = torch.as_tensor(trail_ids, dtype=torch.int64)
    frame = torch.as_tensor(frames, dtype=torch.int64)
    n = len(observations)
    return TensorDict({
        C.AGENTS: agents,
        C.SCENARIO_ID: torch.full((n,), scenario_id, dtype=torch.int64),
        C.TRAIL_ID: trail, C.FRAME_ID: frame,
        C.INDEX: trail * episode_length + frame,  # the corruption key: one per (trail, frame)
    }, batch_size=[n])


def label_frames(td: TensorDict, infos) -> TensorDict:
    """Add the expert's labels of each frame's info to ``frames_from_obs``' frames: the keys
    a2maml.data.generate.frames_from_rollout stores, so driven frames can join a training split."""
    visible = torch.stack([torch.as_tensor(np.asarray(i["hazard_visible"])) for i in infos]).bool()
    td.set((C.AGENTS, "rgb", "hazard_visible"), visible[..., 0])
    td.set((C.AGENTS, "lidar", "hazard_visible"), visible[..., 1])
    td.set(C.LIDAR_HAZARD_HIT, torch.stack([torch.as_tensor(np.asarray(i["lidar_hazard_hit"])) for i in infos]).bool())
    td.set(C.LABEL, torch.tensor([float(i["expert_brake"]) for i in infos], dtype=torch.float32))
    td.set(C.HAZARD_PRESENT, torch.tensor([bool(i["hazard_present"]) for i in infos], dtype=torch.bool))
    td.set(C.ZONE_DISTANCE, torch.tensor([float(i["zone_distance"]) for i in infos], dtype=torch.float32))
    return td
