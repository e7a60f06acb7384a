"""Configuration of the AutoCastSim converter, its validation, and ``AutocastError``."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from ...sim.scenarios import SCENARIOS
from ..storage import SPLIT_IDS as SPLIT_CODES


SCENARIO_IDS = {name: cls.id for name, cls in SCENARIOS.items()}  # the ids the built-in simulator stores
SKIP_REASONS = ("bad_episode", "missing_measurement", "bad_measurement", "nonfinite_measurement", "missing_sensor_file",
                "bad_lidar", "nonfinite_lidar", "bad_rgb")
FORMAT_NOTE = ("expected <root>/<split folder>/<trace_id>/episode_<trace_id:05d>/measurements/<frame>.json "
               "with <actorId>_<sensor>/ folders beside measurements/ (docs/autocast.md)")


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

    for name in ("root", "out"):  # Hydra's mandatory "???" reaches here as a string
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
        if reason not in SKIP_REASONS:  # the skip report counts per reason: only the documented ones
            raise ValueError(f"AutocastError reason {reason!r} is not one of {SKIP_REASONS}")
        super().__init__(message)
        self.reason = reason
