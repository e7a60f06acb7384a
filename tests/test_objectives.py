"""The objective as modules (a2maml/objectives.py): each loss term reads only the keys it
declares, the weights are fixed at construction, and checkpoints written before the objective was a
module still load."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from a2maml import contract as C
from a2maml.methods import METHODS
from a2maml.models import stages as S
from a2maml.objectives import UNCERTAINTY_OBJECTIVES
from a2maml.testing import random_batch
from tests.conftest import build

CASES = [(m, []) for m in sorted(METHODS)] + [
    ("a2maml", [f"method.uncertainty_objective={o}"]) for o in UNCERTAINTY_OBJECTIVES] + [
    ("a2maml", ["method.hazard_weight=0.5"]), ("v2x_vit", ["method.hazard_weight=0.5"]),
    ("a2maml", ["method.selection_target=feature_error"]),
    ("a2maml", ["method.hazard_map_weight=1.0"]), ("v2vnet", ["method.hazard_map_weight=1.0"])]


def _batch():
    td = random_batch(4, 4, height=24, width=24, points=96, seed=3)
    for i, m in enumerate(C.MODALITIES):  # the diagnostic the hazard probe trains on
        td.set(C.hazard_visible_key(m), torch.rand(4, 4, generator=torch.Generator().manual_seed(i)) > 0.5)
    mask = td.get(C.LIDAR_MASK)  # the hazard map loss's target: some returns off the hazard
    td.set(C.LIDAR_HAZARD_HIT, mask & (torch.rand(mask.shape, generator=torch.Generator().manual_seed(9)) < 0.1))
    return td


@pytest.mark.parametrize("method,overrides", CASES, ids=[" ".join([m, *o]) for m, o in CASES])
def test_every_loss_term_reads_only_the_keys_it_declares(method, overrides):
    """The losses on the whole batch equal those on ``td.select(*objective.in_keys)``: a term that
    read an undeclared key would fail or change here."""
    torch.manual_seed(0)
    model = build(method, 4, overrides).train()
    torch.manual_seed(1)
    out = model(_batch())
    torch.manual_seed(2)
    full = model.losses(out)
    torch.manual_seed(2)
    declared = model.losses(out.select(*model.objective.in_keys, strict=False))
    assert set(full.keys()) == set(declared.keys()) and "loss_task" in full.keys()
    for k in full.keys():
        assert torch.equal(full[k], declared[k]), k
    outputs = {k for t in model.objective.terms.values() for k in t.out_keys}
    assert set(full.keys()) <= outputs  # what a term writes is what it declares


def test_loss_weights_are_checked_when_the_model_is_built():
    for key in ("uncertainty_weight", "comm_weight", "hazard_weight"):
        with pytest.raises(ValueError, match=key):
            build("a2maml", 4, [f"method.{key}=-0.1"])


def test_a_zero_bandwidth_weight_adds_no_term():
    assert "communication" not in build("a2maml", 4, ["method.comm_weight=0"]).objective.terms
    assert "communication" in build("a2maml", 4, ["method.comm_weight=0.001"]).objective.terms


def test_the_bandwidth_term_is_off_while_the_policy_warms_up():
    model = build("a2maml", 4, ["method.policy_warmup_epochs=1"]).train()
    out = model(_batch())
    model.set_epoch(0)  # warm-up: the policy accepts everything and pays nothing
    assert "loss_communication" not in model.losses(out).keys()
    model.set_epoch(1)
    assert "loss_communication" in model.losses(out).keys()


@pytest.mark.parametrize("objective", ["evidence", "feature_nll"])
def test_a_checkpoint_written_before_the_objective_was_a_module_still_loads(objective):
    """Older run directories hold the hazard probe and the evidence read-out as the method's own
    parameters (``hazard_probe.*``, ``evidence_weight.*``, ``evidence_bias``)."""
    overrides = [f"method.uncertainty_objective={objective}", "method.hazard_weight=0.3"]
    torch.manual_seed(0)
    trained = build("a2maml", 4, overrides)
    with torch.no_grad():
        for p in trained.objective.parameters():
            p.add_(torch.randn_like(p))
    old = {}
    for k, v in trained.state_dict().items():
        k = k.replace("objective.terms.hazard.probe.", "hazard_probe.")
        k = k.replace("objective.terms.uncertainty.readout.", "evidence_weight.")
        old[k.replace("objective.terms.uncertainty.bias", "evidence_bias")] = v
    assert any(k.startswith("hazard_probe.") for k in old)
    torch.manual_seed(5)
    fresh = build("a2maml", 4, overrides)
    fresh.load_state_dict(old)  # strict: every key found under its new name
    for k, v in trained.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v), k


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_runs_on_the_keys_its_stages_declare(method):
    """The pipeline on ``td.select(*pipeline.in_keys)`` (what its stages declare and no earlier
    stage writes) gives the same outputs as on the whole batch: a stage that read an undeclared
    key would fail or differ here."""
    torch.manual_seed(0)
    model = build(method, 4).eval()
    td = _batch()
    declared = model.pipeline.in_keys
    assert all(k not in declared for k in (C.LABEL, C.CLEAN)), declared  # never a model input
    # a declared key the batch lacks must be one the contract makes optional (a misspelt key
    # would otherwise pass, skipped by the non-strict select below)
    optional = [C.DELAY, *(C.corrupted_key(m) for m in C.MODALITIES)]
    absent = [k for k in declared if k not in td.keys(True, True)]
    assert all(k in optional for k in absent), f"{method} declares keys no batch has: {absent}"
    with torch.no_grad():
        full = model(td.clone())
        only = model(td.select(*declared, strict=False))  # (the oracle's flags are optional)
    for key in (C.LOGIT, C.PACKAGE_BYTES, C.LINK):
        assert torch.equal(full.get(key), only.get(key)), key


def test_a_model_asks_only_for_the_sensor_data_it_reads():
    """The sensor-blind control reads no pixel and no return, so a batch without them is fine for
    it; a model that encodes a modality refuses a batch without that modality by name."""
    td = _batch()
    agents = td.get(C.AGENTS)
    for m in C.MODALITIES:  # keep only the availability flags of each modality
        agents.set(m, agents.get(m).select("available"))
    with torch.no_grad():
        build("blind", 4).eval()(td.clone())
    no_lidar = _batch()
    no_lidar.get(C.AGENTS).del_("lidar")
    with pytest.raises(ValueError, match=r"reads the sensor data of \['rgb', 'lidar'\].*provide \['lidar'\]"):
        build("a2maml", 4).eval()(no_lidar)


def test_feature_nll_outside_training_reads_the_batch_itself_as_clean():
    """Evaluation batches carry no clean copy: the term then takes the batch's own features as the
    clean ones, which equals the term on a batch whose clean copy is its sensors; in training a
    batch without the copy is refused by name."""
    torch.manual_seed(0)
    model = build("a2maml", 4, ["method.uncertainty_objective=feature_nll"]).eval()
    with torch.no_grad():
        with_copy = model(_batch())
        without = model(_batch().exclude(C.CLEAN))
        a, b = model.losses(with_copy), model.losses(without)
    assert torch.isfinite(b["loss_uncertainty"]) and torch.equal(a["loss_uncertainty"], b["loss_uncertainty"])
    model.train()
    out = model(_batch().exclude(C.CLEAN))
    with pytest.raises(KeyError, match="clean sensor copy"):
        model.losses(out)


def test_clean_pass_norm_exact_gives_untouched_sources_no_error_and_broken_ones_the_own_pass_error():
    """method.clean_pass_norm=exact: a source the corruption stage flagged keeps the own-statistics
    clean pass's error (the same per-source loss as ``own``), an untouched one is its own target,
    so its feature_nll is mean(u) exactly (no BatchNorm coupling); the gradient reaches u."""
    from tensordict import TensorDict
    from trainers.trainer import clean_sensor_copy

    td = random_batch(8, seed=2)
    td.set(C.CLEAN, clean_sensor_copy(td))
    pixels = td.get(C.RGB_PIXELS).clone()
    pixels[:2] = 0  # frames 0-1: every camera blacked out and flagged, frames 2-7 untouched
    td.set(C.RGB_PIXELS, pixels)
    flags = torch.zeros(td.get(C.VALID).shape, dtype=torch.bool)
    flags[:2] = True
    td.set(C.corrupted_key("rgb"), flags)
    per = {}
    for norm in ("own", "exact"):
        torch.manual_seed(0)
        # the full clean pass (all): the one whose BatchNorm statistics equal own's
        model = build("a2maml", 4, [f"method.clean_pass_norm={norm}", "method.clean_pass_sources=all"]).train()
        torch.manual_seed(1)
        out = model(td.clone())
        term = model.objective.terms["uncertainty"]
        fs, us = term.features(out)
        avail = S.eligible_sources(out, model.modalities).float()
        per[norm] = term.per_source(out, fs, us, avail, TensorDict({}, batch_size=[]))
        if norm == "exact":
            u_mean = torch.stack([u.mean(-1) for u in us], -1)
            loss = term(out)["loss_uncertainty"]
    rgb = model.modalities.index("rgb")
    have = avail[..., rgb] > 0
    broken, untouched = have.clone(), have.clone()
    broken[2:], untouched[:2] = False, False
    assert broken.any() and untouched.any()
    torch.testing.assert_close(per["exact"][..., rgb][broken], per["own"][..., rgb][broken])
    torch.testing.assert_close(per["exact"][..., rgb][untouched], u_mean[..., rgb][untouched].detach())
    assert bool((per["own"][..., rgb][untouched] > u_mean[..., rgb][untouched] + 1e-6).any())  # own: coupling error
    lidar = model.modalities.index("lidar")  # no lidar flag set: every lidar source is untouched
    torch.testing.assert_close(per["exact"][..., lidar][avail[..., lidar] > 0],
                               u_mean[..., lidar][avail[..., lidar] > 0].detach())
    loss.backward()
    assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for n, p in model.named_parameters() if "log_var" in n)


@pytest.mark.parametrize("norm", ["own", "shared"])
def test_the_clean_pass_with_shared_batch_statistics_sees_no_error_on_untouched_sources(norm):
    """method.clean_pass_norm=shared: the clean pass normalises with the training pass's batch
    statistics, so a source the corruption left alone has exactly its training-pass feature, while
    a blacked-out one differs; with its own statistics every source differs (the blackout shifts
    the batch's statistics), and the clean pass moves the running statistics."""
    from trainers.trainer import clean_sensor_copy

    torch.manual_seed(0)
    model = build("a2maml", 4, [f"method.clean_pass_norm={norm}"])
    model.train()
    td = random_batch(8, seed=2)
    td.set(C.CLEAN, clean_sensor_copy(td))
    pixels = td.get(C.RGB_PIXELS).clone()
    pixels[:2] = 0  # frames 0-1: every camera blacked out, frames 2-7 untouched
    td.set(C.RGB_PIXELS, pixels)
    out = model(td)
    term = model.objective.terms["uncertainty"]
    layers = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    running = [m.running_mean.clone() for m in layers]
    clean = term.clean_features(out)[model.modalities.index("rgb")]
    feat = out.get(C.feature_key("rgb")).detach()
    have = out.get(C.RGB_AVAILABLE) & out.get(C.VALID)
    untouched, broken = have.clone(), have.clone()
    untouched[:2], broken[2:] = False, False
    assert untouched.any() and broken.any()
    err = (feat - clean).abs().amax(-1)
    assert bool((err[broken] > 1e-3).all())
    moved = any(not torch.equal(a, m.running_mean) for a, m in zip(running, layers))
    if norm == "shared":
        torch.testing.assert_close(feat[untouched], clean[untouched], rtol=1e-4, atol=1e-5)
        assert not moved and all(m.training for m in layers)
    else:
        assert bool((err[untouched] > 1e-4).any()) and moved
    model.zero_grad()
    sum(model.losses(out).values()).backward()  # the training pass's graph survives the clean pass
    assert all(p.grad is not None for p in model.policy.parameters())
    with pytest.raises(ValueError, match="method.clean_pass_norm='global'"):
        build("a2maml", 4, ["method.clean_pass_norm=global"])


def test_clean_pass_of_the_needed_sources_only_encodes_the_corrupted_ones_and_keeps_exacts_losses_elsewhere():
    """method.clean_pass_sources=needed (with exact): the clean pass runs the encoder on the clean
    inputs of the flagged sources only (the backbone sees exactly their pre-corruption pixels, and a
    modality with no flag is not encoded again at all); an untouched source's feature_nll stays
    mean(u), the batch's own availability is left as it was, and the gradient reaches u."""
    from tensordict import TensorDict
    td, clean_pixels, flags = _camera_training_batch(blacked=2, flagged=2)  # frames 2-7 untouched
    torch.manual_seed(0)
    model = build("a2maml", 4, ["method.clean_pass_sources=needed", "method.clean_pass_norm=exact"]).train()
    out = model(td.clone())
    seen = {}
    encoders = {e.modality: e for e in model.pipeline if isinstance(e, S.GaussianEncoder)}
    for m, enc in encoders.items():
        enc.backbone.register_forward_hook(lambda mod, args, res, m=m: seen.setdefault(m, []).append(args[0].detach()))
    term = model.objective.terms["uncertainty"]
    fs, us = term.features(out)
    avail = S.eligible_sources(out, model.modalities).float()
    available_before = out.get(C.RGB_AVAILABLE).clone()
    per = term.per_source(out, fs, us, avail, TensorDict({}, batch_size=[]))
    rgb, lidar = model.modalities.index("rgb"), model.modalities.index("lidar")
    have = avail[..., rgb] > 0
    broken = have & flags
    assert broken.any() and (have & ~flags).any()
    assert "lidar" not in seen  # no lidar flag: no lidar clean pass
    (encoded,) = seen["rgb"]
    assert encoded.shape[0] == int(broken.sum())
    as_clean = out.clone()
    as_clean.set(C.RGB_PIXELS, clean_pixels)
    prepared, _, _ = encoders["rgb"]._prepare(as_clean)  # the encoder's own input preparation
    torch.testing.assert_close(encoded, prepared[broken.flatten()])
    assert not torch.equal(encoded, encoders["rgb"]._prepare(out)[0][broken.flatten()])  # not the blacked-out ones
    u_mean = torch.stack([u.mean(-1) for u in us], -1)
    torch.testing.assert_close(per[..., rgb][have & ~flags], u_mean[..., rgb][have & ~flags].detach())
    assert bool((per[..., rgb][broken] > u_mean[..., rgb][broken] + 1e-3).all())  # a blackout moves f
    torch.testing.assert_close(per[..., lidar][avail[..., lidar] > 0], u_mean[..., lidar][avail[..., lidar] > 0].detach())
    assert torch.equal(out.get(C.RGB_AVAILABLE), available_before)
    term(out)["loss_uncertainty"].backward()
    assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for n, p in model.named_parameters() if "log_var" in n)
    own = build("a2maml", 4, ["method.clean_pass_sources=needed", "method.clean_pass_norm=own"])
    assert not own.objective.terms["uncertainty"].corrupted_only  # own: every source needs its clean pass
    with pytest.raises(ValueError, match="method.clean_pass_sources='some'"):
        build("a2maml", 4, ["method.clean_pass_sources=some"])


