"""The fault library (a2maml/modalities/faults.py): every family changes its input, more at higher
severity, keeps shape, dtype and range, and is a pure function of the instance's key."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from a2maml import contract as C
from a2maml.data.corruption import CORRUPTION_TYPES, PAPER_TYPES, CorruptionConfig, SensorCorruption
from a2maml.modalities.faults import FAULT_FAMILIES, families
from a2maml.testing import random_batch

CAMERA, LIDAR = families("rgb"), families("lidar")


def _batch(n=12, seed=0, offset=0):
    td = random_batch(n, 2, 32, 32, 128, seed=seed, p_missing=0.0)
    td[C.AGENTS, "valid"][:] = True
    for m in C.MODALITIES:
        td[C.available_key(m)][:] = True
    # blocky images (edges off the 2^k grid): edges for the blurs, flat areas for the noises
    blocks = torch.rand(n, 2, 3, 6, 6, generator=torch.Generator().manual_seed(seed))
    td[C.RGB_PIXELS] = (F.interpolate(blocks.flatten(0, 1), size=(32, 32), mode="nearest").view(n, 2, 3, 32, 32)
                        * 200 + 30).to(torch.uint8)
    td[C.INDEX] = torch.arange(n) + offset
    return td


def _faulted(td, family, severity, stream=0):
    m = FAULT_FAMILIES[family].modality
    cfg = CorruptionConfig(p=1.0, rgb_types=[family] if m == "rgb" else [],
                           lidar_types=[family] if m == "lidar" else [], severities=[severity])
    return SensorCorruption(cfg)(td.clone(), stream=stream)


def _change(clean, out, m):
    if m == "rgb":
        return (out[C.RGB_PIXELS].float() - clean[C.RGB_PIXELS].float()).abs().mean().item()
    mask_in, mask_out = clean[C.LIDAR_MASK], out[C.LIDAR_MASK]
    moved = (out[C.LIDAR_POINTS] - clean[C.LIDAR_POINTS]).norm(dim=-1) * (mask_in & mask_out)
    return (mask_in != mask_out).float().mean().item() + moved.mean().item()


def test_the_library_has_breadth_and_appends_after_the_paper_types():
    assert len(CAMERA) >= 12 and len(LIDAR) >= 6
    for m in C.MODALITIES:
        assert CORRUPTION_TYPES[m][:len(PAPER_TYPES[m])] == PAPER_TYPES[m]
        assert CORRUPTION_TYPES[m][len(PAPER_TYPES[m]):] == families(m)
    assert CorruptionConfig().rgb_types == list(PAPER_TYPES["rgb"])  # the default draws the paper's types only
    assert CorruptionConfig().lidar_types == list(PAPER_TYPES["lidar"])
    assert all(f.source for f in FAULT_FAMILIES.values())


@pytest.mark.parametrize("family", CAMERA + LIDAR)
def test_family_changes_more_at_higher_severity_and_keeps_the_contract(family):
    m = FAULT_FAMILIES[family].modality
    clean = _batch()
    change = []
    for s in range(1, 6):
        out = _faulted(clean, family, s)
        assert (out[C.corruption_type_key(m)] == CORRUPTION_TYPES[m].index(family)).all()
        for key in [C.RGB_PIXELS, C.LIDAR_POINTS, C.LIDAR_MASK]:
            assert out[key].shape == clean[key].shape and out[key].dtype == clean[key].dtype
        assert torch.isfinite(out[C.LIDAR_POINTS]).all()
        assert (out[C.LIDAR_POINTS][~out[C.LIDAR_MASK]] == 0).all()  # zeros where no return
        other = "lidar" if m == "rgb" else "rgb"  # the other modality untouched
        assert not out[C.corrupted_key(other)].any()
        change.append(_change(clean, out, m))
    assert change[0] > 0, f"{family} at severity 1 changes nothing"
    assert all(b >= 0.97 * a for a, b in zip(change, change[1:])), f"{family}: {change}"
    assert change[-1] > 1.15 * change[0], f"{family}: {change}"


@pytest.mark.parametrize("family", CAMERA + LIDAR)
def test_family_is_a_function_of_the_instance_key(family):
    """Frame 5 of a batch of 12 is faulted as frame 5 of another batch at another position."""
    m = FAULT_FAMILIES[family].modality
    a = _faulted(_batch(12), family, 3)
    small = _batch(12)[torch.tensor([5, 2])]
    b = _faulted(small, family, 3)
    keys = [C.RGB_PIXELS] if m == "rgb" else [C.LIDAR_POINTS, C.LIDAR_MASK]
    for key in keys:
        assert torch.equal(a[key][5], b[key][0])
    c = _faulted(_batch(12), family, 3, stream=1)  # another stream: other draws (deterministic families may agree)
    assert c[C.corruption_type_key(m)].eq(CORRUPTION_TYPES[m].index(family)).all()


def test_severity_is_drawn_per_instance_from_the_configured_list():
    clean = _batch(64)
    cfg = CorruptionConfig(p=1.0, rgb_types=["contrast"], lidar_types=[], severities=[1, 5])
    out = SensorCorruption(cfg)(clean.clone())
    spread = out[C.RGB_PIXELS].float().flatten(2).std(-1).mean(-1).flatten()  # contrast 0.4 or 0.05 of the clean
    base = clean[C.RGB_PIXELS].float().flatten(2).std(-1).mean(-1).flatten()
    ratio = spread / base
    assert ((ratio - 0.4).abs() < 0.05).any() and ((ratio - 0.05).abs() < 0.05).any()


def test_mixed_with_the_paper_types_keeps_the_paper_types_draws():
    """Adding a family to a type list does not touch the instances the paper's types get."""
    clean = _batch(64)
    paper = SensorCorruption(CorruptionConfig(p=1.0))(clean.clone())
    both = SensorCorruption(CorruptionConfig(p=1.0, rgb_types=list(PAPER_TYPES["rgb"]) + ["haze"]))(clean.clone())
    assert torch.equal(paper[C.corrupted_key("rgb")], both[C.corrupted_key("rgb")])
    same = both[C.corruption_type_key("rgb")] < len(PAPER_TYPES["rgb"])
    same_kind = same & (both[C.corruption_type_key("rgb")] == paper[C.corruption_type_key("rgb")])
    assert torch.equal(paper[C.RGB_PIXELS][same_kind], both[C.RGB_PIXELS][same_kind])
    assert torch.equal(paper[C.LIDAR_MASK], both[C.LIDAR_MASK])


@pytest.mark.parametrize("bad, match", [
    (dict(severities=[0]), "corruption.severities"), (dict(severities=[6]), "corruption.severities"),
    (dict(severities=[]), "corruption.severities"), (dict(rgb_types=["fogg"]), "corruption.rgb_types"),
    (dict(lidar_types=["haze"]), "corruption.lidar_types"),  # a camera family is not a LiDAR one
])
def test_bad_settings_are_refused_by_name(bad, match):
    with pytest.raises(ValueError, match=match):
        CorruptionConfig(**bad).validate()
