"""MC dropout as the reference uncertainty (encoder.dropout, a2maml/mc_dropout.py)."""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from hydra.errors import ConfigCompositionException

from a2maml import contract as C
from a2maml.config import EvalConfig
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.evaluation import evaluate_method
from a2maml.mc_dropout import (UNENCODED_SCORE, dropout_encoders, evaluate_mc_dropout, feature_variance,
                               mc_dropout_token)
from tests.conftest import build
from tests.test_health_gate import _smooth_split

SMALL = ["encoder.rgb.widths=[4,8,8]"]


def test_no_dropout_builds_no_layer_and_the_same_weights():
    torch.manual_seed(0)
    plain = build("a2maml", 3, SMALL)
    torch.manual_seed(0)
    off = build("a2maml", 3, [*SMALL, "encoder.dropout=0.0"])
    torch.manual_seed(0)
    on = build("a2maml", 3, [*SMALL, "encoder.dropout=0.2"])
    assert not dropout_encoders(plain) and not dropout_encoders(off) and len(dropout_encoders(on)) == 2
    # dropout has no parameters: the three models hold the same weights, so a checkpoint loads in either
    for a, b in ((plain, off), (plain, on)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    test = _smooth_split(seed=2)
    corruption = SensorCorruption(CorruptionConfig(p=0.5))
    # in evaluation the dropout layer is off: the model with it scores what the one without does
    assert evaluate_method(on, test, corruption, torch.device("cpu")) == pytest.approx(
        evaluate_method(plain, test, corruption, torch.device("cpu")), nan_ok=True)


@pytest.mark.parametrize("value", [-0.1, 1.0, True, "half"])
def test_a_dropout_outside_zero_to_one_is_refused_naming_the_key(value):
    # a value of the wrong type stops at the config's schema, one out of range at the encoder: both name the key
    with pytest.raises((ValueError, ConfigCompositionException), match="encoder.dropout"):
        build("a2maml", 3, [*SMALL, f"encoder.dropout={value}"])


def test_the_feature_variance_is_zero_without_sampling_and_maximal_for_an_unread_source():
    torch.manual_seed(0)
    model = build("a2maml", 3, [*SMALL, "encoder.dropout=0.3"]).eval()
    td = _smooth_split(frames=8, seed=1)
    td.get(C.available_key("lidar"))[:, 2] = False  # agent 2 sends no LiDAR
    lidar = next(e for e in dropout_encoders(model) if e.modality == "lidar")
    score = feature_variance(lidar, td.clone(), passes=4)
    assert score.shape == (8, 3) and bool((score[:, :2] > 0).all()) and bool((score[:, 2] == UNENCODED_SCORE).all())
    assert not lidar.dropout.training  # switched on for the passes only
    # one pass at p -> 0 would be a constant feature: the variance measures the dropout, nothing else
    lidar.dropout.p = 0.0
    assert torch.equal(feature_variance(lidar, td.clone(), passes=3)[:, :2], torch.zeros(8, 2))


def test_the_score_replaces_the_token_in_the_output_only():
    torch.manual_seed(0)
    model = build("a2maml", 3, [*SMALL, "encoder.dropout=0.3"]).eval()
    td = _smooth_split(frames=8, seed=1)
    with torch.no_grad():
        plain = model(td.clone())
        with mc_dropout_token(model, 4):
            scored = model(td.clone())
            again = model(td.clone())
    for m in ("rgb", "lidar"):  # the decision is the plain one; only what is reported as rho differs
        assert torch.equal(scored.get(C.select_key(m)), plain.get(C.select_key(m)))
        assert not torch.equal(scored.get(C.rho_key(m)), plain.get(C.rho_key(m)))
        assert torch.equal(scored.get(C.rho_key(m)), again.get(C.rho_key(m)))  # a fixed seed: deterministic
    assert torch.equal(scored.get(C.LOGIT), plain.get(C.LOGIT))
    assert "forward" not in model.__dict__  # the plain forward is back
    with pytest.raises(ValueError, match="no encoder with dropout"):
        with mc_dropout_token(build("a2maml", 3, SMALL), 4):
            pass


def test_the_evaluation_writes_its_keys_leaves_the_random_stream_and_skips_what_it_cannot_score(caplog):
    torch.manual_seed(0)
    model = build("a2maml", 3, [*SMALL, "encoder.dropout=0.3"])
    val, test = _smooth_split(seed=1), _smooth_split(seed=2)
    corruption = SensorCorruption(CorruptionConfig(p=0.5))
    device = torch.device("cpu")
    cfg = replace(EvalConfig(), mc_dropout_passes=4, heldout=True, heldout_val=["haze", "range_noise"],
                  heldout_test=["jpeg", "crosstalk"])
    state = torch.random.get_rng_state()
    out = evaluate_mc_dropout(model, val, test, corruption, device, cfg)
    assert torch.equal(torch.random.get_rng_state(), state)
    for key in ("mcdrop_rho_auroc_rgb", "mcdrop_rho_auroc_lidar", "val_mcdrop_rho_auroc_lidar",
                "heldout_val_mcdrop_rho_auroc_lidar", "heldout_test_mcdrop_rho_auroc_rgb", "mcdrop_rho_lidar_corrupted"):
        assert key in out, key
    assert all(k.split("mcdrop_")[1].startswith("rho_") for k in out)  # accuracy is the plain evaluation's
    assert evaluate_mc_dropout(model, val, test, corruption, device, cfg) == pytest.approx(out, nan_ok=True)
    assert evaluate_mc_dropout(model, val, test, corruption, device, EvalConfig()) == {}  # off by default
    with caplog.at_level("WARNING"):
        assert evaluate_mc_dropout(build("a2maml", 3, SMALL), val, test, corruption, device, cfg) == {}
    assert "trained without encoder.dropout" in caplog.text
    for bad in (1, -2, 2.5, True):
        with pytest.raises(ValueError, match="eval.mc_dropout_passes"):
            evaluate_mc_dropout(model, val, test, corruption, device, replace(cfg, mc_dropout_passes=bad))


def test_the_report_puts_the_token_beside_mc_dropout_per_set(tmp_path):
    from tests.test_health_gate import _a2maml_row, _report_of_two_seeds

    scores = {"mcdrop_rho_auroc_rgb": 0.61, "mcdrop_rho_auroc_lidar": 0.7,
              "heldout_val_rho_auroc_rgb": 0.9, "heldout_val_rho_auroc_lidar": 0.8,
              "heldout_val_mcdrop_rho_auroc_rgb": 0.66, "heldout_val_mcdrop_rho_auroc_lidar": 0.77,
              "heldout_test_rho_auroc_rgb": 0.85, "heldout_test_rho_auroc_lidar": 0.52,
              "heldout_test_mcdrop_rho_auroc_rgb": 0.64, "heldout_test_mcdrop_rho_auroc_lidar": 0.71}
    # the token's own scores come from the run's metrics.json, MC dropout's from a later evaluation
    text = _report_of_two_seeds(tmp_path, scores, {"rho_auroc_rgb": 0.99, "rho_auroc_lidar": 0.95})
    assert "| mcdrop |" not in text, "MC dropout's keys are not a held-out family of the per-family table"
    row = _a2maml_row(text, "MC dropout as the reference uncertainty")
    assert row == ("| A2MAML | 0.99±0.00 / 0.95±0.00 -> 0.61±0.00 / 0.70±0.00 | 0.90±0.00 / 0.80±0.00 -> 0.66±0.00 / "
                   "0.77±0.00 | 0.85±0.00 / 0.52±0.00 -> 0.64±0.00 / 0.71±0.00 |")
