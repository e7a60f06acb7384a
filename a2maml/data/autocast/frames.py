"""One recorded frame into the data contract: agent selection and sensors per slot."""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
import torch
from tensordict import TensorDict

from ... import contract as C
from ..storage import SPLIT_IDS as SPLIT_CODES
from .carla import contract_pose, preprocess_lidar, relative_matrix
from .config import AutocastConfig, AutocastError, SCENARIO_IDS
from .layout import Episode, read_lidar_file, read_measurement, read_rgb_file


def empty_frame(cfg: AutocastConfig) -> TensorDict:
    """A frame (batch []) with every contract key at its dtype and shape, all zeros / False."""
    a, (h, w), p = 1 + cfg.max_collaborators, cfg.image_size, cfg.lidar.npoints
    z = lambda *s, dt=torch.bool: torch.zeros(*s, dtype=dt)  # noqa: E731
    agents = TensorDict({
        "rgb": {"pixels": z(a, 3, h, w, dt=torch.uint8), "available": z(a), "hazard_visible": z(a)},
        "lidar": {"points": z(a, p, 3, dt=torch.float32), "mask": z(a, p), "available": z(a),
                  "hazard_visible": z(a)},
        "valid": z(a), "in_range": z(a), "pose": z(a, 3, dt=torch.float32), "speed": z(a, dt=torch.float32),
    }, batch_size=[a])
    return TensorDict({
        C.AGENTS: agents,
        C.LABEL: torch.zeros((), dtype=torch.float32),
        C.HAZARD_PRESENT: torch.zeros((), dtype=torch.bool),
        C.SCENARIO_ID: torch.zeros((), dtype=torch.int64),
        C.TRAIL_ID: torch.zeros((), dtype=torch.int64),
        C.FRAME_ID: torch.zeros((), dtype=torch.int64),
        C.INDEX: torch.zeros((), dtype=torch.int64),
    }, batch_size=[])


def _speed(entry: dict[str, Any], where: str = "measurement") -> float:
    v = entry.get("velocity")
    if isinstance(v, (int, float)):
        speed = float(v)
    else:
        vec = entry.get("velocity_vec") if isinstance(entry.get("velocity_vec"), dict) else v
        if isinstance(vec, dict):
            speed = float(math.sqrt(sum(float(vec.get(k, 0.0)) ** 2 for k in ("x", "y", "z", "vx", "vy", "vz"))))
        else:
            speed = 0.0
    if not math.isfinite(speed):  # JSON's Infinity / NaN: never stored
        raise AutocastError(f"{where}: speed {speed} is not finite", "nonfinite_measurement")
    return speed


def _transform(d: Any, where: str) -> dict[str, float]:
    if not isinstance(d, dict) or any(k not in d for k in ("x", "y", "yaw")):
        raise AutocastError(f"{where}: transform must have x, y, yaw (and z, roll, pitch)", "bad_measurement")
    try:
        tf = {k: float(d.get(k, 0.0)) for k in ("x", "y", "z", "roll", "pitch", "yaw")}
    except (TypeError, ValueError) as err:
        raise AutocastError(f"{where}: non-numeric transform ({err})", "bad_measurement") from err
    if not all(math.isfinite(v) for v in tf.values()):
        raise AutocastError(f"{where}: transform {tf} is not finite", "nonfinite_measurement")
    return tf


@dataclass
class Agent:
    actor: int
    pose: tuple[float, float, float]
    distance: float
    speed: float
    extent_z: Optional[float]


def select_agents(meas: dict[str, Any], ep: Episode, cfg: AutocastConfig, where: str) -> list[Agent]:
    """Ego first, then up to max_collaborators connected vehicles within comm_range, nearest first."""
    ego_id = int(meas["ego_vehicle_id"])
    actors = meas["other_actors"]
    ego_entry = actors.get(str(ego_id), {})
    ego_tf = _transform(meas.get("ego_vehicle_transform", ego_entry.get("transform")), f"{where} ego")
    bbox = lambda e: (e.get("bounding_box") or {}).get("extent_z")  # noqa: E731
    ego_speed = _speed(ego_entry, where) if ego_entry else _speed({"velocity_vec": meas.get("ego_velocity", {})}, where)
    ego = Agent(ego_id, (0.0, 0.0, 0.0), 0.0, ego_speed, bbox(ego_entry))
    cands = []
    for key, entry in actors.items():
        try:
            actor = int(key)
        except (TypeError, ValueError):
            raise AutocastError(f"{where}: other_actors key {key!r} is not an actor id", "bad_measurement") from None
        if actor == ego_id or actor not in ep.sensors or not isinstance(entry, dict):
            continue
        if cfg.vehicles_only and isinstance(entry.get("type"), str) and not entry["type"].startswith("vehicle"):
            continue
        tf = _transform(entry.get("transform"), f"{where} actor {key}")
        pose = contract_pose(relative_matrix(ego_tf, tf))
        dist = math.hypot(pose[0], pose[1])
        if dist <= cfg.comm_range:
            cands.append(Agent(actor, pose, dist, _speed(entry, f"{where} actor {actor}"), bbox(entry)))
    cands.sort(key=lambda a: (a.distance, a.actor))
    return [ego] + cands[: cfg.max_collaborators]