def test_the_feature_error_selection_target_rejects_sources_whose_feature_moved_beyond_the_threshold():
    """method.selection_target=feature_error: feature_nll writes, per source, the mean of
    (f - f_clean)^2 / spread (0 where the corruption left the source alone, exact), and the policy's
    supervision is the BCE against "error <= threshold" (by hand), not against the corruption flags;
    the objective does not ask the model's output for the key an earlier term writes; bad settings
    are refused by name."""
    from a2maml.models import equations as eq

    td, _, flags = _camera_training_batch(blacked=2, flagged=4)  # frames 2-3 flagged but left as they were
    torch.manual_seed(0)
    model = build("a2maml", 4, ["method.selection_target=feature_error", "method.selection_error_threshold=0.5"]).train()
    out = model(td.clone())
    assert C.feature_error_key("rgb") not in model.objective.in_keys
    losses = model.losses(out)
    error = out.get(C.feature_error_key("rgb"))
    have = out.get(C.RGB_AVAILABLE) & out.get(C.VALID)
    assert torch.equal(error[have & ~flags], torch.zeros_like(error[have & ~flags]))  # untouched: no error
    # a blackout moves f further than a flag on an unchanged image (only the two passes' BatchNorm
    # statistics differ there): a threshold between them rejects the first and accepts the second
    moved, unmoved = error[:2][have[:2]], error[2:4][have[2:4]]
    assert bool(moved.min() > unmoved.max())
    term = model.objective.terms["selection"]
    assert term.error_threshold == 0.5
    term.error_threshold = float(moved.min() + unmoved.max()) / 2
    rejected = term.rejected(out)
    mods = model.modalities
    assert torch.equal(rejected[..., mods.index("rgb")], error > term.error_threshold)
    assert not torch.equal(rejected[..., mods.index("rgb")] & have, flags & have)  # not the flags
    links = S.eligible(out, mods) & S.collaborator_links(out)[..., None]
    rho = S.stack_keys(out, [C.rho_key(m) for m in mods]).detach()
    prob = model.policy.logits(rho).softmax(-1)[..., 1]
    by_hand = 1.0 * eq.selection_supervision(prob, rejected, links.float())
    torch.testing.assert_close(term(out)["loss_selection"], by_hand)
    assert torch.isfinite(losses["loss_selection"])
    with pytest.raises(ValueError, match="method.selection_target='flags'"):
        build("a2maml", 4, ["method.selection_target=flags"])
    with pytest.raises(ValueError, match="needs method.uncertainty_objective=feature_nll"):
        build("a2maml", 4, ["method.selection_target=feature_error", "method.uncertainty_objective=eq8"])
    with pytest.raises(ValueError, match="method.selection_error_threshold"):
        build("a2maml", 4, ["method.selection_target=feature_error", "method.selection_error_threshold=0"])


