"""A tiny multirun (2 methods x 2 seeds) and the report on it, end to end."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.conftest import TINY

ROOT = Path(__file__).resolve().parents[1]


def test_tiny_multirun_and_report(tmp_path, data_cache):
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "trainers.train", "-m", "method=a2maml,single_agent", "seed=0,1", *TINY,
           "trainer.epochs=1", f"data.cache_dir={data_cache}", f"hydra.sweep.dir={sweep}"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    runs = sorted(sweep.rglob("metrics.json"))
    assert len(runs) == 4
    # the sweep names method, scenario, p and seed in its output directories, then the other
    # overrides (so jobs differing in any other key never share a directory), the same for all four
    parts = [p.parent.relative_to(sweep).parts for p in runs]
    assert {"/".join(x[:4]) for x in parts} == {
        f"{m}/overtaking/p0.3/seed{s}" for m in ("a2maml", "single_agent") for s in (0, 1)}
    assert len({x[4:] for x in parts}) == 1 and "data.train_trails-3" in parts[0][4]
    # one run lost: the report must say which
    next((sweep / "single_agent/overtaking/p0.3/seed1").rglob("metrics.json")).unlink()
    (sweep / "NOTES.md").write_text("Seed 1 of the single agent was lost on purpose.")
    rep = subprocess.run([sys.executable, "-m", "trainers.report", str(sweep)], capture_output=True, text=True,
                         timeout=300, cwd=ROOT)
    assert rep.returncode == 0, rep.stderr[-3000:]
    text = (sweep / "results.md").read_text()
    assert "A2MAML" in text and "Single-Agent" in text and "*paper*" in text and "## AUROC" in text
    assert "## The paper's claims, checked on these runs" in text
    val_section = text.split("## Validation split")[1].split("\n## ")[0]  # TINY has 1 val trail per run
    assert "| a2maml | overtaking | 0.3 | 2 |" in val_section and "| single_agent | overtaking | 0.3 | 1 |" in val_section
    assert "Seed 1 of the single agent was lost on purpose." in text
    assert "single_agent / overtaking / p=0.3 / seed=1" in text
    assert "a2maml / overtaking / p=0.3 / seed=0" not in text.split("Missing")[-1]
    assert (sweep / "table1.tex").read_text().count(r"\\") >= 2
    assert (sweep / "fig_selection.png").exists(), text
    # closed loop: both methods of seed 0 drive one dangerous test trail (trainers/filmstrip.py)
    assert (sweep / "fig_filmstrip_overtaking.png").exists() and "## Closed loop on one test trail: overtaking" in text


def test_claims_are_computed_from_the_runs():
    from trainers.report.aggregate import aggregate
    from trainers.report.claims import check_claims

    def r(method, scenario, p, seed, adr, ps=0.5):
        return {"method": method, "scenario": scenario, "p": p, "seed": seed, "adr": adr,
                "package_size_kib": ps}

    runs = [r("a2maml", "left_turn", 0.3, s, adr, 0.3) for s, adr in ((0, 0.75), (1, 0.45))]
    runs += [r("single_agent", "left_turn", 0.3, s, 0.7, 0.0) for s in (0, 1)]
    runs += [r("v2x_vit", "left_turn", 0.3, s, 0.5, 0.53) for s in (0, 1)]
    runs += [r("a2maml", "left_turn", 0.7, 0, 0.55), r("v2x_vit", "left_turn", 0.7, 0, 0.3)]
    lines = check_claims(aggregate(runs))
    text = "\n".join(lines)
    assert "Left Turn, p = 0.3: A2MAML has the highest mean ADR of 3 methods: **does not hold**" in text
    assert "best Single-Agent 70.0" in text
    assert "Lowest package size among the collaborative methods: holds" in text  # single agent sends nothing
    assert "falls less from p = 0.3 to 0.7 for A2MAML than for V2X-ViT: holds" in text
    assert "ablation" not in text  # no ablation runs, no ablation claim
    # the single-agent reference: mean 60.0 vs 70.0, but seed 0 wins its pair
    assert ("Left Turn, p = 0.3: A2MAML beats the single-agent reference on mean ADR: **does not hold** "
            "(60.0 vs 70.0; higher on 1 of 2 paired seeds)") in text
    assert "validation-matched" not in text  # these runs have no matched_adr: no matched claim


def test_matched_adr_claims_read_the_matched_metric():
    """At 0.5 A2MAML loses, at the validation-matched rate it wins: each claim reads its own metric."""
    from trainers.report.aggregate import aggregate
    from trainers.report.claims import check_claims

    def r(method, seed, adr, matched):
        return {"method": method, "scenario": "red_light", "p": 0.3, "seed": seed, "adr": adr,
                "matched_adr": matched}

    runs = [r("a2maml", s, 0.40, 0.62) for s in (0, 1)] + [r("single_agent", s, 0.55, 0.50) for s in (0, 1)]
    text = "\n".join(check_claims(aggregate(runs)))
    assert "A2MAML has the highest mean ADR of 2 methods: **does not hold**" in text
    assert ("A2MAML has the highest mean ADR at the validation-matched brake rate of 2 methods: holds "
            "(A2MAML 62.0, best A2MAML 62.0)") in text
    assert ("A2MAML beats the single-agent reference on mean ADR at the validation-matched brake rate: holds "
            "(62.0 vs 50.0)") in text


def test_expected_grid_is_the_union_of_launches_sharing_a_directory(tmp_path):
    """table1 then noise_sweep into one sweep dir: multirun.yaml keeps the last launch only,
    the jobs' .hydra/hydra.yaml keep theirs; the grid is the union."""
    from omegaconf import OmegaConf

    from trainers.report.gather import expected_grid

    def job(subdir, params, method, p):
        d = tmp_path / subdir / ".hydra"
        d.mkdir(parents=True)
        OmegaConf.save(OmegaConf.create({"hydra": {"sweeper": {"params": params}, "overrides": {"task": []}}}),
                       d / "hydra.yaml")
        OmegaConf.save(OmegaConf.create({"method": {"name": method}, "scenario": {"name": "left_turn"},
                                         "corruption": {"p": p}, "seed": 0}), d / "config.yaml")

    job("a", {"method": "single_agent,a2maml", "seed": "0,1"}, "a2maml", 0.3)
    job("b", {"method": "a2maml", "corruption.p": "0.5,0.7"}, "a2maml", 0.5)
    grid = {(g["method"], g["p"], g["seed"]) for g in expected_grid(tmp_path)}
    assert grid == {("single_agent", 0.3, 0), ("single_agent", 0.3, 1), ("a2maml", 0.3, 0), ("a2maml", 0.3, 1),
                    ("a2maml", 0.5, 0), ("a2maml", 0.7, 0)}


