"""Memory-mapped frame datasets on disk, keyed by the config that generated them.

Layout of one dataset directory::

    <root>/<name>-<config hash>/
        meta.json          # config, version, counts, label balance, file sizes, "complete"
        train/             # TensorDict.memmap of the train split, batch [N]
        test/              # same for the test split

A directory is written under a temporary name and renamed when complete, so a
crash never leaves a directory that looks finished. ``open_dataset`` checks
``meta.json`` (complete flag, config hash, file sizes) before anything is used,
so a damaged, partial or foreign directory is refused with a message naming it.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import torch
from tensordict import TensorDict, TensorDictBase

from .. import contract as C

FORMAT_VERSION = 1
SPLIT_IDS = {"train": 0, "test": 1, "val": 2}  # a split's code in seeds: trail seeds, AutoCast noise streams


class DatasetError(RuntimeError):
    """A dataset directory is missing, damaged, partial or made with another config."""


def config_hash(config: Mapping[str, Any]) -> str:
    """Stable short hash of a JSON-able config (key order does not matter)."""
    blob = json.dumps({"format": FORMAT_VERSION, "config": config}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _file_sizes(split_dir: Path) -> dict[str, int]:
    return {
        str(p.relative_to(split_dir)): p.stat().st_size
        for p in sorted(split_dir.rglob("*"))
        if p.is_file()
    }


def _file_digests(split_dir: Path) -> dict[str, str]:
    """blake2b of every file of a split (the memmaps and tensordict's own meta files)."""
    out = {}
    for p in sorted(split_dir.rglob("*")):
        if p.is_file():
            h = hashlib.blake2b(digest_size=16)
            with open(p, "rb") as f:
                for block in iter(lambda: f.read(1 << 22), b""):
                    h.update(block)
            out[str(p.relative_to(split_dir))] = h.hexdigest()
    return out


def label_balance(td: TensorDictBase) -> dict[str, float]:
    labels = td[C.LABEL].float()
    n = int(labels.numel())
    pos = int(labels.sum().item())
    return {"frames": n, "brake_frames": pos, "brake_fraction": pos / n if n else 0.0}


class SplitWriter:
    """Preallocates a memmap TensorDict of ``num_frames`` frames and fills it in chunks."""

    def __init__(self, directory: Path, template: TensorDictBase, num_frames: int):
        # template: one frame with batch [] (its "agents" group with batch [A])
        need = num_frames * sum(t.numel() * t.element_size() for t in template.values(True, True))
        free = shutil.disk_usage(directory.parent).free
        if need > free:  # a full disk mid-write kills the process with SIGBUS, without a message
            raise DatasetError(f"{directory}: the split needs {need / 2**20:.0f} MiB but {directory.parent} has "
                               f"{free / 2**20:.0f} MiB free; free space or set data.cache_dir elsewhere")
        self.directory = directory
        self.frame_bytes = need // max(num_frames, 1)
        self.store = template.unsqueeze(0).expand(num_frames).memmap_like(str(directory))
        self.cursor = 0

    def write(self, chunk: TensorDictBase) -> None:
        n = chunk.batch_size[0]
        if self.cursor + n > self.store.batch_size[0]:
            raise DatasetError(f"writer for {self.directory} overflowed: {self.cursor}+{n} frames")
        self.store[self.cursor : self.cursor + n] = chunk
        self.cursor += n

    def close(self, trim: bool = False) -> dict[str, Any]:
        """Finish the split. ``trim``: fewer frames than preallocated are expected (trails
        that end in a collision are shorter); the memmaps are cut to the frames written."""
        capacity = self.store.batch_size[0]
        if self.cursor != capacity and not (trim and 0 < self.cursor < capacity):
            raise DatasetError(f"{self.directory}: wrote {self.cursor} of {capacity} frames")
        if self.cursor < capacity:
            trimmed_dir = self.directory.with_name(self.directory.name + ".trim")
            need, free = self.cursor * self.frame_bytes, shutil.disk_usage(self.directory.parent).free
            if need > free:  # the trim copies the frames written: a full disk mid-copy is a SIGBUS, not a message
                raise DatasetError(f"{self.directory}: trimming the split to its {self.cursor} frames copies "
                                   f"{need / 2**20:.0f} MiB but {self.directory.parent} has {free / 2**20:.0f} MiB "
                                   "free; free space or set data.cache_dir elsewhere")
            trimmed = self.store[: self.cursor].memmap_like(str(trimmed_dir))
            for start in range(0, self.cursor, 1024):  # chunks: paper-scale splits do not fit in RAM
                end = min(start + 1024, self.cursor)
                trimmed[start:end] = self.store[start:end]
            del self.store
            shutil.rmtree(self.directory)
            os.replace(trimmed_dir, self.directory)
            self.store = trimmed  # memmaps follow the renamed files (same inodes)
        info = label_balance(self.store)
        del self.store
        return info


@dataclass
class DatasetDir:
    """A finished dataset directory, and the staging area it is written through."""

    path: Path

    @property
    def staging(self) -> Path:
        return self.path.with_name(self.path.name + f".partial-{os.getpid()}")

    def begin(self) -> Path:
        if self.staging.exists():
            shutil.rmtree(self.staging)
        self.remove_stale_staging()
        self.staging.mkdir(parents=True)
        return self.staging

    def remove_stale_staging(self) -> list[Path]:
        """Delete staging directories of this dataset left by killed writers (their pid is gone),
        which would otherwise fill the disk. A live writer's staging is kept."""
        removed = []
        for stale in self.path.parent.glob(self.path.name + ".partial-*"):
            pid = stale.name.rsplit("-", 1)[-1]
            if not pid.isdigit() or int(pid) == os.getpid():
                continue
            try:
                os.kill(int(pid), 0)  # signal 0: only asks whether the process exists
                continue
            except ProcessLookupError:
                pass
            except PermissionError:  # exists, owned by someone else
                continue
            shutil.rmtree(stale, ignore_errors=True)
            removed.append(stale)
        return removed

    def commit(self, meta: dict[str, Any]) -> None:
        staging = self.staging
        for split in meta["splits"]:
            meta["splits"][split]["files"] = _file_sizes(staging / split)
            meta["splits"][split]["digests"] = _file_digests(staging / split)
        meta["complete"] = True
        (staging / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True))
        if self.path.exists():  # a concurrent writer finished first: keep theirs
            shutil.rmtree(staging)
            return
        os.replace(staging, self.path)


