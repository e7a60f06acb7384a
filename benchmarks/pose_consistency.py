"""Can the agents' own LiDAR tell a wrong broadcast pose? A mutual-observation check, no training.

    python benchmarks/pose_consistency.py <dataset dir> [--split test] [--sigmas 1 2 4 8]

For every linked collaborator of a stored split, half of them (seeded) get a localisation error
of N(0, sigma) metres in x and y and N(0, sigma) degrees in yaw, as `corruption.message_types=[pose]`
gives. The check scores each (frame, collaborator) pair from two observations:

* the ego's LiDAR returns within 2.5 m of where the collaborator says it is: ground returns
  there contradict the message (that place is free road), obstacle returns confirm it;
* the collaborator's returns, moved into the ego frame with the pose it broadcast, inside the
  ego's own box: ground there contradicts it (the ego's place is not free), obstacles confirm it.

It prints the AUROC of the score for mis-posed against correct pairs, over all pairs and over
the pairs where either observation holds any return (the rest carry no evidence either way).
Its results are in docs/method.md ("A source that is confident and wrong").
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch
from torchmetrics.functional.classification import binary_auroc

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package
from a2maml import contract as C  # noqa: E402
from a2maml.data.storage import open_dataset  # noqa: E402
from a2maml.modalities.lidar import LidarEncoderConfig, to_ego_frame  # noqa: E402

GROUND_Z = LidarEncoderConfig.ground_z  # metres in the sensor frame: returns below count as ground
NEAR_M = 2.5  # how close to the claimed position an ego return counts
EGO_BOX = (2.6, 1.1)  # half length, half width of the ego's box (m)


def share(n: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    return n / (n + m + 1.0)


def consistency(ego_pts, ego_mask, pts, mask, claimed):
    """Contradiction score [B] (higher = less consistent) and whether any return spoke [B]."""
    ego_obstacle = ego_mask & (ego_pts[..., 2] > GROUND_Z)
    ego_ground = ego_mask & ~(ego_pts[..., 2] > GROUND_Z)
    near = torch.linalg.norm(ego_pts[..., :2] - claimed[:, None, :2], dim=-1) < NEAR_M
    a_obs, a_gnd = (near & ego_obstacle).sum(1).float(), (near & ego_ground).sum(1).float()
    moved = to_ego_frame(pts, claimed)
    inside = (moved[..., 0].abs() < EGO_BOX[0]) & (moved[..., 1].abs() < EGO_BOX[1]) & mask
    b_obs = (inside & (moved[..., 2] > GROUND_Z)).sum(1).float()
    b_gnd = (inside & ~(moved[..., 2] > GROUND_Z)).sum(1).float()
    score = (share(a_gnd, a_obs) - a_obs / (a_obs + 2.0)
             + share(b_gnd, b_obs) - b_obs / (b_obs + 2.0))
    return score, (a_obs + a_gnd + b_obs + b_gnd) > 0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="a generated dataset directory (python -m trainers.generate)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[1.0, 2.0, 4.0, 8.0])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    td = open_dataset(args.dataset, verify="sizes")[args.split]
    agents = td.get(C.AGENTS)
    pts = agents.get(C.LIDAR_POINTS[1:]).float()
    mask = agents.get(C.LIDAR_MASK[1:]).bool() & agents.get(C.LIDAR_AVAILABLE[1:]).bool()[..., None]
    pose = agents.get(C.POSE[1:]).float()
    linked = agents.get(C.VALID[1:]).bool() & agents.get(C.IN_RANGE[1:]).bool()
    g = torch.Generator().manual_seed(args.seed)
    print(f"{args.dataset} [{args.split}], {pts.shape[0]} frames")
    print("| sigma m/deg | pairs with evidence | AUROC, all pairs | AUROC, pairs with evidence |")
    print("|---|---|---|---|")
    for sigma in args.sigmas:
        scores, faulted, evidence = [], [], []
        for i in range(1, pts.shape[1]):
            err = torch.randn(pts.shape[0], 3, generator=g) * torch.tensor([sigma, sigma, math.radians(sigma)])
            fault = torch.rand(pts.shape[0], generator=g) < 0.5
            claimed = pose[:, i] + torch.where(fault[:, None], err, torch.zeros_like(err))
            s, e = consistency(pts[:, 0], mask[:, 0], pts[:, i], mask[:, i], claimed)
            keep = linked[:, i]
            scores.append(s[keep]), faulted.append(fault[keep]), evidence.append(e[keep])
        s, f, e = torch.cat(scores), torch.cat(faulted).long(), torch.cat(evidence)
        all_pairs = float(binary_auroc(s, f))
        with_evidence = float(binary_auroc(s[e], f[e])) if e.any() and f[e].min() != f[e].max() else float("nan")
        print(f"| {sigma:g} | {float(e.float().mean()):.2f} | {all_pairs:.3f} | {with_evidence:.3f} |", flush=True)


if __name__ == "__main__":
    main()