def test_a_single_valued_override_narrows_the_expected_grid(tmp_path):
    """`+experiment=table1 seed=0`: the grid has one seed, not the experiment's four."""
    from omegaconf import OmegaConf

    from trainers.report.gather import expected_grid

    d = tmp_path / "a" / ".hydra"
    d.mkdir(parents=True)
    OmegaConf.save(OmegaConf.create({"hydra": {"sweeper": {"params": {"method": "single_agent,a2maml",
                                                                      "seed": "0,1,2,3"}},
                                                "overrides": {"task": ["+experiment=table1", "seed=0"]}}}),
                   d / "hydra.yaml")
    OmegaConf.save(OmegaConf.create({"method": {"name": "a2maml"}, "scenario": {"name": "left_turn"},
                                     "corruption": {"p": 0.3}, "seed": 0}), d / "config.yaml")
    grid = {(g["method"], g["seed"]) for g in expected_grid(tmp_path)}
    assert grid == {("single_agent", 0), ("a2maml", 0)}


def test_uncertainty_checks_are_computed_from_the_runs():
    """The uncertainty checks: rho AUROC thresholds, acceptance ratio, paired wins, the collaborators'
    control and the p = 0.7 comparison, each read off crafted runs."""
    from trainers.report.aggregate import aggregate
    from trainers.report.claims import uncertainty_checks
    from trainers.report.tables import uncertainty_table

    rho = {"rho_auroc_rgb": 0.95, "rho_auroc_lidar": 0.99, "rho_auroc_rgb_motion_blur": 0.7,
           "rho_auroc_lidar_blackout": 1.0}

    def r(method, seed, auroc, adr, p=0.3, **extra):
        return {"method": method, "scenario": "overtaking", "p": p, "seed": seed, "auroc": auroc, "adr": adr,
                **extra}

    runs = [r("a2maml", s, 0.80 + 0.01 * s, 0.7, accept_rate_clean=0.9, accept_rate_corrupted=0.4,
              sensors_ego_auroc=0.70, **rho) for s in range(4)]
    runs += [r("single_agent", s, 0.70, 0.7 - 0.1 * (s == 3)) for s in range(4)]  # ADR ties on seeds 0-2
    for run in runs:  # at equal brake rates A2MAML is above on 3 of 4 seeds
        run["matched_adr"] = 0.6 + 0.1 * (run["method"] == "a2maml" and run["seed"] < 3)
    runs += [r("blind", s, 0.60, 0.5) for s in range(4)]
    runs += [r("a2maml", 0, 0.75, 0.6, p=0.7), r("a2maml_wo_selection", 0, 0.70, 0.6, p=0.7),
             r("a2maml_oracle", 0, 0.78, 0.6, p=0.7)]
    agg = aggregate(runs)
    text = "\n".join(uncertainty_checks(runs, agg))
    assert "rho AUROC >= 0.9 per modality and >= 0.8 per type: **does not hold**" in text  # blur 0.7
    assert "lowest type rgb_motion_blur 0.700" in text
    assert "accepts corrupted at most half as often as clean: **holds** (0.400 vs 0.900)" in text
    assert "above Single-Agent on >= 3 of 4 paired seeds: **does not hold** (AUROC 4/4, ADR 1/4)" in text
    assert "above Sensor-blind on >= 3 of 4 paired seeds: **holds** (AUROC 4/4, ADR 4/4)" in text
    assert ("above Single-Agent on >= 3 of 4 paired seeds: **does not hold** (AUROC 4/4, ADR 1/4); the same with "
            "ADR at the validation-matched brake rate: **holds** (AUROC 4/4, matched ADR 3/4)") in text
    assert "lowers its AUROC: **holds** (0.815 -> 0.700)" in text
    assert "at p = 0.7, AUROC above w/o selection: **holds** (0.750 vs 0.700); oracle selection 0.780 (gap +0.030)" in text
    table = "\n".join(uncertainty_table(agg))
    assert "| a2maml | overtaking | 0.3 | 4 | 0.950±0.000 |" in table


