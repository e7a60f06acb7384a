"""AutoCastSim recordings (the paper's real data) into the frame data contract.

Reads the layout that AutoCastSim's data logger writes and Coopernaut reads
(docs/autocast.md, /work/shared/docs/autocastsim-format.md)::

    <root>/{Train,Val}/<trace_id>/episode_<trace_id:05d>/
        measurements/<frame>.json   <actorId>_LIDAR/<frame>.npy   <actorId>_RGB/<frame>.png  ...

and converts it, resumably, into the memmap dataset format of
``a2maml.data.storage`` (``python -m trainers.convert_autocast``), so that
``python -m trainers.train data=autocast data.path=<out>`` runs every method on it.

Frames
    indexed by their CARLA frame ids (``int(stem)`` of ``measurements/*.json``,
    sorted); ``frame_id`` keeps the CARLA id, ``trail_id`` the trace id.
Agents
    slot 0 is the ego (``ego_vehicle_id``); slots 1.. are up to
    ``max_collaborators`` *connected* vehicles (an actor with at least one
    ``<actorId>_<sensor>`` folder in the episode) of ``other_actors`` within
    ``comm_range`` metres of the ego, nearest first (ties: smaller actor id).
Frames of reference
    CARLA is left-handed (x forward, y right, z up, yaw clockwise seen from
    above, degrees). The contract is right-handed (x forward, y left, z up,
    yaw counter-clockwise, radians): a CARLA vector (x, y, z) is (x, -y, z)
    here and a CARLA yaw is its negative. Poses are
    ``inverse(ego transform with z = 0) @ other transform`` (CARLA's world
    matrices) read in the ego's frame and mirrored in y.
LiDAR
    Coopernaut's preprocessing (every step configurable, ``LidarPrepConfig``):
    undo the logger's z negation, add the roof mount height
    ``2 * extent_z + roof_margin`` (z becomes height above the vehicle's origin
    on the ground), rotate by the car alignment, crop and voxelise in that
    aligned frame, keep unique voxels, subsample or pad to ``npoints``; then
    map the aligned frame back into the contract frame (the vehicle frame
    mirrored in y). Padding is *masked* (``mask`` False) by default instead of
    Coopernaut's duplicated points (``pad: repeat`` restores those).
    Random choices use a generator seeded by (seed, split, trace, frame, actor),
    so a frame converts identically in any order, run or resumption.
Bad input
    ``AutocastError`` names the file and what was expected; per frame, it is a
    counted skip (``on_error: skip``) or stops the run (``on_error: raise``).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch
from tensordict import TensorDict

from .. import contract as C
from ..sim.scenarios import SCENARIOS
from .storage import SPLIT_IDS as SPLIT_CODES, DatasetDir, DatasetError, SplitWriter, config_hash, read_meta

SCENARIO_IDS = {name: cls.id for name, cls in SCENARIOS.items()}  # the ids the built-in simulator stores
SKIP_REASONS = ("bad_episode", "missing_measurement", "bad_measurement", "missing_sensor_file",
                "bad_lidar", "nonfinite_lidar", "bad_rgb")
FORMAT_NOTE = ("expected <root>/<split folder>/<trace_id>/episode_<trace_id:05d>/measurements/<frame>.json "
               "with <actorId>_<sensor>/ folders beside measurements/ (docs/autocast.md)")


# --------------------------------------------------------------------------------------------- config
@dataclass
class LidarPrepConfig:
    """Coopernaut's LiDAR preprocessing, step by step (defaults in conf/autocast.yaml)."""

    npoints: int  # P of the contract
    negate_z: bool  # the logger stored -z: undo it
    roof_offset: bool  # add 2 * extent_z + roof_margin (sensor height -> height above ground)
    roof_margin: float
    alignment: list[list[float]]  # 3x3 car alignment; crop and voxels live in this frame
    range_min: list[float]  # crop box in the aligned frame
    range_max: list[float]
    voxel_size: float  # 0 = no voxelisation (exact duplicates are still merged)
    pad: str  # mask (padding has mask False) | repeat (Coopernaut: random duplicates, mask True)
    nonfinite: str  # error (bad frame, reason nonfinite_lidar) | drop (drop those points)