def _camera_training_batch(blacked: int, flagged: int):
    """A training batch of 8 frames with its clean copy: the cameras of the first ``blacked`` frames
    blacked out, those of the first ``flagged`` frames flagged as corrupted; -> (td, clean pixels, flags)."""
    from trainers.trainer import clean_sensor_copy

    td = random_batch(8, seed=2)
    td.set(C.CLEAN, clean_sensor_copy(td))
    clean_pixels = td.get(C.RGB_PIXELS).clone()
    pixels = clean_pixels.clone()
    pixels[:blacked] = 0
    td.set(C.RGB_PIXELS, pixels)
    flags = torch.zeros(td.get(C.VALID).shape, dtype=torch.bool)
    flags[:flagged] = True
    td.set(C.corrupted_key("rgb"), flags)
    return td, clean_pixels, flags


def test_hazard_cells_marks_the_map_cells_of_hazard_returns():
    from a2maml.objectives import hazard_cells

    extent, shape = (-16.0, 112.0, -48.0, 48.0), (16, 12)  # 8 m map cells
    points = torch.tensor([[[10.0, 0.0, 0.0], [10.0, 0.0, 0.0], [-20.0, 0.0, 0.0], [100.0, -47.0, 0.0],
                            [50.0, 20.0, 0.0]]])
    hit = torch.tensor([[True, True, True, True, False]])  # the 3rd is outside the grid, the 5th no hit
    cells = hazard_cells(points, hit, extent, shape)
    assert cells.shape == (1, 16, 12) and cells.sum() == 2
    assert cells[0, 3, 6] == 1 and cells[0, 14, 0] == 1  # x 10 m -> row 3, y 0 -> column 6; (100, -47)


