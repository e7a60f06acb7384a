"""What the run-directory commands share: ``key=value`` arguments and the printed tables."""
from __future__ import annotations

import contextlib
import re
from typing import Sequence

from omegaconf.errors import OmegaConfBaseException

from a2maml.data.controls import CONTROL_PREFIX, pose_error_prefix
from trainers.checkpoint import CheckpointError


@contextlib.contextmanager
def one_line_errors(prog: str):
    """A run-directory command's refusals (a bad setting, file or checkpoint) as one line naming the key or
    file, not a traceback."""
    try:
        yield
    except (CheckpointError, OSError, ValueError, OmegaConfBaseException) as err:
        raise SystemExit(f"{prog}: {str(err).strip()}") from None


def run_cli_args(args: Sequence[str], own: Sequence[str], prog: str, usage: str) -> tuple[dict, list[str]] | None:
    """The ``key=value`` arguments of a run-directory command (``a2maml-evaluate``, ``a2maml-drive``):
    (the command's own keys, the config overrides), or None for --help. A bare word is an error."""
    if any(a in ("-h", "--help") for a in args):
        return None
    bad = [a for a in args if "=" not in a]
    if bad:
        raise SystemExit(f"{prog}: expected key=value arguments, got {bad}\n{usage}")
    pairs = [a.split("=", 1) for a in args]
    if [k for k, _ in pairs].count("run") > 1:
        raise SystemExit(f"{prog}: name one run directory with run=<dir>\n{usage}")
    return {k: v for k, v in pairs if k in own}, [a for a, (k, _) in zip(args, pairs) if k not in own]


def cli_int(kv: dict, name: str, default: int | None, prog: str, usage: str, low: int | None = None) -> int | None:
    """``kv[name]`` of a run-directory command as an integer (``default`` where absent), at least
    ``low`` when given; otherwise a clear SystemExit naming the key."""
    if name not in kv:
        return default
    try:
        value = int(kv[name])
    except ValueError:
        raise SystemExit(f"{prog}: {name} must be an integer, got {kv[name]!r}\n{usage}") from None
    if low is not None and value < low:
        raise SystemExit(f"{prog}: {name} must be >= {low}, got {value}")
    return value


def format_table(metrics: dict, title: str) -> str:
    keys = ["adr", "eir", "precision", "f1", "auroc", "ece", "package_size_kib",
            "accept_rate_clean", "accept_rate_corrupted"]
    head = "| " + " | ".join(keys) + " |"
    sep = "|" + "|".join("---" for _ in keys) + "|"
    row = "| " + " | ".join(f"{metrics.get(k, float('nan')):.3f}" for k in keys) + " |"
    return f"\n{title}\n{head}\n{sep}\n{row}\n"


def format_controls(metrics: dict, title: str, keys=("auroc", "adr", "eir")) -> str:
    """The test metrics beside each sensor-blind control present in ``metrics`` (``<prefix>_<metric>``)."""
    rows = [("sensors", "")] + [(name, f"{prefix}_") for name, prefix in CONTROL_PREFIX.items()
                                 if f"{prefix}_{keys[0]}" in metrics]
    sigmas = sorted(float(k[len("pose_error"):-len(keys[0]) - 1]) for k in metrics
                    if re.fullmatch(rf"pose_error[0-9.e+-]+_{keys[0]}", k))  # eval.pose_errors
    rows += [(f"pose error {s:g} m/deg", f"{pose_error_prefix(s)}_") for s in sigmas]
    lines = [f"\n{title}", "| control | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    lines += [f"| {name} | " + " | ".join(f"{metrics.get(pre + k, float('nan')):.3f}" for k in keys) + " |"
              for name, pre in rows]
    # the metadata trees (a2maml/data/metadata_control.py) score AUROC only: no brake decision to count
    lines += [f"| metadata trees ({variant}) | {metrics[f'metadata_{variant}_{keys[0]}']:.3f} | "
              + " | ".join("–" for _ in keys[1:]) + " |"
              for variant in ("fleet", "ego") if isinstance(metrics.get(f"metadata_{variant}_{keys[0]}"), float)]
    return "\n".join(lines) + "\n"
