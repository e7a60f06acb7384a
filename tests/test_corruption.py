"""Sensor corruption: rates, types, reproducibility, batch independence, flags."""
from __future__ import annotations

import pytest
import torch

from a2maml import contract as C
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.testing import random_batch


def _batch(n=256, seed=0):
    td = random_batch(n, 4, 16, 16, 64, seed=seed, p_missing=0.0)
    td[C.AGENTS, "valid"][:] = True
    for m in C.MODALITIES:
        td[C.available_key(m)][:] = True
    td[C.LIDAR_MASK][:] = True
    return td


def test_rate_matches_p_and_all_types_occur():
    td = SensorCorruption(CorruptionConfig(p=0.5))(_batch(400))
    for m, n_types in (("rgb", 3), ("lidar", 2)):
        flags = td[C.corrupted_key(m)]
        assert abs(flags.float().mean().item() - 0.5) < 0.05
        kinds = td[C.corruption_type_key(m)]
        assert set(kinds[flags].unique().tolist()) == set(range(n_types))
        assert (kinds[~flags] == -1).all()


def test_p_zero_changes_nothing_and_p_one_everything():
    clean = _batch(32)
    out = SensorCorruption(CorruptionConfig(p=0.0))(clean.clone())
    assert torch.equal(out[C.RGB_PIXELS], clean[C.RGB_PIXELS])
    assert torch.equal(out[C.LIDAR_MASK], clean[C.LIDAR_MASK])
    out = SensorCorruption(CorruptionConfig(p=1.0))(clean.clone())
    assert out[C.corrupted_key("rgb")].all() and out[C.corrupted_key("lidar")].all()


def test_each_type_does_what_it_says():
    clean = _batch(200)
    out = SensorCorruption(CorruptionConfig(p=1.0))(clean.clone())
    kinds = out[C.corruption_type_key("rgb")]
    black = kinds == 2
    assert (out[C.RGB_PIXELS][black] == 0).all()
    noisy = kinds == 0
    assert (out[C.RGB_PIXELS][noisy].float() - clean[C.RGB_PIXELS][noisy].float()).abs().mean() > 20
    blur = kinds == 1  # a box blur lowers horizontal differences
    diff = lambda x: (x[..., 1:].float() - x[..., :-1].float()).abs().mean()
    assert diff(out[C.RGB_PIXELS][blur]) < 0.5 * diff(clean[C.RGB_PIXELS][blur])
    lk = out[C.corruption_type_key("lidar")]
    assert not out[C.LIDAR_MASK][lk == 1].any()  # blackout
    kept = out[C.LIDAR_MASK][lk == 0].float().sum() / clean[C.LIDAR_MASK][lk == 0].float().sum()
    assert 0.03 < kept < 0.45  # drop fraction in [0.6, 0.95]
    assert (out[C.LIDAR_POINTS][~out[C.LIDAR_MASK]] == 0).all()


