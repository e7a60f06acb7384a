"""Spatial (BEV) fusion and the feature_nll uncertainty objective."""
from __future__ import annotations

import math

import pytest
import torch

from a2maml import contract as C
from a2maml.metrics import EvalMetrics
from a2maml.models import equations as eq
from a2maml.models import stages as S
from a2maml.models.encoders import BEVNet, rasterise_bev
from a2maml.testing import random_batch
from tests.conftest import build

BEV = ["encoder/lidar=bev"]
EXTENT = (-16.0, 112.0, -48.0, 48.0)


def test_rasterise_bev_by_hand():
    # three returns of one cloud: two obstacle returns in one cell, one ground return, one outside
    pts = torch.tensor([[[1.0, 1.0, 0.5], [1.5, 0.5, 1.5], [5.0, -3.0, -2.0], [500.0, 0.0, 1.0]]])
    mask = torch.tensor([[True, True, True, True]])
    r = rasterise_bev(pts, mask, extent=(0.0, 8.0, -4.0, 4.0), cell=2.0, ground_z=-1.3)
    assert r.shape == (1, 3, 4, 4)
    # rows along x: x=1, 1.5 -> row 0; y=1, 0.5 -> column 2 (from y_min=-4)
    assert float(r[0, 1, 0, 2]) == pytest.approx(math.log(3.0))  # two obstacle returns
    assert float(r[0, 2, 0, 2]) == pytest.approx((1.5 + 1.3) / 2)  # highest above the ground, /2
    assert float(r[0, 0, 2, 0]) == pytest.approx(math.log(2.0))  # x=5 -> row 2, y=-3 -> column 0
    assert float(r.sum()) == pytest.approx(math.log(3.0) + 1.4 + math.log(2.0))  # nothing else
    # returns beyond the grid on any side count nothing (and index no other cloud's cells)
    far = torch.tensor([[[-50.0, 0.0, 0.0], [90.0, 0.0, 0.0], [4.0, -60.0, 0.0], [7.0, 70.0, 0.0]]]).repeat(2, 1, 1)
    assert float(rasterise_bev(far, torch.ones(2, 4, dtype=torch.bool), (0.0, 8.0, -4.0, 4.0), 2.0, -1.3).abs().sum()) == 0
    # masked returns count nothing
    assert float(rasterise_bev(pts, torch.zeros_like(mask), (0.0, 8.0, -4.0, 4.0), 2.0, -1.3).abs().sum()) == 0


def _rasterise_by_point(points, mask, extent, cell, ground_z):
    """The raster of rasterise_bev built one return at a time (the definition, slow)."""
    x0, x1, y0, y1 = extent
    h, w = int(round((x1 - x0) / cell)), int(round((y1 - y0) / cell))
    counts = torch.zeros(points.shape[0], 2, h, w)
    top = torch.zeros(points.shape[0], h, w)
    for k, cloud in enumerate(points):
        for (x, y, z), keep in zip(cloud.tolist(), mask[k].tolist()):
            if not keep:
                continue
            i, j = math.floor((x - x0) / cell), math.floor((y - y0) / cell)
            if 0 <= i < h and 0 <= j < w:
                counts[k, int(z - ground_z > 0), i, j] += 1
                if z - ground_z > 0:
                    top[k, i, j] = max(float(top[k, i, j]), float(torch.tensor(z) - ground_z))
    return torch.cat([torch.log1p(counts), top[:, None] / 2.0], dim=1)


