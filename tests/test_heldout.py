"""The held-out fault protocol (a2maml/heldout.py) and the faults of the messages' content
(a2maml/data/messages.py ContentFaults)."""
from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from a2maml import contract as C
from a2maml.config import EvalConfig
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.data.messages import CONTENT_FAULT_TYPES, MESSAGE_FAULT_TYPES, ContentFaults, content_donors
from a2maml.evaluation import evaluate_method
from a2maml.heldout import check_heldout, evaluate_heldout
from a2maml.testing import random_batch
from tests.conftest import TINY, build, compose_config


def _split(trails=3, frames=4, agents=3, seed=0):
    td = random_batch(trails * frames, agents, 16, 16, 64, seed=seed, p_missing=0.0)
    td[C.AGENTS, "valid"][:] = True
    td[C.AGENTS, "in_range"][:] = True
    td[C.TRAIL_ID] = torch.arange(trails).repeat_interleave(frames)
    td[C.FRAME_ID] = torch.arange(frames).repeat(trails) * 4
    td[C.INDEX] = torch.arange(trails * frames)
    td[C.LABEL] = (torch.arange(trails * frames) % 3 == 0).float()
    return td


# ------------------------------------------------------------------ bad settings
@pytest.mark.parametrize("bad, match", [
    (dict(heldout_val=["fogg"]), "eval.heldout_val: unknown fault family"),
    (dict(heldout_test=["gaussian_noise"]), "eval.heldout_test: unknown fault family"),  # a paper type, not a family
    (dict(heldout_severities=[0, 3]), "eval.heldout_severities"),
    (dict(heldout_severities=[6]), "eval.heldout_severities"),
    (dict(heldout_val=[]), "eval.heldout_val is empty"),
    (dict(heldout_test=[]), "eval.heldout_test is empty"),
    (dict(heldout_test=["haze", "jpeg"], heldout_val=["haze"]), "eval.heldout_test: \\['haze'\\] are also in eval.heldout_val"),
    (dict(heldout_messages=["spoof"]), "eval.heldout_messages"),
    (dict(heldout_message_p=1.5), "eval.heldout_message_p"),
    (dict(heldout_message_lag=0), "eval.heldout_message_lag"),
])
def test_bad_heldout_settings_are_one_line_errors_naming_the_key(bad, match):
    with pytest.raises(ValueError, match=match) as err:
        check_heldout(replace(EvalConfig(), heldout=True, **bad), CorruptionConfig())
    assert "\n" not in str(err.value)


def test_a_heldout_family_may_not_be_trained_with():
    trained = CorruptionConfig(rgb_types=["gaussian_noise", "haze"])
    with pytest.raises(ValueError, match="eval.heldout_val: \\['haze'\\] are in the trained set"):
        check_heldout(replace(EvalConfig(), heldout=True), trained)


def test_the_default_split_is_valid_and_off():
    assert check_heldout(EvalConfig(), CorruptionConfig()) is None  # opt-in
    sets = check_heldout(replace(EvalConfig(), heldout=True), CorruptionConfig())
    assert sets["val"] and sets["test"] and not set(sets["val"]) & set(sets["test"])


# ------------------------------------------------------------------ content faults
def test_stale_and_latency_take_an_earlier_frame_of_the_same_trail_and_replay_another_trail():
    split = _split()
    stale = content_donors(split, "stale", 2, seed=0)
    trail, frame = split[C.TRAIL_ID], split[C.FRAME_ID]
    moved = stale != torch.arange(12)
    assert torch.equal(trail[stale], trail) and (frame[stale][moved] == frame[moved] - 8).all()
    assert int(moved.sum()) == 3 * 2  # frames 0 and 1 of each trail have no frame 2 back
    replay = content_donors(split, "replay", 2, seed=0)
    assert (trail[replay] != trail).all()


@pytest.mark.parametrize("kind", CONTENT_FAULT_TYPES)
def test_content_faults_send_the_donors_sensors_and_flag_the_message(kind):
    split = _split()
    batch = split.clone()
    fault = ContentFaults(split, kind, p=1.0, seed=0, stream=0, lag=1)
    out = fault(batch.clone())
    flag = out[C.MESSAGE_FAULT]
    assert (flag[:, 0] == -1).all()  # the ego's own sensors are never a message
    hit = flag >= 0
    assert hit.any() and (flag[hit] == len(MESSAGE_FAULT_TYPES) + CONTENT_FAULT_TYPES.index(kind)).all()
    b, a = hit.nonzero(as_tuple=True)
    donor = fault.donor[b]
    assert torch.equal(out[C.RGB_PIXELS][b, a], split[C.RGB_PIXELS][donor, a])
    assert torch.equal(out[C.LIDAR_POINTS][b, a], split[C.LIDAR_POINTS][donor, a])
    assert torch.equal(out[C.RGB_PIXELS][~hit], batch[C.RGB_PIXELS][~hit])
    if kind == "latency":
        assert torch.equal(out[C.POSE][b, a], split[C.POSE][donor, a]) and (out[C.DELAY][b, a] > 0).all()
    else:
        assert torch.equal(out[C.POSE], batch[C.POSE])
    again = ContentFaults(split, kind, p=1.0, seed=0, stream=0, lag=1)(split[torch.tensor([7, 3])].clone())
    assert torch.equal(again[C.RGB_PIXELS], out[C.RGB_PIXELS][torch.tensor([7, 3])])  # whatever the batch