@pytest.mark.parametrize("length", [[9, 9], [7, 17], [41, 45]])  # the last longer than the 16-pixel image
def test_motion_blur_is_a_horizontal_box_filter_of_a_length_in_the_configured_range(length):
    """Each blurred image equals the box filter (edges replicated) of an odd width 2h+1 with h =
    floor(L / 2) for a length L in ``corruption.blur_length``, and the widths cover the range."""
    import torch.nn.functional as F

    clean = _batch(120)
    cfg = CorruptionConfig(p=1.0, rgb_types=["motion_blur"], lidar_types=["blackout"], blur_length=length)
    out = SensorCorruption(cfg)(clean.clone())
    img = clean[C.RGB_PIXELS].flatten(0, 1).float()
    got = out[C.RGB_PIXELS].flatten(0, 1)
    halves = range(length[0] // 2, length[1] // 2 + 1)
    refs = []
    for h in halves:
        window = F.pad(img, (h, h, 0, 0), mode="replicate").unfold(-1, 2 * h + 1, 1).sum(-1)
        refs.append((window / float(2 * h + 1)).round().clamp(0, 255).to(torch.uint8))
    match = torch.stack([(ref == got).flatten(1).all(1) for ref in refs], 1)  # [instances, halves]
    assert match.any(1).all(), f"{int((~match.any(1)).sum())} blurred images are no box filter of width {list(length)}"
    assert match.any(0).float().mean() > 0.5  # the drawn lengths spread over the range


@pytest.mark.parametrize("rgb_type", ["gaussian_noise", "motion_blur", "blackout"])
def test_each_type_alone_corrupts(rgb_type):
    """Every type works when it is the only one drawn (type 0 too: no 'no type above 0' shortcut)."""
    clean = _batch(16)
    cfg = CorruptionConfig(p=1.0, rgb_types=[rgb_type], lidar_types=["ray_drop"])
    out = SensorCorruption(cfg)(clean.clone())
    assert not torch.equal(out[C.RGB_PIXELS], clean[C.RGB_PIXELS])
    assert out[C.LIDAR_MASK].sum() < clean[C.LIDAR_MASK].sum()


def test_same_frames_same_corruption_whatever_the_batching():
    full = _batch(64)
    corr = SensorCorruption(CorruptionConfig(p=0.5, seed=3))
    whole = corr(full.clone())
    perm = torch.randperm(64)
    parts = torch.cat([corr(full[perm[:20]].clone()), corr(full[perm[20:]].clone())])
    inv = torch.argsort(perm)
    assert torch.equal(parts[inv][C.RGB_PIXELS], whole[C.RGB_PIXELS])
    assert torch.equal(parts[inv][C.LIDAR_MASK], whole[C.LIDAR_MASK])


def test_seed_and_stream_change_the_draws():
    td = _batch(64)
    a = SensorCorruption(CorruptionConfig(p=0.5, seed=0))(td.clone())
    b = SensorCorruption(CorruptionConfig(p=0.5, seed=1))(td.clone())
    c = SensorCorruption(CorruptionConfig(p=0.5, seed=0))(td.clone(), stream=1)
    f = lambda x: x[C.corrupted_key("rgb")]
    assert not torch.equal(f(a), f(b)) and not torch.equal(f(a), f(c))
    # the per-return draws (which rays drop) too: each stream its own
    corruption, index = SensorCorruption(CorruptionConfig(seed=0)), torch.arange(8)
    assert not torch.equal(corruption.element_draws(index, 0, 1, 3, 16), corruption.element_draws(index, 1, 1, 3, 16))


def test_the_draws_are_the_same_in_every_version():
    """The corrupted test set is a function of (seed, p) only, across versions too: the hash that
    makes every draw is pinned (values written when it was fixed; change them only with a note
    that every published corrupted test set changes)."""
    from a2maml.hashing import hashed_uniform

    torch.testing.assert_close(hashed_uniform(3, 7, torch.arange(4)),
                               torch.tensor([0.842139482498169, 0.15485060214996338, 0.10192455351352692,
                                             0.19555644690990448]))
    torch.testing.assert_close(hashed_uniform(0, torch.tensor([[1], [2]]), torch.arange(3)),
                               torch.tensor([[0.28933900594711304, 0.8306317925453186, 0.05939517915248871],
                                             [0.8612070083618164, 0.6908859014511108, 0.5980250835418701]]))


def test_frame_mode_corrupts_every_vehicle_of_a_frame():
    out = SensorCorruption(CorruptionConfig(p=0.5, mode="frame"))(_batch(200))
    rgb, lidar = out[C.corrupted_key("rgb")], out[C.corrupted_key("lidar")]
    per_frame = rgb.any(1)
    assert (rgb.all(1) == per_frame).all() and (lidar.all(1) == per_frame).all()
    assert 0.35 < per_frame.float().mean() < 0.65


def test_unavailable_sensors_are_never_flagged():
    td = random_batch(64, 4, 16, 16, 64, seed=2, p_missing=0.5)
    out = SensorCorruption(CorruptionConfig(p=1.0))(td)
    for m in C.MODALITIES:
        ok = out[C.available_key(m)] & out[C.VALID]
        assert torch.equal(out[C.corrupted_key(m)], ok)


@pytest.mark.parametrize("bad", [dict(p=1.5), dict(mode="agent"), dict(rgb_types=["fog"]), dict(drop_fraction=[0.9, 0.1])])
def test_bad_config_is_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad)) if "drop" not in next(iter(bad)) else "drop_fraction"):
        SensorCorruption(CorruptionConfig(**bad))


def test_training_ranges_change_only_the_training_splits_strengths():
    """corruption.train_*: the training split draws the same instances and types at its own strengths;
    the evaluation corruption is the default's."""
    cfg = CorruptionConfig(p=1.0, train_noise_std=[0.01, 0.02], train_drop_fraction=[0.1, 0.2])
    evaluation, training = SensorCorruption(cfg), SensorCorruption(cfg).for_training()
    assert training.config.noise_std == [0.01, 0.02] and evaluation.config.noise_std == [0.25, 0.6]
    assert training.config.blur_length == evaluation.config.blur_length  # not set: the evaluation range
    clean = _batch(200)
    test, train = evaluation(clean.clone(), stream=1), training(clean.clone(), stream=1)
    for m in C.MODALITIES:  # the same instances and types
        assert torch.equal(test[C.corruption_type_key(m)], train[C.corruption_type_key(m)])
    noisy = train[C.corruption_type_key("rgb")] == 0
    change = lambda out: (out[C.RGB_PIXELS][noisy].float() - clean[C.RGB_PIXELS][noisy].float()).abs().mean()
    assert change(train) < 8 < 20 < change(test)  # std 1-2 % of 255 against 25-60 %
    dropped = train[C.corruption_type_key("lidar")] == 0
    kept = lambda out: out[C.LIDAR_MASK][dropped].float().mean()
    assert 0.75 < kept(train) < 0.95 and kept(test) < 0.45
    assert SensorCorruption(CorruptionConfig()).for_training().config == CorruptionConfig()


@pytest.mark.parametrize("bad", [dict(train_noise_std=[0.5, 0.1]), dict(train_drop_fraction=[0.1, 1.5]),
                                 dict(train_blur_length=[3]), dict(train_noise_std=["a", 0.3])])
def test_bad_training_ranges_are_refused_naming_the_key(bad):
    with pytest.raises(ValueError, match=f"corruption.{next(iter(bad))}"):
        SensorCorruption(CorruptionConfig(**bad))