def test_rasterise_bev_equals_its_definition_bit_for_bit():
    """The vectorised raster (one bincount, log1p by lookup, channels-last) gives exactly the
    values of the definition on clouds that overflow the grid and pile many returns in one cell."""
    g = torch.Generator().manual_seed(3)
    pts = torch.randn(3, 400, 3, generator=g) * torch.tensor([30.0, 30.0, 1.5]) + torch.tensor([40.0, 0.0, -1.0])
    pts[1, :150] = torch.tensor([5.1, 0.3, 0.4])  # 150 obstacle returns in one cell
    # 6 obstacle and 46 ground returns in two cells: counts where log(1 + c) and log1p(c) differ by a bit
    pts[2, :6], pts[2, 6:52] = torch.tensor([10.1, 5.3, 0.2]), torch.tensor([20.1, -7.7, -1.6])
    mask = torch.rand(3, 400, generator=g) > 0.2
    mask[:, :150] = True
    pts[0, 380:], mask[0, 380:] = float("nan"), False  # masked padding may hold anything
    fast = rasterise_bev(pts, mask, EXTENT, 2.0, -1.3)
    assert fast.shape == (3, 3, 64, 48) and fast.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(fast, _rasterise_by_point(pts, mask, EXTENT, 2.0, -1.3))
    empty = rasterise_bev(torch.zeros(2, 0, 3), torch.zeros(2, 0, dtype=torch.bool), EXTENT, 2.0, -1.3)
    assert empty.shape == (2, 3, 64, 48) and float(empty.abs().sum()) == 0


def test_bev_grid_must_cover_the_ego_and_be_well_formed():
    with pytest.raises(ValueError, match="does not cover the ego"):
        BEVNet(bev_extent=(10.0, 50.0, -10.0, 10.0))
    # the ego's cell is [x0, x0 + cell): a grid may start at the ego, but not end there
    assert BEVNet(bev_extent=(0.0, 40.0, 0.0, 16.0)).map_shape == (5, 2)
    for ends_at_the_ego in ((-40.0, 0.0, -8.0, 8.0), (0.0, 40.0, -16.0, 0.0)):
        with pytest.raises(ValueError, match="does not cover the ego"):
            BEVNet(bev_extent=ends_at_the_ego)
    with pytest.raises(ValueError, match="encoder.lidar.extent"):
        BEVNet(bev_extent=(10.0, -5.0, -10.0, 10.0))
    with pytest.raises(ValueError, match="encoder.lidar.extent"):
        build("a2maml", 4, [*BEV, "encoder.lidar.extent=[0.0,10.0]"])


def test_bev_strides_set_the_map_and_are_checked():
    assert BEVNet(bev_strides=(2, 2, 1)).map_shape == (16, 12)
    assert BEVNet(bev_strides=(2, 2, 2)).map_shape == (8, 6)
    with pytest.raises(ValueError, match="encoder.lidar.strides"):
        BEVNet(bev_strides=(1, 2))
    with pytest.raises(ValueError, match="encoder.lidar.strides"):
        build("a2maml", 4, [*BEV, "encoder.lidar.strides=[1,3,2]"])


def test_channels_last_encoders_equal_the_default_layout():
    """The CNNs run channels-last for speed (docs/benchmarks.md); the values must be those of the
    same weights in the default layout, in training (batch statistics) and in evaluation."""
    from a2maml.models.encoders import SmallCNN
    torch.manual_seed(0)
    pixels = torch.randn(6, 3, 48, 48)
    pts, mask = torch.randn(6, 300, 3) * 0.6, torch.rand(6, 300) > 0.2
    for net, run in ((SmallCNN(), lambda n, fmt: n(pixels.contiguous(memory_format=fmt))),
                     (BEVNet(), lambda n, fmt: n.net(rasterise_bev(pts * 50, mask, EXTENT, 2.0, -1.3)
                                                     .contiguous(memory_format=fmt)))):
        for training in (True, False):
            net.train(training)
            layer = net.net
            assert next(layer.parameters()).is_contiguous(memory_format=torch.channels_last)
            fast = run(net, torch.channels_last)
            layer.to(memory_format=torch.contiguous_format)
            plain = run(net, torch.contiguous_format)
            layer.to(memory_format=torch.channels_last)
            assert torch.allclose(fast, plain, rtol=1e-4, atol=1e-4 * float(plain.abs().max()))