def _sensor_file(ep: Episode, actor: int, sensor: str, suffix: str, frame: int, cfg: AutocastConfig):
    files = ep.files(actor, sensor, suffix)
    if files is None:
        return None  # this agent has no such sensor: the modality is unavailable
    if frame not in files:
        if cfg.missing_file == "unavailable":
            return None
        raise AutocastError(f"{ep.path / f'{actor}_{sensor}'}: no file for frame {frame} although the folder "
                            "exists", "missing_sensor_file")
    return files[frame]


def convert_frame(ep: Episode, frame: int, cfg: AutocastConfig, stats: Counter) -> dict[str, np.ndarray]:
    """One frame as numpy arrays keyed like the contract; AutocastError (with reason) on bad input."""
    where = str(ep.measurements[frame])
    meas = read_measurement(ep.measurements[frame])
    try:
        brake = float(meas["brake"])
    except (TypeError, ValueError):
        raise AutocastError(f"{where}: brake {meas['brake']!r} is not a number", "bad_measurement") from None
    if not math.isfinite(brake):  # NaN > threshold is False: it would become label 0 silently
        raise AutocastError(f"{where}: brake {brake} is not finite", "nonfinite_measurement")
    agents = select_agents(meas, ep, cfg, where)
    a, (h, w), p = 1 + cfg.max_collaborators, cfg.image_size, cfg.lidar.npoints
    out = {
        "pixels": np.zeros((a, 3, h, w), np.uint8), "rgb_available": np.zeros(a, bool),
        "points": np.zeros((a, p, 3), np.float32), "mask": np.zeros((a, p), bool),
        "lidar_available": np.zeros(a, bool), "valid": np.zeros(a, bool),
        "pose": np.zeros((a, 3), np.float32), "speed": np.zeros(a, np.float32),
    }
    for slot, ag in enumerate(agents):
        out["valid"][slot] = True
        out["pose"][slot] = ag.pose
        out["speed"][slot] = ag.speed
        lidar_path = _sensor_file(ep, ag.actor, cfg.lidar_sensor, ".npy", frame, cfg)
        if lidar_path is not None:
            raw = read_lidar_file(lidar_path)
            if cfg.lidar.roof_offset and ag.extent_z is None:
                raise AutocastError(f"{where}: actor {ag.actor} has no bounding_box.extent_z for the LiDAR roof "
                                    "offset (set lidar.roof_offset=false to skip it)", "bad_measurement")
            rng = np.random.default_rng([cfg.seed, SPLIT_CODES[ep.split], ep.trace_id, frame, ag.actor])
            try:
                pts, mask, dropped = preprocess_lidar(raw, float(ag.extent_z or 0.0), cfg.lidar, rng)
            except AutocastError as err:
                raise AutocastError(f"{lidar_path}: {err}", err.reason) from None
            stats["nonfinite_points_dropped"] += dropped
            if mask.any():
                out["points"][slot], out["mask"][slot] = pts, mask
                out["lidar_available"][slot] = True
            else:
                stats["empty_lidar_after_crop"] += 1  # no point left: the encoders need one, mark unavailable
        rgb_path = _sensor_file(ep, ag.actor, cfg.rgb_sensor, ".png", frame, cfg)
        if rgb_path is not None:
            out["pixels"][slot] = read_rgb_file(rgb_path, (h, w))
            out["rgb_available"][slot] = True
    stats["collaborators_%d" % (len(agents) - 1)] += 1
    for slot in range(a):
        stats[f"slot{slot}_rgb"] += int(out["rgb_available"][slot])
        stats[f"slot{slot}_lidar"] += int(out["lidar_available"][slot])
    out["label"] = np.float32(brake > cfg.brake_threshold)
    out["frame_id"] = np.int64(frame)
    return out


def frames_to_td(frames: list[dict[str, np.ndarray]], ep: Episode, cfg: AutocastConfig) -> TensorDict:
    """Stack converted frames into contract frames [T] (dtypes as a2maml.data.generate.frames_from_rollout)."""
    t = len(frames)
    a = 1 + cfg.max_collaborators
    st = lambda k: torch.from_numpy(np.stack([f[k] for f in frames]))  # noqa: E731
    valid = st("valid")
    no = torch.zeros(t, a, dtype=torch.bool)
    label = st("label").to(torch.float32)
    agents = TensorDict({
        "rgb": {"pixels": st("pixels"), "available": st("rgb_available"), "hazard_visible": no.clone()},
        "lidar": {"points": st("points"), "mask": st("mask"), "available": st("lidar_available"),
                  "hazard_visible": no.clone()},
        "valid": valid, "in_range": valid.clone(), "pose": st("pose"), "speed": st("speed"),
    }, batch_size=[t, a])
    scenario = SCENARIO_IDS[cfg.scenario_name] if cfg.scenario_name is not None else -1
    return TensorDict({
        C.AGENTS: agents,
        C.LABEL: label,
        C.HAZARD_PRESENT: label > 0 if cfg.hazard_present == "label" else torch.zeros(t, dtype=torch.bool),
        C.SCENARIO_ID: torch.full((t,), scenario, dtype=torch.int64),
        C.TRAIL_ID: torch.full((t,), ep.trace_id, dtype=torch.int64),
        C.FRAME_ID: st("frame_id").to(torch.int64),
        C.INDEX: torch.zeros(t, dtype=torch.int64),  # set when the split is assembled
    }, batch_size=[t])