def _map_loss_case(weight=2.0, bias=0.7):
    """A map model's loss on a hand-made batch: the probe reads only its bias, so every cell's
    logit is ``bias`` and the balanced BCE has a closed form."""
    from a2maml.objectives import HazardMapLoss

    b, a, p = 2, 2, 4
    shape = (8, 16, 12)
    points = torch.zeros(b, a, p, 3)
    points[..., 0] = 10.0  # every return 10 m ahead of its agent
    td = TensorDict({C.AGENTS: TensorDict({
        "lidar": {"points": points, "mask": torch.ones(b, a, p, dtype=torch.bool),
                  "available": torch.tensor([[True, True], [True, False]]),
                  "hazard_hit": torch.zeros(b, a, p, dtype=torch.bool),
                  "feature": torch.randn(b, a, 8 * 16 * 12, requires_grad=True)},
        "valid": torch.ones(b, a, dtype=torch.bool),
        "pose": torch.zeros(b, a, 3)}, batch_size=[b, a])}, batch_size=[b])
    term = HazardMapLoss(shape, (-16.0, 112.0, -48.0, 48.0), weight)
    with torch.no_grad():
        term.probe.weight.zero_()
        term.probe.bias.fill_(bias)
    return term, td


def test_the_hazard_map_loss_is_a_balanced_bce_per_cell():
    import math as _m

    softplus = lambda x: _m.log1p(_m.exp(x))
    term, td = _map_loss_case(weight=2.0, bias=0.7)
    no_hit = term(td)["loss_hazard_map"]  # no return off the hazard: the negative half alone
    assert no_hit.item() == pytest.approx(2.0 * softplus(0.7), rel=1e-5)
    hit = td.get(C.LIDAR_HAZARD_HIT).clone()
    hit[0, 1, 2] = True  # one return of frame 0's collaborator hits the hazard, 10 m ahead
    td.set(C.LIDAR_HAZARD_HIT, hit)
    both = term(td)["loss_hazard_map"]
    assert both.item() == pytest.approx(2.0 * 0.5 * (softplus(-0.7) + softplus(0.7)), rel=1e-5)
    mask = td.get(C.LIDAR_MASK).clone()
    mask[0, 1] = False  # that scan blacked out: its hit is no target any more
    td.set(C.LIDAR_MASK, mask)
    assert term(td)["loss_hazard_map"].item() == pytest.approx(no_hit.item(), rel=1e-6)