@pytest.mark.parametrize("method", ["a2maml", "v2x_vit"])
def test_folding_batch_norm_keeps_every_output_and_leaves_the_model_trainable(method):
    """a2maml.models.inference.fold_batch_norm (the drive's model): every float output of a
    trained-statistics model in eval mode is the same up to rounding, the copy has no BatchNorm
    left in a conv block, and the original still has its BatchNorms and trains."""
    from a2maml.models.inference import fold_batch_norm
    from trainers.experiment import build_model, compose

    torch.manual_seed(0)
    model = build_model(compose(["preset=quick", f"method={method}"]), 4)
    with torch.no_grad():  # running statistics away from their initial 0 / 1
        for seed in range(3):
            model(random_batch(6, 4, 48, 48, 256, seed=seed))
    model.eval()
    folded = fold_batch_norm(model)
    norms = lambda m: sum(isinstance(x, torch.nn.BatchNorm2d) for x in m.modules())
    assert norms(folded) == 0 < norms(model)
    batch = random_batch(5, 4, 48, 48, 256, seed=7)
    with torch.no_grad():
        a, b = model(batch.clone()), folded(batch.clone())
    keys = [k for k in a.keys(True, True) if a.get(k).is_floating_point()]
    assert keys
    for k in keys:
        x, y = a.get(k), b.get(k)
        assert torch.allclose(x, y, rtol=1e-4, atol=1e-4 * max(1.0, float(x.abs().max()))), k
    model.train()
    before = next(p for n, p in model.named_parameters() if "net.1" in n or "bn" in n).clone()
    loss = sum(model.losses(model(random_batch(6, 4, 48, 48, 256, seed=9))).values())
    loss.backward()
    assert all(p.grad is not None for n, p in model.named_parameters() if p.requires_grad and ".net.1." in n)
    assert torch.equal(before, next(p for n, p in model.named_parameters() if "net.1" in n or "bn" in n))


def test_map_encoder_needs_ego_frame_and_refuses_pose_embedding():
    with pytest.raises(ValueError, match="encoder.lidar.ego_frame"):
        build("a2maml", 4, [*BEV, "encoder.lidar.ego_frame=false"])
    with pytest.raises(ValueError, match="pose_embedding"):
        build("a2maml", 4, [*BEV, "method.pose_embedding=true"])
    with pytest.raises(ValueError, match="uncertainty_objective"):
        build("a2maml", 4, ["method.uncertainty_objective=nll"])


def test_map_features_and_token_are_the_global_average_of_the_u_map():
    model = build("a2maml", 4, BEV).eval()
    enc = next(s for s in model.pipeline if isinstance(s, S.GaussianEncoder) and s.modality == "lidar")
    c, h, w = enc.map_shape
    assert (c, h, w) == (8, 16, 12)
    with torch.no_grad():
        out = model(random_batch(3, 4))
    u = out.get(C.log_var_key("lidar"))
    assert u.shape == (3, 4, c * h * w)
    torch.testing.assert_close(out.get(C.rho_key("lidar")), u.view(3, 4, c, h, w).mean((-1, -2, -3)))
    # a missing LiDAR: f = 0 and u = +bound over the whole map
    missing = ~out.get(C.available_key("lidar"))
    if missing.any():
        assert float(out.get(C.feature_key("lidar"))[missing].abs().max()) == 0.0
        assert bool((u[missing] == enc.bound).all())


def _aggregate(f_map, u_map, z):
    """BayesianAggregation over one map modality next to a vector modality."""
    b, a, d = f_map.shape
    td = random_batch(b, a)
    td.set(C.feature_key("lidar"), f_map)
    td.set(C.log_var_key("lidar"), u_map)
    td.set(C.feature_key("rgb"), torch.randn(b, a, 5))
    td.set(C.log_var_key("rgb"), torch.randn(b, a, 5))
    td.set(C.select_key("lidar"), z)
    td.set(C.select_key("rgb"), torch.ones(b, a))
    return S.BayesianAggregation(["rgb", "lidar"], bound=6.0)(td)


