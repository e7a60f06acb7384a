"""Reading an AutoCastSim recording: files, measurements and the episode layout."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .config import AutocastConfig, AutocastError, FORMAT_NOTE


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