@dataclass
class AutocastConfig:
    """Schema of conf/autocast.yaml (``python -m trainers.convert_autocast``)."""

    root: str
    out: str
    splits: dict[str, Optional[str]]  # contract split -> folder under root (null: not converted)
    lidar_sensor: str  # <actorId>_<lidar_sensor>/ is read as the agent's LiDAR
    rgb_sensor: str  # <actorId>_<rgb_sensor>/ is read as the agent's RGB (RGB = BEV camera, Left = front)
    image_size: list[int]  # [H, W]
    max_collaborators: int
    comm_range: float
    vehicles_only: bool  # ignore other_actors whose type does not start with "vehicle"
    brake_threshold: float  # label = brake > brake_threshold
    hazard_present: str  # label (copy of the label) | none (all False)
    scenario_name: Optional[str]  # overtaking | left_turn | red_light | null (scenario_id -1)
    seed: int
    on_error: str  # skip | raise
    missing_file: str  # error (bad frame) | unavailable (that modality is masked)
    resume: bool
    progress: bool
    chunk_frames: int  # frames per write (memory bound while converting)
    lidar: LidarPrepConfig


# fields that do not change a converted frame (excluded from the config hash)
_NOT_CONTENT = ("root", "out", "on_error", "resume", "progress", "chunk_frames")


def as_config(cfg: Any) -> AutocastConfig:
    """An AutocastConfig from a dataclass, a DictConfig or a plain dict."""
    if isinstance(cfg, AutocastConfig):
        return cfg
    from omegaconf import OmegaConf

    if not isinstance(cfg, dict):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    d = dict(cfg)
    d.pop("hydra", None)
    d["splits"] = {k: v for k, v in dict(d.get("splits") or {}).items() if v}
    lid = d.pop("lidar")
    return AutocastConfig(**d, lidar=lid if isinstance(lid, LidarPrepConfig) else LidarPrepConfig(**dict(lid)))


def validate_config(cfg: AutocastConfig) -> None:
    def bad(name, msg):
        raise ValueError(f"autocast config {name}: {msg}")

    for name in ("root", "out"):  # Hydra's mandatory "???" reaches here as a string (issue 12, A4)
        if getattr(cfg, name) in (None, "", "???"):
            bad(name, f"is required: {name}=<directory> (root: the AutoCastSim recordings, out: where to write)")
    if cfg.on_error not in ("skip", "raise"):
        bad("on_error", f"must be 'skip' or 'raise', got {cfg.on_error!r}")
    if cfg.missing_file not in ("error", "unavailable"):
        bad("missing_file", f"must be 'error' or 'unavailable', got {cfg.missing_file!r}")
    if cfg.hazard_present not in ("label", "none"):
        bad("hazard_present", f"must be 'label' or 'none', got {cfg.hazard_present!r}")
    if cfg.scenario_name is not None and cfg.scenario_name not in SCENARIO_IDS:
        bad("scenario_name", f"must be one of {sorted(SCENARIO_IDS)} or null, got {cfg.scenario_name!r}")
    if len(cfg.image_size) != 2 or min(cfg.image_size) < 1:
        bad("image_size", f"must be [H, W] with positive sizes, got {list(cfg.image_size)}")
    if cfg.max_collaborators < 0:
        bad("max_collaborators", f"must be >= 0, got {cfg.max_collaborators}")
    if not cfg.comm_range > 0:
        bad("comm_range", f"must be > 0, got {cfg.comm_range}")
    if not cfg.splits:
        bad("splits", "map at least one split, e.g. splits.train=Train splits.test=Val")
    unknown = [s for s in cfg.splits if s not in SPLIT_CODES]
    if unknown:
        bad("splits", f"unknown split name(s) {unknown}; the trainer reads {sorted(SPLIT_CODES)}")
    if cfg.chunk_frames < 1:
        bad("chunk_frames", f"must be >= 1, got {cfg.chunk_frames}")
    lp = cfg.lidar
    if lp.npoints < 1:
        bad("lidar.npoints", f"must be >= 1, got {lp.npoints}")
    if np.asarray(lp.alignment, dtype=np.float64).shape != (3, 3):
        bad("lidar.alignment", "must be a 3x3 matrix")
    if abs(np.linalg.det(np.asarray(lp.alignment, dtype=np.float64))) < 1e-9:
        bad("lidar.alignment", "must be invertible")
    if len(lp.range_min) != 3 or len(lp.range_max) != 3 or any(a >= b for a, b in zip(lp.range_min, lp.range_max)):
        bad("lidar.range_min/range_max", f"need three values each with min < max, got {lp.range_min}, {lp.range_max}")
    if lp.voxel_size < 0:
        bad("lidar.voxel_size", f"must be >= 0, got {lp.voxel_size}")
    if lp.pad not in ("mask", "repeat"):
        bad("lidar.pad", f"must be 'mask' or 'repeat', got {lp.pad!r}")
    if lp.nonfinite not in ("error", "drop"):
        bad("lidar.nonfinite", f"must be 'error' or 'drop', got {lp.nonfinite!r}")


