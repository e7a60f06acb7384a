"""results.md assembled from the tables, claims and figures, section by section."""
from __future__ import annotations

from pathlib import Path

from a2maml.identity import RunKey
from a2maml.results import write_atomic
from trainers.qualitative import selection_figure, uncertainty_figure
from trainers.report.aggregate import aggregate, drive_rules, has_runs, mixed_groups
from trainers.report.bandwidth import bandwidth_sections
from trainers.report.claims import benchmark_checks, check_claims, closed_loop_checks, uncertainty_checks
from trainers.report.figures import noise_figure
from trainers.report.filmstrip import sweep_filmstrips
from trainers.report.gather import describe_job, expected_grid, gather, unfinished_jobs
from trainers.report.robustness import robustness_sections
from trainers.report.paper import BEYOND_PAPER, ORACLES, SCENARIOS, SCENARIO_TITLES, TABLE1, TABLE2, TITLES
from trainers.report.tables import budget_table, closed_loop_table, controls_table, latex_table, method_table, \
    onset_table, pm, pose_error_table, uncertainty_table, visibility_table


def report(root: Path, out: Path | None = None, qualitative: bool = True) -> Path:
    """results.md (and the LaTeX tables) of the sweep under ``root``, written to ``out`` (default: root)."""
    out = out or root
    out.mkdir(parents=True, exist_ok=True)
    problems: list = []  # (path, reason) of every result file that could not be used
    runs = gather(root, problems)
    agg = aggregate(runs)
    lines = [*_header_sections(root, out, runs, agg), *_per_p_sections(agg, runs),
             *robustness_sections(runs, SHOWN), *_diagnostic_sections(agg),
             *_figure_sections(out, runs, agg, qualitative), *_missing_section(root, runs, problems)]
    write_atomic(out / "results.md", "\n".join(lines))
    _write_latex_tables(out, agg)
    return out / "results.md"


def _header_sections(root: Path, out: Path, runs: list, agg: dict) -> list[str]:
    """Title, code commits, the benchmark's validity checks, the paper's claims, the uncertainty checks,
    the sweep's NOTES.md."""
    lines = [f"# Results from `{root}`", "",
             f"{len(runs)} finished runs; mean ± std over seeds (a value without ± comes from one seed); ADR, EIR in %; ECE in [0, 1]; "
             "PS = KiB received by the ego per in-range collaborator per frame (mean over scenarios). "
             "Rows in *italics* are the paper's numbers (AutoCastSim, 200 epochs, their hardware).", ""]
    commits = sorted({str(r.get("commit", "unknown")) for r in runs})
    lines += [f"Code: commit{'s' if len(commits) > 1 else ''} {', '.join(commits)}.", ""]
    mixed = mixed_groups(runs, root)
    if mixed:
        lines += ["## Warning: runs of different configs in one row", "", *mixed, ""]
    validity = [line for p in sorted({key[2] for key in agg}) for line in benchmark_checks(agg, p)]  # every p
    if validity:
        lines += ["## Does the benchmark need the sensors? (mean test AUROC)", "", *validity, ""]
    claims = check_claims(agg)
    if claims:
        lines += ["## The paper's claims, checked on these runs", "", *claims, ""]
    spatial = uncertainty_checks(runs, agg)
    if spatial:
        lines += ["## Does the uncertainty measure sensor reliability, and does collaboration pay? (test split)", "",
                  *spatial, ""]
    notes = out / "NOTES.md"  # hand-written reading of the runs (why a claim does or does not hold)
    if notes.is_file():
        lines += ["## Notes by the people who ran this sweep (from NOTES.md)", "", notes.read_text().strip(), ""]
    return lines


SHOWN = TABLE1 + BEYOND_PAPER + TABLE2[1:] + ORACLES  # the methods of the per-p tables beyond Tables 1 and 2