def read_meta(path: Path) -> dict[str, Any]:
    meta_file = path / "meta.json"
    if not path.is_dir():
        raise DatasetError(f"dataset directory {path} does not exist")
    if not meta_file.is_file():
        raise DatasetError(
            f"{path} has no meta.json: it is a partial or damaged dataset "
            "(delete it and generate again)"
        )
    try:
        meta = json.loads(meta_file.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{meta_file} is not valid JSON ({err}); the dataset is damaged") from err
    if not isinstance(meta, dict) or not isinstance(meta.get("splits", {}), dict):
        raise DatasetError(f"{meta_file} must hold a JSON object with a 'splits' object; the dataset is damaged")
    bad = [name for name, split in meta.get("splits", {}).items() if not isinstance(split, dict)]
    if bad:
        raise DatasetError(f"{meta_file}: splits.{bad[0]} must be an object (its files and sizes); the dataset is "
                           "damaged")
    if not meta.get("complete", False):
        raise DatasetError(f"{path} is marked incomplete: generation did not finish")
    if meta.get("format") != FORMAT_VERSION:
        raise DatasetError(
            f"{path} has format {meta.get('format')}, this version reads {FORMAT_VERSION}"
        )
    return meta


def same_frames(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two dataset directories hold the same frames: every split's file digests equal (a
    dataset regenerated under a new name, after a change of the simulator's code that moved no
    frame). False where either is missing or damaged, or has no digests (written before them)."""
    try:
        splits = [read_meta(Path(p))["splits"] for p in (a, b)]
    except DatasetError:
        return False
    digests = [{name: split.get("digests") for name, split in s.items()} for s in splits]
    return all(all(d is not None for d in x.values()) for x in digests) and digests[0] == digests[1]


def open_dataset(path: str | os.PathLike, expected_hash: str | None = None,
                 verify: str = "checksums") -> dict[str, TensorDict]:
    """Open a finished dataset directory; returns {split: memmap TensorDict [N]}.

    Raises ``DatasetError`` when the directory is missing, partial, damaged
    (files missing, of the wrong size, or, with ``verify="checksums"`` and digests in
    meta.json, of other contents), holds anything but tensors, or, given
    ``expected_hash``, was made with another config. ``verify="sizes"`` skips the digests
    (they read every byte: about 1 s per GB); a meta.json without digests gets the size check only.
    """
    if verify not in ("checksums", "sizes"):
        raise ValueError(f"verify must be 'checksums' or 'sizes', got {verify!r}")
    path = Path(path)
    meta = read_meta(path)
    if expected_hash is not None and meta.get("config_hash") != expected_hash:
        raise DatasetError(
            f"{path} was generated with another config (hash {meta.get('config_hash')}, "
            f"expected {expected_hash}); refusing to reuse it. Differences: "
            f"see {path / 'meta.json'}"
        )
    out = {}
    for split, info in meta["splits"].items():
        split_dir = path / split
        sizes = _file_sizes(split_dir) if split_dir.is_dir() else {}
        expected = info.get("files", {})
        missing = sorted(set(expected) - set(sizes))
        wrong = sorted(k for k in expected if k in sizes and sizes[k] != expected[k])
        if missing or wrong:
            raise DatasetError(
                f"{split_dir} is damaged: missing files {missing[:5]}, wrong sizes {wrong[:5]}"
            )
        if verify == "checksums" and "digests" in info:  # catches a same-size overwrite
            digests = _file_digests(split_dir)
            changed = sorted(k for k, v in info["digests"].items() if digests.get(k) != v)
            if changed:
                raise DatasetError(f"{split_dir} is damaged: the contents of {changed[:5]} differ from meta.json's "
                                   "checksums; regenerate it (delete the directory)")
        try:
            # allow_pickle=False: a dataset is data, never code. tensordict would otherwise
            # unpickle a non-tensor sidecar found in the directory
            td = TensorDict.load_memmap(str(split_dir), allow_pickle=False)
        except Exception as err:  # tensordict raises assorted errors on bad metadata
            raise DatasetError(f"cannot load {split_dir}: {err}") from err
        # tensordict hides non-tensor entries from its leaves by default: ask for every entry that is
        # not a nested TensorDict, then refuse whatever is not a tensor
        keys = td.keys(True, True, is_leaf=lambda cls: not issubclass(cls, TensorDictBase))
        strangers = [".".join(k) if isinstance(k, tuple) else k for k in keys
                     if not isinstance(td.get(k), torch.Tensor)]
        if strangers:  # a dataset holds tensors only
            raise DatasetError(f"{split_dir} holds non-tensor entries {strangers[:5]}; refusing it")
        if td.batch_size[0] != info["frames"]:
            raise DatasetError(
                f"{split_dir} holds {td.batch_size[0]} frames, meta.json says {info['frames']}"
            )
        out[split] = td
    return out


def iterate_batches(
    td: TensorDictBase,
    batch_size: int,
    shuffle: bool,
    generator: torch.Generator | None = None,
    drop_last: bool = False,
    shard: tuple[int, int] = (0, 1),
) -> Iterator[TensorDictBase]:
    """Yield ``td[idx]`` batches (no collate over frames; indices sorted per batch for memmap locality).

    ``shard=(rank, world)`` gives each DDP rank a disjoint, equal-sized slice of the order.
    """
    n = td.batch_size[0]
    order = torch.randperm(n, generator=generator) if shuffle else torch.arange(n)
    rank, world = shard
    if world > 1:
        per_rank = n // world
        order = order[rank * per_rank : (rank + 1) * per_rank]
    stop = len(order) - (len(order) % batch_size if drop_last else 0)
    for start in range(0, stop, batch_size):
        idx = order[start : start + batch_size].sort().values
        yield td[idx]