def test_closed_loop_rows_and_claims_are_computed_from_the_runs(tmp_path):
    """drive.json's model rows count only for the model that drove (same fingerprint); the
    reference rows always; the claims read the means."""
    from trainers.report.aggregate import aggregate
    from trainers.report.claims import closed_loop_checks
    from trainers.report.tables import closed_loop_table
    from trainers.report.gather import drive_metrics

    (tmp_path / "drive.json").write_text(json.dumps({"fingerprint": "abc", "model_collision_rate": 0.25,
                                                     "expert_collision_rate": 0.0, "frames": 100}))
    assert drive_metrics(tmp_path, "abc") == {"model_collision_rate": 0.25, "expert_collision_rate": 0.0}
    assert drive_metrics(tmp_path, "other") == {"expert_collision_rate": 0.0}  # a retrained run: no stale row
    from trainers.report.paper import DRIVE_RULE
    from trainers.report.aggregate import drive_rules

    (tmp_path / "drive.json").write_text(json.dumps({"fingerprint": "abc", "model_collision_rate": 0.25,
                                                     "model_threshold_rule": "val_drive"}))
    assert drive_metrics(tmp_path, "abc")[DRIVE_RULE] == "val_drive" and DRIVE_RULE not in drive_metrics(tmp_path, "x")
    mixed = [{"p": 0.3, DRIVE_RULE: "val_rate"}, {"p": 0.3, DRIVE_RULE: "val_rate"}, {"p": 0.3, DRIVE_RULE: "val_drive"},
             {"p": 0.5, DRIVE_RULE: "0.5"}, {"p": 0.3}]
    assert drive_rules(mixed, 0.3) == "`val_drive` (1 run), `val_rate` (2 runs)" and drive_rules(mixed, 0.7) == ""

    def r(method, seed, coll, succ):
        return {"method": method, "scenario": "left_turn", "p": 0.3, "seed": seed, "adr": 0.5,
                "model_collision_rate": coll, "model_success_rate": succ, "model_progress": 0.9,
                "expert_collision_rate": 0.0, "expert_success_rate": 1.0, "expert_progress": 1.0}

    runs = [r("a2maml", 0, 0.10, 0.90), r("a2maml", 1, 0.20, 0.80), r("single_agent", 0, 0.40, 0.50),
            r("single_agent", 1, 0.40, 0.40), r("v2x_vit", 0, 0.05, 0.70)]
    agg = aggregate(runs)
    table = "\n".join(closed_loop_table(agg, ["single_agent", "v2x_vit", "a2maml"], 0.3))
    assert "| *expert (no model)* | – | – | – | 0 | 100 | 1.00 |" in table
    assert "| A2MAML | – | – | – | 15±7 | 85±7 | 0.90±0.00 |" in table
    assert "*Coopernaut (CARLA)*" in table
    text = "\n".join(closed_loop_checks(agg))
    assert ("Left Turn, p = 0.3: A2MAML has the lowest collision rate of 3 methods: **does not hold** "
            "(A2MAML 15.0 %, lowest of the others V2X-ViT 5.0 %)") in text
    assert "at least 35 points above the single agent's: holds (85.0 vs 45.0 %)" in text
    # a tie holds, and says so
    tied = [{**r(m, 0, 0.10, 0.5), "scenario": "overtaking"} for m in ("a2maml", "single_agent")]
    text = "\n".join(closed_loop_checks(aggregate(tied)))
    assert ("Overtaking, p = 0.3: A2MAML has the lowest collision rate of 2 methods: holds (A2MAML 10.0 %, lowest of "
            "the others Single-Agent 10.0 %, tied)") in text
    assert "each ablation" not in text  # no ablation drove: no Table-2 line
    # Table 2 in closed loop: a line only once every ablation drove; a tie with one ablation does not hold
    abl = [r("a2maml", 0, 0.10, 0.9), r("a2maml_wo_selection", 0, 0.20, 0.8), r("a2maml_wo_bayesian", 0, 0.30, 0.7)]
    assert "each ablation" not in "\n".join(closed_loop_checks(aggregate(abl)))
    text = "\n".join(closed_loop_checks(aggregate(abl + [r("a2maml_wo_both", 0, 0.40, 0.6)])))
    assert ("Left Turn, p = 0.3: full A2MAML collides less often than each ablation: holds (collision % A2MAML 10.0, "
            "w/o Active selection 20.0, w/o Bayesian fusion 30.0, w/o both 40.0)") in text
    text = "\n".join(closed_loop_checks(aggregate(abl + [r("a2maml_wo_both", 0, 0.10, 0.6)])))
    assert "full A2MAML collides less often than each ablation: **does not hold**" in text


