"""Paired gain of one method over another, with its trail-bootstrap uncertainty:
``python -m trainers.paired sweep=<dir> a=<method> b=<method>`` / ``a2maml-paired``.

    python -m trainers.paired sweep=multirun/quick a=a2maml b=single_agent
    python -m trainers.paired sweep=<dir> a=v2vnet b=blind resamples=2000 out=gain.json

Finds every finished run of methods ``a`` and ``b`` under ``sweep`` (their ``metrics.json``), pairs
them by scenario, p and seed on the same dataset, rebuilds each model from its checkpoint
(``checkpoints/last.pt``, refused if of another config, as ``a2maml-evaluate`` does), and scores
the validation and test splits under the run's own corruption streams, so the AUROCs equal
``metrics.json``'s. Per (scenario, p, split) it prints the mean over seeds of AUROC(a) - AUROC(b)
and that mean's spread over the *trails*: every seed's frames are resampled by the same bootstrap
draw of whole trails (frames of one trail are not independent), ``resamples`` times.

Why: the seeds' spread says how much training noise moves a gain, not how much the finite set
of trails does, and the trails are shared by every seed (a trail's seed is its split and index),
so four seeds cannot average that out. With the quick preset's 64 validation trails a paired
left-turn gain has a trail-bootstrap standard error of about 0.012, with its 192 test trails about
0.009 (docs/method.md, "How far a split resolves a gain").
"""
from __future__ import annotations

import json
import logging
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from a2maml import contract as C
from a2maml.data.storage import iterate_batches
from a2maml.evaluation import TEST_STREAM, VAL_STREAM
from a2maml.identity import RunKey
from a2maml.results import ResultFileError, run_results, write_atomic
from trainers.checkpoint import CheckpointError
from trainers.cli import cli_int, run_cli_args
from trainers.experiment import load_run

log = logging.getLogger("a2maml")
USAGE = ("usage: python -m trainers.paired sweep=<dir> a=<method> b=<method> [resamples=1000] [seed=0] "
         "[out=<file.json>]")
STREAMS = {"val": VAL_STREAM, "test": TEST_STREAM}
_KEYS = ("sweep", "a", "b", "resamples", "seed", "out")


def finished_runs(sweep: Path, method: str) -> dict[tuple, Path]:
    """{(scenario, p, seed, dataset): run dir} of ``method``'s finished runs under ``sweep``."""
    runs = {}
    for path, m in run_results(sweep):
        if isinstance(m, ResultFileError):
            log.warning("%s; that run is left out of the pairs", m)
            continue
        if m.get("method") != method:
            continue
        run = RunKey.of(m)
        key = (run.scenario, run.p, run.seed, str(m.get("dataset", "")))
        if key in runs:
            raise SystemExit(f"a2maml-paired: two finished runs of {method} for scenario {key[0]}, p={key[1]}, "
                             f"seed {key[2]}: {runs[key].parent} and {path.parent}; point sweep= at one of them")
        runs[key] = path.parent
    return runs


