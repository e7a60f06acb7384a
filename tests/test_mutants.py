"""Value checks that catch the plausible bugs no test caught (the mutants of
../shared/docs/test-audit.md, M03-M23): each test names the mutant it kills."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml
from tensordict import TensorDict

from a2maml import contract as C
from a2maml.metrics import EvalMetrics
from a2maml.models import stages as S
from a2maml.testing import random_batch
from tests.conftest import build


def _agents_td(b=2, a=3):
    valid = torch.ones(b, a, dtype=torch.bool)
    group = {"valid": valid, "in_range": valid.clone(), "pose": torch.zeros(b, a, 3), "speed": torch.zeros(b, a),
             "rgb": {"available": valid.clone()}, "lidar": {"available": valid.clone()}}
    return TensorDict({C.AGENTS: TensorDict(group, batch_size=[b, a])}, batch_size=[b])


def test_rho_is_the_mean_of_u_not_its_max():  # M03
    td = _agents_td()
    u = torch.tensor([[0.0, 0.0, 3.0, 1.0]]).expand(2, 3, 4).clone()
    td.set(C.log_var_key("rgb"), u)
    td.set(C.log_var_key("lidar"), -u)
    S.UncertaintyToken(["rgb", "lidar"])(td)
    assert torch.equal(td.get(C.rho_key("rgb")), torch.full((2, 3), 1.0))
    assert torch.equal(td.get(C.rho_key("lidar")), torch.full((2, 3), -1.0))


@pytest.mark.parametrize("bias,accepts", [((0.0, 5.0), True), ((5.0, 0.0), False)])
def test_the_policy_at_evaluation_accepts_exactly_when_the_accept_logit_wins(bias, accepts):  # M04
    policy = S.SelectionPolicy(["rgb", "lidar"]).eval()
    with torch.no_grad():
        policy.w2.zero_()
        policy.b2.copy_(torch.tensor([bias, bias]))
    td = _agents_td()
    for m in ("rgb", "lidar"):
        td.set(C.rho_key(m), torch.randn(2, 3))
    policy(td)
    for m in ("rgb", "lidar"):
        z = td.get(C.select_key(m))
        assert torch.equal(z[:, 0], torch.ones(2))  # the ego keeps its own sensors
        assert torch.equal(z[:, 1:], torch.full((2, 2), float(accepts)))


def test_the_task_loss_alone_trains_the_policy_through_the_straight_through_estimator():  # M16
    torch.manual_seed(0)
    model = build("a2maml").train()
    policy = next(m for m in model.modules() if isinstance(m, S.SelectionPolicy))
    td = random_batch(batch=16, height=24, width=24, points=128, p_missing=0.0)
    td[C.IN_RANGE][:] = td[C.VALID]
    out = model(td)
    model.losses(out)["loss_task"].backward()
    assert policy.w2.grad is not None and float(policy.w2.grad.abs().sum()) > 0


def test_the_eq8_uncertainty_loss_is_eq8_made_well_posed():  # M10
    model = build("a2maml", overrides=["method.uncertainty_objective=eq8", "encoder/lidar=pointnet"]).train()
    td = random_batch(batch=4, height=24, width=24, points=128)
    out = model(td)
    f = S.stack_keys(out, [C.log_var_key(m) for m in model.modalities])
    avail = S.eligible_sources(out, model.modalities).float()
    want = model.cfg.uncertainty_weight * ((f + torch.exp(-f) - 1).mean(-1) * avail).sum() / avail.sum()
    torch.testing.assert_close(model.losses(out)["loss_uncertainty"], want)


def test_the_default_feature_nll_loss_on_an_uncorrupted_batch_is_the_mean_log_variance():
    """Its clean copy equal to the input, every feature error is 0 and feature_nll reduces to
    lambda x mean(u) over the available sources (a sign flip or a dropped term changes that)."""
    model = build("a2maml").train()
    assert model.cfg.uncertainty_objective == "feature_nll"
    out = model(random_batch(batch=4, height=24, width=24, points=128))
    avail = S.eligible_sources(out, model.modalities).float()
    mean_u = torch.stack([out.get(C.log_var_key(m)).mean(-1) for m in model.modalities], -1)
    want = model.cfg.uncertainty_weight * (mean_u * avail).sum() / avail.sum()
    torch.testing.assert_close(model.losses(out)["loss_uncertainty"], want)


def test_evaluation_runs_the_model_in_eval_mode():  # M17
    from a2maml.data.corruption import CorruptionConfig, SensorCorruption
    from a2maml.evaluation import evaluate_method

    model = build("a2maml").train()
    modes = []
    model.register_forward_pre_hook(lambda mod, args: modes.append(mod.training))
    td = random_batch(batch=6, height=24, width=24, points=128)
    evaluate_method(model, td, SensorCorruption(CorruptionConfig(p=0.0)), torch.device("cpu"))
    assert modes and not any(modes)


def test_the_training_corruption_changes_every_epoch(tiny_cfg):  # M18
    from trainers.train import run

    seen = []
    tiny_cfg.corruption.p = 0.5

    def record(batch):
        seen.append(torch.cat([batch.get(C.corrupted_key(m)).flatten() for m in ("rgb", "lidar")]).clone())

    run(tiny_cfg, trainer_hooks={"process_optim_batch": [record]})
    per_epoch = len(seen) // tiny_cfg.trainer.epochs
    first, second = torch.cat(seen[:per_epoch]), torch.cat(seen[per_epoch:2 * per_epoch])
    assert first.any() and not torch.equal(first, second)


def _scored(prob, label, package_bytes=None, links=None):
    td = random_batch(batch=len(prob), height=8, width=8, points=8)
    td["label"] = torch.tensor(label, dtype=torch.float32)
    td["logit"] = torch.logit(torch.tensor(prob, dtype=torch.float32))
    m = EvalMetrics(["rgb", "lidar"])
    n = len(prob)
    m.update(td, torch.zeros(n, 4) if package_bytes is None else package_bytes,
             torch.ones(n, 4) if links is None else links)
    return m.compute()


def test_ece_precision_f1_and_auroc_take_their_textbook_values():  # M09
    g = torch.Generator().manual_seed(3)
    prob = [round(float(x), 4) for x in torch.rand(60, generator=g) * 0.98 + 0.01]
    label = [int(x) for x in (torch.rand(60, generator=g) < torch.tensor(prob))]
    out = _scored(prob, label)
    # torchmetrics' binary ECE: 15 equal-width bins of the brake probability p,
    # ECE = sum_b n_b/N |mean(label)_b - mean(p)_b| (calibration of p itself)
    bins = {}
    for c, ok in zip(prob, label):
        bins.setdefault(min(int(c * 15), 14), []).append((c, ok))
    ece = sum(len(v) / len(prob) * abs(sum(o for _, o in v) / len(v) - sum(c for c, _ in v) / len(v))
              for v in bins.values())
    assert out["ece"] == pytest.approx(ece, abs=1e-6)
    tp = sum(p > 0.5 and y for p, y in zip(prob, label))
    fp = sum(p > 0.5 and not y for p, y in zip(prob, label))
    fn = sum(p <= 0.5 and y for p, y in zip(prob, label))
    assert out["precision"] == pytest.approx(tp / (tp + fp))
    assert out["f1"] == pytest.approx(2 * tp / (2 * tp + fp + fn))
    pos, neg = [p for p, y in zip(prob, label) if y], [p for p, y in zip(prob, label) if not y]
    auc = sum((a > b) + 0.5 * (a == b) for a in pos for b in neg) / (len(pos) * len(neg))
    assert out["auroc"] == pytest.approx(auc)


def test_package_size_is_bytes_per_link_not_per_frame():  # M19
    bytes_ = torch.tensor([[0.0, 1024.0, 2048.0, 0.0], [0.0, 3072.0, 0.0, 0.0]])
    links = torch.tensor([[0, 1, 1, 0], [0, 1, 0, 0]], dtype=torch.bool)
    out = _scored([0.7, 0.2], [1, 0], bytes_, links)
    assert out["package_size_kib"] == pytest.approx(6144 / 3 / 1024)  # 3 links, not 2 frames


def test_acceptance_rates_count_collaborators_only():  # M22
    td = random_batch(batch=3)
    td["label"] = torch.tensor([1.0, 0.0, 1.0])
    td["logit"] = torch.zeros(3)
    td[C.VALID][:] = True
    for m in ("rgb", "lidar"):
        td[C.available_key(m)][:] = True
        select = torch.zeros(3, 4)
        select[:, 0] = 1.0  # the ego always keeps its own sensors
        select[0, 1] = 1.0  # one collaborator modality accepted
        td.set((C.AGENTS, m, "select"), select)
    links = torch.zeros(3, 4, dtype=torch.bool)
    links[:, 1:] = True
    m = EvalMetrics(["rgb", "lidar"])
    m.update(td, torch.zeros(3, 4), links)
    assert m.compute()["accept_rate_clean"] == pytest.approx(2 / 18)  # 2 of 3 frames x 3 slots x 2 modalities


CONF = Path(__file__).resolve().parents[1] / "conf"


@pytest.mark.parametrize("experiment", sorted(p.stem for p in (CONF / "experiment").glob("*.yaml")))
def test_every_experiment_sweeps_registered_methods_and_scenarios(experiment):  # M23
    from a2maml.methods import METHODS
    from a2maml.sim import SCENARIOS

    params = yaml.safe_load((CONF / "experiment" / f"{experiment}.yaml").read_text())["hydra"]["sweeper"]["params"]
    for name in str(params["method"]).split(","):
        assert name.strip() in METHODS, f"{experiment}: unknown method {name!r}"
    for name in str(params.get("scenario", "overtaking")).split(","):
        assert name.strip() in SCENARIOS, f"{experiment}: unknown scenario {name!r}"
    for seed in str(params.get("seed", "0")).split(","):
        assert int(seed) >= 0


@pytest.mark.parametrize("method", ["a2maml", "single_agent", "v2vnet", "who2com", "when2com", "v2x_vit", "blind",
                                    "a2maml_wo_selection", "a2maml_wo_bayesian", "a2maml_wo_both"])
def test_no_method_reads_a_diagnostic_key_even_undeclared(method):  # M21
    """Flipping every diagnostic (ground-truth corruption flags and types, hazard visibility,
    label, hazard_present, zone_distance) leaves the outputs bit-identical: a stage that td.get()s one inside
    forward without declaring it is caught, which the in_keys check cannot do."""
    model = build(method).eval()
    base = random_batch(batch=5, height=24, width=24, points=128)
    outs = []
    for flag in (False, True):
        td = base.clone()
        for m in ("rgb", "lidar"):
            td.set(C.corrupted_key(m), torch.full((5, 4), flag))
            td.set(C.corruption_type_key(m), torch.full((5, 4), 1 if flag else -1, dtype=torch.int8))
            td.set(C.hazard_visible_key(m), torch.full((5, 4), flag))
        td.set(C.LABEL, torch.full((5,), float(flag)))
        td.set(C.HAZARD_PRESENT, torch.full((5,), flag))
        td.set(C.ZONE_DISTANCE, torch.full((5,), 30.0 if flag else -30.0))
        with torch.no_grad():
            outs.append(model(td)["logit"])
    assert torch.equal(outs[0], outs[1])
