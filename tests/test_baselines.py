"""Every registered method trains, runs for any number of agents, and accounts its bandwidth.

Parametrised over the METHODS registry, so a new method is tested as soon as
it registers. Models are built from their Hydra yaml (method=<name>) with the
small encoder; inputs come from ``a2maml.testing.random_batch``. Plus crafted
checks that Who2com uses exactly one supporter at evaluation while When2com
can use none or several (docs/methods.md).
"""
from __future__ import annotations

import functools

import pytest
import torch
from trainers.experiment import compose
from omegaconf import OmegaConf
from tensordict import TensorDict
from torch import nn

from a2maml import contract as C
from a2maml.methods import METHODS, build_method
from a2maml.models import stages as S
from a2maml.testing import random_batch

TRAINED_AGENTS = 4
# the vector LiDAR encoder, for the tests whose hand computations assume D values per modality
# (the map encoder, the default, is covered for every method in tests/test_spatial.py)
VECTOR = "encoder/lidar=pointnet"
FUSED = (C.FUSED, "embedding")
SIZES = dict(height=16, width=16, points=64)  # random_batch image/point sizes (small_cnn pools globally)
SIZES_RGB = (3, 3, SIZES["height"], SIZES["width"])  # [frames, C, H, W] of one agent slot

# Projection + concatenation over agent slots fixes the number of slots: these
# methods run only with the A they were built for, and are not permutation invariant.
FIXED_SLOTS = {"a2maml_wo_bayesian", "a2maml_wo_both"}
# Parameters that get no gradient by design, per method (name substring -> why).
NO_GRADIENT_BY_DESIGN = {
    name: {".head.log_var": "agent-level baselines use the encoders' mean feature only; u is never read"}
    for name in ("v2vnet", "who2com", "when2com", "v2x_vit", "where2comm")
}


@functools.lru_cache(maxsize=None)
def method_config(name: str, *overrides: str):
    cfg = compose([f"method={name}", "encoder=small", *overrides])
    return OmegaConf.to_object(cfg.method), OmegaConf.to_object(cfg.encoder)


def build(name: str, num_agents: int = TRAINED_AGENTS, *overrides: str):
    torch.manual_seed(0)
    method_cfg, enc_cfg = method_config(name, *overrides)
    return build_method(method_cfg, enc_cfg, num_agents)


def batch(frames: int = 4, agents: int = TRAINED_AGENTS, seed: int = 0, **kw):
    return random_batch(frames, agents, seed=seed, **{**SIZES, **kw})


def run(model, td, train: bool):
    model.train(train)
    with torch.set_grad_enabled(train):
        return model(td.clone())


# ------------------------------------------------------------------ training
@pytest.mark.parametrize("name", sorted(METHODS))
def test_a_few_steps_give_finite_losses_and_gradients(name):
    model = build(name)
    exempt = NO_GRADIENT_BY_DESIGN.get(name, {})
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    td = batch(frames=6, seed=1)
    for step in range(3):
        out = run(model, td, train=True)
        loss = sum(model.losses(out).values())
        assert torch.isfinite(loss), (name, step)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for pname, p in model.named_parameters():
            reason = [why for part, why in exempt.items() if part in pname]
            if reason:  # no gradient, or exact zeros (a layer computed together with a used one)
                assert p.grad is None or not p.grad.any(), \
                    f"{name}: {pname} is listed as unused ({reason[0]}) but got a gradient"
                continue
            assert p.grad is not None, f"{name}: no gradient reaches {pname}"
            assert torch.isfinite(p.grad).all(), f"{name}: non-finite gradient in {pname}"
            if step == 0:
                assert p.grad.abs().sum() > 0, f"{name}: zero gradient on {pname}"
        optimizer.step()


# -------------------------------------------------------------------- shapes
@pytest.mark.parametrize("name", sorted(METHODS))
def test_runs_for_batch_1_and_3_and_1_to_6_agents(name):
    for agents in (1, 2, 4, 6):  # 6 > the 4 slots seen in training
        model = build(name, agents if name in FIXED_SLOTS else TRAINED_AGENTS)
        for frames in (1, 3):
            td = batch(frames, agents, seed=agents + frames)
            for train in (True, False):
                out = run(model, td, train)
                assert out.get("logit").shape == (frames,), (name, agents, frames)
                assert torch.isfinite(out.get("logit")).all(), (name, agents, frames, train)
                sizes = model.package_bytes(out)
                assert sizes.shape == (frames, agents)
                assert (sizes >= 0).all() and (sizes[:, 0] == 0).all()


