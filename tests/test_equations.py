"""The paper's equations (a2maml/models/equations.py) against hand computations."""
from __future__ import annotations

import math

import pytest
import torch

from a2maml.models import equations as eq


def test_token_is_the_mean_of_u():
    u = torch.tensor([[[0.0, 2.0, 4.0], [1.0, 1.0, 4.0]]])  # [B=1, A=2, D=3]
    assert eq.uncertainty_token(u).tolist() == [[2.0, 2.0]]


def test_pairwise_logits_by_hand():
    # one modality, hidden width 1: h = relu(rho_ego * 1 + rho_i * (-1)); logits = [0, 2h + 0.5]
    w1 = torch.tensor([[[1.0], [-1.0]]])
    b1, w2, b2 = torch.zeros(1, 1), torch.tensor([[[0.0, 2.0]]]), torch.tensor([[0.0, 0.5]])
    rho = torch.tensor([[[3.0], [1.0], [5.0]]])  # ego 3, collaborators 1 and 5
    logits = eq.pairwise_logits(rho, w1, b1, w2, b2)
    assert logits.shape == (1, 3, 1, 2)
    # ego: relu(3 - 3) = 0; collaborator 1: relu(3 - 1) = 2 -> 4.5; collaborator 2: relu(-2) = 0
    assert logits[0, :, 0, 1].tolist() == [0.5, 4.5, 0.5] and logits[..., 0].abs().sum() == 0


def test_select_is_argmax_at_evaluation_and_straight_through_while_training():
    logits = torch.tensor([[[[1.0, 0.0]], [[0.0, 1.0]], [[0.3, 0.2]]]], requires_grad=True)
    assert eq.select(logits, 1.0, training=False).flatten().tolist() == [0.0, 1.0, 0.0]
    torch.manual_seed(0)
    z = eq.select(logits, 1.0, training=True)
    assert set(z.flatten().tolist()) <= {0.0, 1.0}
    z.sum().backward()  # straight through: the hard decision carries the softmax's gradient
    assert logits.grad is not None and logits.grad.abs().sum() > 0


def test_inverse_variance_fusion_by_hand():
    # two agents, one modality, one channel: f = (1, 3), u = (0, ln 3) -> w = (1, 1/3)
    f = torch.tensor([1.0, 3.0]).view(1, 2, 1, 1)
    u = torch.tensor([0.0, math.log(3.0)]).view(1, 2, 1, 1)
    fused, fused_u, present = eq.inverse_variance_fusion(f, u, torch.ones(1, 2, 1, 1), bound=5.0)
    assert float(fused) == pytest.approx((1 * 1 + 3 / 3) / (1 + 1 / 3))  # 1.5
    assert float(fused_u) == pytest.approx(-math.log(1 + 1 / 3))  # precisions add up
    assert present.tolist() == [[True]]
    # the second agent rejected: exactly the ego's feature and log-variance
    fused, fused_u, _ = eq.inverse_variance_fusion(f, u, torch.tensor([1.0, 0.0]).view(1, 2, 1, 1), bound=5.0)
    assert float(fused) == 1.0 and float(fused_u) == 0.0
    # nobody chosen: 0, the bound, not present; huge u never overflow to NaN
    fused, fused_u, present = eq.inverse_variance_fusion(f, u, torch.zeros(1, 2, 1, 1), bound=5.0)
    assert float(fused) == 0.0 and float(fused_u) == 5.0 and present.tolist() == [[False]]
    fused, _, _ = eq.inverse_variance_fusion(f, torch.tensor([-1e4, -1e4 + math.log(3.0)]).view(1, 2, 1, 1),
                                             torch.ones(1, 2, 1, 1), bound=5.0)
    assert float(fused) == pytest.approx(1.5, abs=1e-4)  # float32 holds 1e4 - ln 3 to about 5e-4


def test_budget_keeps_the_best_scored_accepted_collaborators_per_modality():
    # one frame, ego + 3 collaborators, 2 modalities
    select = torch.tensor([[[1., 1.], [1., 0.], [1., 1.], [0., 1.]]])
    score = torch.tensor([[[9., 9.], [0.2, 5.0], [0.7, 0.1], [0.9, 0.3]]])
    out = eq.budget_top_k(select, score, 1)
    # modality 0: accepted are agents 1, 2 -> keep agent 2 (0.7; agent 3 was rejected, its 0.9 does not count)
    # modality 1: accepted are agents 2, 3 -> keep agent 3 (0.3 > 0.1; agent 1's 5.0 was rejected)
    assert out.tolist() == [[[1., 1.], [0., 0.], [1., 0.], [0., 1.]]]
    assert eq.budget_top_k(select, score, 2).tolist() == select.tolist()  # no more than accepted: unchanged
    assert eq.budget_top_k(select, score, 0)[:, 1:].sum() == 0 and eq.budget_top_k(select, score, 0)[:, 0].sum() == 2
    ties = eq.budget_top_k(torch.ones(1, 4, 1), torch.zeros(1, 4, 1), 2)
    assert ties[0, :, 0].tolist() == [1., 1., 1., 0.]  # ties go to the lower slot


