"""Pictures of the built-in simulator: ``python -m trainers.render [out_dir] [--frame N] [--seed S]``.

For each scenario, one frame after N expert steps: the top-down map with actors
and sensor fields of view, each agent's camera and LiDAR, clean
(``<scenario>.png``) and with every sensor corrupted (``<scenario>_corrupted.png``), and
``manifest.json``: a hash of each scene's data, which a test compares with the current
simulator's (a simulator change that moves what the pictures show fails it until they are
regenerated with this command).
"""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from tensordict import TensorDict

from a2maml import contract as C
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
    kinds = {m: out["agents", m, "corruption_type"].tolist() for m in C.MODALITIES}
    return new, kinds


MANIFEST = "manifest.json"  # what the pictures show, hashed: tests/test_sim.py checks they are not stale


def scene(name: str, frame: int, seed: int):
    """The simulator frame a picture shows: observation, info and top-down map after ``frame`` expert steps."""
    sim = make_sim(name, SimConfig())
    obs, info = sim.reset(seed=seed)
    for _ in range(frame):
        obs, _, _, _, info = sim.step(info["expert_brake"])
    return obs, info, sim.render_topdown()


def scene_digest(obs: dict, info: dict, top) -> str:
    """A hash of the data a picture draws (not of the PNG, whose bytes depend on matplotlib's version)."""
    digest = hashlib.sha256()

    def feed(x):
        if isinstance(x, dict):
            for k in sorted(x):
                digest.update(str(k).encode())
                feed(x[k])
        elif isinstance(x, (list, tuple)):
            for v in x:
                feed(v)
        else:
            arr = np.asarray(x)
            if arr.dtype.kind == "f":
                arr = np.round(arr.astype(np.float64), 4)  # float noise across platforms is not staleness
            digest.update(str(arr.dtype).encode() + str(arr.shape).encode() + np.ascontiguousarray(arr).tobytes())

    feed({"obs": obs, "expert_brake": int(info["expert_brake"]), "frame": int(info["frame"]), "top": top})
    return digest.hexdigest()[:16]


def render(out_dir: Path, frame: int = 15, seed: int = 3) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written, manifest = [], {"command": f"python -m trainers.render {out_dir} --frame {frame} --seed {seed}",
                             "frame": frame, "seed": seed, "scenes": {}}
    for name in SCENARIOS:
        obs, info, top = scene(name, frame, seed)
        manifest["scenes"][name] = scene_digest(obs, info, top)
        fig = plot_frame(obs, info, top, title=f"{name}: clean (expert brake = {info['expert_brake']})")
        written.append(out_dir / f"{name}.png")
        fig.savefig(written[-1], dpi=80, bbox_inches="tight")
        bad, kinds = corrupt_obs(obs, seed)
        fig = plot_frame(bad, info, top, title=f"{name}: corrupted (rgb types {kinds['rgb']}, lidar types {kinds['lidar']}; "
                                               "rgb 0 noise 1 blur 2 blackout, lidar 0 ray drop 1 blackout)")
        written.append(out_dir / f"{name}_corrupted.png")
        fig.savefig(written[-1], dpi=80, bbox_inches="tight")
        plt.close("all")
    (out_dir / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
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