def _per_p_sections(agg: dict, runs: list) -> list[str]:
    """For every corruption probability: Tables 1 and 2, AUROC, the sensor-blind controls, the
    closed loop, the bandwidth budget, the localisation error and the brake onset."""
    ps_all = sorted({k[2] for k in agg})
    lines = [line for p in ps_all for line in _paper_tables(agg, p)]
    lines += [line for p in ps_all for line in _auroc_table(agg, p)]
    lines += [line for p in ps_all for line in _controls_section(agg, p)]
    return lines + [line for p in ps_all for line in _evaluation_sections(agg, runs, p)]


def _paper_tables(agg: dict, p: float) -> list[str]:
    lines = []
    t1 = method_table(agg, TABLE1, p)
    if t1:
        lines += [f"## Table 1 layout, p = {p}", "", t1, ""]
    t2 = method_table(agg, TABLE2, p)
    if t2 and any(m != "a2maml" and (m, s, p) in agg for m in TABLE2 for s in SCENARIOS):
        lines += [f"## Table 2 layout (ablations), p = {p}", "", t2, ""]
    return lines


def _auroc_table(agg: dict, p: float) -> list[str]:
    rows = [m for m in SHOWN if has_runs(agg, m, p)]
    if not rows:
        return []
    lines = [f"## AUROC (threshold-free), p = {p}", "",
             "ADR and EIR threshold the brake probability at 0.5, so a model that is a little more or "
             "less confident moves them a lot; AUROC ranks frames without a threshold.", "",
             "| method | " + " | ".join(SCENARIO_TITLES[sc] for sc in SCENARIOS) + " |",
             "|---|" + "---|" * len(SCENARIOS)]
    for m in rows:
        cells = [pm(agg[(m, sc, p)]["auroc"], 1.0, 3, agg[(m, sc, p)]["n"]) if (m, sc, p) in agg else "missing"
                 for sc in SCENARIOS]
        lines.append(f"| {TITLES.get(m, m)} | " + " | ".join(cells) + " |")
    return lines + [""]


def _controls_section(agg: dict, p: float) -> list[str]:
    return _section(
        f"Sensor-blind controls, p = {p}",
        "The test metrics again with the sensors taken away at test time, on top of the same test "
        "corruption (a2maml/data/controls.py): *none* = every agent's RGB and LiDAR blacked out, "
        "*ego* = only the collaborators' sensors blacked out, *shuffle meta* = the collaborators' "
        "poses and speeds taken from other test frames. The gain column is the method's mean AUROC "
        "minus the strongest sensor-blind control's in the same scenario: the `blind` method (pose, "
        "speed and sensor flags only, no sensor data) or the metadata trees on the fleet's non-sensor "
        "inputs, whichever scores higher; * = clearly above it (by more than the two seed stds "
        "together). A result says something about the sensors only where that control is clearly "
        "below it and *none* falls; – = the runs predate the controls (`python -m trainers.evaluate "
        "run=<dir>` adds them).", controls_table(agg, SHOWN, p))