def test_pairwise_logits_bias_of_the_hidden_layer():
    # as test_pairwise_logits_by_hand with b1 = -1: collaborator 1 gives relu(3 - 1 - 1) = 1 -> 2.5
    w1 = torch.tensor([[[1.0], [-1.0]]])
    b1, w2, b2 = torch.full((1, 1), -1.0), torch.tensor([[[0.0, 2.0]]]), torch.tensor([[0.0, 0.5]])
    logits = eq.pairwise_logits(torch.tensor([[[3.0], [1.0], [5.0]]]), w1, b1, w2, b2)
    assert logits[0, :, 0, 1].tolist() == [0.5, 2.5, 0.5]


def test_select_at_evaluation_is_a_float_decision_and_a_tie_rejects():
    logits = torch.tensor([[[[0.4, 0.4]], [[0.0, 1.0]]]], dtype=torch.float64)
    z = eq.select(logits, 1.0, training=False)
    assert z.dtype == torch.float64 and z.flatten().tolist() == [0.0, 1.0]  # accept only if l_1 > l_0


def test_select_training_gradient_is_that_of_the_tempered_softmax():
    """Eq. 4 with temperature tau: the straight-through gradient is the Jacobian of
    softmax((l + g) / tau), with g the Gumbel noise F.gumbel_softmax draws for the seed."""
    base = torch.tensor([[[[0.5, -0.3]], [[0.2, 0.9]], [[-1.0, 0.4]]]])
    for tau in (0.5, 2.0):
        logits = base.clone().requires_grad_(True)
        torch.manual_seed(7)
        eq.select(logits, tau, training=True).sum().backward()
        ref = base.clone().requires_grad_(True)
        torch.manual_seed(7)
        g = -torch.empty_like(ref).exponential_().log()  # as torch.nn.functional.gumbel_softmax
        torch.softmax((ref + g) / tau, dim=-1)[..., 1].sum().backward()
        assert torch.allclose(logits.grad, ref.grad, atol=1e-6), tau


def test_budget_ties_go_to_the_lower_slot_in_a_large_fleet():
    # 40 accepted collaborators with equal scores: the budget keeps slots 1..k, whatever the sort
    out = eq.budget_top_k(torch.ones(2, 41, 1), torch.zeros(2, 41, 1), 5)
    assert out[:, 1:, 0].nonzero()[:, 1].tolist() == [0, 1, 2, 3, 4] * 2 and out[:, 0].sum() == 2


def test_budget_per_frame_is_the_budget_of_each_frame_alone():
    torch.manual_seed(0)
    select = (torch.rand(6, 5, 2) > 0.3).float()
    score = torch.randn(6, 5, 2)
    k = torch.tensor([0, 1, 2, 3, 4, 1])
    out = eq.budget_top_k(select, score, k)
    for b in range(6):
        assert out[b:b + 1].tolist() == eq.budget_top_k(select[b:b + 1], score[b:b + 1], int(k[b])).tolist()


def test_gumbel_top_k_keeps_at_most_k_eligible_sources_and_equals_eq4_without_a_binding_budget():
    torch.manual_seed(1)
    logits = torch.randn(64, 4, 2, 2)
    eligible = torch.rand(64, 4, 2) > 0.2
    k = torch.randint(0, 4, (64,))
    z = eq.gumbel_top_k_select(logits, 1.0, k, eligible)
    kept = z[:, 1:].sum(1)  # [B, M] collaborators kept per frame and modality
    assert bool((kept <= k[:, None]).all()) and bool((z[~eligible] == 0).all())
    # K = A-1 (every collaborator) binds nothing: Eq. 4's decision for the same noise draw
    torch.manual_seed(2)
    free = eq.gumbel_top_k_select(logits, 1.0, torch.full((64,), 3), eligible)
    torch.manual_seed(2)
    assert free.tolist() == (eq.select(logits, 1.0, training=True) * eligible).tolist()
    # the budget keeps the largest perturbed margins: a source with a far higher accept logit
    # than the others is the one kept under K = 1 whatever the noise
    strong = torch.zeros(1, 4, 1, 2)
    strong[0, 2, 0, 1] = 30.0
    strong[0, 1:, 0, 1] += 10.0  # every collaborator is accepted
    one = eq.gumbel_top_k_select(strong, 1.0, torch.tensor([1]), torch.ones(1, 4, 1, dtype=torch.bool))
    assert one[0, :, 0].tolist() == [1.0, 0.0, 1.0, 0.0]