def test_per_cell_aggregation_equals_the_closed_form_on_random_maps():
    g = torch.Generator().manual_seed(3)
    b, a, d = 4, 3, 2 * 5 * 4
    f, u = torch.randn(b, a, d, generator=g), torch.randn(b, a, d, generator=g) * 2
    z = (torch.rand(b, a, generator=g) > 0.4).float()
    z[:, 0] = 1
    out = _aggregate(f, u, z)
    w = z[..., None] * torch.exp(-u)
    torch.testing.assert_close(out.get(C.fused_key("lidar", "feature")), (w * f).sum(1) / w.sum(1))
    torch.testing.assert_close(out.get(C.fused_key("lidar", "log_var")), -torch.log(w.sum(1)))
    assert out.get(C.fused_key("rgb", "feature")).shape == (b, 5)  # the vector modality beside it


def test_a_cell_only_a_collaborator_sees_takes_the_collaborators_feature():
    b, a, d = 1, 2, 6
    f = torch.stack([torch.full((d,), -1.0), torch.arange(d, dtype=torch.float32)])[None]
    u = torch.zeros(b, a, d)
    u[0, 0, 2:4] = 6.0  # the ego cannot see cells 2 and 3 (u at the bound) ...
    u[0, 1, [0, 1, 4, 5]] = 6.0  # ... the collaborator sees only them
    fused = _aggregate(f, u, torch.ones(b, a)).get(C.fused_key("lidar", "feature"))[0]
    assert fused[2:4].tolist() == pytest.approx([2.0, 3.0], abs=0.02)
    assert fused[[0, 1, 4, 5]].tolist() == pytest.approx([-1.0] * 4, abs=0.02)


@pytest.mark.parametrize("method", ["a2maml", "a2maml_wo_selection", "v2x_vit", "when2com"])
def test_permuting_collaborators_leaves_the_output_unchanged(method):
    torch.manual_seed(0)
    model = build(method, 4, BEV).eval()
    td = random_batch(4, 4, p_missing=0.0, seed=5)
    perm = torch.tensor([0, 3, 1, 2])
    shuffled = td.clone()
    shuffled.set(C.AGENTS, td.get(C.AGENTS)[:, perm])
    with torch.no_grad():
        a, b = model(td.clone()).get(C.LOGIT), model(shuffled).get(C.LOGIT)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


METHODS = ["a2maml", "a2maml_wo_selection", "a2maml_wo_bayesian", "a2maml_wo_both", "single_agent", "v2vnet",
           "who2com", "when2com", "v2x_vit"]


# the concatenation ablations fix the number of agent slots when built: only their own count
CASES = [(m, a) for m in METHODS for a in (1, 2, 4) if a == 4 or m not in ("a2maml_wo_bayesian", "a2maml_wo_both")]


@pytest.mark.parametrize("method,agents", CASES)
def test_every_method_runs_on_the_map_encoder(method, agents):
    model = build(method, agents, BEV)
    td = random_batch(3, agents, p_missing=0.5, seed=agents)
    out = model.train()(td.clone())
    loss = sum(model.losses(out).values())
    loss.backward()
    assert torch.isfinite(loss)
    with torch.no_grad():
        logit = model.eval()(td.clone()).get(C.LOGIT)
    assert logit.shape == (3,) and bool(torch.isfinite(logit).all())


def test_lidar_only_map_model():
    model = build("a2maml", 4, [*BEV, "encoder.modalities=[lidar]"]).eval()
    with torch.no_grad():
        out = model(random_batch(2, 4, modalities=("lidar",)))
    assert bool(torch.isfinite(out.get(C.LOGIT)).all())


