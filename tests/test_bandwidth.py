"""The byte count (docs/method.md "What a message costs") and the accuracy-per-byte curve
(a2maml/byte_curve.py): every method's bytes by hand on a crafted batch, the per-frame metrics
beside the per-link package size, and bytes that fall as the accept threshold rises and as the
budget shrinks."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from a2maml import contract as C
from a2maml.byte_curve import CURVE_METRICS, DEFAULT_THRESHOLDS, accept_threshold, check_byte_curve, curve_point, \
    curve_prefix, evaluate_byte_curve
from a2maml.methods import METHODS
from a2maml.methods.base import message_precision, selection_budget
from a2maml.metrics import EvalMetrics
from tests.test_baselines import TRAINED_AGENTS, VECTOR, batch, build, run

D, M, BPV = 64, 2, 4  # the small encoder's vector width, the two modalities, float32
KEY = 64  # Who2com's and When2com's key (conf/method/who2com.yaml, when2com.yaml)


def crafted_batch(frames: int = 3):
    """Frame 0: nobody in range; frame 1: slot 1 linked, slots 2 and 3 padding; frame 2: slots 1-3
    linked, slot 3 without a camera."""
    td = batch(frames, TRAINED_AGENTS, seed=11, p_missing=0.0)
    agents = td.get(C.AGENTS)
    agents.get("in_range")[0, 1:] = False
    agents.get("valid")[1, 2:] = False
    agents.get("in_range")[1, 2:] = False
    agents.get("valid")[2] = True
    agents.get("in_range")[2] = True
    agents.get("rgb").get("available")[2, 3] = False
    return td


def by_hand(name: str, out) -> torch.Tensor:
    """[B, A] bytes received from each slot, counted from the documented convention (float32 values)."""
    link = (out.get(C.VALID) & out.get(C.IN_RANGE)).float()
    link[:, 0] = 0
    keys = out.keys(include_nested=True)  # the blind control selects nothing: no select keys
    sel = sum(out.get(C.select_key(m)) if C.select_key(m) in keys else 0 * link for m in ("rgb", "lidar")) * link
    features = M * D + M  # an agent-level message: M x D features and M availability flags
    used = out.get((C.AGENTS, "link_used"), None)
    table = {
        "a2maml": link * M + sel * 2 * D,  # tokens, then f and u of each accepted modality
        "a2maml_budget": link * M + sel * 2 * D,  # as A2MAML: the budget is a way of training
        "a2maml_wo_selection": sel * 2 * D,  # no policy, no tokens
        "a2maml_wo_bayesian": link * M + sel * D,  # concatenation: f only
        "a2maml_wo_both": sel * D,
        "a2maml_oracle": sel * 2 * D,  # the flags choose, no token is sent
        "single_agent": 0 * link,
        "v2vnet": link * (features + 3),  # + pose
        "v2x_vit": link * (features + 5),  # + pose, speed, timestamp
        "blind": link * (3 + 1 + M),  # pose, speed, availability flags
        "where2comm": sel * D,  # vectors have no cells: each sent whole (a map's cells: tests/test_where2comm.py)
        "who2com": None if used is None else link * KEY + used.float() * features,
        "when2com": None if used is None else link * KEY + used.float() * features,
    }
    return table[name] * BPV


HAND_COUNTED = ("a2maml", "a2maml_budget", "a2maml_wo_selection", "a2maml_wo_bayesian", "a2maml_wo_both", "a2maml_oracle",
                "single_agent", "v2vnet", "v2x_vit", "blind", "who2com", "when2com", "where2comm")


def test_every_method_has_a_hand_count():
    assert sorted(HAND_COUNTED) == sorted(METHODS), "a new method: add its byte count to by_hand"


@pytest.mark.parametrize("name", sorted(METHODS))
def test_bytes_by_hand_on_a_crafted_batch(name):
    model = build(name, TRAINED_AGENTS, VECTOR)
    out = run(model, crafted_batch(), False)
    got = out.get(C.PACKAGE_BYTES)
    torch.testing.assert_close(got, by_hand(name, out).float())
    assert (got[0] == 0).all() and (got[:, 0] == 0).all(), "nothing from the ego's own slot or without a link"
    metrics = EvalMetrics(model.modalities)
    metrics.update(out.to("cpu"))
    scored = metrics.compute()
    links = float(out.get(C.LINK).sum())
    assert scored["package_size_kib"] == pytest.approx(float(got.sum()) / links / 1024)  # per link, unchanged
    assert scored["bytes_per_frame"] == pytest.approx(float(got.sum()) / 3)  # per frame, summed over senders
    if got.sum() > 0:
        assert scored["log2_bytes_per_frame"] == pytest.approx(math.log2(float(got.sum()) / 3))
    else:
        assert math.isnan(scored["log2_bytes_per_frame"])


def _bytes(model, td) -> float:
    with torch.no_grad():
        return float(run(model, td, False).get(C.PACKAGE_BYTES).sum())


def test_bytes_fall_as_the_accept_threshold_rises():
    model = build("a2maml", TRAINED_AGENTS, VECTOR)
    td = batch(8, TRAINED_AGENTS, seed=3, p_missing=0.0)
    prob = torch.stack([run(model, td, False).get(C.accept_prob_key(m))[:, 1:] for m in ("rgb", "lidar")])
    assert prob.min() < 0.9 and prob.max() > 0.1  # a spread of decisions to cut through
    curve = []
    for t in DEFAULT_THRESHOLDS:
        with accept_threshold(model, t):
            curve.append(_bytes(model, td))
    assert all(a >= b for a, b in zip(curve, curve[1:])), curve
    assert curve[0] > curve[-1]
    assert curve[0] == _bytes(build("a2maml_wo_selection", TRAINED_AGENTS, VECTOR), td) + _tokens(td)
    assert curve[-1] == _tokens(td), "threshold 1 accepts nothing: the tokens alone"
    assert model.policy.accept_threshold is None, "restored on exit"


def _tokens(td) -> float:
    link = (td.get(C.VALID) & td.get(C.IN_RANGE))[:, 1:]
    return float(link.sum()) * M * BPV


def test_argmax_is_the_half_threshold():
    model = build("a2maml", TRAINED_AGENTS, VECTOR)
    td = batch(8, TRAINED_AGENTS, seed=3)
    plain = run(model, td, False)
    with accept_threshold(model, 0.5):
        halved = run(model, td.clone(), False)
    for m in ("rgb", "lidar"):
        assert torch.equal(plain.get(C.select_key(m)), halved.get(C.select_key(m)))


def test_bytes_fall_as_the_budget_shrinks():
    model = build("a2maml", TRAINED_AGENTS, VECTOR)
    td = batch(8, TRAINED_AGENTS, seed=3, p_missing=0.0)
    curve = []
    for k in (3, 2, 1, 0):
        with selection_budget(model, k, "policy"), accept_threshold(model, 0.0):
            curve.append(_bytes(model, td))
    assert all(a >= b for a, b in zip(curve, curve[1:])), curve
    assert curve[0] > curve[-1] == _tokens(td)


def test_the_curve_writes_one_point_per_setting():
    class Eval:
        byte_curve, byte_curve_thresholds, byte_curve_budgets, byte_curve_bits = True, [0.0, 0.5, 1.0], [1, 0], []

    model = build("a2maml", TRAINED_AGENTS, VECTOR)
    td = batch(16, TRAINED_AGENTS, seed=4, p_missing=0.0)
    out = evaluate_byte_curve(model, td, td, None, torch.device("cpu"), Eval)
    assert sorted(out) == sorted(f"{curve_prefix(kind, v)}_{metric}" for kind, vs in (("threshold", [0.0, 0.5, 1.0]),
                                                                                         ("budget", [1, 0]))
                                 for v in vs for metric in CURVE_METRICS)
    bytes_ = [out[f"curve_threshold{t:g}_bytes"] for t in (0.0, 0.5, 1.0)]
    assert bytes_ == sorted(bytes_, reverse=True) and out["curve_budget1_bytes"] >= out["curve_budget0_bytes"]
    assert out["curve_threshold1_log2_bytes"] == pytest.approx(math.log2(out["curve_threshold1_bytes"]))
    # encoded once for every point: the same numbers as one full evaluation pass per point
    val = batch(16, TRAINED_AGENTS, seed=5, p_missing=0.0)
    out = evaluate_byte_curve(model, val, td, None, torch.device("cpu"), Eval)
    for t in (0.0, 0.5, 1.0):
        with accept_threshold(model, t):
            full = curve_point(model, val, td, None, torch.device("cpu"))
        assert {k: out[f"curve_threshold{t:g}_{k}"] for k in full} == pytest.approx(full, nan_ok=True)
    with selection_budget(model, 1, "policy"):
        full = curve_point(model, val, td, None, torch.device("cpu"))
    assert {k: out[f"curve_budget1_{k}"] for k in full} == pytest.approx(full, nan_ok=True)
    # the validation numbers on which an operating point is chosen: the same pass on the validation split
    for t in (0.0, 1.0):
        with accept_threshold(model, t):
            on_val = curve_point(model, None, val, None, torch.device("cpu"))
        assert out[f"curve_threshold{t:g}_val_auroc"] == pytest.approx(on_val["auroc"], nan_ok=True)
        assert out[f"curve_threshold{t:g}_val_bytes"] == pytest.approx(on_val["bytes"])
    assert evaluate_byte_curve(build("v2vnet", TRAINED_AGENTS, VECTOR), td, td, None, torch.device("cpu"), Eval) == {}


def test_quantised_points_at_other_thresholds_compose_both_settings():
    class Eval:
        byte_curve, byte_curve_thresholds, byte_curve_budgets, byte_curve_bits = True, [0.0, 0.5], [], [8]
        byte_curve_bits_thresholds = [0.0]

    model = build("a2maml", TRAINED_AGENTS, VECTOR)
    td = batch(16, TRAINED_AGENTS, seed=4, p_missing=0.0)
    out = evaluate_byte_curve(model, td, td, None, torch.device("cpu"), Eval)
    assert curve_prefix("bits", 8, 0.0) == "curve_bits8_threshold0"
    with message_precision(model, 8), accept_threshold(model, 0.0):
        both = curve_point(model, td, td, None, torch.device("cpu"))
    assert {k: out[f"curve_bits8_threshold0_{k}"] for k in both} == pytest.approx(both, nan_ok=True)
    assert out["curve_bits8_threshold0_bytes"] < out["curve_threshold0_bytes"] / 3  # a quarter, plus headers
    with pytest.raises(ValueError, match="only a quantised point"):
        curve_prefix("budget", 1, 0.5)
    Eval.byte_curve_bits_thresholds = [2.0]
    with pytest.raises(ValueError, match="eval.byte_curve_bits_thresholds"):
        check_byte_curve(Eval)


def test_the_curve_is_off_by_default_and_checks_its_settings():
    from a2maml.config import EvalConfig

    assert check_byte_curve(EvalConfig()) == ([], [], [])
    for bad in ([0], [17]):
        with pytest.raises(ValueError, match="eval.byte_curve_bits"):
            check_byte_curve(EvalConfig(byte_curve=True, byte_curve_bits=bad))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        check_byte_curve(EvalConfig(byte_curve=True, byte_curve_thresholds=[1.5]))
    with pytest.raises(ValueError, match=">= 0"):
        check_byte_curve(EvalConfig(byte_curve=True, byte_curve_budgets=[-1]))
    assert curve_prefix("threshold", 0.05) == "curve_threshold0.05" and curve_prefix("budget", 2) == "curve_budget2"


# ------------------------------------------------------------------ quantised messages
@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3, width=32), min_size=1, max_size=40), st.integers(1, 16))
def test_the_quantiser_round_trip_is_within_half_a_step(values, bits):
    from a2maml.models.equations import quantise

    x = torch.tensor(values, dtype=torch.float32)[None]
    q = quantise(x, bits)
    step = float(x.max() - x.min()) / (2 ** bits - 1)
    assert float((q - x).abs().max()) <= step / 2 * (1 + 1e-5) + 1e-4
    if float(x.max() - x.min()) == 0:
        assert torch.equal(q, x)  # a constant row is exact


def test_quantised_messages_are_counted_at_their_bits_and_leave_the_ego_and_the_batch_as_they_were(monkeypatch):
    from a2maml.methods.base import message_precision
    from a2maml.models.equations import QUANT_HEADER_BYTES, quantise

    model = build("a2maml", TRAINED_AGENTS, VECTOR).eval()
    td = crafted_batch()
    with torch.no_grad():
        full = model(td.clone())
        seen = {}
        agg = next(m for m in model.modules() if type(m).__name__ == "BayesianAggregation")
        fuse = type(agg).forward

        def look(stage, received):  # what the fusion receives
            seen["f"] = received.get(C.feature_key("rgb")).clone()
            return fuse(stage, received)

        monkeypatch.setattr(type(agg), "forward", look)
        with message_precision(model, 8):
            sent = td.clone()
            q = model(sent)
    # bytes by hand: tokens (float32) + for each accepted modality f and u at 8 bits + a header each
    accepted = torch.stack([q.get(C.select_key(m)) for m in model.modalities], 2)
    link = (q.get(C.VALID) & q.get(C.IN_RANGE)).float()
    link[:, 0] = 0
    want = link * (M * BPV + (accepted * 2 * (D * 8 / 8 + QUANT_HEADER_BYTES)).sum(2))
    assert torch.allclose(q.get(C.PACKAGE_BYTES), want)
    assert float(q.get(C.PACKAGE_BYTES).sum()) < float(full.get(C.PACKAGE_BYTES).sum()) / 3
    f = full.get(C.feature_key("rgb"))
    assert torch.equal(seen["f"][:, 0], f[:, 0])  # the ego's own features are not sent, not quantised
    assert torch.allclose(seen["f"][:, 1:], quantise(f[:, 1:], 8))
    assert torch.equal(sent.get(C.feature_key("rgb")), f)  # the caller's batch keeps the float32 features
    assert torch.equal(q.get(C.feature_key("rgb")), seen["f"])  # the output: what the ego decoded
    assert model.message_bits is None  # restored
    with pytest.raises(ValueError, match="sends no f and u maps"):
        with message_precision(build("v2vnet", TRAINED_AGENTS, VECTOR), 8):
            pass


def test_the_curve_quantises_every_method_that_sends_f_and_u():
    class Eval:
        byte_curve, byte_curve_thresholds, byte_curve_budgets, byte_curve_bits = True, [0.5], [], [16, 4]

    td = batch(16, TRAINED_AGENTS, seed=4, p_missing=0.0)
    for name in ("a2maml", "a2maml_wo_selection"):
        model = build(name, TRAINED_AGENTS, VECTOR)
        out = evaluate_byte_curve(model, td, td, None, torch.device("cpu"), Eval)
        assert "curve_bits4_auroc" in out and out["curve_bits4_bytes"] < out["curve_bits16_bytes"]
        assert ("curve_threshold0.5_auroc" in out) == (name == "a2maml")  # only a learned policy has a threshold
        own = curve_point(model, td, td, None, torch.device("cpu"))
        assert out["curve_bits16_auroc"] == pytest.approx(own["auroc"], abs=2e-3)  # 16 bits: as float32
    assert evaluate_byte_curve(build("single_agent", TRAINED_AGENTS, VECTOR), td, td, None, torch.device("cpu"), Eval) == {}


# ------------------------------------------------------------------ the report's figure and table
def _synthetic_runs():
    """Two seeds in the first scenario at p = 0.3: the single agent (AUROC 0.60, no bytes), accept-all
    (0.70 at 10,000 B per frame), V2VNet (0.65 at 8,192 B) and an A2MAML curve."""
    from trainers.report.paper import SCENARIOS

    def r(method, seed, auroc, nbytes, **curve):
        return {"method": method, "scenario": SCENARIOS[0], "p": 0.3, "seed": seed, "auroc": auroc,
                "matched_adr": auroc - 0.1, "bytes_per_frame": nbytes, **curve}

    runs = []
    for seed, (mid_bytes, mid_auroc) in enumerate(((2900.0, 0.696), (3100.0, 0.698))):
        curve = {"curve_threshold0_bytes": 10000.0, "curve_threshold0_auroc": 0.70,
                 "curve_threshold0.5_bytes": mid_bytes, "curve_threshold0.5_auroc": mid_auroc,
                 "curve_threshold0.9_bytes": 500.0, "curve_threshold0.9_auroc": 0.68,
                 "curve_budget0_bytes": 64.0, "curve_budget0_auroc": 0.62, "curve_budget0_matched_adr": 0.5}
        runs += [r("a2maml", seed, mid_auroc, mid_bytes, **curve), r("single_agent", seed, 0.60, 0.0),
                 r("a2maml_wo_selection", seed, 0.70, 10000.0), r("v2vnet", seed, 0.65, 8192.0)]
    return runs


def test_the_bandwidth_table_arithmetic():
    from trainers.report.bandwidth import bandwidth_aggregate, bandwidth_rows, bandwidth_table
    from trainers.report.paper import SCENARIOS

    bw = bandwidth_aggregate(_synthetic_runs())
    a2 = {s: (b, a) for s, b, a, _ in bw[("a2maml", SCENARIOS[0], 0.3)]["points"]}
    assert a2["threshold0.5"] == pytest.approx((3000.0, 0.697)) and a2["own"] == pytest.approx((3000.0, 0.697))
    rows = {r["method"]: r for r in bandwidth_rows(bw, SCENARIOS[0], 0.3)}
    assert sorted(rows) == ["a2maml", "a2maml_wo_selection", "v2vnet"]
    # the gain is 0.10: 95 % is AUROC 0.695 (the 3,000 B point), 98 % is 0.698 (only the 10,000 B point)
    assert rows["a2maml"]["reach"] == {0.95: 3000.0, 0.98: 10000.0}
    assert rows["a2maml"]["share"] == {0.95: pytest.approx(0.3), 0.98: pytest.approx(1.0)}
    assert rows["v2vnet"]["reach"] == {0.95: None, 0.98: None}
    assert rows["a2maml_wo_selection"]["reach"] == {0.95: 10000.0, 0.98: 10000.0}
    # the area: the best AUROC reachable with at most 2^x bytes, x from 4 to 16, over the width 12
    steps = [(4.0, 0.60), (6.0, 0.62), (math.log2(500), 0.68), (math.log2(3000), 0.697), (math.log2(10000), 0.70)]
    area = sum(a * (x1 - x0) for (x0, a), (x1, _) in zip(steps, steps[1:] + [(16.0, None)])) / 12
    assert rows["a2maml"]["area"] == pytest.approx(area)
    assert rows["v2vnet"]["area"] == pytest.approx((0.60 * (13 - 4) + 0.65 * 3) / 12)
    text = "\n".join(bandwidth_table(bw, 0.3))
    assert "| A2MAML | 2 | 5 | 3,000 B (30 %) | 10,000 B (100 %) |" in text.replace("A2MAML (curve)", "A2MAML")
    assert "not reached" in text and "+0.100" in text


def test_the_bandwidth_figure_is_drawn(tmp_path):
    from trainers.report.bandwidth import bandwidth_sections

    lines = bandwidth_sections(_synthetic_runs(), tmp_path)
    assert (tmp_path / "fig_bandwidth.png").stat().st_size > 10_000
    assert "![bandwidth](fig_bandwidth.png)" in lines and any(line.startswith("### Bytes to") for line in lines)
    no_curve = [r for r in _synthetic_runs() if r["method"] != "a2maml"]
    assert bandwidth_sections(no_curve, tmp_path / "none") == []


def test_the_report_tabulates_quantised_messages_against_float32():
    from trainers.report.bandwidth import bandwidth_aggregate, quantisation_table

    runs = _synthetic_runs()
    for r in runs:
        if r["method"] == "a2maml":
            r.update(curve_bits8_auroc=r["auroc"] - 0.002, curve_bits8_bytes=r["bytes_per_frame"] / 4,
                     curve_bits4_auroc=r["auroc"] - 0.01, curve_bits4_bytes=r["bytes_per_frame"] / 8)
    rows = quantisation_table(bandwidth_aggregate(runs), 0.3)
    assert "8-bit: AUROC change, bytes (% of float32)" in rows[0] and "4-bit" in rows[0]
    (a2,) = [r for r in rows if "| A2MAML |" in r]
    assert "| 0.697 | 3,000 | -0.0020, 750 (25 %) | -0.0100, 375 (12 %) |" in a2


def test_the_budget_trained_policy_is_compared_with_the_usual_one_seed_by_seed():
    from trainers.report.bandwidth import area_under_curve, budget_training_rows, budget_training_table

    runs = _synthetic_runs()
    for r in [r for r in runs if r["method"] == "a2maml"]:
        trained = dict(r, method="a2maml_budget", curve_budget0_auroc=0.65)  # better with no collaborator
        trained.pop("curve_threshold0.9_auroc")  # a threshold point: not on the budget curve either way
        runs.append(trained)
    runs.append(dict(runs[-1], seed=7))  # no usual run at seed 7: no pair
    (row,) = budget_training_rows(runs)
    assert [pr["seed"] for pr in row["pairs"]] == [0, 1]
    for pr, mid in zip(row["pairs"], ((2900.0, 0.696), (3100.0, 0.698))):
        usual = area_under_curve([("budget0", 64.0, 0.62, None), ("threshold0.5", *mid, None)], 0.60)
        trained = area_under_curve([("budget0", 64.0, 0.65, None), ("threshold0.5", *mid, None)], 0.60)
        assert pr["usual"] == pytest.approx(usual) and pr["trained"] == pytest.approx(trained) and trained > usual
    text = "\n".join(budget_training_table(runs))
    assert "| 2 of 2 |" in text and "0.620 / 0.650" in text and "no budget: usual / trained" in text
    assert budget_training_rows([r for r in runs if r["method"] != "a2maml"]) == []


def test_the_operating_point_is_chosen_on_validation_and_only_scored_on_test():
    from trainers.report.bandwidth import chosen_on_validation, chosen_on_validation_table

    runs = _synthetic_runs()
    for r in runs:
        r["val_auroc"] = {"single_agent": 0.50, "a2maml_wo_selection": 0.60}.get(r["method"], 0.55)
        if r["method"] == "a2maml":
            # on validation the 500 B point reaches 98 % of the gain (0.598), on test it does not (0.68 of 0.70)
            r.update({"curve_threshold0.9_val_auroc": 0.599, "curve_threshold0.9_val_bytes": 480.0,
                      "curve_threshold0_val_auroc": 0.60, "curve_threshold0_val_bytes": 9000.0,
                      "curve_threshold0.5_val_auroc": 0.58, "curve_threshold0.5_val_bytes": 2800.0,
                      "curve_budget0_val_auroc": 0.52, "curve_budget0_val_bytes": 60.0})
    rows = chosen_on_validation(runs)
    assert [(r["seed"], r["setting"]) for r in rows] == [(0, "threshold0.9"), (1, "threshold0.9")]
    assert rows[0]["gain_share"] == pytest.approx(0.8) and rows[0]["bytes_share"] == pytest.approx(0.05)
    text = "\n".join(chosen_on_validation_table(runs))
    assert "| 0 of 2 |" in text and "threshold0.9, 80 %, 5 %" in text
    for r in runs:  # a test score never chooses: the best test point changes nothing
        if r["method"] == "a2maml":
            r["curve_threshold0.5_auroc"] = 0.75
    assert [r["setting"] for r in chosen_on_validation(runs)] == ["threshold0.9", "threshold0.9"]
    for r in runs:
        if r["method"] == "a2maml":
            r["curve_threshold0.9_val_auroc"] = 0.50
    assert [r["setting"] for r in chosen_on_validation(runs)] == ["threshold0", "threshold0"]


def test_the_curve_is_compared_with_each_baseline_point_at_its_bytes():
    from trainers.report.bandwidth import bandwidth_aggregate, equal_bytes_table

    text = "\n".join(equal_bytes_table(bandwidth_aggregate(_synthetic_runs()), 0.3))
    # V2VNet at 8,192 B and 0.65: the curve's best within 8,192 B is the 3,000 B point at 0.697
    assert "| V2VNet | 8,192 | 0.650 | 0.697 (+0.047) | above |" in text
    # accept-all at 10,000 B and 0.70: the curve's 10,000 B point is level with it
    assert "| w/o Active selection | 10,000 | 0.700 | 0.700 (+0.000) | level (within 0.0005) |" in text