def _evaluation_sections(agg: dict, runs: list, p: float) -> list[str]:
    """The closed loop with its claims, the bandwidth budget, the localisation error and the brake onset at p."""
    lines = []
    loop = _section(
        f"Closed loop, p = {p} (eval.drive; docs/closed_loop.md)",
        "The run's model brakes the ego on held-out test trails of 100 frames, with the run's sensor "
        "corruption applied online; collision and success in % of trails (success = no collision "
        "and at least 80 % of the expert's distance), progress = distance / the expert's. The rows "
        "in italics need no model; Coopernaut's rows are its CARLA closed-loop figures "
        "(success / collision % from its project page), another world than ours: a reference for "
        "the size of a collaboration gain, not a comparison."
        + (f" Brake threshold (eval.drive_threshold): {drive_rules(runs, p)}." if drive_rules(runs, p) else ""),
        closed_loop_table(agg, SHOWN, p))
    checks = closed_loop_checks(agg, p) if loop else []
    lines += loop + (["Claims, closed loop:", "", *checks, ""] if checks else [])
    lines += _section(
        f"Selection under a bandwidth budget, p = {p} (eval.budgets)",
        "The same models evaluated with at most K collaborators per modality and frame reaching the "
        "fusion, chosen among those the selection accepted by: *policy* = the policy's accept "
        "probability, *rho* = lowest uncertainty token first, *random* = a fixed random order (the "
        "control), *oracle* = clean before corrupted by the ground-truth flags (a diagnostic that "
        "reads them). Every ranking spends the same bytes. Without a budget the fusion's "
        "inverse-variance weights already discount a broken source, so rejecting it buys little; "
        "under a binding budget the choice itself decides what the ego sees.", budget_table(agg, runs, SHOWN, p))
    lines += _section(
        f"Localisation error at test time, p = {p} (eval.pose_errors; docs/corruption.md)",
        "The same models, test AUROC again with every linked collaborator's broadcast pose off by "
        "N(0, sigma) m in x and y and N(0, sigma) deg in yaw (the same draws for every method), "
        "sensors as usual. The single agent reads no collaborator: its row is the reference that "
        "a method falls to when what it takes from collaborators is worth nothing.", pose_error_table(agg, SHOWN, p))
    lines += _section(
        f"Brake onset, open loop, p = {p}",
        "ADR onset = recall on the first 3 frames of every brake episode (before the ego's speed "
        "says it brakes); trail detect = share of braking trails where the model fires within 3 "
        "frames of the expert's first brake or earlier; detect lead = frames by which the "
        "model's first brake precedes the expert's (negative: later). Matched rate: the same ADRs at "
        "the threshold where the model brakes on the validation split as often as the expert "
        "(equal brake rates for every method; docs/closed_loop.md).", onset_table(agg, SHOWN, p))
    return lines


def _section(title: str, text: str, rows: list[str]) -> list[str]:
    """A titled report section (its explanation, then its rows), or nothing when it has no rows."""
    return [f"## {title}", "", text, "", *rows, ""] if rows else []


def _diagnostic_sections(agg: dict) -> list[str]:
    """The validation split, the selection diagnostics, rho's AUROC and the hazard visibility."""
    lines = []
    val_rows = [(k, st) for k, st in sorted(agg.items()) if st["val_adr"] is not None]
    if val_rows:
        lines += ["## Validation split (where choices between variants are made; not a result)", "",
                  "The same metrics on held-out validation trails (`data.val_trails`), under their own "
                  "corruption draws. Compare variants here, report the tables above.", "",
                  "| method | scenario | p | seeds | val ADR | val AUROC |", "|---|---|---|---|---|---|"]
        lines += [f"| {m} | {s} | {p} | {st['n']} | {pm(st['val_adr'], 100, 1, st['n'])} | "
                  f"{pm(st['val_auroc'], 1, 3, st['n'])} |" for (m, s, p), st in val_rows] + [""]
    diag = ["| method | scenario | p | seeds | accept rate clean | accept rate corrupted | wall s/run |",
            "|---|---|---|---|---|---|---|"]
    for (m, s, p), st in sorted(agg.items()):
        n = st["n"]
        diag.append(f"| {m} | {s} | {p} | {n} | {pm(st['accept_rate_clean'], 1, 3, n)} | "
                    f"{pm(st['accept_rate_corrupted'], 1, 3, n)} | {pm(st['wall_seconds'], 1, 0, n)} |")
    lines += ["## Selection diagnostics (ground-truth corruption flags; no model reads them)", "", *diag, ""]
    rho = uncertainty_table(agg)
    if rho:
        lines += ["## Does the uncertainty token see broken sensors?", "",
                  "AUROC of rho for telling corrupted from clean collaborator sensors on the test split, over every "
                  "corruption and per type (1 = every broken sensor has a higher token than every clean one, "
                  "0.5 = chance).", "", *rho, ""]
    vis = visibility_table(agg)
    if vis:
        lines += ["## Where collaboration can help (ground-truth hazard visibility; no model reads it)", "",
                  "ADR on the brake frames split by whose sensors hit the hazard actor: the ego's, only a linked "
                  "collaborator's, or nobody's. Only the middle group needs collaboration; a high single-agent ADR "
                  "there means the label is predictable from the ego's own state (its speed, the scene layout).", "",
                  *vis, ""]
    return lines