def test_package_size_counts_the_map():
    model = build("a2maml_wo_selection", 4, BEV).eval()
    td = random_batch(2, 4, p_missing=0.0)
    with torch.no_grad():
        out = model(td)
    # every linked collaborator sends f and u of both modalities: rgb 64 values, lidar 8 x 16 x 12
    per_link = 2 * (64 + 8 * 16 * 12) * model.cfg.bytes_per_value
    link = out.get(C.LINK)
    assert out.get(C.PACKAGE_BYTES)[link].unique().tolist() == [float(per_link)]


def test_feature_nll_value_and_gradient_by_hand():
    f = torch.tensor([[1.0, 2.0]], requires_grad=True)
    f_clean = torch.tensor([[1.0, 0.0]])
    u = torch.tensor([[0.0, math.log(4.0)]], requires_grad=True)
    loss = eq.feature_nll(u, f, f_clean)  # mean(0 * 1 + 0, 4 * 1/4 + ln 4)
    assert float(loss.detach()) == pytest.approx((1 + math.log(4.0)) / 2)
    loss.sum().backward()
    # d/du (e exp(-u) + u) / 2 = (1 - e exp(-u)) / 2: 1/2 where the error is 0, 0 at u = ln e
    assert u.grad[0].tolist() == pytest.approx([0.5, 0.0])
    assert f.grad is None or float(f.grad.abs().sum()) == 0.0  # the error is detached: f learns nothing here


def test_feature_nll_needs_the_clean_copy_while_training():
    model = build("a2maml", 4, [*BEV, "method.uncertainty_objective=feature_nll"]).train()
    out = model(random_batch(2, 4, clean_copy=False))
    with pytest.raises(KeyError, match="clean"):
        model.losses(out)


def test_feature_nll_target_is_the_encoder_on_the_clean_input():
    from trainers.trainer import clean_sensor_copy

    model = build("a2maml", 4, [*BEV, "method.uncertainty_objective=feature_nll"]).eval()
    td = random_batch(3, 4, p_missing=0.0, clean_copy=False)
    clean = clean_sensor_copy(td)
    with torch.no_grad():
        reference = model(td.clone()).get(C.feature_key("lidar"))
        broken = td.clone()
        broken.set((C.AGENTS, "lidar", "mask"), torch.zeros_like(td.get(C.LIDAR_MASK)))  # every LiDAR blacked out
        broken.set(C.CLEAN, clean)
        out = model(broken)
        targets = dict(zip(model.modalities, model.objective.terms["uncertainty"].clean_features(out)))
    torch.testing.assert_close(targets["lidar"], reference)
    assert not torch.allclose(out.get(C.feature_key("lidar")), reference)


def test_rho_auroc_by_hand():
    td = random_batch(2, 3, p_missing=0.0)
    out = build("a2maml", 3).eval()(td)
    link = out.get(C.LINK)
    link[:] = torch.tensor([[False, True, True], [False, True, True]])
    out.set(C.LINK, link)
    # collaborator tokens 1, 5 | 2, 4; corrupted (ray_drop, blackout) are the 5 and the 4 -> AUROC 1
    out.set(C.rho_key("lidar"), torch.tensor([[0.0, 1.0, 5.0], [0.0, 2.0, 4.0]]))
    out.set(C.corrupted_key("lidar"), torch.tensor([[False, False, True], [False, False, True]]))
    out.set(C.corruption_type_key("lidar"), torch.tensor([[-1, -1, 0], [-1, -1, 1]], dtype=torch.int8))
    out.set(C.rho_key("rgb"), torch.tensor([[0.0, 3.0, 1.0], [0.0, 2.0, 4.0]]))
    out.set(C.corrupted_key("rgb"), torch.tensor([[False, True, False], [False, False, True]]))
    out.set(C.corruption_type_key("rgb"), torch.tensor([[-1, 2, -1], [-1, -1, 2]], dtype=torch.int8))
    m = EvalMetrics(["rgb", "lidar"])
    m.update(out)
    res = m.compute()
    assert res["rho_auroc_lidar"] == 1.0 and res["rho_auroc_lidar_ray_drop"] == 1.0
    assert res["rho_auroc_lidar_blackout"] == 1.0
    # rgb: corrupted 3, 4 against clean 1, 2 -> 1.0; noise and blur never drawn -> NaN
    assert res["rho_auroc_rgb"] == 1.0 and math.isnan(res["rho_auroc_rgb_gaussian_noise"])
    out.set(C.rho_key("rgb"), torch.tensor([[0.0, 1.0, 3.0], [0.0, 2.0, 4.0]]))  # corrupted 1, 4 vs 3, 2
    m = EvalMetrics(["rgb", "lidar"])
    m.update(out)
    assert m.compute()["rho_auroc_rgb"] == 0.5