# ------------------------------------------------------------------ the protocol
def test_heldout_evaluation_writes_its_keys_and_moves_nothing_the_evaluation_uses():
    torch.manual_seed(0)
    model = build("a2maml", 3, ["encoder.rgb.widths=[4,8,8]"])
    val, test = _split(seed=1), _split(seed=2)
    corruption = SensorCorruption(CorruptionConfig(p=0.5))
    device = torch.device("cpu")
    before = evaluate_method(model, test, corruption, device)
    rng = torch.get_rng_state()
    cfg = replace(EvalConfig(), heldout=True, heldout_val=["haze", "range_noise"], heldout_test=["jpeg", "crosstalk"],
                  heldout_per_family=True, heldout_messages=["stale"])
    out = evaluate_heldout(model, val, test, corruption, device, cfg)
    assert torch.equal(torch.get_rng_state(), rng)
    assert evaluate_method(model, test, corruption, device) == pytest.approx(before, nan_ok=True)
    for key in ("heldout_val_auroc", "heldout_test_auroc", "heldout_test_matched_adr", "heldout_val_matched_threshold",
                "heldout_test_rho_auroc_rgb", "heldout_test_accept_rate_rgb_corrupted", "heldout_test_accept_rate_clean",
                "heldout_test_jpeg_auroc", "heldout_val_haze_auroc", "heldout_test_crosstalk_matched_adr",
                "message_stale_auroc", "val_message_stale_auroc", "message_stale_accept_rate_message_fault"):
        assert key in out, key
    assert evaluate_heldout(model, val, test, corruption, device, cfg) == pytest.approx(out, nan_ok=True)
    assert evaluate_heldout(model, val, test, corruption, device, EvalConfig()) == {}  # off by default


@pytest.fixture(scope="module")
def heldout_run(tmp_path_factory, data_cache):
    from trainers.train import run

    root = tmp_path_factory.mktemp("heldout_run")
    cfg = compose_config([*TINY, "trainer.epochs=1", "trainer.dagger_rounds=0", f"data.cache_dir={data_cache}",
                          "method=single_agent", "eval.controls=[]", "eval.heldout=true",
                          "eval.heldout_messages=[replay]", f"run_dir={root}"])
    return root, run(cfg)


def test_a_run_with_eval_heldout_writes_the_keys_and_evaluate_adds_them_later(heldout_run):
    from trainers.evaluate import main

    run_dir, result = heldout_run
    stored = json.loads((run_dir / "metrics.json").read_text())
    for key in ("heldout_val_auroc", "heldout_test_auroc", "heldout_test_matched_adr", "message_replay_auroc"):
        assert key in stored, key
    main([f"run={run_dir}", "eval.controls=[]", "eval.heldout=true", "eval.heldout_messages=[]"])
    controls = json.loads((run_dir / "controls.json").read_text())
    assert controls["heldout_test_auroc"] == pytest.approx(stored["heldout_test_auroc"], abs=0, nan_ok=True)
    with pytest.raises(SystemExit, match="eval.heldout_test"):
        main([f"run={run_dir}", "eval.controls=[]", "eval.heldout=true", "eval.heldout_test=[nothing]"])


# ------------------------------------------------------------------ the report
def _run(root, method, seed, auroc, heldout, in_controls=False, p=0.3):
    d = root / method / "left_turn" / f"p{p}" / f"seed{seed}"
    d.mkdir(parents=True)
    keys = {"heldout_val_auroc": heldout + 0.02, "heldout_test_auroc": heldout, "heldout_test_matched_adr": 0.5,
            "heldout_test_jpeg_auroc": heldout - 0.05, "heldout_test_accept_rate_corrupted": 0.3,
            "heldout_test_accept_rate_clean": 0.9, "message_stale_auroc": auroc - 0.01,
            "message_stale_accept_rate_message_fault": 0.4, "message_stale_accept_rate_clean": 0.95}
    m = {"method": method, "scenario": "left_turn", "p": p, "seed": seed, "auroc": auroc, "adr": 0.6, "eir": 0.7,
         "ece": 0.1, "package_size_kib": 0.5, "fingerprint": f"f{method}{seed}", "matched_adr": 0.55,
         **({} if in_controls or p == 0.0 else keys)}
    (d / "metrics.json").write_text(json.dumps(m))
    if in_controls:
        (d / "controls.json").write_text(json.dumps({"fingerprint": f"f{method}{seed}", **keys}))