def test_fixed_slot_ablations_refuse_other_agent_counts():
    model = build("a2maml_wo_both", TRAINED_AGENTS)
    with pytest.raises(ValueError, match="agent slots"):
        run(model, batch(2, TRAINED_AGENTS + 2), train=False)


@pytest.mark.parametrize("name", sorted(METHODS))
def test_missing_modalities_run(name):
    td = batch(frames=4, seed=3, p_missing=0.5)
    lidar, rgb = td.get((C.AGENTS, "lidar")), td.get((C.AGENTS, "rgb"))
    lidar.set("available", torch.zeros_like(lidar.get("available")))  # no LiDAR at all in frame 0
    lidar.get("available")[1:] = td.get(C.VALID)[1:]
    lidar.get("available")[1, 0] = False  # the ego lacks LiDAR in frame 1
    rgb.get("available")[2, 1:] = False  # no collaborator has a camera in frame 2
    lidar.set("mask", lidar.get("mask") & lidar.get("available")[..., None])
    model = build(name)
    for train in (True, False):
        out = run(model, td, train)
        assert torch.isfinite(out.get("logit")).all(), (name, train)
        assert torch.isfinite(model.package_bytes(out)).all()


# -------------------------------------------------------- invariance, determinism
@pytest.mark.parametrize("name", sorted(set(METHODS) - FIXED_SLOTS))
def test_permuting_collaborators_leaves_the_output_unchanged(name):
    model = build(name)
    td = batch(frames=5, agents=TRAINED_AGENTS, seed=4)
    order = torch.tensor([0, 3, 1, 2])
    permuted = td.clone()
    permuted.set(C.AGENTS, td.get(C.AGENTS)[:, order])
    out, out_p = run(model, td, False), run(model, permuted, False)
    torch.testing.assert_close(out_p.get("logit"), out.get("logit"), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(model.package_bytes(out_p), model.package_bytes(out)[:, order])


@pytest.mark.parametrize("name", sorted(METHODS))
def test_out_of_range_and_absent_agents_are_ignored(name):
    model = build(name)
    td = batch(frames=3, seed=9, p_missing=0.0)
    group = td.get(C.AGENTS)
    group.get("in_range")[:, 2] = False  # slot 2: a vehicle out of communication range
    group.get("valid")[:, 3] = False  # slot 3: padding
    group.get("in_range")[:, 3] = False
    poked = td.clone()
    g = torch.Generator().manual_seed(1)
    for slot in (2, 3):
        poked.get((C.AGENTS, "rgb", "pixels"))[:, slot] = torch.randint(0, 256, SIZES_RGB, generator=g,
                                                                         dtype=torch.uint8)
        poked.get(C.LIDAR_POINTS)[:, slot] *= -3.0
        poked.get(C.POSE)[:, slot] += 7.0
        poked.get(C.SPEED)[:, slot] += 3.0
    torch.testing.assert_close(run(model, poked, False).get("logit"), run(model, td, False).get("logit"))


@pytest.mark.parametrize("name", sorted(METHODS))
def test_evaluation_is_deterministic(name):
    model = build(name)
    td = batch(frames=3, seed=5)
    first, second = run(model, td, False), run(model, td, False)
    assert torch.equal(first.get("logit"), second.get("logit"))


# ------------------------------------------------------------ package sizes
@pytest.mark.parametrize("name", sorted(METHODS))
def test_package_bytes_zero_without_links(name):
    td = batch(frames=3, seed=6)
    td.get(C.AGENTS).get("in_range")[0, 1:] = False  # frame 0: nobody in range
    td.get(C.AGENTS).get("valid")[1, 1:] = False  # frame 1: nobody there
    td.get(C.AGENTS).get("in_range")[1, 1:] = False
    model = build(name)
    for train in (True, False):
        sizes = model.package_bytes(run(model, td, train))
        assert (sizes >= 0).all()
        assert (sizes[:2] == 0).all(), (name, sizes)
        if name == "single_agent":
            assert (sizes == 0).all()
        else:
            assert (sizes[2] > 0).any(), "frame 2 has linked collaborators: something must be received"


def test_package_bytes_follow_the_documented_convention():
    td = batch(frames=4, seed=7)
    links = (td.get(C.VALID) & td.get(C.IN_RANGE)).float()
    links[:, 0] = 0
    message = 2 * (64 + 1)  # M x D features + M availability flags, float32
    # blind: pose (3) + speed (1) + one availability flag per modality (2), no sensor data
    expected = {"v2vnet": message + 3, "v2x_vit": message + 5, "blind": 3 + 1 + 2}
    for name, values in expected.items():
        model = build(name, TRAINED_AGENTS, VECTOR)
        torch.testing.assert_close(model.package_bytes(run(model, td, False)), links * values * 4)
    for name in ("who2com", "when2com"):
        model = build(name, TRAINED_AGENTS, VECTOR)
        for train in (True, False):
            out = run(model, td, train)
            used = out.get((C.AGENTS, "link_used")).float()
            if train:
                assert torch.equal(used, links), "training is soft: every linked collaborator sends"
            torch.testing.assert_close(model.package_bytes(out), (links * 64 + used * message) * 4)


def test_who2com_evaluation_uses_exactly_one_linked_supporter():
    model = build("who2com")
    td = batch(frames=8, seed=8)
    td.get(C.AGENTS).get("in_range")[0, 1:] = False
    out = run(model, td, False)
    used = out.get((C.AGENTS, "link_used"))
    has_link = (td.get(C.VALID) & td.get(C.IN_RANGE))[:, 1:].any(1)
    assert torch.equal(used.sum(1), has_link.long())
    assert not used[:, 0].any()


# ---------------------------------------------- crafted Who2com vs When2com
class _Constant(nn.Module):
    def __init__(self, value):
        super().__init__()
        self.value = value

    def forward(self, x):
        return self.value.expand(*x.shape[:-1], -1)


class _FirstDims(nn.Module):
    def __init__(self, dims):
        super().__init__()
        self.dims = dims

    def forward(self, x):
        return x[..., : self.dims]


def _crafted(name: str, scores: list[float]):
    """The method's fusion stage rigged so score_j = embedding_j[0], and a frame with those scores."""
    model = build(name, TRAINED_AGENTS, VECTOR)
    stage = model.fusion.eval()
    handshake, key_dim = stage.handshake, stage.handshake.w_general.shape[0]
    query = torch.zeros(handshake.w_general.shape[1])
    query[0] = 1.0
    handshake.query_net, handshake.key_net = _Constant(query), _FirstDims(key_dim)
    with torch.no_grad():
        handshake.w_general.zero_()
        handshake.w_general[0, 0] = 1.0
    agents = len(scores)
    embedding = torch.randn(1, agents, model.cfg.fusion_dim, generator=torch.Generator().manual_seed(0))
    embedding[0, :, 0] = torch.tensor(scores)
    group = {"embedding": embedding, "valid": torch.ones(1, agents, dtype=torch.bool),
             "in_range": torch.ones(1, agents, dtype=torch.bool)}
    for m in model.modalities:
        group[m] = {"available": torch.ones(1, agents, dtype=torch.bool)}
    td = TensorDict({C.AGENTS: TensorDict(group, batch_size=[1, agents])}, batch_size=[1])
    return model, stage, td, key_dim


def _influence(stage, td, agent: int, key_dim: int) -> bool:
    """Does perturbing agent's message (outside its key dims, so scores stay) change the ego's fusion?"""
    base = stage(td.clone()).get(FUSED)
    poked = td.clone()
    poked.get((C.AGENTS, "embedding"))[0, agent, key_dim:] += 5.0
    return not torch.allclose(stage(poked).get(FUSED), base)


def test_who2com_crafted_uses_the_argmax_supporter_only():
    model, stage, td, key_dim = _crafted("who2com", [9.0, 1.0, 3.0, 2.0])  # the ego's own score is ignored
    out = stage(td.clone())
    assert torch.equal(out.get((C.AGENTS, "link_weight")), torch.tensor([[0.0, 0.0, 1.0, 0.0]]))
    assert [_influence(stage, td, j, key_dim) for j in (1, 2, 3)] == [False, True, False]
    assert model.package_bytes(out).tolist() == [[0.0, 64 * 4, (64 + 130) * 4, 64 * 4]]
    stage.train()
    soft = stage(td.clone()).get((C.AGENTS, "link_weight"))
    torch.testing.assert_close(soft[0, 1:], torch.tensor([1.0, 3.0, 2.0]).softmax(0))
    assert soft[0, 0] == 0


def test_when2com_crafted_can_use_no_collaborator():
    model, stage, td, key_dim = _crafted("when2com", [5.0, 0.0, 0.0, 0.0])  # the ego is confident
    out = stage(td.clone())
    weight = out.get((C.AGENTS, "link_weight"))
    assert weight[0, 0] > 0.2 and (weight[0, 1:] == 0).all()
    assert not any(_influence(stage, td, j, key_dim) for j in (1, 2, 3))
    assert (model.package_bytes(out)[0, 1:] == 64 * 4).all(), "keys only: no message is requested"


def test_when2com_crafted_can_use_several_collaborators_without_renormalising():
    model, stage, td, key_dim = _crafted("when2com", [0.0, 2.0, 2.0, -5.0])
    out = stage(td.clone())
    weight = out.get((C.AGENTS, "link_weight"))
    full = torch.tensor([0.0, 2.0, 2.0, -5.0]).softmax(0)
    torch.testing.assert_close(weight[0], full * (full > 0.2))  # ego (0.06) and agent 3 dropped, no renormalisation
    assert [_influence(stage, td, j, key_dim) for j in (0, 1, 2, 3)] == [False, True, True, False]
    assert out.get((C.AGENTS, "link_used"))[0].tolist() == [False, True, True, False]


# ------------------------------------------------------------ configuration
@pytest.mark.parametrize("name,selection,bayesian", [
    ("a2maml_wo_selection", False, True), ("a2maml_wo_bayesian", True, False), ("a2maml_wo_both", False, False)])
def test_ablation_presets_match_the_overrides(name, selection, bayesian):
    preset, _ = method_config(name)
    assert (preset.name, preset.selection, preset.bayesian_fusion) == (name, selection, bayesian)
    override, _ = method_config("a2maml", f"method.selection={str(selection).lower()}",
                                f"method.bayesian_fusion={str(bayesian).lower()}")
    assert {k: v for k, v in vars(override).items() if k != "name"} == \
        {k: v for k, v in vars(preset).items() if k != "name"}
    stages = [type(s) for s in build("a2maml", TRAINED_AGENTS, f"method.selection={str(selection).lower()}",
                                     f"method.bayesian_fusion={str(bayesian).lower()}").pipeline]
    assert (S.SelectionPolicy in stages) == selection and (S.BayesianAggregation in stages) == bayesian


def test_bandwidth_term_prices_the_expected_package_and_trains_the_policy():
    """loss_communication = comm_weight x E[KiB per link]: with accept probabilities forced to
    the hard decisions it equals the package (less the tokens); its gradient reaches pi_theta."""
    td = batch(frames=8, seed=3)
    model = build("a2maml")
    out = run(model, td, True)
    losses = model.losses(out)
    policy = next(s for s in model.pipeline if isinstance(s, S.SelectionPolicy))
    losses["loss_communication"].backward()
    assert policy.w2.grad is not None and policy.w2.grad.abs().sum() > 0
    for m in model.modalities:  # hard probabilities: the expectation is the package itself
        out.set(C.accept_prob_key(m), out.get(C.select_key(m)).detach())
    links = model.links(out)
    tokens = len(model.modalities) * 4
    package = (model.package_bytes(out).sum() - tokens * links.sum()) / links.sum() / 1024
    torch.testing.assert_close(model.losses(out)["loss_communication"].detach(), model.cfg.comm_weight * package)
    for name in ("a2maml_wo_selection", "single_agent"):  # nothing to choose: no bandwidth term
        other = build(name)
        assert "loss_communication" not in other.losses(run(other, td, True)).keys()


def policy_name(model) -> str:
    return next(n for n, m in model.named_modules() if m is model.policy) + "."


def test_selection_supervision_is_the_bce_towards_the_clean_sources_and_trains_only_the_policy():
    """method.selection_supervision: loss_selection = weight x BCE(accept prob, not corrupted) over
    the eligible collaborator links (the ego and ineligible slots excluded; a batch without flags
    counts as clean); its gradient reaches pi_theta and nothing upstream of the tokens' use."""
    td = batch(frames=8, seed=5)
    model = build("a2maml", TRAINED_AGENTS, "method.selection_supervision=0.5")
    out = run(model, td, True)
    flags = {m: torch.rand(out.get(C.accept_prob_key(m)).shape, generator=torch.Generator().manual_seed(1)) < 0.4
             for m in model.modalities}
    for m, f in flags.items():
        out.set(C.corrupted_key(m), f)
    loss = model.losses(out)["loss_selection"]
    links = S.eligible(out, model.modalities) & S.collaborator_links(out)[..., None]
    assert links[:, 0].sum() == 0 and links.sum() > 0
    prob = torch.stack([out.get(C.accept_prob_key(m)) for m in model.modalities], 2)[links]
    target = (~torch.stack([flags[m] for m in model.modalities], 2))[links].float()
    expected = -(target * prob.log() + (1 - target) * (1 - prob).log()).mean()
    torch.testing.assert_close(loss, 0.5 * expected)
    loss.backward()
    policy = model.policy
    assert policy.w1.grad is not None and policy.w1.grad.abs().sum() > 0
    others = [p.grad for n, p in model.named_parameters() if not n.startswith(policy_name(model))]
    assert others and all(g is None or g.abs().sum() == 0 for g in others)  # only pi_theta learns from the flags
    for m in model.modalities:  # no flags: every source counts as clean
        out.exclude(C.corrupted_key(m), inplace=True)
    clean = model.losses(out)["loss_selection"].detach()
    torch.testing.assert_close(clean, 0.5 * -prob.detach().log().mean())
    for name in ("a2maml_wo_selection", "single_agent", "a2maml_oracle"):  # no learned policy: no term
        other = build(name, TRAINED_AGENTS, "method.selection_supervision=0.5")
        assert "loss_selection" not in other.losses(run(other, td, True)).keys()
    assert "loss_selection" in build("a2maml").losses(run(build("a2maml"), td, True)).keys()  # on by default
    paper = build("a2maml", TRAINED_AGENTS, "method.selection_supervision=0")
    assert "loss_selection" not in paper.losses(run(paper, td, True)).keys()
    with pytest.raises(ValueError, match="method.selection_supervision must be a finite number >= 0"):
        build("a2maml", TRAINED_AGENTS, "method.selection_supervision=-1")


def test_evidence_objective_is_the_per_source_bottleneck_and_trains_every_part():
    """uncertainty_objective=evidence: loss_uncertainty = lambda x mean over available sources of
    0.5 (f^2 + e^u - u - 1) (zero at the prior f = 0, u = 0), plus a per-source BCE whose
    gradient reaches its read-out and the encoders' u (docs/method.md)."""
    td = batch(frames=6, seed=4)
    model = build("a2maml", TRAINED_AGENTS, "method.uncertainty_objective=evidence", VECTOR)
    out = run(model, td, True)
    losses = model.losses(out)
    assert set(losses.keys()) >= {"loss_task", "loss_evidence", "loss_uncertainty"}
    avail = S.eligible_sources(out, model.modalities)
    f = torch.stack([out.get(C.feature_key(m)) for m in model.modalities], 2)[avail]
    u = torch.stack([out.get(C.log_var_key(m)) for m in model.modalities], 2)[avail]
    kl = (0.5 * (f ** 2 + u.exp() - u - 1)).mean(-1).mean()
    torch.testing.assert_close(losses["loss_uncertainty"], model.cfg.uncertainty_weight * kl)
    sum(losses.values()).backward()
    assert all(w.grad.abs().sum() > 0 for w in model.objective.terms["uncertainty"].readout)
    log_var_grads = [p.grad for n, p in model.named_parameters() if ".head.log_var." in n]
    assert log_var_grads and all(g is not None and g.abs().sum() > 0 for g in log_var_grads)
    for m in model.modalities:  # at the prior the bottleneck costs nothing
        out.set(C.feature_key(m), torch.zeros_like(out.get(C.feature_key(m))))
        out.set(C.log_var_key(m), torch.zeros_like(out.get(C.log_var_key(m))))
    assert model.losses(out)["loss_uncertainty"].item() == 0.0
    with pytest.raises(ValueError, match="uncertainty_objective"):
        build("a2maml", TRAINED_AGENTS, "method.uncertainty_objective=kl")


def test_a2maml_variants_start_from_the_single_agent_weights():
    """Common random numbers: for one seed, the encoders, fusion and head of A2MAML and of every
    ablation are initialised exactly as the single-agent reference's; only their own stages differ."""
    reference = build("single_agent").state_dict()
    for name in ("a2maml", "a2maml_wo_selection", "a2maml_wo_bayesian", "a2maml_wo_both"):
        state = build(name).state_dict()
        shared = [k for k in state if k in reference]
        assert any(".head." in k for k in shared) and any("net." in k for k in shared), shared
        for k in shared:
            assert torch.equal(state[k], reference[k]), (name, k)


# ----------------------------------------------------------- V2X-ViT delay
def test_v2x_vit_encodes_delay_times_its_scale():
    """The delay code is V2X-ViT's sinusoid of delay x ``delay_scale`` (seconds -> 100 ms steps):
    with scale s a delay d gives the output of delay d * s at scale 1, and it is read at all."""
    from a2maml.methods.v2x_vit import V2XViTFusion, sinusoidal_encoding

    angles = torch.tensor([0.0, 1.0, 2.5])
    code = sinusoidal_encoding(angles, 4)  # channels: sin t, cos t, sin t/100, cos t/100
    expected = torch.stack([angles.sin(), angles.cos(), (angles / 100).sin(), (angles / 100).cos()], -1)
    torch.testing.assert_close(code, expected)

    torch.manual_seed(0)
    fusion = V2XViTFusion(16, 1, 2, 32, 0.0, 50.0, 10.0, 10.0).eval()
    td = batch(frames=3, agents=3)
    td.set(C.AGENT_EMBEDDING, torch.randn(3, 3, 16))
    delay = torch.tensor([[0.0, 0.1, 0.25], [0.0, 0.3, 0.05], [0.0, 0.2, 0.2]])

    def fused(d, scale):
        fusion.delay_scale = scale
        with torch.no_grad():
            return fusion(td.clone().set(C.DELAY, d)).get(C.FUSED_EMBEDDING)

    torch.testing.assert_close(fused(delay, 10.0), fused(delay * 10.0, 1.0))
    assert not torch.allclose(fused(delay, 10.0), fused(torch.zeros_like(delay), 10.0), atol=1e-4)
    torch.testing.assert_close(fused(delay.double(), 10.0), fused(delay, 10.0))  # any float, as the pose


def test_a_delay_that_is_not_a_float_per_agent_is_refused_by_name():
    model = build("v2x_vit").eval()
    td = batch()
    for wrong in (torch.zeros(4, TRAINED_AGENTS, dtype=torch.long), torch.zeros(4, TRAINED_AGENTS, 2)):
        with pytest.raises(ValueError, match=r"'agents', 'delay'.*expected a floating dtype with 2 dims"):
            model(td.clone().set(C.DELAY, wrong))


def test_balanced_selection_supervision_weighs_each_class_half_by_hand():
    """method.selection_supervision_balanced: the mean of the clean sources' mean BCE and the
    corrupted sources' mean BCE (one clean and three corrupted links: the clean one weighs 1/2, not
    1/4); a batch with one class only is that class's mean; ineligible links count for nothing."""
    from a2maml.models import equations as eq
    prob = torch.tensor([0.9, 0.2, 0.6, 0.3, 0.5])
    corrupted = torch.tensor([False, True, True, True, False])
    weight = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0])  # the last link is not eligible
    bce = -torch.where(corrupted, (1 - prob).log(), prob.log())
    torch.testing.assert_close(eq.selection_supervision(prob, corrupted, weight, balanced=True),
                               0.5 * bce[0] + 0.5 * bce[1:4].mean())
    torch.testing.assert_close(eq.selection_supervision(prob, corrupted, weight), bce[:4].mean())
    only_corrupted = torch.tensor([0.0, 1.0, 1.0, 1.0, 0.0])
    torch.testing.assert_close(eq.selection_supervision(prob, corrupted, only_corrupted, balanced=True),
                               bce[1:4].mean())
    model = build("a2maml", TRAINED_AGENTS, "method.selection_supervision_balanced=true")
    assert model.objective.terms["selection"].balanced