def test_oracle_selection_accepts_exactly_the_clean_eligible_sensors():
    from a2maml.methods import ORACLE_METHODS

    assert "a2maml_oracle" in ORACLE_METHODS
    model = build("a2maml_oracle", 4).eval()
    td = random_batch(6, 4, seed=2)
    g = torch.Generator().manual_seed(1)
    for m in C.MODALITIES:
        td.set(C.corrupted_key(m), torch.rand(6, 4, generator=g) > 0.5)
    with torch.no_grad():
        out = model(td.clone())
    elig = S.eligible(out, list(C.MODALITIES))
    for i, m in enumerate(C.MODALITIES):
        z = out.get(C.select_key(m)) > 0
        want = elig[..., i] & ~td.get(C.corrupted_key(m))
        assert z[:, 1:].tolist() == want[:, 1:].tolist()
        assert z[:, 0].tolist() == td.get(C.available_key(m))[:, 0].tolist()  # the ego keeps its own
    assert not model.uses_tokens  # it needs no tokens, so none are sent
    metrics = EvalMetrics(list(C.MODALITIES))
    metrics.update(out)
    res = metrics.compute()
    for m in C.MODALITIES:  # per modality, from the ground-truth flags
        assert res[f"accept_rate_{m}_clean"] == 1.0 and res[f"accept_rate_{m}_corrupted"] == 0.0
    assert res["accept_rate_clean"] == 1.0 and res["accept_rate_corrupted"] == 0.0


def test_feature_nll_error_is_relative_to_the_clean_spread():
    from a2maml.objectives import clean_spread

    f_clean = torch.tensor([[[0.0, 2.0], [2.0, 0.0], [4.0, 4.0]]])  # [B=1, A=3, D=2]
    have = torch.tensor([[True, True, False]])
    assert float(clean_spread(f_clean, have)) == pytest.approx(2.0)  # var of (0, 2) and (2, 0) = 2, 2
    assert float(clean_spread(f_clean, torch.tensor([[True, False, False]]))) == 1.0  # one source: no spread
    # scaling the features by 10 leaves the optimal u unchanged: the error is relative
    u = torch.zeros(1, 2)
    small = eq.feature_nll(u, torch.tensor([[1.0, 1.0]]), torch.zeros(1, 2), scale=2.0)
    large = eq.feature_nll(u, torch.tensor([[10.0, 10.0]]), torch.zeros(1, 2), scale=200.0)
    torch.testing.assert_close(small, large)


def test_feature_nll_training_end_to_end_keeps_features_informative(tmp_path, data_cache):
    """The trainer hands the clean copy to the loss; after training the LiDAR maps still vary
    across frames (no collapse onto a constant), and every loss term stayed finite."""
    from omegaconf import OmegaConf

    from a2maml.data.sources import load_data
    from tests.conftest import TINY, compose_config
    from trainers.experiment import load_run
    from trainers.train import run

    cfg = compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={tmp_path / 'run'}", *BEV,
                          "method.uncertainty_objective=feature_nll", "method.policy_warmup_epochs=1"])
    metrics = run(cfg)
    assert 0.0 <= metrics["auroc"] <= 1.0 and "rho_auroc_lidar" in metrics
    model = load_run(tmp_path / "run").model
    with torch.no_grad():
        out = model(load_data(cfg.data, cfg.scenario).test[:64])
    have = out.get(C.available_key("lidar")) & out.get(C.VALID)
    f = out.get(C.feature_key("lidar"))[have]
    assert f.shape[0] > 4 and float(f.std(0).mean()) > 1e-3
    assert OmegaConf.load(tmp_path / "run" / "config.yaml").method.uncertainty_objective == "feature_nll"