@torch.no_grad()
def frame_probabilities(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per split the run has (validation, test): (brake probability, label, trail id) per frame, as
    the trainer scores it (the run's corruption under the split's stream, batches of 256,
    evaluation mode). The model and data are loaded once for both splits."""
    run = load_run(run_dir)
    data = run.data()
    scored = {}
    for split, stream in STREAMS.items():
        td = getattr(data, split, None)
        if td is None:  # data.val_trails=0
            continue
        probs, labels, trails = [], [], []
        for batch in iterate_batches(td, 256, shuffle=False):
            batch = run.corruption(batch, stream=stream)
            probs.append(torch.sigmoid(run.model(batch).get(C.LOGIT).float()))
            labels.append(batch.get(C.LABEL).long())
            trails.append(batch.get(C.TRAIL_ID).long())
        scored[split] = torch.cat(probs).numpy(), torch.cat(labels).numpy(), torch.cat(trails).numpy()
    return scored


def auroc(label: np.ndarray, prob: np.ndarray) -> float:
    """Binary AUROC by ranks (ties share their mean rank, as torchmetrics); NaN for one class, where
    torchmetrics returns 0. In numpy: the bootstrap calls it thousands of times."""
    pos = label.astype(bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    _, inverse, counts = np.unique(prob, return_inverse=True, return_counts=True)
    ranks = (np.cumsum(counts) - (counts - 1) / 2)[inverse]  # 1-based, the mean rank within ties
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def paired_gain(probs_a: list[np.ndarray], probs_b: list[np.ndarray], label: np.ndarray, trail: np.ndarray,
                resamples: int, seed: int = 0) -> dict:
    """Mean over seeds of AUROC(a) - AUROC(b) on the same frames, and its trail bootstrap: each draw
    resamples whole trails with replacement, the same draw for every seed and both methods."""
    gain = float(np.mean([auroc(label, pa) - auroc(label, pb) for pa, pb in zip(probs_a, probs_b)]))
    ids = np.unique(trail)
    frames = [np.flatnonzero(trail == t) for t in ids]
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(resamples):
        pick = np.concatenate([frames[i] for i in rng.integers(0, len(ids), len(ids))])
        y = label[pick]
        if y.min() == y.max():  # one class only in this draw: no AUROC
            continue
        draws.append(np.mean([auroc(y, pa[pick]) - auroc(y, pb[pick]) for pa, pb in zip(probs_a, probs_b)]))
    draws = np.asarray(draws)
    ok = len(draws) >= max(10, resamples // 2)
    return {"gain": gain, "se": float(draws.std(ddof=1)) if ok else math.nan,
            "low": float(np.quantile(draws, 0.05)) if ok else math.nan,
            "high": float(np.quantile(draws, 0.95)) if ok else math.nan,
            "trails": int(len(ids)), "brake_frames": int(label.sum()), "frames": int(len(label)),
            "resamples_used": int(len(draws))}


def compare(sweep: Path, a: str, b: str, resamples: int = 1000, seed: int = 0) -> list[dict]:
    """One row per (scenario, p, split) where both methods have runs on the same seeds and data."""
    if not Path(sweep).is_dir():
        raise SystemExit(f"a2maml-paired: sweep directory {sweep} does not exist")
    runs_a, runs_b = finished_runs(sweep, a), finished_runs(sweep, b)
    for name, runs in ((a, runs_a), (b, runs_b)):
        if not runs:
            raise SystemExit(f"a2maml-paired: no finished run of method {name!r} under {sweep}")
    groups = defaultdict(list)
    for key in sorted(set(runs_a) & set(runs_b)):
        groups[(key[0], key[1], key[3])].append(key)
    if not groups:
        raise SystemExit(f"a2maml-paired: no (scenario, p, seed) on the same dataset has runs of both {a!r} and "
                         f"{b!r} under {sweep}")
    rows = []
    for (scenario, p, _dataset), keys in sorted(groups.items()):
        scored = [(frame_probabilities(runs_a[key]), frame_probabilities(runs_b[key])) for key in keys]
        for split in STREAMS:
            if not all(split in a_ and split in b_ for a_, b_ in scored):
                log.warning("%s, p=%s: no %s split in every paired run; skipped", scenario, p, split)
                continue
            label, trail = scored[0][0][split][1:]
            for key, (a_, b_) in zip(keys, scored):
                if not all(np.array_equal(x[split][1], label) and np.array_equal(x[split][2], trail) for x in (a_, b_)):
                    raise SystemExit(f"a2maml-paired: the {split} frames of {runs_a[key]} and {runs_b[key]} differ; "
                                     "paired runs must score the same frames")
            row = paired_gain([a_[split][0] for a_, _ in scored], [b_[split][0] for _, b_ in scored], label, trail,
                              resamples, seed)
            rows.append({"scenario": scenario, "p": p, "split": split, "seeds": [k[2] for k in keys], **row})
    return rows


def format_rows(rows: list[dict], a: str, b: str) -> str:
    fmt = lambda x: "–" if not math.isfinite(x) else f"{x:+.4f}"  # noqa: E731
    lines = [f"AUROC({a}) - AUROC({b}), mean over paired seeds; SE and 90 % interval over a bootstrap of trails",
             "| scenario | p | split | seeds | trails | brake frames | gain | SE | 90 % interval |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        se = "–" if not math.isfinite(r["se"]) else f"{r['se']:.4f}"
        lines.append(f"| {r['scenario']} | {r['p']} | {r['split']} | {len(r['seeds'])} | {r['trails']} | "
                     f"{r['brake_frames']} | {fmt(r['gain'])} | {se} | [{fmt(r['low'])}, {fmt(r['high'])}] |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parsed = run_cli_args(sys.argv[1:] if argv is None else list(argv), _KEYS, "a2maml-paired", USAGE)
    if parsed is None:
        print(__doc__)
        return
    kv, extra = parsed
    if extra:
        raise SystemExit(f"a2maml-paired: unknown argument(s) {extra}; it takes {list(_KEYS)}\n{USAGE}")
    missing = [k for k in ("sweep", "a", "b") if k not in kv]
    if missing:
        raise SystemExit(f"a2maml-paired: missing {missing}\n{USAGE}")
    resamples = cli_int(kv, "resamples", 1000, "a2maml-paired", USAGE, low=20)
    seed = cli_int(kv, "seed", 0, "a2maml-paired", USAGE, low=0)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    torch.set_num_threads(1)
    out = Path(kv["out"]) if "out" in kv else None
    if out is not None and (not out.parent.is_dir() or out.is_dir()):  # before the scoring, not after it
        raise SystemExit(f"a2maml-paired: out={out}: " + (f"{out} is a directory" if out.is_dir() else
                                                           f"its directory {out.parent} does not exist"))
    try:
        rows = compare(Path(kv["sweep"]), kv["a"], kv["b"], resamples, seed)
    except (CheckpointError, FileNotFoundError) as err:
        raise SystemExit(f"a2maml-paired: {err}") from err
    print(format_rows(rows, kv["a"], kv["b"]))
    if out is not None:
        write_atomic(out, json.dumps({"a": kv["a"], "b": kv["b"], "resamples": resamples, "rows": rows}, indent=2)
                     + "\n")


if __name__ == "__main__":
    main()
