"""The resumable converter: episodes into the memmap dataset format, with skip reports."""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch
from tensordict import TensorDict

from ... import contract as C
from ...results import ResultFileError, read_json, write_atomic
from ..storage import FORMAT_VERSION, DatasetDir, DatasetError, SplitWriter, config_hash, read_meta
from .carla import carla_matrix, contract_pose, preprocess_lidar, relative_matrix
from .config import AutocastConfig, AutocastError, LidarPrepConfig, as_config, content_config, validate_config
from .frames import convert_frame, empty_frame, frames_to_td
from .layout import Episode, check_root, open_episode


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


def read_episode(ep: Episode, cfg: AutocastConfig, report: Optional["EpisodeReport"] = None) -> TensorDict:
    """All good frames of an episode as contract frames [T] in memory (skips counted in ``report``)."""
    report = report if report is not None else EpisodeReport()
    frames = [f for f in (_try_frame(ep, fr, cfg, report) for fr in ep.frame_ids) if f is not None]
    return frames_to_td(frames, ep, cfg) if frames else empty_frame(cfg).unsqueeze(0)[:0]


def _atomic_write_json(path: Path, obj: Any) -> None:
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=True))


def check_episode_report(path: Path, store: Path) -> dict[str, Any]:
    """An episode report of the work folder (``EpisodeReport.to_json``), checked: a JSON object
    with a whole ``frames`` within what the episode's stored frames hold, and counts and examples
    of their types. Raises ResultFileError naming the file and the key."""
    rep = read_json(path)
    if not isinstance(rep, dict):
        raise ResultFileError(f"{path}: an episode report must be a JSON object, not {type(rep).__name__}")
    frames = rep.get("frames")
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        raise ResultFileError(f"{path}: 'frames' must be a whole number >= 0, not {frames!r}")
    for key in ("skipped", "stats"):
        counts = rep.get(key)
        if not isinstance(counts, dict) or not all(
                isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in counts.values()):
            raise ResultFileError(f"{path}: {key!r} must map reasons to counts, not {counts!r}")
    if not isinstance(rep.get("examples"), list):
        raise ResultFileError(f"{path}: 'examples' must be a list")
    if frames:
        slots = _stored_frames(store)
        if frames > slots:
            raise ResultFileError(f"{path}: 'frames' is {frames} but {store} holds {slots} frames")
    return rep


def _stored_frames(store: Path) -> int:
    try:
        return int(TensorDict.load_memmap(str(store), allow_pickle=False).batch_size[0])
    except Exception:  # a missing or damaged store holds no frame the report can count on
        return 0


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
        """The report of a finished episode, or None when the episode must be converted (again):
        a report that is torn or not one this converter writes is named in a warning and redone,
        so it never ends a rerun in a bare JSON error or assembles frames that were not written."""
        f = self.work / split / f"{trace_id}.json"
        if not f.exists():
            return None
        try:
            return check_episode_report(f, self.work / split / str(trace_id))
        except ResultFileError as err:
            warnings.warn(f"{err}; converting episode {split}/{trace_id} again", stacklevel=2)
            f.unlink(missing_ok=True)
            return None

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
        if self.out.exists() and not self.out.is_dir():
            raise AutocastError(f"out={self.out} is a file, not a dataset directory; choose another out")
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
            "format": FORMAT_VERSION, "source": "autocast", "config": dataclasses.asdict(cfg), "content_config": self.content,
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