def test_paired_wins_skip_a_seed_whose_adr_is_undefined():
    # a seed without brake frames scores ADR NaN (a2maml/metrics.py): it is neither a win nor a loss
    from trainers.report.aggregate import aggregate

    nan = float("nan")
    rows = [(m, seed, adr) for m, adrs in (("a2maml", (0.8, 0.7, nan)), ("single_agent", (0.6, 0.9, 0.5)))
            for seed, adr in enumerate(adrs)]
    runs = [{"method": m, "scenario": "overtaking", "p": 0.3, "seed": s, "adr": a} for m, s, a in rows]
    stats = aggregate(runs)[("a2maml", "overtaking", 0.3)]
    assert stats["paired_wins_over_single"] == (1, 2)
    assert stats["adr"][0] == 0.75  # the mean over the seeds that define it


def test_the_onset_table_shows_adr_at_the_matched_rate_where_the_runs_have_it():
    from trainers.report.aggregate import aggregate
    from trainers.report.tables import onset_table

    base = {"scenario": "overtaking", "p": 0.3, "adr": 0.9, "adr_onset": 0.8, "trail_detect": 0.7, "detect_lead": 1.0}
    runs = [{**base, "method": "a2maml", "seed": s, "matched_adr": a, "matched_adr_onset": 0.5}
            for s, a in enumerate((0.6, 0.4))]
    runs.append({**base, "method": "single_agent", "seed": 0})  # a run from before the matched metrics
    lines = onset_table(aggregate(runs), ["a2maml", "single_agent"], 0.3)
    assert "ADR, matched rate" in lines[0]
    a2maml, single = (next(x for x in lines if x.startswith(f"| {t} ")) for t in ("A2MAML", "Single-Agent"))
    assert a2maml.rstrip(" |").endswith("50.0±14.1 | 50.0±0.0") and single.endswith("| n/a | n/a |")