def content_config(cfg: AutocastConfig) -> dict[str, Any]:
    """The fields that shape the frames (hashed into meta.json's config_hash)."""
    d = dataclasses.asdict(cfg)
    for k in _NOT_CONTENT:
        d.pop(k, None)
    d["converter"] = "a2maml.data.autocast 1"
    return d


# --------------------------------------------------------------------------------------------- errors
class AutocastError(ValueError):
    """Recordings that do not follow the AutoCastSim layout; the message names the path."""

    def __init__(self, message: str, reason: str = "bad_episode"):
        super().__init__(message)
        self.reason = reason


# --------------------------------------------------------------------------------------------- geometry
def carla_matrix(tf: dict[str, Any]) -> np.ndarray:
    """CARLA's 4x4 world matrix of a transform {x, y, z, roll, pitch, yaw} (degrees, left-handed)."""
    cy, sy = math.cos(math.radians(tf["yaw"])), math.sin(math.radians(tf["yaw"]))
    cr, sr = math.cos(math.radians(tf.get("roll", 0.0))), math.sin(math.radians(tf.get("roll", 0.0)))
    cp, sp = math.cos(math.radians(tf.get("pitch", 0.0))), math.sin(math.radians(tf.get("pitch", 0.0)))
    return np.array([
        [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, tf["x"]],
        [cp * sy, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, tf["y"]],
        [sp, -cp * sr, cp * cr, tf.get("z", 0.0)],
        [0.0, 0.0, 0.0, 1.0],
    ], dtype=np.float64)


def relative_matrix(ego_tf: dict[str, Any], other_tf: dict[str, Any]) -> np.ndarray:
    """inverse(ego pose with z = 0) @ other pose: the other's transform in the ego's CARLA frame."""
    ego = carla_matrix({**ego_tf, "z": 0.0})
    return np.linalg.inv(ego) @ carla_matrix(other_tf)


def contract_pose(rel: np.ndarray) -> tuple[float, float, float]:
    """(x, y, yaw) in the contract's right-handed ego frame from a relative CARLA matrix."""
    x, y_right = rel[0, 3], rel[1, 3]
    yaw_carla = math.atan2(rel[1, 0], rel[0, 0])  # heading of the other's x axis, clockwise positive
    yaw = -yaw_carla
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return float(x), float(-y_right), float(yaw)


MIRROR_Y = np.diag([1.0, -1.0, 1.0])  # CARLA (left-handed) <-> contract (right-handed)


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """pts @ m.T for (N, 3) points, column by column (BLAS matmul with K = 3 is slow on many threads)."""
    return np.stack([pts[:, 0] * m[i, 0] + pts[:, 1] * m[i, 1] + pts[:, 2] * m[i, 2] for i in range(3)], 1)


