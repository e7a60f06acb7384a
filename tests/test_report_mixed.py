"""The report says when one of its rows averages runs of different configs."""
from __future__ import annotations

from trainers.report.aggregate import mixed_groups, run_variant


def _run(root, seed, *variant, method="a2maml"):
    path = root.joinpath(method, "overtaking", "p0.3", f"seed{seed}", *variant)
    return {"method": method, "scenario": "overtaking", "p": 0.3, "seed": seed, "_dir": str(path)}


def test_other_overrides_in_the_path_or_a_repeated_seed_are_named(tmp_path):
    on, off = _run(tmp_path, 0, "method.hazard_map_weight=1.0"), _run(tmp_path, 0, "method.hazard_map_weight=0.0")
    assert run_variant(on, tmp_path) == "method.hazard_map_weight=1.0" and run_variant(_run(tmp_path, 1), tmp_path) == ""
    lines = mixed_groups([on, off, _run(tmp_path, 1, method="single_agent")], tmp_path)
    assert len(lines) == 1 and "a2maml, overtaking" in lines[0] and "method.hazard_map_weight=0.0" in lines[0]
    assert len(mixed_groups([_run(tmp_path, 0), _run(tmp_path, 0, method="a2maml")], tmp_path)) == 1  # seed 0 twice


def test_one_config_over_several_seeds_is_not_mixed(tmp_path):
    runs = [_run(tmp_path, k, "loop=dagger") for k in range(4)] + [_run(tmp_path, k, method="blind") for k in range(2)]
    assert mixed_groups(runs, tmp_path) == []