def test_report_has_the_robustness_table_with_the_corruption_error(tmp_path):
    from trainers.report import report

    for seed in (0, 1):
        _run(tmp_path, "single_agent", seed, 0.70, 0.60)
        _run(tmp_path, "a2maml", seed, 0.80, 0.70, in_controls=True)  # published later: controls.json
    _run(tmp_path, "a2maml", 0, 0.85, 0.0, p=0.0)  # a clean run
    text = report(tmp_path, qualitative=False).read_text()
    section = text.split("## Robustness to unseen faults, Left Turn, p = 0.3")[1].split("\n## ")[0]
    table = section.split("Test AUROC per test-held-out family")[0]
    rows = {line.split(" | ")[0].lstrip("| "): line for line in table.splitlines() if line.startswith("| ")}
    assert "| 0.850 | 0.800±0.000 | 0.720±0.000 | 0.700±0.000 | 55.0±0.0 |" in rows["A2MAML"]
    assert "| 0.75 | 0.78 |" in rows["A2MAML"], "CE = 0.3 / 0.4; mCE over jpeg = 0.35 / 0.45"
    assert "| 30±0 / 90±0 |" in rows["A2MAML"]
    assert "| A2MAML | stale | 0.790±0.000 | 0.800±0.000 |" in section and "| 40±0 / 95±0 |" in section
    assert "jpeg" in section and "(CE 0.78)" in section


def test_the_bracket_gives_the_share_of_the_oracles_gap_the_selection_recovers():
    from trainers.report.robustness import bracket_rows, bracket_table

    def run(method, seed, trained, held):
        return {"method": method, "scenario": "overtaking", "p": 0.5, "seed": seed, "auroc": trained,
                "heldout_test_auroc": held}

    runs = []
    for seed in (0, 1):
        runs += [run("single_agent", seed, 0.70, 0.65), run("a2maml_wo_selection", seed, 0.80, 0.70),
                 run("a2maml_oracle", seed, 0.79, 0.80), run("a2maml", seed, 0.81, 0.77 + 0.02 * seed)]
    runs.append(run("a2maml", 2, 0.99, 0.99))  # no bracket at seed 2: left out of the means
    rows = {r["set"]: r for r in bracket_rows(runs, "overtaking", 0.5)}
    assert sorted(rows) == ["test-held-out", "trained"] and rows["trained"]["seeds"] == 2
    assert rows["trained"]["share"] is None  # the oracle is below accept-all: nothing to win
    assert rows["test-held-out"]["share"] == pytest.approx(0.8)  # (0.78 - 0.70) / (0.80 - 0.70)
    text = "\n".join(bracket_table(runs, "overtaking", 0.5))
    assert "| test-held-out | 2 | 0.650 | 0.700 | 0.800 | 0.780 | +0.100 | 80 % |" in text
    assert "nothing measurable for a selection to win" in text and bracket_table(runs, "left_turn", 0.5) == []


def test_the_bracket_puts_the_health_token_beside_a2maml_where_every_seed_has_it():
    from trainers.report.robustness import bracket_rows, bracket_table

    runs = []
    for seed in (0, 1):
        runs += [{"method": m, "scenario": "left_turn", "p": 0.5, "seed": seed, "heldout_test_auroc": a, "auroc": 0.7}
                 for m, a in (("single_agent", 0.65), ("a2maml_wo_selection", 0.70), ("a2maml_oracle", 0.80))]
        runs.append({"method": "a2maml", "scenario": "left_turn", "p": 0.5, "seed": seed, "auroc": 0.7,
                     "heldout_test_auroc": 0.75, "heldout_test_htoken_auroc": 0.78 + 0.02 * seed})
    rows = {r["set"]: r for r in bracket_rows(runs, "left_turn", 0.5)}
    assert rows["test-held-out"]["token_share"] == pytest.approx(0.9)  # (0.79 - 0.70) / (0.80 - 0.70)
    assert "htoken_" not in rows["trained"]["means"]  # no seed has the token on the trained faults: no column
    text = "\n".join(bracket_table([r for r in runs if "heldout_test_auroc" in r], "left_turn", 0.5))
    assert "| test-held-out | 2 | 0.650 | 0.700 | 0.800 | 0.750 | 0.790 | +0.100 | 50 % | 90 % |" in text
    assert "AUROC A2MAML, health token" in text


