"""Result files (metrics.json, controls.json, drive.json, job.json, the drive reference cache, the
report's outputs): one way to write them and one way to read them.

``write_atomic`` writes through a temporary file in the same directory, fsyncs it and renames it
over the target, so a kill, a full disk or a file-size limit leaves the previous file or the new
one, never a torn one, and no temporary file. ``read_result`` opens regular files only (a FIFO or
a directory named like a result file is refused without opening it), and refuses a file that is
not a JSON object, holds a non-finite number, or holds a value of the wrong type, with an error
naming the file and the key.
"""
from __future__ import annotations

import json
import math
import os
import stat
from pathlib import Path

# the keys of a result file that hold text or lists; every other key holds a number or null
TEXT_KEYS = frozenset({"note", "commit", "dataset", "fingerprint", "method", "scenario", "corruption_mode",
                       "checkpoint", "model_threshold_rule", "select_factors", "select_objective"})
LIST_KEYS = frozenset({"controls", "budgets", "pose_errors", "trail_seeds"})
# what a run's coordinates must be for it to be placed in a table
COORDINATES = {"method": str, "scenario": str, "p": float, "seed": int}


class ResultFileError(ValueError):
    """A result file that cannot be used; the message names the file and, where there is one, the key."""


def write_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same directory, fsync and rename.
    A failed write removes the temporary file, leaves the previous ``path`` as it was, and raises an
    OSError naming ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OSError(err.errno, f"cannot write {path}: {err.strerror or err}") from err


def _regular_text(path: Path) -> str:
    try:
        mode = os.stat(path).st_mode
    except OSError as err:
        raise ResultFileError(f"{path}: cannot read it ({err.strerror or err})") from err
    if not stat.S_ISREG(mode):
        kind = "a directory" if stat.S_ISDIR(mode) else "not a regular file"
        raise ResultFileError(f"{path}: {kind}, not a result file")
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ResultFileError(f"{path}: cannot read it ({err})") from err


def _refuse_constant(token: str):
    raise ValueError(f"non-finite number {token}")


def _check_value(path: Path, key: str, value) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ResultFileError(f"{path}: key {key!r} holds the non-finite number {value}")
    if key in TEXT_KEYS:
        if value is not None and not isinstance(value, str):
            raise ResultFileError(f"{path}: key {key!r} must be text, got {json.dumps(value)[:60]}")
    elif key in LIST_KEYS:
        if not isinstance(value, list):
            raise ResultFileError(f"{path}: key {key!r} must be a list, got {json.dumps(value)[:60]}")
    elif value is not None and isinstance(value, (bool, str, list, dict)):
        raise ResultFileError(f"{path}: key {key!r} must be a number or null, got {json.dumps(value)[:60]}")


def read_json(path: str | Path):
    """The JSON value of a regular file, strictly (no NaN or Infinity); ResultFileError naming the file."""
    path = Path(path)
    text = _regular_text(path)
    try:
        return json.loads(text, parse_constant=_refuse_constant)
    except ValueError as err:
        raise ResultFileError(f"{path} is not valid JSON ({err}): torn by a failed or killed write? delete it "
                              "and run the command that writes it again") from err


def read_result(path: str | Path, required: dict | None = None) -> dict:
    """A result file as the dict a run returns (an undefined metric, null, reads as NaN), checked:
    a JSON object, finite numbers, text where text belongs, numbers elsewhere, and the keys of
    ``required`` ({key: type}) present with that type. ResultFileError names the file and the key."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise ResultFileError(f"{path} must hold a JSON object, got {type(data).__name__} "
                              f"{json.dumps(data)[:60]}")
    for key, value in data.items():
        _check_value(path, key, value)
    for key, kind in (required or {}).items():
        value = data.get(key)
        ok = isinstance(value, (int, float)) if kind is float else isinstance(value, kind)
        if value is None or isinstance(value, bool) or not ok:
            raise ResultFileError(f"{path}: key {key!r} must be {kind.__name__}, got "
                                  f"{'nothing' if key not in data else json.dumps(value)[:60]}")
    return {k: float("nan") if v is None and k not in TEXT_KEYS | LIST_KEYS else v for k, v in data.items()}


def run_results(root: str | Path):
    """(path, metrics or the ResultFileError that refused it) of every ``metrics.json`` under ``root``,
    in path order, each read with ``read_result`` and the run's coordinates required: the one walk
    over a sweep that the report, the paired comparison and the metadata control share."""
    for path in sorted(Path(root).rglob("metrics.json")):
        try:
            yield path, read_result(path, required=COORDINATES)
        except ResultFileError as err:
            yield path, err