def _figure_sections(out: Path, runs: list, agg: dict, qualitative: bool) -> list[str]:
    """The noise figure and, with ``qualitative``, the selection and uncertainty figures of an A2MAML run."""
    lines = []
    drawn = noise_figure(agg, out / "fig_noise.png")
    if drawn:
        title = "ADR" + (" and closed-loop collisions" if "model_collision_rate" in drawn else "")
        lines += [f"## {title} against corruption probability", "", "![noise](fig_noise.png)", ""]
    lines += bandwidth_sections(runs, out)  # accuracy per byte (eval.byte_curve), [] without a curve
    if qualitative:
        a2 = [r for r in runs if r["method"] == "a2maml"]
        if a2:
            try:
                selection_figure(Path(a2[0]["_dir"]), out / "fig_selection.png")
                lines += ["## Qualitative example of active selection", "", "![selection](fig_selection.png)", ""]
            except Exception as err:  # the tables matter more than the picture
                lines += [f"(qualitative figure failed: {err})", ""]
            try:
                if uncertainty_figure(Path(a2[0]["_dir"]), out / "fig_uncertainty.png"):
                    lines += ["## The uncertainty token and the u maps", "",
                              "Left: rho of clean and corrupted sensors by corruption type on the test split. Right: "
                              "for one test frame, the LiDAR u map of the ego, of a collaborator and after the "
                              "per-cell fusion, on the ego-centred grid (the ego at the triangle, forward up).", "",
                              "![uncertainty](fig_uncertainty.png)", ""]
            except Exception as err:
                lines += [f"(uncertainty figure failed: {err})", ""]
        try:  # closed loop, one test trail per scenario, from the runs that kept their checkpoints
            for path in sweep_filmstrips(runs, out):
                scenario = path.stem.removeprefix("fig_filmstrip_")
                lines += [f"## Closed loop on one test trail: {scenario} (trainers/report/filmstrip.py)", "",
                          "Each method's ego on the same dangerous test trail (the expert finishes it, never_brake "
                          "collides), one seed, under the run's own corruption and brake threshold.", "",
                          f"![filmstrip {scenario}]({path.name})", ""]
        except Exception as err:
            lines += [f"(filmstrip failed: {err})", ""]
    return lines


def _missing_section(root: Path, runs: list, problems: list) -> list[str]:
    """The runs the sweep asked for (its multirun.yaml) that did not finish, with what is known of each,
    and every result file that could not be used, with its path and why."""
    grid = expected_grid(root, problems)
    done = {RunKey.of(r) for r in runs}
    missing = [g for g in (grid or []) if RunKey.of(g) not in done]
    lines = []
    if grid is None:
        lines += ["No multirun.yaml found: the expected grid is unknown, so missing runs cannot be listed.", ""]
    elif missing:
        jobs = unfinished_jobs(root)
        lines += [f"## Missing or failed runs ({len(missing)})", ""]
        lines += [f"- {g['method']} / {g['scenario']} / p={g['p']} / seed={g['seed']}: "
                  + describe_job(jobs.get(RunKey.of(g))) for g in missing] + [""]
    else:
        lines += ["All runs of the sweep finished.", ""]
    if problems:
        lines += [f"## Missing or failed: result files that could not be read ({len(problems)})", "",
                  "Each is left out of every table above; the run's other files and the other runs are reported.",
                  "", *[f"- `{path}`: {reason}" for path, reason in problems], ""]
    return lines


def _write_latex_tables(out: Path, agg: dict) -> None:
    ps_all = sorted({k[2] for k in agg})
    for p in ps_all:
        suffix = "" if p == 0.3 else f"_p{p}"
        for name, methods, caption in (("table1", TABLE1, "Performance"), ("table2", TABLE2, "Ablations")):
            if sum(has_runs(agg, m, p) for m in methods) >= 2:  # a comparison, not one row
                write_atomic(out / f"{name}{suffix}.tex", latex_table(agg, methods, p, f"{caption} (\\%) at p={p}"))