def test_the_bracket_gives_no_share_of_a_gap_within_the_noise():
    from trainers.report.robustness import MIN_GAP, bracket_rows

    runs = [{"method": m, "scenario": "red_light", "p": 0.3, "seed": 0, "auroc": a} for m, a in
            (("single_agent", 0.6), ("a2maml_wo_selection", 0.7), ("a2maml_oracle", 0.7 + MIN_GAP / 2), ("a2maml", 0.75))]
    (row,) = bracket_rows(runs, "red_light", 0.3)
    assert row["share"] is None and row["gap"] == pytest.approx(MIN_GAP / 2)


def test_the_heldout_check_compares_drops_from_clean_and_gains_seed_by_seed():
    from trainers.report.robustness import heldout_check, heldout_check_lines

    def run(method, seed, p, auroc, heldout=None):
        r = {"method": method, "scenario": "left_turn", "p": p, "seed": seed, "auroc": auroc}
        return r if heldout is None else {**r, "heldout_test_auroc": heldout}

    runs = []
    for seed, (ours_heldout, ours_clean) in enumerate([(0.78, 0.85), (0.78, 0.85), (0.78, 0.85), (0.70, 0.85)]):
        runs += [run("a2maml", seed, 0.3, 0.80, ours_heldout), run("a2maml", seed, 0.0, ours_clean),
                 run("single_agent", seed, 0.3, 0.70, 0.66), run("single_agent", seed, 0.0, 0.72)]
    check = heldout_check(runs, "left_turn", 0.3)
    first, last = check["seeds"][0], check["seeds"][3]
    # seed 0: drop 0.07 <= 0.06 + 0.02, gain 0.12 >= 0.5 x 0.10: passes; seed 3: drop 0.15 > 0.08: fails
    assert first["drop"] == pytest.approx(0.07) and first["ref_drop"] == pytest.approx(0.06) and first["passes"]
    assert first["gain"] == pytest.approx(0.12) and first["trained_gain"] == pytest.approx(0.10)
    assert not last["passes"] and check["passing"] == 3 and check["holds"]
    runs[0]["heldout_test_auroc"] = 0.70  # seed 0 now loses its gain too: 2 of 4
    assert not heldout_check(runs, "left_turn", 0.3)["holds"]
    assert "**does not hold**" in heldout_check_lines(runs, "left_turn", 0.3)[0]
    without_clean = [r for r in runs if not (r["method"] == "a2maml" and r["p"] == 0.0)]
    assert heldout_check(without_clean, "left_turn", 0.3) is None  # no p = 0 run: nothing to compare with
    assert heldout_check_lines(without_clean, "left_turn", 0.3) == []


def test_the_clean_test_split_is_scored_by_the_protocol_or_alone_and_preferred_by_the_check():
    from a2maml.evaluation import evaluate_method
    from a2maml.heldout import evaluate_heldout
    from tests.conftest import build
    from trainers.report.robustness import heldout_check

    torch.manual_seed(0)
    model = build("a2maml", 3, ["encoder.rgb.widths=[4,8,8]"])
    test = _split(seed=2)
    device = torch.device("cpu")
    clean = evaluate_heldout(model, None, test, SensorCorruption(CorruptionConfig(p=0.5)), device,
                             replace(EvalConfig(), clean=True))
    assert {"clean_auroc", "clean_adr", "clean_f1"} <= set(clean) and all(k.startswith("clean_") for k in clean)
    # the same as scoring the split without any corruption
    assert clean["clean_auroc"] == pytest.approx(evaluate_method(model, test, None, device)["auroc"])
    assert evaluate_heldout(model, None, test, SensorCorruption(CorruptionConfig(p=0.5)), device, EvalConfig()) == {}

    def run(method, p, auroc, heldout=None, clean_auroc=None):
        r = {"method": method, "scenario": "left_turn", "p": p, "seed": 0, "auroc": auroc}
        r.update({} if heldout is None else {"heldout_test_auroc": heldout})
        return r | ({} if clean_auroc is None else {"clean_auroc": clean_auroc})

    runs = [run("a2maml", 0.3, 0.80, 0.78, clean_auroc=0.83), run("a2maml", 0.0, 0.90),
            run("single_agent", 0.3, 0.70, 0.66, clean_auroc=0.69), run("single_agent", 0.0, 0.72)]
    seed = heldout_check(runs, "left_turn", 0.3)["seeds"][0]
    assert seed["drop"] == pytest.approx(0.05) and seed["ref_drop"] == pytest.approx(0.03)  # the same models', not p = 0's