def test_the_hazard_map_loss_trains_the_lidar_map_and_needs_its_target():
    term, td = _map_loss_case()
    with torch.no_grad():
        term.probe.weight.normal_()
    hit = td.get(C.LIDAR_HAZARD_HIT).clone()
    hit[1, 0, 0] = True
    td.set(C.LIDAR_HAZARD_HIT, hit)
    term(td)["loss_hazard_map"].backward()
    grad = td.get(C.feature_key("lidar")).grad
    assert grad[0].abs().sum() > 0 and grad[1, 0].abs().sum() > 0
    assert grad[1, 1].abs().sum() == 0  # frame 1's collaborator has no LiDAR: not supervised
    del td[C.LIDAR_HAZARD_HIT]
    with pytest.raises(KeyError, match="hazard_hit"):
        term(td)


def test_the_hazard_map_weight_builds_its_term_only_on_a_map_encoder():
    import warnings

    for method in ("a2maml", "single_agent", "v2x_vit"):  # on by default for every method on the map encoder
        assert "hazard_map" in build(method, 4).objective.terms
    with warnings.catch_warnings():  # off, and silent, where there is no map: blind, the paper preset
        warnings.simplefilter("error")
        assert "hazard_map" not in build("blind", 4).objective.terms
        assert "hazard_map" not in build("a2maml", 4, ["preset=paper"]).objective.terms
    assert "hazard_map" not in build("a2maml", 4, ["method.hazard_map_weight=0"]).objective.terms
    with pytest.raises(ValueError, match="hazard_map_weight"):
        build("a2maml", 4, ["method.hazard_map_weight=-1"])
    with pytest.warns(UserWarning, match="hazard_map_weight=1.0 has no effect.*encoder/lidar=bev"):
        assert "hazard_map" not in build("a2maml", 4, ["method.hazard_map_weight=1.0", "encoder/lidar=pointnet"]).objective.terms
    with pytest.warns(UserWarning, match="hazard_map_weight=1.0 has no effect on method 'a2maml'"):  # camera only
        assert "hazard_map" not in build("a2maml", 4, ["encoder.modalities=[rgb]"]).objective.terms
