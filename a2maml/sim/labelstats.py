"""Label balance and who sees the hazard, per scenario and kind of expert.

    python -m a2maml.sim.labelstats [--trails 24] [--first-seed 0]

prints the markdown table of docs/simulator.md ("Measured label balance and
occlusion"): the expert drives each trail; fractions of brake frames are over the
frames it brakes in. A brake frame where nobody sees the hazard is one whose label
no sensor of the fleet explains at that moment.
"""
from __future__ import annotations

import argparse

import numpy as np

from . import make_sim
from .config import EXPERT_KNOWS, SimConfig
from .scenarios import SCENARIOS


def expert_label_stats(name: str, cfg: SimConfig, seeds) -> dict[str, float]:
    """Drive the expert through trails ``seeds`` of scenario ``name`` and summarise its labels."""
    sim = make_sim(name, cfg)
    labels, ego, collab, onset, braking_trails, hazard_trails, collisions = [], [], [], 0, 0, 0, 0
    for seed in seeds:
        _, info = sim.reset(seed)
        hazard_trails += int(info["hazard_present"])
        trail = []
        while True:
            trail.append(info["expert_brake"])
            vis = info["hazard_visible"]
            ego.append(bool(vis[0].any()))
            collab.append(bool(vis[1:].any()))
            if sim.done:
                break
            _, _, terminated, _, info = sim.step(info["expert_brake"])
            collisions += int(terminated and info["collision"])
        labels += trail
        if any(trail):
            braking_trails += 1
            onset += int(trail[0])
    lab = np.array(labels, bool)
    ego, collab = np.array(ego)[lab], np.array(collab)[lab]
    frac = lambda x: float(x.mean()) if lab.any() else float("nan")
    return {
        "trails_with_hazard": hazard_trails / len(seeds),
        "brake_fraction": float(lab.mean()),
        "collaborator_only": frac(~ego & collab),
        "ego_sees": frac(ego),
        "nobody_sees": frac(~ego & ~collab),
        "braking_from_first_frame": onset / braking_trails if braking_trails else float("nan"),
        "expert_collisions": collisions,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trails", type=int, default=24)
    ap.add_argument("--first-seed", type=int, default=0)
    args = ap.parse_args(argv)
    seeds = range(args.first_seed, args.first_seed + args.trails)
    cols = ["trails_with_hazard", "brake_fraction", "collaborator_only", "ego_sees", "nobody_sees",
            "braking_from_first_frame", "expert_collisions"]
    print("| scenario | expert_knows | " + " | ".join(c.replace("_", " ") for c in cols) + " |")
    print("|---|---|" + "---|" * len(cols))
    for name in SCENARIOS:
        for knows in EXPERT_KNOWS:
            s = expert_label_stats(name, SimConfig(expert_knows=knows), seeds)
            cells = [f"{s[c]:.2f}" if isinstance(s[c], float) else str(s[c]) for c in cols]
            print(f"| {name} | {knows} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