def preprocess_lidar(raw: np.ndarray, extent_z: float, lp: LidarPrepConfig,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int]:
    """A logged cloud (N, 3) -> (points [P, 3] float32 in the contract frame, mask [P] bool, dropped).

    Steps: negate z, add the roof height, rotate by ``alignment``, crop to
    [range_min, range_max] and voxelise (voxel centres) in the aligned frame,
    unique, subsample / pad to ``npoints``; finally back from the aligned frame
    to the vehicle frame (inverse alignment) mirrored in y (contract frame).
    ``dropped`` counts non-finite points removed under ``nonfinite: drop``.
    """
    pts = raw[:, :3].astype(np.float64)
    finite = np.isfinite(pts).all(1)
    dropped = int((~finite).sum())
    if dropped:
        if lp.nonfinite == "error":
            raise AutocastError(f"{dropped} of {len(pts)} points are NaN or infinite", "nonfinite_lidar")
        pts = pts[finite]
    if lp.negate_z:
        pts[:, 2] = -pts[:, 2]
    if lp.roof_offset:
        pts[:, 2] += 2.0 * extent_z + lp.roof_margin
    align = np.asarray(lp.alignment, dtype=np.float64)
    pts = _apply(align, pts)
    lo, hi = np.asarray(lp.range_min, np.float64), np.asarray(lp.range_max, np.float64)
    keep = np.ones(len(pts), dtype=bool)
    for i in range(3):
        keep &= (pts[:, i] >= lo[i]) & (pts[:, i] <= hi[i])
    pts = pts[keep]
    if lp.voxel_size > 0:
        idx = np.floor((pts - lo) / lp.voxel_size).astype(np.int64)
        dims = np.floor((hi - lo) / lp.voxel_size).astype(np.int64) + 1
        flat = np.unique((idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2])  # sorted, as unique rows
        idx = np.stack([flat // (dims[1] * dims[2]), (flat // dims[2]) % dims[1], flat % dims[2]], 1)
        pts = lo + (idx + 0.5) * lp.voxel_size
    else:
        pts = np.unique(pts, axis=0)
    n, p = len(pts), lp.npoints
    mask = np.zeros(p, dtype=bool)
    if n > p:
        pts = pts[np.sort(rng.choice(n, size=p, replace=False))]
        mask[:] = True
    elif n == p or (n > 0 and lp.pad == "repeat"):
        if n < p:
            pts = np.concatenate([pts, pts[rng.choice(n, size=p - n, replace=True)]])
        mask[:] = True
    else:  # pad with zeros, masked out (also the empty cloud)
        pts = np.concatenate([pts, np.zeros((p - n, 3))])
        mask[:n] = True
    to_contract = MIRROR_Y @ np.linalg.inv(align)
    pts = _apply(to_contract, pts)
    pts[~mask] = 0.0
    return pts.astype(np.float32), mask, dropped


# --------------------------------------------------------------------------------------------- reading
def read_lidar_file(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as err:  # truncated / corrupt files raise assorted numpy errors
        raise AutocastError(f"{path}: unreadable LiDAR file ({type(err).__name__}: {err}); "
                            "expected a float32 (N, 3) .npy", "bad_lidar") from err
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] < 3 or arr.dtype.kind not in "fiu":
        raise AutocastError(f"{path}: LiDAR array has shape {getattr(arr, 'shape', None)} and dtype "
                            f"{getattr(arr, 'dtype', None)}; expected a numeric (N, 3) array", "bad_lidar")
    return arr


def read_rgb_file(path: Path, size: tuple[int, int]) -> np.ndarray:
    """A PNG resized to (H, W) with PIL (bilinear) -> uint8 [3, H, W]."""
    from PIL import Image

    h, w = size
    try:
        with Image.open(path) as img:
            img = img.convert("RGB")
            if img.size != (w, h):
                img = img.resize((w, h), Image.BILINEAR)
            arr = np.asarray(img, dtype=np.uint8)
    except Exception as err:  # PIL raises OSError, UnidentifiedImageError, SyntaxError, ...
        raise AutocastError(f"{path}: unreadable image ({type(err).__name__}: {err})", "bad_rgb") from err
    return np.ascontiguousarray(arr.transpose(2, 0, 1))


def read_measurement(path: Path) -> dict[str, Any]:
    try:
        meas = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise AutocastError(f"{path}: unreadable measurement JSON ({err})", "bad_measurement") from err
    if not isinstance(meas, dict):
        raise AutocastError(f"{path}: a measurement must be a JSON object", "bad_measurement")
    for key in ("ego_vehicle_id", "brake", "other_actors"):
        if key not in meas:
            raise AutocastError(f"{path}: measurement lacks the field {key!r}", "bad_measurement")
    if not isinstance(meas["other_actors"], dict):
        raise AutocastError(f"{path}: other_actors must be an object keyed by actor id", "bad_measurement")
    return meas


def _stems(folder: Path, suffix: str) -> dict[int, Path]:
    out = {}
    for p in folder.iterdir():
        if p.suffix == suffix and p.stem.isdigit():
            out[int(p.stem)] = p
    return out


@dataclass
class Episode:
    """One recorded episode: its measurement files and sensor folders, indexed by CARLA frame id."""

    split: str
    trace_id: int
    path: Path
    measurements: dict[int, Path]  # frame id -> json
    sensors: dict[int, dict[str, Path]]  # actor id -> sensor name -> folder
    _files: dict[Path, dict[int, Path]] = field(default_factory=dict, repr=False)

    @property
    def frame_ids(self) -> list[int]:
        return sorted(self.measurements)

    def files(self, actor: int, sensor: str, suffix: str) -> Optional[dict[int, Path]]:
        """frame id -> file of one sensor folder (listed once), or None when the folder is absent."""
        folder = self.sensors.get(actor, {}).get(sensor)
        if folder is None:
            return None
        if folder not in self._files:
            self._files[folder] = _stems(folder, suffix)
        return self._files[folder]

    def orphan_frames(self, sensors: tuple[tuple[str, str], ...]) -> list[int]:
        """Frame ids that have files of the read sensors but no measurement file."""
        seen: set[int] = set()
        for actor, names in self.sensors.items():
            for name, suffix in sensors:
                if name in names:
                    seen |= set(self.files(actor, name, suffix) or {})
        return sorted(seen - set(self.measurements))


def open_episode(split: str, trace_dir: Path) -> Episode:
    """Scan <trace_id>/episode_<trace_id:05d>/; AutocastError (reason bad_episode) when it is malformed."""
    trace_id = int(trace_dir.name)
    ep_dir = trace_dir / f"episode_{trace_id:05d}"
    if not ep_dir.is_dir():
        found = sorted(p.name for p in trace_dir.glob("episode_*") if p.is_dir())
        if len(found) != 1:
            raise AutocastError(f"{trace_dir}: no episode folder episode_{trace_id:05d}/ "
                                f"(found {found or 'none'}); {FORMAT_NOTE}")
        ep_dir = trace_dir / found[0]
    meas_dir = ep_dir / "measurements"
    if not meas_dir.is_dir():
        raise AutocastError(f"{ep_dir}: no measurements/ folder; {FORMAT_NOTE}")
    measurements = _stems(meas_dir, ".json")
    sensors: dict[int, dict[str, Path]] = {}
    for p in ep_dir.iterdir():
        if not p.is_dir() or not any(ch.isdigit() for ch in p.name) or "_" not in p.name:
            continue
        actor, _, sensor = p.name.partition("_")
        if actor.lstrip("-").isdigit() and sensor:
            sensors.setdefault(int(actor), {})[sensor] = p
    return Episode(split, trace_id, ep_dir, measurements, sensors)


def scan_split(root: Path, folder: str) -> list[Path]:
    """The trace folders (integer names) of one split folder, sorted by trace id."""
    split_dir = root / folder
    if not split_dir.is_dir():
        present = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        raise AutocastError(f"split folder {split_dir} does not exist (root {root} holds {present or 'nothing'}); "
                            f"{FORMAT_NOTE}; map the splits with splits.train=<folder> splits.test=<folder>")
    traces = sorted((p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))
    if not traces:
        raise AutocastError(f"{split_dir} holds no trace folders with integer names; {FORMAT_NOTE}")
    return traces


def check_root(root: Path, cfg: AutocastConfig) -> dict[str, list[Path]]:
    if not root.is_dir():
        raise AutocastError(f"AutoCastSim root {root} does not exist or is not a directory; {FORMAT_NOTE}")
    return {split: scan_split(root, folder) for split, folder in cfg.splits.items()}


# --------------------------------------------------------------------------------------------- frames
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
    if not math.isfinite(speed):  # JSON's Infinity / NaN (issue 12, M13): never stored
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
    if not math.isfinite(brake):  # NaN > threshold is False: it would become label 0 silently (issue 12, A6)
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


def read_episode(ep: Episode, cfg: AutocastConfig, report: Optional["EpisodeReport"] = None) -> TensorDict:
    """All good frames of an episode as contract frames [T] in memory (skips counted in ``report``)."""
    report = report if report is not None else EpisodeReport()
    frames = [f for f in (_try_frame(ep, fr, cfg, report) for fr in ep.frame_ids) if f is not None]
    return frames_to_td(frames, ep, cfg) if frames else empty_frame(cfg).unsqueeze(0)[:0]


# --------------------------------------------------------------------------------------------- conversion
@dataclass
class EpisodeReport:
    frames: int = 0
    skipped: Counter = field(default_factory=Counter)
    stats: Counter = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)

    def skip(self, err: AutocastError, cfg: AutocastConfig) -> None:
        if cfg.on_error == "raise":
            raise err
        self.skipped[err.reason] += 1
        if len(self.examples) < 5:
            self.examples.append(str(err))

    def to_json(self) -> dict[str, Any]:
        return {"frames": self.frames, "skipped": dict(self.skipped), "stats": dict(self.stats),
                "examples": self.examples}


def _try_frame(ep: Episode, frame: int, cfg: AutocastConfig, report: EpisodeReport):
    try:
        return convert_frame(ep, frame, cfg, report.stats)
    except AutocastError as err:
        report.skip(err, cfg)
        return None


def _atomic_write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
    os.replace(tmp, path)


class Converter:
    """Resumable conversion of a recordings root into a dataset directory at ``cfg.out``.

    Work goes into ``<out>.converting/``: ``state.json`` (config hash), one
    memmap per finished episode in ``<split>/<trace_id>/`` and its report
    ``<split>/<trace_id>.json`` (written last: an episode counts as finished
    only when its report exists). A rerun with the same config skips finished
    episodes; when all are done, the splits are assembled through
    ``DatasetDir`` (atomic rename) and the work folder is removed.
    """

    def __init__(self, cfg: Any, on_episode_done: Optional[Callable[[str, int, dict], None]] = None):
        self.cfg = as_config(cfg)
        validate_config(self.cfg)
        self.on_episode_done = on_episode_done
        self.root = Path(self.cfg.root).expanduser()
        self.out = Path(self.cfg.out).expanduser()
        self.work = self.out.with_name(self.out.name + ".converting")
        self.content = content_config(self.cfg)
        self.hash = config_hash(self.content)

    # -- state ---------------------------------------------------------------------------------
    def _prepare_work(self) -> None:
        state_file = self.work / "state.json"
        if self.work.exists() and not self.cfg.resume:
            shutil.rmtree(self.work)
        if self.work.exists():
            try:
                state = json.loads(state_file.read_text())
            except (OSError, json.JSONDecodeError):
                state = {}
            if state.get("config_hash") != self.hash:
                raise AutocastError(
                    f"{self.work} holds a conversion made with another config (hash {state.get('config_hash')}, "
                    f"this one {self.hash}); delete it or pass resume=false to start over")
            return
        self.work.mkdir(parents=True)
        _atomic_write_json(state_file, {"config_hash": self.hash, "config": self.content})

    def _done(self, split: str, trace_id: int) -> Optional[dict[str, Any]]:
        f = self.work / split / f"{trace_id}.json"
        return json.loads(f.read_text()) if f.is_file() else None

    # -- one episode ---------------------------------------------------------------------------
    def convert_episode(self, split: str, trace_dir: Path, bar) -> dict[str, Any]:
        cfg, report = self.cfg, EpisodeReport()
        trace_id = int(trace_dir.name)
        ep_store = self.work / split / str(trace_id)
        if ep_store.exists():  # an interrupted attempt: start this episode again
            shutil.rmtree(ep_store)
        try:
            ep = open_episode(split, trace_dir)
        except AutocastError as err:
            report.skip(err, cfg)
            return report.to_json()
        orphans = ep.orphan_frames(((cfg.lidar_sensor, ".npy"), (cfg.rgb_sensor, ".png")))
        for fr in orphans:
            report.skip(AutocastError(f"{ep.path}: frame {fr} has sensor files but no measurements/{fr:05d}.json",
                                      "missing_measurement"), cfg)
        ids = ep.frame_ids
        if not ids:
            report.skip(AutocastError(f"{ep.path / 'measurements'}: no measurement files"), cfg)
            return report.to_json()
        writer = SplitWriter(ep_store, empty_frame(cfg), len(ids))  # at most one slot per measurement
        pending: list[dict[str, np.ndarray]] = []
        for fr in ids:
            f = _try_frame(ep, fr, cfg, report)
            if f is not None:
                pending.append(f)
            if len(pending) >= cfg.chunk_frames:
                writer.write(frames_to_td(pending, ep, cfg))
                pending = []
            bar.update(1)
        if pending:
            writer.write(frames_to_td(pending, ep, cfg))
        report.frames = writer.cursor
        del writer  # the unused tail of the preallocation is cut off at assembly
        return report.to_json()

    # -- whole run -----------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        from tqdm.auto import tqdm

        started = time.perf_counter()
        if self.out.exists():
            meta = read_meta(self.out)
            if meta.get("config_hash") != self.hash:
                raise AutocastError(f"{self.out} already holds a dataset converted with another config (hash "
                                    f"{meta.get('config_hash')}, this one {self.hash}); choose another out")
            print(f"{self.out} is already converted with this config; nothing to do")
            return meta
        traces = check_root(self.root, self.cfg)
        self._prepare_work()
        total = 0
        for split, dirs in traces.items():
            for d in dirs:
                m = d / f"episode_{int(d.name):05d}" / "measurements"
                total += sum(1 for _ in m.glob("*.json")) if m.is_dir() else 0
        bar = tqdm(total=total, desc="convert autocast", unit="frame", disable=not self.cfg.progress)
        reports: dict[str, dict[int, dict[str, Any]]] = {}
        for split, dirs in traces.items():
            (self.work / split).mkdir(exist_ok=True)
            reports[split] = {}
            for d in dirs:
                trace_id = int(d.name)
                rep = self._done(split, trace_id)
                if rep is None:
                    bar.set_postfix_str(f"{split}/{trace_id}")
                    rep = self.convert_episode(split, d, bar)
                    _atomic_write_json(self.work / split / f"{trace_id}.json", rep)
                    if self.on_episode_done is not None:
                        self.on_episode_done(split, trace_id, rep)
                else:
                    m = d / f"episode_{trace_id:05d}" / "measurements"
                    bar.update(sum(1 for _ in m.glob("*.json")) if m.is_dir() else 0)
                reports[split][trace_id] = rep
        bar.close()
        self._remove_stale_staging()
        meta = self._assemble(reports)
        meta["conversion_seconds"] = round(time.perf_counter() - started, 3)
        DatasetDir(self.out).commit(meta)
        shutil.rmtree(self.work, ignore_errors=True)
        print(skip_summary(meta))
        return meta

    def _remove_stale_staging(self) -> None:
        """Staging folders ``<out>.partial-<pid>`` left by an assembly whose process is gone."""
        for p in self.out.parent.glob(self.out.name + ".partial-*"):
            pid = p.name.rsplit("-", 1)[-1]
            if not pid.isdigit() or int(pid) == os.getpid():
                continue
            try:
                os.kill(int(pid), 0)
            except ProcessLookupError:
                shutil.rmtree(p, ignore_errors=True)
            except PermissionError:
                pass  # another user's live process

    def _assemble(self, reports: dict[str, dict[int, dict[str, Any]]]) -> dict[str, Any]:
        cfg = self.cfg
        target = DatasetDir(self.out)
        staging = target.begin()
        meta: dict[str, Any] = {
            "format": 1, "source": "autocast", "config": dataclasses.asdict(cfg), "content_config": self.content,
            "config_hash": self.hash, "splits": {}, "skipped": {}, "skipped_total": 0, "examples": [],
            "notes": {"hazard_visible": "all False (no ground truth in the recordings)",
                      "hazard_present": "copy of the label" if cfg.hazard_present == "label" else "all False",
                      "frame_id": "CARLA frame id", "trail_id": "AutoCastSim trace id"},
        }
        for split, eps in reports.items():
            n = sum(r["frames"] for r in eps.values())
            skipped, stats = Counter(), Counter()
            for r in eps.values():
                skipped.update(r["skipped"])
                stats.update(r["stats"])
                meta["examples"].extend(r["examples"][: max(0, 20 - len(meta["examples"]))])
            if n == 0:
                raise AutocastError(f"split {split!r} ({self.root / cfg.splits[split]}): no frame could be "
                                    f"converted; skipped {dict(skipped)}; first problems: {meta['examples'][:3]}")
            writer = SplitWriter(staging / split, empty_frame(cfg), n)
            for trace_id in sorted(eps):
                frames = eps[trace_id]["frames"]
                if frames == 0:
                    continue
                store = TensorDict.load_memmap(str(self.work / split / str(trace_id)), allow_pickle=False)
                for s in range(0, frames, cfg.chunk_frames):
                    part = store[s: min(frames, s + cfg.chunk_frames)].clone()
                    part[C.INDEX] = torch.arange(writer.cursor, writer.cursor + part.batch_size[0])
                    writer.write(part)
                del store
            info = writer.close()
            meta["splits"][split] = {**info, "episodes": len(eps),
                                     "episodes_with_frames": sum(1 for r in eps.values() if r["frames"]),
                                     "skipped": dict(skipped), "stats": dict(stats)}
            for k, v in skipped.items():
                meta["skipped"][k] = meta["skipped"].get(k, 0) + v
        meta["skipped_total"] = sum(meta["skipped"].values())
        return meta


def skip_summary(meta: dict[str, Any]) -> str:
    lines = [f"converted AutoCastSim recordings -> {meta.get('config', {}).get('out')}"]
    for split, info in meta["splits"].items():
        lines.append(f"  {split}: {info['frames']} frames from {info['episodes']} episodes, "
                     f"brake fraction {info['brake_fraction']:.3f}, skipped {info['skipped'] or 'none'}")
    lines.append(f"  skipped frames/episodes in total: {meta['skipped_total']}"
                 + (f" {meta['skipped']}" if meta["skipped"] else ""))
    for ex in meta.get("examples", [])[:5]:
        lines.append(f"    e.g. {ex}")
    return "\n".join(lines)


def convert(cfg: Any, on_episode_done: Optional[Callable[[str, int, dict], None]] = None) -> dict[str, Any]:
    """Convert ``cfg.root`` into ``cfg.out`` (resumable); returns meta.json's content."""
    return Converter(cfg, on_episode_done).run()


__all__ = ["AutocastConfig", "LidarPrepConfig", "AutocastError", "Converter", "convert", "open_episode",
           "read_episode", "convert_frame", "preprocess_lidar", "carla_matrix", "relative_matrix",
           "contract_pose", "empty_frame", "DatasetError"]