def test_gather_takes_the_matched_metrics_from_controls_json(tmp_path):
    """`trainers.evaluate` writes the matched-rate metrics of an older run into controls.json; the
    report reads them there (not the ones of another config's controls.json, nor over metrics.json)."""
    from trainers.report.gather import gather

    for seed, fingerprint in ((0, "f0"), (1, "other")):
        d = tmp_path / "a2maml" / f"seed{seed}"
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps({"method": "a2maml", "scenario": "overtaking", "p": 0.3,
                                                    "seed": seed, "adr": 0.5, "fingerprint": "f0"}))
        (d / "controls.json").write_text(json.dumps({"fingerprint": fingerprint, "matched_adr": 0.7,
                                                     "matched_threshold": 0.6, "adr": 0.1}))
    runs = {r["seed"]: r for r in gather(tmp_path)}
    assert runs[0]["matched_adr"] == 0.7 and runs[0]["matched_threshold"] == 0.6
    assert runs[0]["adr"] == 0.5, "controls.json never overrides metrics.json"
    assert "matched_adr" not in runs[1], "another config's controls are not read"


def test_the_noise_figure_adds_the_closed_loop_row_once_the_runs_drove(tmp_path):
    """fig_noise.png: ADR against p; a second row of closed-loop collision rates only when runs
    drove; no figure with a single p (a single agent at one p beside them changes neither)."""
    from trainers.report.aggregate import aggregate
    from trainers.report.figures import noise_figure

    def r(method, p, seed, drove):
        run = {"method": method, "scenario": "overtaking", "p": p, "seed": seed, "adr": 0.6 - p / 2}
        return {**run, "model_collision_rate": p / 4} if drove else run

    grid = [(m, p, s) for m in ("a2maml", "v2x_vit") for p in (0.3, 0.7) for s in (0, 1)]
    assert noise_figure(aggregate([r(m, 0.3, s, True) for m, _, s in grid]), tmp_path / "one.png") == []
    assert not (tmp_path / "one.png").exists()
    assert noise_figure(aggregate([r(*g, False) for g in grid]), tmp_path / "open.png") == ["adr"]
    runs = [r(*g, True) for g in grid] + [r("single_agent", 0.3, 0, True)]
    assert noise_figure(aggregate(runs), tmp_path / "drove.png") == ["adr", "model_collision_rate"]
    assert (tmp_path / "open.png").stat().st_size > 0 and (tmp_path / "drove.png").stat().st_size > 0
