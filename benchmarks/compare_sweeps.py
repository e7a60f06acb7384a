"""Two sweeps compared run by run: every value of each run's result files (metrics.json, drive.json,
controls.json) equal except timings, commit and fingerprint; keys only the later run has are
listed as new metrics, not as differences.

A refactor that claims "no behaviour change" runs the same sweep before and after and shows

    python benchmarks/compare_sweeps.py <before sweep dir> <after sweep dir>

(docs/testing.md). Undefined values (NaN, or null in files written by json_metrics) count as
equal. Exit status 1 when a run differs or is missing after.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package, not an installed one
from a2maml.config import DIRNAME_ITEM_SEP, DIRNAME_KV_SEP  # noqa: E402

# what may differ without a behaviour change: timings, the code's commit, the config's hash (a
# renamed key changes it) and the dataset's path
SKIP = {"commit", "wall_seconds", "train_frames_per_s", "fingerprint", "dataset"}
TIMING_PREFIX = "seconds_"  # a run's time profile (seconds_fit, seconds_data, ...)
TIMING_SUFFIX = "_seconds"  # other timings (metadata_control_seconds: the metadata trees' fit)


def undefined(x) -> bool:
    return x is None or (isinstance(x, float) and x != x)


RESULT_FILES = ("metrics.json", "drive.json", "controls.json")


def _renamed(part: str) -> str:
    """A run directory's override part written as key=value,key=value, in today's spelling
    (a2maml.config.DIRNAME_KV_SEP, DIRNAME_ITEM_SEP); other path parts unchanged."""
    if "=" not in part:
        return part
    return DIRNAME_ITEM_SEP.join(item.replace("=", DIRNAME_KV_SEP, 1) for item in part.split(","))


def compare(before: Path, after: Path) -> list[tuple[str, bool, str]]:
    rows = []
    for path in sorted(p for name in RESULT_FILES for p in before.rglob(name)):
        rel = path.relative_to(before)
        other = after / rel
        if not other.is_file():  # a run directory named before overrides joined as key-value+key-value
            other = after / Path(*(_renamed(part) for part in rel.parts))
        if not other.is_file():
            rows.append((str(rel), False, "missing after"))
            continue
        a, b = json.loads(path.read_text()), json.loads(other.read_text())
        # a key only the later run has is a new metric, not a changed one: listed, not a difference
        timing = lambda k: k.startswith(TIMING_PREFIX) or k.endswith(TIMING_SUFFIX)
        added = sorted(k for k in set(b) - set(a) - SKIP if not timing(k))
        keys = sorted(k for k in set(a) - SKIP if not timing(k))
        diff = [k for k in keys if not (a.get(k) == b.get(k) or (undefined(a.get(k)) and undefined(b.get(k))))]
        shown = ", ".join(f"{k}: {a.get(k)} -> {b.get(k)}" for k in diff[:4])
        text = f"{len(keys) - len(diff)}/{len(keys)} values equal" + (f"; {shown}" if diff else "")
        rows.append((str(rel), not diff, text + (f"; {len(added)} new keys ({', '.join(added[:3])}, ...)" if added else "")))
    return rows


def main() -> None:
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    rows = compare(Path(sys.argv[1]), Path(sys.argv[2]))
    for run, _, text in rows:
        print(f"{run} | {text}")
    if not rows or not all(ok for _, ok, _ in rows):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
