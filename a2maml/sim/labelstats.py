"""Statistics that keep the benchmark honest, per scenario (docs/simulator.md).

    python -m a2maml.sim.labelstats [--train-trails 96] [--test-trails 48] [--expert-knows all|fleet]

Drives every trail with the data generation's behaviour policy (a2maml.sim.behaviour;
the expert labels every frame) and prints one markdown row per scenario:

* label balance, and who sees the hazard in the brake frames ("collaborator only" = no
  ego sensor but at least one collaborator sensor hits it; the share a collaborative
  method can win);
* ``speed AUROC``: how well the ego's speed alone ranks the labels (direction-free:
  max(AUROC, 1 - AUROC));
* ``meta -> hazard AUROC``: a small classifier on what the collaborators broadcast besides
  sensors (slot validity and range, pose, speed, sensor availability) at the first frame
  of 400 trails, measured on 400 other trails (one independent sample per trail), for
  ``hazard_present``: whether the collaborators' placement gives the hazard away;
* ``meta -> label AUROC``: the same classifier on every non-sensor input a model gets (the
  collaborators' metadata and the ego's speed) for the label: the sensor-blind floor;
* ceilings of one frame: the same classifier on what a perfect perception of the frame would
  report (whether there is a hazard, its position and heading in the ego frame; the ego's speed
  and distance to its commit zone; not the hazard's speed), given always (``pose ceiling``), only when some
  connected sensor sees the hazard in this frame (``fleet ceiling``), only when an ego sensor
  does (``ego ceiling``). Fleet minus ego is what collaboration can win at best; a model far
  below the fleet ceiling is limited by its perception, not by what the frame holds;
* braking from the first frame (trails without an onset), collisions of the behaviour policy
  and of the expert where it drove.

A benchmark that needs the sensors keeps the three AUROCs near 0.5 (the project's bound:
<= 0.65 for speed and <= 0.6 for the metadata; tests check both with a margin).
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from . import make_sim
from .behaviour import BehaviourPolicy
from .config import SimConfig
from .scenarios import SCENARIOS


def roll(name: str, cfg: SimConfig, seeds) -> dict[str, np.ndarray]:
    """Every frame of trails ``seeds`` driven by the behaviour policy, as arrays per frame."""
    sim = make_sim(name, cfg)
    out: dict[str, list] = {k: [] for k in ("label", "hazard", "ego_sees", "collab_sees", "speed", "meta",
                                             "hazard_pose", "trail", "frame")}
    onset, braking_trails, collisions, expert_collisions = 0, 0, 0, 0
    for seed in seeds:
        obs, info = sim.reset(seed)
        driver = BehaviourPolicy(cfg.behaviour, seed, cfg.episode_length)
        trail = []
        while True:
            trail.append(info["expert_brake"])
            vis, ag = info["hazard_visible"], obs["agents"]
            out["ego_sees"].append(bool(vis[0].any()))
            out["collab_sees"].append(bool(vis[1:].any()))
            out["hazard"].append(bool(info["hazard_present"]))
            out["speed"].append(float(ag["speed"][0]))
            out["meta"].append(metadata_features(ag, with_ego_speed=False))
            out["hazard_pose"].append(hazard_pose_features(sim))
            out["trail"].append(seed)
            out["frame"].append(info["frame"])
            if sim.done:
                break
            obs, _, terminated, _, info = sim.step(driver.act(info["frame"], info["expert_brake"]))
            if terminated and info["collision"]:
                collisions += 1
                expert_collisions += int(driver.expert_drives)
                break  # the crashed state is not kept (as in data generation)
        out["label"] += trail
        if any(trail):
            braking_trails += 1
            onset += int(trail[0])
    arrays = {k: np.asarray(v) for k, v in out.items()}
    arrays["counts"] = np.array([onset, braking_trails, collisions, expert_collisions])
    return arrays


def hazard_pose_features(sim) -> np.ndarray:
    """[exists, x / 50, y / 50, cos, sin of the relative heading, ego speed / 10, zone distance / 50]:
    the trail's hazard in the ego's frame (zeros without one), as a perfect one-frame perception
    would report it, and where the ego is: its speed and its distance to the commit zone (the
    scenery its own sensors see, the road and the buildings, tells it)."""
    x, y, yaw = sim.poses()
    h = sim.trail.hazard
    zone = sim.zone_distance()
    ego = [float(sim.v[0]) / 10.0, zone / 50.0 if np.isfinite(zone) else 0.0]
    if h < 0:
        return np.array([0.0, 0.0, 0.0, 0.0, 0.0, *ego], np.float32)
    c, s = np.cos(yaw[0]), np.sin(yaw[0])
    dx, dy = x[h] - x[0], y[h] - y[0]
    rel = yaw[h] - yaw[0]
    return np.array([1.0, (c * dx + s * dy) / 50.0, (-s * dx + c * dy) / 50.0, np.cos(rel), np.sin(rel), *ego],
                    np.float32)


def seen_pose(r: dict[str, np.ndarray], who: str) -> np.ndarray:
    """``hazard_pose_features`` per frame, the hazard blanked (the ego's own columns kept) where
    ``who`` does not see it: ``pose`` always keeps it, ``fleet`` where the ego or a collaborator
    sees it in this frame, ``ego`` where an ego sensor does."""
    seen = {"pose": np.ones(len(r["label"]), bool), "fleet": r["ego_sees"] | r["collab_sees"], "ego": r["ego_sees"]}[who]
    x = r["hazard_pose"].copy()
    x[~seen, :5] = 0.0
    return x


def metadata_features(agents: dict, with_ego_speed: bool) -> np.ndarray:
    """What the collaborators broadcast besides sensors, one vector per frame (slots 1..A-1)."""
    link = (agents["valid"][1:] * agents["in_range"][1:]).astype(np.float32)
    pose = agents["pose"][1:]
    cols = [link, pose[:, 0] / 50.0, pose[:, 1] / 50.0, np.cos(pose[:, 2]), np.sin(pose[:, 2]),
            agents["speed"][1:] / 10.0, agents["rgb"]["available"][1:], agents["lidar"]["available"][1:]]
    feats = np.stack([c.astype(np.float32) * link for c in cols], axis=1).ravel()
    if with_ego_speed:
        feats = np.r_[feats, np.float32(agents["speed"][0] / 10.0)]
    return feats


def auroc(score: np.ndarray, target: np.ndarray, direction_free: bool = False) -> float:
    from torchmetrics.functional.classification import binary_auroc

    if target.min() == target.max():
        return float("nan")
    a = float(binary_auroc(torch.as_tensor(score, dtype=torch.float32), torch.as_tensor(target).long()))
    return max(a, 1.0 - a) if direction_free else a


def classifier_auroc(x_train, y_train, x_test, y_test, seed: int = 0, epochs: int = 300) -> float:
    """Test AUROC of a small MLP fit on (x_train, y_train): how much x tells about y."""
    if y_train.min() == y_train.max() or y_test.min() == y_test.max():
        return float("nan")
    g = torch.Generator().manual_seed(seed)
    xt, yt = torch.as_tensor(x_train, dtype=torch.float32), torch.as_tensor(y_train, dtype=torch.float32)
    mean, std = xt.mean(0), xt.std(0) + 1e-3
    net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], 64), torch.nn.ReLU(), torch.nn.Linear(64, 64),
                              torch.nn.ReLU(), torch.nn.Linear(64, 1))
    for p in net.parameters():
        with torch.no_grad():
            p.copy_(torch.randn(p.shape, generator=g) * (0.1 if p.dim() > 1 else 0.0))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3, weight_decay=1e-4)
    for _ in range(epochs):
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net((xt - mean) / std).squeeze(-1), yt)
        loss.backward()
        opt.step()
    with torch.no_grad():
        score = net((torch.as_tensor(x_test, dtype=torch.float32) - mean) / std).squeeze(-1).numpy()
    return auroc(score, y_test)


def first_frames(name: str, cfg: SimConfig, seeds) -> tuple[np.ndarray, np.ndarray]:
    """(collaborator metadata at frame 0, hazard_present) of many trails: one independent
    sample per trail, so the metadata test is not fooled by frames of the same trail."""
    sim = make_sim(name, cfg)
    feats, hazard = [], []
    for seed in seeds:
        obs, info = sim.reset(seed)
        feats.append(metadata_features(obs["agents"], with_ego_speed=False))
        hazard.append(bool(info["hazard_present"]))
    return np.stack(feats), np.array(hazard)


def metadata_hazard_auroc(name: str, cfg: SimConfig, n_train: int = 400, n_test: int = 400,
                          first_seed: int = 10_000) -> float:
    """Test AUROC of a classifier of ``hazard_present`` from the collaborators' frame-0 metadata."""
    x_tr, y_tr = first_frames(name, cfg, range(first_seed, first_seed + n_train))
    x_te, y_te = first_frames(name, cfg, range(first_seed + n_train, first_seed + n_train + n_test))
    return classifier_auroc(x_tr, y_tr, x_te, y_te)


def benchmark_stats(name: str, cfg: SimConfig, train_seeds, test_seeds, meta_trails: int = 400) -> dict[str, float]:
    tr, te = roll(name, cfg, train_seeds), roll(name, cfg, test_seeds)
    lab = np.r_[tr["label"], te["label"]].astype(bool)
    ego, collab = np.r_[tr["ego_sees"], te["ego_sees"]][lab], np.r_[tr["collab_sees"], te["collab_sees"]][lab]
    onset, braking, collisions, expert_collisions = tr["counts"] + te["counts"]
    n_trails = len(train_seeds) + len(test_seeds)
    frac = lambda x: float(x.mean()) if lab.any() else float("nan")
    hazard_trails = len(set(np.r_[tr["trail"], te["trail"]][np.r_[tr["hazard"], te["hazard"]]].tolist()))
    blind_tr = np.c_[tr["meta"], tr["speed"] / 10.0]
    blind_te = np.c_[te["meta"], te["speed"] / 10.0]
    return {
        "trails_with_hazard": hazard_trails / n_trails,
        "brake_fraction": float(lab.mean()),
        "collaborator_only": frac(~ego & collab),
        "ego_sees": frac(ego),
        "nobody_sees": frac(~ego & ~collab),
        "speed_auroc": auroc(te["speed"], te["label"], direction_free=True),
        "meta_hazard_auroc": metadata_hazard_auroc(name, cfg, meta_trails, meta_trails),
        "meta_label_auroc": classifier_auroc(blind_tr, tr["label"], blind_te, te["label"]),
        **{f"{who}_ceiling": classifier_auroc(seen_pose(tr, who), tr["label"], seen_pose(te, who), te["label"])
           for who in ("pose", "fleet", "ego")},
        "braking_from_first_frame": onset / braking if braking else float("nan"),
        "collisions": int(collisions),
        "expert_collisions": int(expert_collisions),
    }


COLUMNS = ["trails_with_hazard", "brake_fraction", "collaborator_only", "ego_sees", "nobody_sees", "speed_auroc",
           "meta_hazard_auroc", "meta_label_auroc", "pose_ceiling", "fleet_ceiling", "ego_ceiling",
           "braking_from_first_frame", "collisions", "expert_collisions"]


def _with_field(cfg: SimConfig, item: str) -> SimConfig:
    """``cfg`` with one (nested) field set from ``field=value``, typed by the dataclass (OmegaConf)."""
    from omegaconf import OmegaConf

    if "=" not in item:
        raise SystemExit(f"--set wants FIELD=VALUE, got {item!r}")
    try:
        merged = OmegaConf.merge(OmegaConf.structured(cfg), OmegaConf.from_dotlist([item]))
    except Exception as err:  # omegaconf's key and type errors: name the item, not a traceback
        raise SystemExit(f"--set {item}: {str(err).splitlines()[0]}") from None
    return OmegaConf.to_object(merged)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train-trails", type=int, default=96)
    ap.add_argument("--test-trails", type=int, default=48)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--expert-knows", default=SimConfig.expert_knows)
    ap.add_argument("--meta-trails", type=int, default=400, help="trails per side of the metadata test")
    ap.add_argument("--expert-share", type=float, default=None, help="override SimConfig.behaviour.expert_share")
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    ap.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                    help="SimConfig fields as for scenario.sim, e.g. lidar.fov_down_deg=-10 lookout=true")
    args = ap.parse_args(argv)
    cfg = SimConfig(expert_knows=args.expert_knows)
    if args.expert_share is not None:
        cfg.behaviour.expert_share = args.expert_share
    for item in args.set:
        cfg = _with_field(cfg, item)
    cfg.validate()
    s0 = args.first_seed
    train = range(s0, s0 + args.train_trails)
    test = range(s0 + args.train_trails, s0 + args.train_trails + args.test_trails)
    print(f"expert_knows={cfg.expert_knows}, behaviour={cfg.behaviour}, {args.train_trails} train / "
          f"{args.test_trails} test trails")
    print("| scenario | " + " | ".join(c.replace("_", " ") for c in COLUMNS) + " |")
    print("|---|" + "---|" * len(COLUMNS))
    for name in args.scenarios:
        s = benchmark_stats(name, cfg, train, test, args.meta_trails)
        cells = [f"{s[c]:.2f}" if isinstance(s[c], float) else str(s[c]) for c in COLUMNS]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