def test_gumbel_top_k_gradient_reaches_only_the_kept_sources():
    logits = torch.zeros(1, 4, 1, 2)
    logits[0, 1:, 0, 1] = torch.tensor([12.0, 10.0, 11.0])  # all accepted; ranked 1, 3, 2 (noise < 2 apart rarely)
    logits.requires_grad_(True)
    torch.manual_seed(3)
    z = eq.gumbel_top_k_select(logits, 1.0, torch.tensor([2]), torch.ones(1, 4, 1, dtype=torch.bool))
    z.sum().backward()
    kept = z[0, 1:, 0] > 0
    grad = logits.grad[0, 1:, 0].abs().sum(-1)
    assert int(kept.sum()) == 2 and bool((grad[~kept] == 0).all()) and bool((grad[kept] > 0).all())


def test_the_policy_trains_under_budgets_on_the_share_of_frames_it_is_given():
    from a2maml import contract as C
    from a2maml.models import stages as S
    from a2maml.testing import random_batch

    td = random_batch(batch=400, agents=4, height=8, width=8, points=16, p_missing=0.0, seed=3)
    mods = list(C.MODALITIES)
    for key in (C.VALID, C.IN_RANGE, *(C.available_key(m) for m in mods)):
        td.set(key, torch.ones_like(td.get(key)))  # every collaborator eligible in every modality
    for m in mods:
        td.set(C.rho_key(m), torch.zeros(400, 4))
    budgeted = {}
    for share in (1.0, 0.5):
        torch.manual_seed(0)
        policy = S.SelectionPolicy(mods, train_budget=True, train_budget_share=share).train()
        with torch.no_grad():
            policy.b2.copy_(torch.tensor([[0.0, 30.0]]).repeat(len(mods), 1))  # every eligible source accepted
        out = policy(td.clone())
        kept = S.stack_keys(out, [C.select_key(m) for m in mods])[:, 1:].sum(1)  # [B, M]
        budgeted[share] = float((kept < 3).float().mean())  # frames whose K < 3 collaborators bound
    # K uniform in 0..3 binds 3 frames in 4; at share 0.5 half as many (400 frames: within 0.1)
    assert abs(budgeted[1.0] - 0.75) < 0.1 and abs(budgeted[0.5] - 0.375) < 0.1
    with pytest.raises(ValueError, match="method.train_budget_share"):
        S.SelectionPolicy(mods, train_budget=True, train_budget_share=0.0)


def test_beta_nll_weighs_each_element_by_its_detached_variance_and_keeps_the_minimiser():
    g = torch.Generator().manual_seed(0)
    f, f_clean = torch.randn(4, 6, generator=g), torch.randn(4, 6, generator=g)
    u = torch.randn(4, 6, generator=g)
    err = (f - f_clean).square() / 0.7
    plain = eq.feature_nll(u, f, f_clean, 0.7)
    assert torch.equal(plain, eq.feature_nll(u, f, f_clean, 0.7, beta=0.0))
    assert torch.allclose(plain, (err * torch.exp(-u) + u).mean(-1))
    beta = 0.5
    u_b = u.clone().requires_grad_(True)
    weighted = eq.feature_nll(u_b, f, f_clean, 0.7, beta=beta)
    assert torch.allclose(weighted, (torch.exp(beta * u) * (err * torch.exp(-u) + u)).mean(-1))
    weighted.sum().backward()
    # the weight is detached: the gradient is the plain NLL's, scaled by exp(beta u) per element
    u_p = u.clone().requires_grad_(True)
    eq.feature_nll(u_p, f, f_clean, 0.7).sum().backward()
    assert torch.allclose(u_b.grad, torch.exp(beta * u) * u_p.grad)
    # so the minimiser is the plain NLL's, u = log(err): the gradient vanishes there for any beta
    u_star = torch.log(err).requires_grad_(True)
    eq.feature_nll(u_star, f, f_clean, 0.7, beta=1.0).sum().backward()
    assert torch.allclose(u_star.grad, torch.zeros_like(u_star), atol=1e-6)


def test_beta_nll_is_refused_outside_zero_to_one_and_without_feature_nll():
    from tests.test_baselines import method_config
    from a2maml.methods import build_method
    for bad in (-0.1, 1.5):
        cfg, enc = method_config("a2maml", f"method.uncertainty_beta={bad}")
        with pytest.raises(ValueError, match="method.uncertainty_beta"):
            build_method(cfg, enc, 3)
    cfg, enc = method_config("a2maml", "method.uncertainty_beta=0.5", "method.uncertainty_objective=eq8")
    with pytest.raises(ValueError, match="method.uncertainty_beta.*feature_nll"):
        build_method(cfg, enc, 3)
