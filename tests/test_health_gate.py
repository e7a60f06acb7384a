"""The sensor health gate (a2maml/data/health.py) and its evaluation (a2maml/heldout.py
evaluate_health_gate)."""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from a2maml import contract as C
from a2maml.config import EvalConfig
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.data.health import HealthGate, descriptor, lidar_descriptor, rgb_descriptor
from a2maml.evaluation import evaluate_method
from a2maml.heldout import check_heldout, evaluate_health_gate
from tests.conftest import build
from tests.test_heldout import _split


def _smooth_split(frames=64, agents=3, seed=0):
    """Frames whose sensors look alike (smooth images, a ring of returns), so a broken one stands out."""
    td = _split(trails=frames // 4, frames=4, agents=agents, seed=seed)
    g = torch.Generator().manual_seed(seed)
    b, a = td.batch_size[0], agents
    h, w = td.get(C.RGB_PIXELS).shape[-2:]
    ramp = torch.linspace(60, 200, h)[:, None].expand(h, w)
    pixels = ramp + torch.randn(b, a, 3, h, w, generator=g) * 4
    td.set(C.RGB_PIXELS, pixels.clamp(0, 255).to(torch.uint8))
    p = td.get(C.LIDAR_POINTS).shape[-2]
    az = torch.linspace(-3.1, 3.1, p)
    r = 15 + torch.randn(b, a, p, generator=g)
    td.set(C.LIDAR_POINTS, torch.stack([r * az.cos(), r * az.sin(), torch.full_like(r, -1.0)], -1))
    td.set(C.LIDAR_MASK, torch.ones(b, a, p, dtype=torch.bool))
    return td


def test_the_descriptors_are_batched_over_frames_and_agents():
    td = _smooth_split(frames=8, agents=3)
    rgb, lidar = descriptor(td, "rgb"), descriptor(td, "lidar")
    assert rgb.shape == (8, 3, 17) and lidar.shape == (8, 3, 28) and torch.isfinite(rgb).all() and torch.isfinite(lidar).all()
    # one slot alone gives the same descriptor as in the batch: agents are a tensor dimension, nothing mixes them
    assert torch.allclose(rgb_descriptor(td.get(C.RGB_PIXELS)[2:3, 1:2]), rgb[2:3, 1:2])
    assert torch.allclose(lidar_descriptor(td.get(C.LIDAR_POINTS)[:, 2:], td.get(C.LIDAR_MASK)[:, 2:]), lidar[:, 2:])
    with pytest.raises(ValueError, match="no descriptor for modality 'radar'"):
        descriptor(td, "radar")


def test_the_gate_drops_broken_collaborator_sources_keeps_the_ego_and_about_the_quantile_of_clean_ones():
    train, val, test = _smooth_split(seed=0), _smooth_split(seed=1), _smooth_split(seed=2)
    gate = HealthGate.fit(train, val, ["rgb", "lidar"], quantile=0.9)
    broken = test.clone()
    broken.get(C.RGB_PIXELS)[:, :, ...] = 0  # every camera blacked out, the ego's too
    broken.get(C.LIDAR_MASK)[:, :, ::2] = False  # half the rays dropped
    flags = torch.zeros(test.batch_size[0], 3, dtype=torch.bool)
    flags[:, 1] = True  # only collaborator 1 is flagged corrupted for the detection metrics
    for m in ("rgb", "lidar"):
        broken.set(C.corrupted_key(m), flags)
    gate.records = []
    out = gate(broken.clone())
    assert out.get(C.available_key("rgb"))[:, 0].all() and out.get(C.available_key("lidar"))[:, 0].all()  # the ego's own
    assert not out.get(C.available_key("rgb"))[:, 1:].any() and not out.get(C.available_key("lidar"))[:, 1:].any()
    # clean test sources: kept at about the quantile (10 % dropped by construction, give or take)
    broken_records, gate.records = gate.records, None  # the detection metrics below: the broken batch only
    clean = gate(test.clone())
    kept = torch.cat([clean.get(C.available_key(m))[:, 1:].flatten() for m in ("rgb", "lidar")]).float().mean()
    assert 0.75 <= float(kept) <= 1.0
    gate.records = broken_records
    metrics = gate.detection_metrics()
    assert metrics["gate_drop_rate_rgb_corrupted"] == 1.0 and metrics["gate_drop_rate_lidar_corrupted"] == 1.0
    # the flagged-clean collaborator 2 was broken too, so here it is dropped as well: AUROC needs both classes
    assert metrics["gate_drop_rate_rgb_clean"] == 1.0
    assert metrics["gate_detect_auroc_rgb"] == pytest.approx(0.5)


@pytest.mark.parametrize("q", [0.0, 1.0, -0.1, "x"])
def test_a_bad_gate_quantile_is_refused_naming_the_key(q):
    with pytest.raises(ValueError, match="eval.health_gate_quantile") as err:
        check_heldout(replace(EvalConfig(), health_gate=True, health_gate_quantile=q), CorruptionConfig())
    assert "\n" not in str(err.value)


def test_the_gated_evaluation_writes_its_keys_and_moves_nothing_the_evaluation_uses():
    torch.manual_seed(0)
    model = build("a2maml", 3, ["encoder.rgb.widths=[4,8,8]"])
    train, val, test = _smooth_split(seed=0), _smooth_split(seed=1), _smooth_split(seed=2)
    corruption = SensorCorruption(CorruptionConfig(p=0.5))
    device = torch.device("cpu")
    before = evaluate_method(model, test, corruption, device)
    rng = torch.get_rng_state()
    cfg = replace(EvalConfig(), health_gate=True, heldout=True, heldout_val=["haze", "range_noise"],
                  heldout_test=["jpeg", "crosstalk"], heldout_messages=["stale"])
    out = evaluate_health_gate(model, train, val, test, corruption, device, cfg)
    assert torch.equal(torch.get_rng_state(), rng)
    assert evaluate_method(model, test, corruption, device) == pytest.approx(before, nan_ok=True)
    for key in ("gate_auroc", "gate_bytes_per_frame", "val_gate_auroc", "gate_detect_auroc_lidar",
                "gate_drop_rate_rgb_corrupted", "gate_drop_rate_rgb_clean", "heldout_val_gate_auroc",
                "heldout_test_gate_auroc", "heldout_test_gate_detect_auroc_rgb", "message_stale_gate_auroc"):
        assert key in out, key
    # the trained corruption (blackout, noise, blur, ray drop) is what the gate sees best
    assert out["gate_drop_rate_rgb_corrupted"] > out["gate_drop_rate_rgb_clean"]
    assert evaluate_health_gate(model, train, val, test, corruption, device, cfg) == pytest.approx(out, nan_ok=True)
    assert evaluate_health_gate(model, train, val, test, corruption, device, EvalConfig()) == {}  # off by default


def _report_of_two_seeds(tmp_path, controls: dict, metrics: dict | None = None) -> str:
    """The report over two seeds of one A2MAML run (``metrics`` added to its metrics.json) whose
    controls.json ``evaluate`` extended later."""
    import json

    from trainers.report import report

    for seed in (0, 1):
        d = tmp_path / "a2maml" / "left_turn" / "p0.3" / f"seed{seed}"
        d.mkdir(parents=True)
        m = {"method": "a2maml", "scenario": "left_turn", "p": 0.3, "seed": seed, "auroc": 0.8, "adr": 0.6, "eir": 0.7,
             "ece": 0.1, "package_size_kib": 0.5, "fingerprint": f"f{seed}", "matched_adr": 0.55, "bytes_per_frame": 1200,
             "heldout_val_auroc": 0.75, "heldout_test_auroc": 0.7, **(metrics or {})}
        (d / "metrics.json").write_text(json.dumps(m))
        (d / "controls.json").write_text(json.dumps({"fingerprint": f"f{seed}", **controls}))
    return report(tmp_path, qualitative=False).read_text()


def _a2maml_row(text: str, heading: str) -> str:
    """A2MAML's row of the table that follows the paragraph starting with ``heading``."""
    section = text.split(heading)[1].split("\n\n", 2)[1]
    return next(line for line in section.splitlines() if line.startswith("| A2MAML"))


def test_the_report_puts_each_method_beside_itself_behind_the_gate(tmp_path):
    gate = {"gate_auroc": 0.78, "heldout_val_gate_auroc": 0.74, "heldout_test_gate_auroc": 0.72, "gate_bytes_per_frame": 900,
            "heldout_test_gate_detect_auroc_rgb": 0.99, "heldout_test_gate_detect_auroc_lidar": 0.9,
            "heldout_test_gate_drop_rate_rgb_corrupted": 0.97, "heldout_test_gate_drop_rate_rgb_clean": 0.05,
            "heldout_test_gate_drop_rate_lidar_corrupted": 0.8, "heldout_test_gate_drop_rate_lidar_clean": 0.04}
    text = _report_of_two_seeds(tmp_path, gate)
    assert "| gate |" not in text, "the gated keys are not a held-out family of the per-family table"
    row = _a2maml_row(text, "Behind the sensor health gate")
    assert row.startswith("| A2MAML | 0.800±0.000 / 0.780±0.000 | 0.750±0.000 / 0.740±0.000 | 0.700±0.000 / 0.720±0.000 |")
    assert "| 1200±0 / 900±0 | 0.99±0.00 / 0.90±0.00 | 97±0-5±0 / 80±0-4±0 |" in row


# ------------------------------------------------------------------ the health check as an uncertainty
def _forward(model, td):
    model.eval()
    with torch.no_grad():
        return model(td.clone())


def test_raised_uncertainty_moves_rho_by_the_shift_and_is_undone_on_exit():
    from a2maml.methods.base import raised_uncertainty

    torch.manual_seed(0)
    model = build("a2maml", 3, ["encoder.rgb.widths=[4,8,8]"])
    td = _smooth_split(frames=8, seed=3)
    before = _forward(model, td)

    def shift(batch, rho, modalities):
        out = torch.zeros_like(rho)
        out[:, 1, modalities.index("rgb")] = 2.0  # collaborator 1's camera only
        return out

    with raised_uncertainty(model, shift):
        raised = _forward(model, td)
    rho_before, rho_after = before.get(C.rho_key("rgb")), raised.get(C.rho_key("rgb"))
    assert torch.allclose(rho_after[:, 1], rho_before[:, 1] + 2.0, atol=1e-5)  # rho is still the mean of u
    assert torch.equal(rho_after[:, [0, 2]], rho_before[:, [0, 2]])
    assert torch.equal(raised.get(C.rho_key("lidar")), before.get(C.rho_key("lidar")))
    assert not torch.equal(raised.get(C.LOGIT), before.get(C.LOGIT))  # the policy and the fusion saw it
    assert torch.equal(_forward(model, td).get(C.LOGIT), before.get(C.LOGIT))  # undone on exit
    with pytest.raises(ValueError, match="no uncertainty token"):
        with raised_uncertainty(build("v2vnet", 3, ["encoder.rgb.widths=[4,8,8]"]), shift):
            pass


def test_the_health_token_raises_only_flagged_sources_and_only_up_to_the_reference():
    from a2maml.data.health import HealthToken

    train, val, test = _smooth_split(seed=0), _smooth_split(seed=1), _smooth_split(seed=2)
    gate = HealthGate.fit(train, val, ["rgb", "lidar"], quantile=0.9)
    with pytest.raises(ValueError, match="reference rho for every modality; missing \\['lidar'\\]"):
        HealthToken(gate, {"rgb": 1.0})
    token = HealthToken(gate, {"rgb": 1.0, "lidar": 2.0})
    broken = test.clone()
    broken.get(C.RGB_PIXELS)[:, 1] = 0  # collaborator 1's camera blacked out
    broken.get(C.LIDAR_MASK)[:, 2, ::2] = False  # collaborator 2 loses half its rays
    rho = torch.zeros(test.batch_size[0], 3, 2)
    rho[:4, 2, 1] = 3.0  # already above the reference: left alone
    shift = token(broken, rho, ["rgb", "lidar"])
    held = torch.stack([broken.get(C.available_key(m)) for m in ("rgb", "lidar")], -1).bool()  # [B, A, M]
    assert held[:, 1, 0].sum() > 8 and held[4:, 2, 1].sum() > 8
    # every broken source that is there is raised to its reference (rgb 1, lidar 2); one that is not, never
    assert torch.equal(shift[:, 1, 0], held[:, 1, 0].float())
    assert torch.equal(shift[4:, 2, 1], 2.0 * held[4:, 2, 1].float())
    assert torch.equal(shift[:4, 2, 1], torch.zeros(4))
    clean_share = (token(test.clone(), rho, ["rgb", "lidar"]) > 0).float().mean()
    assert float(clean_share) <= 0.25  # about the quantile of clean sources, never the broken share


def test_a_graded_health_token_raises_each_flagged_source_by_its_share_of_the_gap():
    from a2maml.data.health import HealthToken

    train, val, test = _smooth_split(seed=0), _smooth_split(seed=1), _smooth_split(seed=2)
    gate = HealthGate.fit(train, val, ["rgb", "lidar"], quantile=0.9)
    broken = test.clone()
    broken.get(C.LIDAR_MASK)[:, 2, ::2] = False
    broken.get(C.RGB_PIXELS)[:, 1] = broken.get(C.RGB_PIXELS)[:, 1] // 2  # a darker camera: some sources just past the check
    rho = torch.zeros(test.batch_size[0], 3, 2)
    reference = {"rgb": 1.0, "lidar": 2.0}
    full = HealthToken(gate, reference)(broken, rho, ["rgb", "lidar"])
    for grade in (1.0, 2.0):
        graded = HealthToken(gate, reference, grade)(broken, rho, ["rgb", "lidar"])
        score = gate.scores(broken)
        threshold = torch.tensor([gate.densities[m].threshold for m in ("rgb", "lidar")])
        expected = torch.where(full > 0, full * (1 - (threshold / score) ** grade), torch.zeros_like(full))
        assert torch.allclose(graded, expected, atol=1e-6)
        assert bool((graded <= full + 1e-6).all()) and bool((graded[full == 0] == 0).all())
        assert bool((graded[full > 0] > 0).all())  # flagged: raised, by less than the whole gap
    assert torch.equal(HealthToken(gate, reference, 0)(broken, rho, ["rgb", "lidar"]), full)
    for bad in (-1, float("nan"), True, "1"):
        with pytest.raises(ValueError, match="eval.health_token_grade must be a finite number >= 0"):
            check_heldout(replace(EvalConfig(), health_token=True, health_token_grade=bad), CorruptionConfig())


def test_the_health_token_evaluation_writes_its_keys_and_moves_nothing_the_evaluation_uses(caplog):
    torch.manual_seed(0)
    model = build("a2maml", 3, ["encoder.rgb.widths=[4,8,8]"])
    train, val, test = _smooth_split(seed=0), _smooth_split(seed=1), _smooth_split(seed=2)
    corruption = SensorCorruption(CorruptionConfig(p=0.5))
    device = torch.device("cpu")
    before = evaluate_method(model, test, corruption, device)
    cfg = replace(EvalConfig(), health_token=True, heldout=True, heldout_val=["haze", "range_noise"],
                  heldout_test=["jpeg", "crosstalk"])
    out = evaluate_health_gate(model, train, val, test, corruption, device, cfg)
    assert evaluate_method(model, test, corruption, device) == pytest.approx(before, nan_ok=True)
    for key in ("htoken_auroc", "val_htoken_auroc", "htoken_rho_auroc_lidar", "htoken_accept_rate_rgb_corrupted",
                "heldout_val_htoken_auroc", "heldout_test_htoken_rho_auroc_rgb", "heldout_test_htoken_matched_adr",
                "htoken_reference_rho_rgb", "htoken_reference_rho_lidar", "htoken_grade"):
        assert key in out, key
    assert not any(k.startswith("gate_") for k in out)  # the gate is off: only the token's keys
    assert evaluate_health_gate(model, train, val, test, corruption, device, cfg) == pytest.approx(out, nan_ok=True)
    # a method with no token: nothing to raise, so nothing is written (the gate would still apply to it)
    baseline = build("v2vnet", 3, ["encoder.rgb.widths=[4,8,8]"])
    assert evaluate_health_gate(baseline, train, val, test, corruption, device, cfg) == {}
    # no corrupted source to tell a broken token from: skipped with a warning that says why
    with caplog.at_level("WARNING"):
        assert evaluate_health_gate(model, train, val, test, SensorCorruption(CorruptionConfig(p=0.0)), device,
                                    cfg) == {}
    assert "eval.health_token is not evaluated" in caplog.text


def test_the_report_puts_each_method_beside_itself_with_the_health_token(tmp_path):
    token = {"htoken_auroc": 0.79, "heldout_val_htoken_auroc": 0.73, "heldout_test_htoken_auroc": 0.71,
             "heldout_test_rho_auroc_rgb": 0.85, "heldout_test_rho_auroc_lidar": 0.52,
             "heldout_test_htoken_rho_auroc_rgb": 0.98, "heldout_test_htoken_rho_auroc_lidar": 0.93,
             "heldout_test_accept_rate_lidar_corrupted": 0.89, "heldout_test_accept_rate_lidar_clean": 0.91,
             "heldout_test_htoken_accept_rate_lidar_corrupted": 0.39, "heldout_test_htoken_accept_rate_lidar_clean": 0.92}
    text = _report_of_two_seeds(tmp_path, token)
    assert "| htoken |" not in text, "the token's keys are not a held-out family of the per-family table"
    row = _a2maml_row(text, "With the health token")
    assert row == ("| A2MAML | 0.800±0.000 / 0.790±0.000 | 0.750±0.000 / 0.730±0.000 | 0.700±0.000 / 0.710±0.000 | "
                   "0.85±0.00 / 0.52±0.00 -> 0.98±0.00 / 0.93±0.00 | 89±0 / 91±0 -> 39±0 / 92±0 |")
