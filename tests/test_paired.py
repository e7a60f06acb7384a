"""trainers.paired: the paired gain between two methods and its trail bootstrap."""
from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch
from torchmetrics.functional.classification import binary_auroc

from conftest import TINY, compose_config
from trainers.paired import auroc, compare, main, paired_gain


def test_auroc_matches_torchmetrics_with_ties_and_is_nan_for_one_class():
    rng = np.random.default_rng(1)
    for n in (7, 60, 500):
        label = rng.integers(0, 2, n)
        prob = np.round(rng.random(n), 1).astype(np.float32)  # many ties
        assert auroc(label, prob) == pytest.approx(float(binary_auroc(torch.tensor(prob), torch.tensor(label))), abs=1e-6)
    assert math.isnan(auroc(np.zeros(4, int), np.arange(4.0)))


def _trails(n_trails=40, frames=10, seed=0):
    rng = np.random.default_rng(seed)
    trail = np.repeat(np.arange(n_trails), frames)
    label = np.repeat(rng.random(n_trails) < 0.4, frames).astype(int)
    return rng, label, trail


def test_paired_gain_is_the_mean_gain_over_seeds_and_zero_spread_for_the_same_predictions():
    rng, label, trail = _trails()
    good = [label + rng.normal(0, s, label.shape) for s in (0.3, 0.5)]
    poor = [rng.random(label.shape) for _ in range(2)]
    row = paired_gain(good, poor, label, trail, resamples=200)
    expected = np.mean([auroc(label, g) - auroc(label, p) for g, p in zip(good, poor)])
    assert row["gain"] == pytest.approx(expected, abs=1e-12)
    assert row["gain"] > 0.2 and 0 < row["se"] < 0.1 and row["low"] < row["gain"] < row["high"]
    assert row["trails"] == 40 and row["frames"] == 400 and row["brake_frames"] == int(label.sum())
    # the same draw for both methods: a method against itself has no spread at all (an unpaired
    # bootstrap, resampling each side on its own, would give it one)
    same = paired_gain(good, good, label, trail, resamples=200)
    assert same["gain"] == 0 and same["se"] == 0 and same["low"] == same["high"] == 0


def test_paired_gain_resamples_whole_trails():
    """Frames of one trail move together: with a trail's frames copied 10 times the spread is that
    of 40 trails, not of 400 independent frames: the same as with one frame per trail."""
    rng, label1, trail1 = _trails(frames=1, seed=3)
    a1, b1 = [label1 + rng.normal(0, 0.8, 40)], [rng.random(40)]
    label10, trail10 = np.repeat(label1, 10), np.repeat(trail1, 10)
    a10, b10 = [np.repeat(a1[0], 10)], [np.repeat(b1[0], 10)]
    se1 = paired_gain(a1, b1, label1, trail1, resamples=400)["se"]
    se10 = paired_gain(a10, b10, label10, trail10, resamples=400)["se"]
    assert se1 > 0 and se10 == pytest.approx(se1, rel=1e-6)  # frame draws would give about se1 / sqrt(10)


def test_paired_gain_skips_draws_with_one_class_and_reports_nan_when_too_few_remain():
    label, trail = np.array([0, 0, 1, 1]), np.array([0, 0, 1, 1])  # two trails, one class each
    row = paired_gain([np.array([0.1, 0.2, 0.8, 0.9])], [np.array([0.5, 0.6, 0.4, 0.3])], label, trail, resamples=40)
    assert row["gain"] == pytest.approx(1.0)  # 1.0 - 0.0 on the frames as they are
    assert row["resamples_used"] < 40
    one = paired_gain([np.array([0.1, 0.9])], [np.array([0.2, 0.3])], np.array([0, 1]), np.array([0, 0]), resamples=40)
    assert one["resamples_used"] == 40 and one["se"] == 0  # one trail: every draw is the split itself
    none = paired_gain([np.array([0.1, 0.9])], [np.array([0.2, 0.3])], np.array([0, 0]), np.array([0, 1]),
                       resamples=40)
    assert math.isnan(none["gain"]) and math.isnan(none["se"])


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory, data_cache):
    """Finished tiny runs of the single agent and blind, laid out as a sweep."""
    from trainers.train import run

    root = tmp_path_factory.mktemp("paired_sweep")
    results = {}
    for method in ("single_agent", "blind"):
        tiny = [o for o in TINY if not o.startswith("data.test_trails=")]
        cfg = compose_config([*tiny, "trainer.epochs=1", "data.test_trails=6", "scenario.sim.hazard_prob=1.0",
                              f"data.cache_dir={data_cache}",
                              f"method={method}", f"run_dir={root / method / 'seed0'}", "eval.controls=[]"])
        results[method] = run(cfg)
    return root, results


def test_compare_scores_the_runs_as_training_did(tiny_sweep, capsys):
    root, results = tiny_sweep
    rows = {r["split"]: r for r in compare(root, "single_agent", "blind", resamples=50)}
    expected = results["single_agent"]["auroc"] - results["blind"]["auroc"]
    assert math.isfinite(expected)  # the tiny test split has brake and other frames
    assert rows["test"]["gain"] == pytest.approx(expected, abs=1e-5)  # the checkpoints, rescored
    assert rows["test"]["seeds"] == [0] and rows["test"]["trails"] == 6 and rows["test"]["scenario"] == "overtaking"
    if math.isfinite(results["single_agent"]["val_auroc"]) and math.isfinite(results["blind"]["val_auroc"]):
        assert rows["val"]["gain"] == pytest.approx(results["single_agent"]["val_auroc"] - results["blind"]["val_auroc"],
                                                    abs=1e-5)
    out = root / "gain.json"
    main([f"sweep={root}", "a=single_agent", "b=blind", "resamples=50", f"out={out}"])
    assert "| overtaking | 0.3 | test | 1 | 6 |" in capsys.readouterr().out
    stored = json.loads(out.read_text())
    assert stored["a"] == "single_agent" and [r["split"] for r in stored["rows"]] == ["val", "test"]


def test_paired_errors_are_clear(tiny_sweep, tmp_path):
    root, _ = tiny_sweep
    with pytest.raises(SystemExit, match="does not exist"):
        main([f"sweep={tmp_path / 'nowhere'}", "a=a2maml", "b=blind"])
    with pytest.raises(SystemExit, match="no finished run of method 'a2maml'"):
        main([f"sweep={root}", "a=a2maml", "b=blind"])
    with pytest.raises(SystemExit, match="missing"):
        main([f"sweep={root}", "a=blind"])
    with pytest.raises(SystemExit, match="resamples must be an integer"):
        main([f"sweep={root}", "a=single_agent", "b=blind", "resamples=many"])
    with pytest.raises(SystemExit, match="resamples must be >= 20"):
        main([f"sweep={root}", "a=single_agent", "b=blind", "resamples=3"])
    with pytest.raises(SystemExit, match="unknown argument"):
        main([f"sweep={root}", "a=single_agent", "b=blind", "method.name=x"])
    copy = tmp_path / "copy"
    shutil.copytree(root / "blind" / "seed0", copy / "blind" / "seed0")
    shutil.copytree(root / "blind" / "seed0", copy / "blind" / "again")
    shutil.copytree(root / "single_agent" / "seed0", copy / "single_agent" / "seed0")
    with pytest.raises(SystemExit, match="two finished runs of blind"):
        main([f"sweep={copy}", "a=single_agent", "b=blind"])