@pytest.mark.parametrize("rank", ["policy", "rho", "random", "oracle"])
def test_a_budget_caps_the_collaborators_each_ranking_keeps(rank):
    """methods.base.selection_budget: at most K collaborators per modality reach the fusion, the
    package shrinks to match, the ranking decides which, and leaving the context restores it."""
    from a2maml.methods.base import selection_budget
    from a2maml.contract import select_key

    model = build("a2maml_wo_selection", 4).eval()
    td = random_batch(batch=6, agents=4, p_missing=0.0, clean_copy=False)
    td.set(C.IN_RANGE, td.get(C.VALID))
    for m in C.MODALITIES:  # agent 1 corrupted in every frame: the oracle must skip it
        flag = torch.zeros(6, 4, dtype=torch.bool)
        flag[:, 1] = True
        td.set(C.corrupted_key(m), flag)
    full = model(td.clone())
    with selection_budget(model, 1, rank):
        capped = model(td.clone())
    again = model(td.clone())
    for m in C.MODALITIES:
        z_full, z_cap = full.get(select_key(m)), capped.get(select_key(m))
        assert bool((z_cap[:, 1:].sum(1) <= 1).all()) and bool((z_cap <= z_full).all())
        assert torch.equal(z_cap[:, 0], z_full[:, 0])  # the ego keeps its own
        if rank == "oracle":
            assert not bool(z_cap[:, 1].any())
        assert torch.equal(again.get(select_key(m)), z_full)  # restored
    assert capped.get(C.PACKAGE_BYTES).sum() < full.get(C.PACKAGE_BYTES).sum()


def test_budgets_are_checked_and_only_put_on_methods_that_select():
    from a2maml.methods.base import selection_budget
    from a2maml.evaluation import check_budgets, evaluate_budgets

    with pytest.raises(ValueError, match="unknown eval.budget_ranks \\['best'\\]"):
        check_budgets([1], ["best"])
    with pytest.raises(ValueError, match="eval.budgets must be numbers of collaborator modalities >= 0"):
        check_budgets([-1], ["rho"])
    v2x = build("v2x_vit", 4)
    with pytest.raises(ValueError, match="has no selection stage"):
        with selection_budget(v2x, 1):
            pass
    assert evaluate_budgets(v2x, None, None, torch.device("cpu"), [1], ["rho"]) == {}


def test_a_budget_above_the_fleet_is_the_plain_evaluation_under_the_same_stream():
    """With more slots than collaborators the budget changes nothing: the metrics equal those of
    evaluate_method under the same corruption stream (here not the test stream's)."""
    from a2maml.data.corruption import CorruptionConfig, SensorCorruption
    from a2maml.evaluation import evaluate_budgets, evaluate_method

    torch.manual_seed(0)
    model = build("a2maml", 4).eval()
    td = random_batch(24, 4, height=24, width=24, points=96, seed=2)
    corruption = SensorCorruption(CorruptionConfig(p=0.5))
    plain = evaluate_method(model, td, corruption, torch.device("cpu"), stream=3)
    budget = evaluate_budgets(model, td, corruption, torch.device("cpu"), [8], ["rho"], stream=3)
    for name in ("auroc", "adr", "package_size_kib", "accept_rate_corrupted"):
        assert budget[f"budget8_rho_{name}"] == pytest.approx(plain[name], nan_ok=True), name


