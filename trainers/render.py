"""Pictures of the built-in simulator: ``python -m trainers.render [out_dir] [--frame N] [--seed S]``.

For each scenario, one frame after N expert steps: the top-down map with actors
and sensor fields of view, each agent's camera and LiDAR, clean
(``<scenario>.png``) and with every sensor corrupted (``<scenario>_corrupted.png``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.sim import SCENARIOS, SimConfig, make_sim
from a2maml.sim.viz import plot_frame


def corrupt_obs(obs: dict, seed: int) -> tuple[dict, dict]:
    """Apply the training-time corruption (p = 1) to one simulator observation."""
    ag = obs["agents"]
    group = {
        "rgb": {"pixels": torch.from_numpy(ag["rgb"]["pixels"]), "available": torch.from_numpy(ag["rgb"]["available"]).bool()},
        "lidar": {"points": torch.from_numpy(ag["lidar"]["points"]), "mask": torch.from_numpy(ag["lidar"]["mask"]).bool(),
                  "available": torch.from_numpy(ag["lidar"]["available"]).bool()},
        "valid": torch.from_numpy(ag["valid"]).bool(),
    }
    td = TensorDict({"agents": TensorDict(group, batch_size=[ag["valid"].shape[0]]), "index": torch.tensor(seed)}, [])
    out = SensorCorruption(CorruptionConfig(p=1.0, seed=seed))(td.unsqueeze(0))[0]
    new = {**obs, "agents": {**ag, "rgb": {**ag["rgb"], "pixels": out["agents", "rgb", "pixels"].numpy()},
                             "lidar": {**ag["lidar"], "points": out["agents", "lidar", "points"].numpy(),
                                       "mask": out["agents", "lidar", "mask"].numpy().astype(np.int8)}}}
    kinds = {m: out["agents", m, "corruption_type"].tolist() for m in ("rgb", "lidar")}
    return new, kinds


def render(out_dir: Path, frame: int = 15, seed: int = 3) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name in SCENARIOS:
        sim = make_sim(name, SimConfig())
        obs, info = sim.reset(seed=seed)
        for _ in range(frame):
            obs, _, _, _, info = sim.step(info["expert_brake"])
        top = sim.render_topdown()
        fig = plot_frame(obs, info, top, title=f"{name}: clean (expert brake = {info['expert_brake']})")
        written.append(out_dir / f"{name}.png")
        fig.savefig(written[-1], dpi=80, bbox_inches="tight")
        bad, kinds = corrupt_obs(obs, seed)
        fig = plot_frame(bad, info, top, title=f"{name}: corrupted (rgb types {kinds['rgb']}, lidar types {kinds['lidar']}; "
                                               "rgb 0 noise 1 blur 2 blackout, lidar 0 ray drop 1 blackout)")
        written.append(out_dir / f"{name}_corrupted.png")
        fig.savefig(written[-1], dpi=80, bbox_inches="tight")
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("out_dir", nargs="?", default="docs/images")
    parser.add_argument("--frame", type=int, default=15)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    for path in render(Path(args.out_dir), args.frame, args.seed):
        print(path)


if __name__ == "__main__":
    main()
