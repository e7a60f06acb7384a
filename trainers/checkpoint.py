"""Checkpoint files: written atomically, loaded with ``weights_only=True``, refused when another
config (fingerprint, a2maml/identity.py) made them."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import torch


class CheckpointError(RuntimeError):
    pass


def atomic_save(obj, path: Path) -> None:
    """torch.save through a temporary file and a rename: a failed save leaves the previous file.
    A failure (a full disk shows up as torch's "unexpected pos" error) names the path and the
    free space, and removes the partial temporary file."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        # our own handle, closed before the unlink below: torch's writer left open would hold
        # the partial file's space, so the free space named and the job.json written after a
        # failure would still see a full disk
        with open(tmp, "wb") as fh:
            torch.save(obj, fh)
    except (OSError, RuntimeError) as err:
        tmp.unlink(missing_ok=True)
        free = shutil.disk_usage(path.parent).free
        raise OSError(f"cannot write checkpoint {path} ({free / 2**20:.1f} MiB free on its disk; full?): {err}") from err
    try:
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OSError(err.errno, f"cannot write checkpoint {path}: {err.strerror or err}") from err


def load_checkpoint(path: Path, fingerprint: str) -> dict:
    """Load a checkpoint with weights_only=True and refuse one made with another config."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"cannot load checkpoint {path}: {err}") from err
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"checkpoint {path} is not a checkpoint of this project (a {type(ckpt).__name__}, "
                              "not a dict with 'model' and 'fingerprint')")
    if ckpt.get("fingerprint") != fingerprint:
        raise CheckpointError(
            f"checkpoint {path} was made with another config (fingerprint {ckpt.get('fingerprint')}, "
            f"this run {fingerprint}); refusing to load it. Start a fresh run directory or restore the config.")
    return ckpt
