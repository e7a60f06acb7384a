"""A2MAML's stages against the paper's equations and the issue's invariants."""
from __future__ import annotations


import pytest
import torch

from a2maml import contract as C
from a2maml.models import stages as S
from a2maml.testing import random_batch
from tests.conftest import build

MODS = ["rgb", "lidar"]


def _fusion_input(b=3, a=4, d=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    from tensordict import TensorDict

    group = {"valid": torch.ones(b, a, dtype=torch.bool), "in_range": torch.ones(b, a, dtype=torch.bool)}
    for m in MODS:
        group[m] = {"feature": torch.randn(b, a, d, generator=g), "log_var": torch.randn(b, a, d, generator=g) * 2,
                    "select": (torch.rand(b, a, generator=g) > 0.4).float(),
                    "available": torch.ones(b, a, dtype=torch.bool)}
    return TensorDict({C.AGENTS: TensorDict(group, batch_size=[b, a])}, batch_size=[b])


def test_bayesian_aggregation_equals_closed_form():
    td = _fusion_input()
    for m in MODS:  # the ego is always selected, so every frame has a source
        td[C.AGENTS, m, "select"][:, 0] = 1.0
    out = S.BayesianAggregation(MODS, bound=6.0)(td.clone())
    for m in MODS:
        f, u, z = (td[C.AGENTS, m, k] for k in ("feature", "log_var", "select"))
        w = z[..., None] * torch.exp(-u)
        expected = (w * f).sum(1) / w.sum(1)  # Eq. 6 with Eq. 7
        torch.testing.assert_close(out["fused", m, "feature"], expected)
        torch.testing.assert_close(out["fused", m, "log_var"], -torch.log(w.sum(1)))


def test_weight_vanishes_as_uncertainty_grows():
    td = _fusion_input(b=1, a=2, d=3)
    for m in MODS:
        td[C.AGENTS, m, "select"][:] = 1.0
    agg = S.BayesianAggregation(MODS, bound=1e6)
    gaps = []
    for big in (1.0, 10.0, 100.0, 1000.0):
        x = td.clone()
        x[C.AGENTS, "rgb", "log_var"][:, 1] = big
        fused = agg(x)["fused", "rgb", "feature"]
        gaps.append((fused - _only_ego(x)).abs().max().item())
    assert gaps[-1] < 1e-6 and gaps == sorted(gaps, reverse=True)


def _only_ego(x):
    return x[C.AGENTS, "rgb", "feature"][:, 0]


def test_no_source_and_ego_only_are_defined():
    td = _fusion_input(b=2, a=3, d=4)
    td[C.AGENTS, "rgb", "select"][:] = 0.0  # nobody provides rgb
    td[C.AGENTS, "lidar", "select"][:] = 0.0
    td[C.AGENTS, "lidar", "select"][:, 0] = 1.0  # only the ego provides lidar
    out = S.BayesianAggregation(MODS, bound=6.0)(td.clone())
    assert torch.isfinite(out["fused", "rgb", "feature"]).all()
    assert (out["fused", "rgb", "feature"] == 0).all() and not out["fused", "rgb", "present"].any()
    assert (out["fused", "rgb", "log_var"] == 6.0).all()
    torch.testing.assert_close(out["fused", "lidar", "feature"], td[C.AGENTS, "lidar", "feature"][:, 0])


def test_concat_fusion_marks_a_modality_nobody_provides_as_absent():
    td = _fusion_input(b=2, a=3, d=4)
    td[C.AGENTS, "rgb", "select"][:] = 0.0
    td[C.AGENTS, "lidar", "select"][:] = 0.0
    td[C.AGENTS, "lidar", "select"][0, 2] = 1.0  # frame 0: one collaborator's lidar
    out = S.ConcatAggregation(MODS, 3, 4, {m: (4,) for m in MODS})(td.clone())
    assert not out["fused", "rgb", "present"].any()
    assert out["fused", "lidar", "present"].tolist() == [True, False]


@pytest.mark.parametrize("overrides", [[], ["method.selection=false"], ["method.communicate=false"]])
def test_collaborator_permutation_invariance(overrides):
    torch.manual_seed(0)
    model = build("a2maml", overrides=overrides).eval()
    td = random_batch(4, 4, 48, 48, 256, seed=1)
    perm = torch.tensor([0, 3, 1, 2])
    permuted = td.clone()
    permuted[C.AGENTS] = td[C.AGENTS][:, perm]
    with torch.no_grad():
        a, b = model(td.clone())["logit"], model(permuted)["logit"]
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("agents", [1, 2, 3, 4, 7])
def test_any_number_of_collaborators(agents):
    model = build("a2maml", num_agents=4)
    model.train()
    out = model(random_batch(3, agents, 48, 48, 256, seed=agents))
    assert out["logit"].shape == (3,) and torch.isfinite(out["logit"]).all()
    model.eval()
    with torch.no_grad():
        assert torch.isfinite(model(random_batch(1, agents, 48, 48, 256))["logit"]).all()


def test_modality_missing_on_some_agents_and_everywhere():
    model = build("a2maml").eval()
    td = random_batch(4, 4, 48, 48, 256, p_missing=0.6, seed=3)
    td[C.AGENTS, "rgb", "available"][:, 1:] = False
    td[C.AGENTS, "lidar", "available"][2] = False  # frame 2: no lidar at all, ego included
    with torch.no_grad():
        out = model(td)
    assert torch.isfinite(out["logit"]).all()
    assert not out["fused", "lidar", "present"][2]


def test_straight_through_is_binary_and_trains_the_policy():
    torch.manual_seed(0)
    model = build("a2maml").train()
    td = random_batch(16, 4, 48, 48, 256, seed=5)
    out = model(td)
    for m in MODS:
        z = out[C.AGENTS, m, "select"]
        assert set(z.unique().tolist()) <= {0.0, 1.0}
    loss = sum(model.losses(out).values())
    loss.backward()
    policy = next(s for s in model.pipeline if isinstance(s, S.SelectionPolicy))
    assert policy.w1.grad is not None and policy.w1.grad.abs().sum() > 0


def test_policy_never_selects_ineligible_and_always_keeps_ego():
    model = build("a2maml").train()
    td = random_batch(32, 4, 48, 48, 256, seed=6, p_missing=0.5)
    td[C.AGENTS, "in_range"][:, 3] = False
    out = model(td)
    for m in MODS:
        z = out[C.AGENTS, m, "select"]
        avail = td[C.AGENTS, m, "available"]
        assert (z[:, 1:][~avail[:, 1:]] == 0).all()
        assert (z[:, 3] == 0).all()
        assert (z[:, 0] == avail[:, 0].float()).all()


def test_evaluation_is_deterministic():
    model = build("a2maml").eval()
    td = random_batch(4, 4, 48, 48, 256, seed=7)
    with torch.no_grad():
        a = model(td.clone())["logit"]
        torch.rand(10)  # global RNG use in between must not matter
        b = model(td.clone())["logit"]
    assert torch.equal(a, b)


def test_non_finite_sensor_is_maximally_uncertain_not_nan():
    model = build("a2maml").eval()
    td = random_batch(3, 4, 48, 48, 256, seed=8)
    td[C.AGENTS, "lidar", "points"][0, 1, :5] = float("nan")
    td[C.AGENTS, "lidar", "points"][1, 0, 0, 0] = float("inf")
    with torch.no_grad():
        out = model(td)
    assert torch.isfinite(out["logit"]).all()
    bound = 6.0
    assert (out[C.AGENTS, "lidar", "log_var"][0, 1] == bound).all()
    assert (out[C.AGENTS, "lidar", "log_var"][1, 0] == bound).all()


def test_models_never_read_diagnostic_keys():
    from a2maml.methods import METHODS, ORACLE_METHODS

    for name in METHODS:
        if name in ORACLE_METHODS:  # reads the corruption flags by design (tests/test_spatial.py)
            continue
        try:
            model = build(name)
        except Exception as err:  # a method whose yaml is missing fails its own tests
            pytest.fail(f"{name}: {err}")
        for stage in model.pipeline:
            for key in stage.in_keys:
                leaf = key[-1] if isinstance(key, tuple) else key
                assert leaf not in C.DIAGNOSTIC_PREFIXES, (name, key)
                assert key not in C.DIAGNOSTIC_ROOT_KEYS, (name, key)


def test_bad_batches_get_clear_errors():
    model = build("a2maml")
    td = random_batch(2, 4, 48, 48, 256, modalities=("lidar",))
    with pytest.raises(ValueError, match="modalities"):
        model(td)
    td = random_batch(2, 4, 48, 48, 256)
    td[C.AGENTS, "valid"][:, 0] = False
    with pytest.raises(ValueError, match="ego"):
        model(td)


def test_package_bytes_counts_tokens_features_and_variances():
    model = build("a2maml", overrides=["encoder/lidar=pointnet"]).eval()  # D values per modality
    td = random_batch(8, 4, 48, 48, 256, seed=9)
    with torch.no_grad():
        out = model(td)
    got = model.package_bytes(out)
    d = model.feature_dim
    accepted = sum(out[C.AGENTS, m, "select"] for m in MODS)
    link = (td[C.AGENTS, "valid"] & td[C.AGENTS, "in_range"]).float()
    link[:, 0] = 0
    expected = link * (2 * 4 + accepted * 2 * d * 4)
    torch.testing.assert_close(got, expected)
    assert (build("single_agent").package_bytes(out) == 0).all()


def test_lidar_encoder_in_the_ego_frame_reads_the_pose():
    """ego_frame=True: moving a collaborator changes its LiDAR feature only; ego_frame=False ignores poses."""
    from a2maml.models.encoders import PointNet
    from a2maml.models.stages import GaussianEncoder
    from a2maml.testing import random_batch

    td = random_batch(2, 3, points=64, seed=5, p_missing=0.0)
    moved = td.clone()
    moved.get((C.AGENTS, "pose"))[:, 1] += torch.tensor([15.0, -4.0, 0.7])
    for ego_frame in (True, False):
        torch.manual_seed(0)
        enc = GaussianEncoder("lidar", PointNet(max_points=64), 16, 6.0, ego_frame=ego_frame).eval()
        assert (C.POSE in enc.in_keys) == ego_frame
        a = enc(td.clone()).get((C.AGENTS, "lidar", "feature"))
        b = enc(moved.clone()).get((C.AGENTS, "lidar", "feature"))
        torch.testing.assert_close(a[:, [0, 2]], b[:, [0, 2]])
        assert (not torch.allclose(a[:, 1], b[:, 1])) == ego_frame
    with pytest.raises(ValueError, match="LiDAR points only"):
        GaussianEncoder("rgb", PointNet(), 16, 6.0, ego_frame=True)


def test_pose_embedding_adds_a_linear_code_of_each_agents_pose():
    td = _fusion_input(b=2, a=3, d=5)
    td[C.POSE] = torch.tensor([[0.0, 0.0, 0.0], [25.0, -5.0, 1.0], [-10.0, 40.0, -2.0]]).expand(2, 3, 3).clone()
    stage = S.PoseEmbedding(MODS, feature_dim=5)
    before = {m: td[C.feature_key(m)].clone() for m in MODS}
    stage(td)
    for m in MODS:  # zero-initialised: the identity until trained
        assert torch.equal(td[C.feature_key(m)], before[m])
    with torch.no_grad():
        stage.weight.normal_()
    out = stage(td.clone())
    x, y, yaw = 25.0, -5.0, torch.tensor(1.0)
    code = torch.tensor([x / 50, y / 50, torch.sin(yaw), torch.cos(yaw)])
    for i, m in enumerate(MODS):
        torch.testing.assert_close(out[C.feature_key(m)][:, 1] - td[C.feature_key(m)][:, 1],
                                   (code @ stage.weight[i]).expand(2, 5))


def test_hazard_loss_is_the_masked_bce_of_a_probe_and_off_changes_nothing():
    """method.hazard_weight: the auxiliary loss equals a hand BCE of each modality's probe over the
    available, uncorrupted sources; with the weight at 0 the model has no probe, the same initial
    weights and the same losses as before; a batch without the diagnostic is refused by name."""
    import torch.nn.functional as F

    torch.manual_seed(0)  # the map form off in both: it is built after this probe, from the same generator
    off = build("a2maml", 4, ["method.hazard_map_weight=0"])
    torch.manual_seed(0)
    on = build("a2maml", 4, ["method.hazard_weight=0.5", "method.hazard_map_weight=0"])
    assert "hazard" not in off.objective.terms and set(on.objective.terms["hazard"].probe) == {"rgb", "lidar"}
    on_state = on.state_dict()
    assert all(torch.equal(v, on_state[k]) for k, v in off.state_dict().items())
    td = random_batch(3, 4, seed=1)
    seen = {m: torch.rand(3, 4, generator=torch.Generator().manual_seed(i)) > 0.5 for i, m in enumerate(C.MODALITIES)}
    for m in C.MODALITIES:
        td.set(C.hazard_visible_key(m), seen[m])
    td.set(C.corrupted_key("lidar"), torch.tensor([[False, True, False, False]] * 3))
    on.eval()
    out = on(td.clone())
    got = on.losses(out)["loss_hazard"]
    total, count = 0.0, 0.0
    for m in C.MODALITIES:
        use = (out.get(C.available_key(m)) & out.get(C.VALID)).float()
        if m == "lidar":
            use[:, 1] = 0.0
        logit = on.objective.terms["hazard"].probe[m](out.get(C.feature_key(m))).squeeze(-1)
        total += (F.binary_cross_entropy_with_logits(logit, seen[m].float(), reduction="none") * use).sum()
        count += use.sum()
    assert float(got) == pytest.approx(0.5 * float(total / count), rel=1e-5)
    assert "loss_hazard" not in off.eval().losses(off(td.clone())).keys()
    with pytest.raises(KeyError, match="hazard_visible"):
        on.losses(on(random_batch(3, 4, seed=1)))
    with pytest.raises(ValueError, match="hazard_weight"):
        build("a2maml", 4, ["method.hazard_weight=-1"])
    with pytest.warns(UserWarning, match=r"method.hazard_weight=0.5 has no effect on method 'blind'"):
        blind = build("blind", 4, ["method.hazard_weight=0.5"])
    assert "hazard" not in blind.objective.terms


def test_a_rho_budget_keeps_the_collaborators_with_the_lowest_tokens():
    """eval.budget_ranks=rho ranks accepted collaborators by -rho: the most certain first (a sampled
    mutmut survivor flipped the sign)."""
    from tensordict import TensorDict

    from a2maml.models.stages import AcceptAll

    stage = AcceptAll(["rgb"]).eval()
    a = 4
    td = TensorDict({C.AGENTS: TensorDict({"valid": torch.ones(1, a, dtype=torch.bool),
                                           "in_range": torch.ones(1, a, dtype=torch.bool),
                                           "rgb": {"available": torch.ones(1, a, dtype=torch.bool),
                                                   "rho": torch.tensor([[0.0, 0.9, -0.4, 0.2]])}},
                                          batch_size=[1, a])}, batch_size=[1])
    stage.budget, stage.budget_rank = 1, "rho"
    assert stage(td).get(C.select_key("rgb")).tolist() == [[1.0, 0.0, 1.0, 0.0]]  # the ego, then rho -0.4
    stage.budget = 2
    assert stage(td).get(C.select_key("rgb")).tolist() == [[1.0, 0.0, 1.0, 1.0]]


def test_the_head_declares_the_ego_speed_only_when_it_reads_it():
    assert C.SPEED in S.PredictionHead(8, ego_speed=True).in_keys
    assert C.SPEED not in S.PredictionHead(8, ego_speed=False).in_keys


def test_a_random_budget_draws_each_modality_on_its_own():
    """budget_rank=random ranks every (frame, agent, modality) by its own hash: with one slot,
    the kept collaborator of RGB and of LiDAR differ in some frames."""
    from a2maml.methods.base import selection_budget

    torch.manual_seed(0)
    model = build("a2maml", overrides=["method.selection=false"]).eval()
    td = random_batch(32, 4, 24, 24, 96, seed=4, p_missing=0.0)
    with torch.no_grad(), selection_budget(model, 1, "random"):
        out = model(td)
    kept = {m: out[C.select_key(m)][:, 1:].argmax(1) for m in ("rgb", "lidar")}
    assert (out[C.select_key("rgb")][:, 1:].sum(1) == 1).all()
    assert (kept["rgb"] != kept["lidar"]).any() and (kept["rgb"] == kept["lidar"]).any()


def test_the_uncertainty_term_is_a_mean_over_sources_even_for_one():
    """One eligible source (the ego's LiDAR) gives the same term as two identical frames of it."""
    torch.manual_seed(0)
    model = build("a2maml", overrides=["method.uncertainty_objective=eq8"]).eval()
    one = random_batch(1, 1, 24, 24, 96, seed=6)
    one[C.AGENTS, "rgb", "available"][:] = False
    two = torch.cat([one, one.clone()])
    two[C.INDEX] = torch.arange(2)
    with torch.no_grad():
        a = model.losses(model(one))["loss_uncertainty"]
        b = model.losses(model(two))["loss_uncertainty"]
    torch.testing.assert_close(a, b)


def test_an_encoder_gives_each_instance_the_same_f_and_u_whether_or_not_every_slot_holds_the_sensor():
    """The encoder skips the gather and scatter when every slot holds the sensor (a fast path for
    one ego decision); the other path must give the same values for the same instances."""
    model = build("a2maml").eval()
    td = random_batch(3, 4, 48, 48, 256, seed=4)
    for m in C.MODALITIES:
        td.set(C.available_key(m), torch.ones(3, 4, dtype=torch.bool))
    td.set(C.VALID, torch.ones(3, 4, dtype=torch.bool))
    for stage in model.pipeline[:2]:  # the two GaussianEncoders
        key_f, key_u = stage.out_keys
        with torch.no_grad():
            full = stage(td.clone())
            partial_in = td.clone()
            partial_in.set(C.available_key(stage.modality), torch.tensor([[True, True, False, True]] * 3))
            partial = stage(partial_in)
        keep = torch.tensor([0, 1, 3])
        assert torch.allclose(full.get(key_f)[:, keep], partial.get(key_f)[:, keep], atol=1e-5), stage.modality
        assert torch.allclose(full.get(key_u)[:, keep], partial.get(key_u)[:, keep], atol=1e-5), stage.modality
        assert (partial.get(key_u)[:, 2] == stage.bound).all()