def test_u_stats_feed_the_uncertainty_only_and_see_a_horizontal_blur():
    """encoder.rgb.u_stats: the backbone appends each block's spatial mean and std after its pooled
    feature; f is the feature of the plain backbone (same weights), only u reads the statistics;
    and the statistics differ between an image and its horizontally blurred copy."""
    from a2maml.models.encoders import GaussianHead, SmallCNN
    torch.manual_seed(0)
    plain, stats = SmallCNN(), SmallCNN(u_stats=True)
    stats.load_state_dict(plain.state_dict())  # the option adds no weights to the backbone
    plain.eval(), stats.eval()
    pixels = torch.randn(5, 3, 48, 48)
    h = stats(pixels)
    assert h.shape == (5, stats.out_dim + stats.stats_dim) and stats.stats_dim == 2 * (16 + 32 + 64)
    assert torch.allclose(h[:, :stats.out_dim], plain(pixels), atol=1e-6)
    head = GaussianHead(stats.out_dim, 8, 6.0, stats.stats_dim)
    f, u = head(h)
    h2 = h.clone()
    h2[:, stats.out_dim:] += 1.0  # other statistics: f must not move, u must
    f2, u2 = head(h2)
    assert torch.equal(f, f2) and not torch.allclose(u, u2)
    blurred = torch.nn.functional.avg_pool2d(pixels, (1, 9), stride=1, padding=(0, 4))
    first_block_std = slice(stats.out_dim + 16, stats.out_dim + 32)
    assert not torch.allclose(stats(blurred)[:, first_block_std], h[:, first_block_std], atol=1e-2)
    stats.train()
    black = torch.zeros(4, 3, 48, 48)  # a blacked-out camera: channels constant over the image, std 0
    head(stats(black))[1].sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in stats.parameters() if p.grad is not None)


def test_u_stats_is_built_into_the_model_and_refused_where_it_cannot_apply():
    model = build("a2maml", 3, ["encoder.rgb.u_stats=true"])
    enc = next(m for m in model.modules() if isinstance(m, S.GaussianEncoder) and m.modality == "rgb")
    assert enc.head.log_var.in_features == enc.head.mean.in_features + enc.backbone.stats_dim > enc.head.mean.in_features
    td = random_batch(batch=3, agents=3)
    out = model(td)
    assert torch.isfinite(out.get(C.LOGIT)).all()
    with pytest.raises(ValueError, match="encoder.rgb.u_stats"):
        build("a2maml", 3, ["encoder/rgb=resnet18", "encoder.feature_dim=512", "encoder.rgb.u_stats=true"])


def test_u_hidden_puts_a_relu_layer_in_u_only_and_refuses_a_negative_width():
    """encoder.rgb.u_hidden: u's head gets one hidden ReLU layer (u can then be non-monotone in the
    image statistics); f's head and the backbone are untouched; 0 is the linear head of earlier runs."""
    linear = build("a2maml", 3, [])
    hidden = build("a2maml", 3, ["encoder.rgb.u_hidden=32"])
    enc_l, enc_h = (next(m for m in mdl.modules() if isinstance(m, S.GaussianEncoder) and m.modality == "rgb")
                    for mdl in (linear, hidden))
    assert isinstance(enc_l.head.log_var, torch.nn.Linear)
    first, act, last = enc_h.head.log_var
    assert isinstance(act, torch.nn.ReLU) and first.out_features == 32 == last.in_features
    assert first.in_features == enc_l.head.log_var.in_features and last.out_features == enc_l.head.log_var.out_features
    assert enc_h.head.mean.weight.shape == enc_l.head.mean.weight.shape
    out = hidden(random_batch(batch=3, agents=3))
    assert torch.isfinite(out.get(C.LOGIT)).all()
    u = out.get(C.log_var_key("rgb"))
    assert (u.abs() <= enc_h.bound).all()
    with pytest.raises(ValueError, match="encoder.rgb.u_hidden"):
        build("a2maml", 3, ["encoder.rgb.u_hidden=-1"])
