"""The README's headline table, computed from the published result folders.

    python -m trainers.report --headline docs/results                     # print it
    python -m trainers.report --headline docs/results --readme README.md  # rewrite the README's copy

One row per result a reader looks for first (Table 1, the closed loop, Table 2, the noise sweep),
each cell a mean over the seeds found (± their standard deviation), and beside the methods of each
folder and p the strongest sensor-blind control: the largest of the ``blind`` method's test AUROC,
A2MAML's own with every sensor blacked out (``sensors_none_auroc``) and the metadata trees' on the
fleet's non-sensor inputs (``metadata_fleet_auroc``). A folder that is missing
gives no rows, never made-up ones.
"""
from __future__ import annotations

from pathlib import Path

from trainers.report.aggregate import aggregate, metadata_control
from trainers.report.gather import gather
from trainers.report.paper import SCENARIOS, TITLES

FOLDERS = ("table1", "table2", "noise_sweep")  # under docs/results, each with its runs/
BASELINES = ("v2vnet", "who2com", "when2com", "v2x_vit")  # the paper's collaborative baselines
START = "<!-- headline: python -m trainers.report --headline docs/results -->"
END = "<!-- /headline -->"


def _text(stat, n, scale=1.0, digits=3) -> str:
    mean, std = stat
    return f"{mean * scale:.{digits}f}" + (f" ± {std * scale:.{digits}f}" if n > 1 else "")


def _cells(agg, method, p, metric, scale=1.0, digits=3) -> list[str]:
    out = []
    for s in SCENARIOS:
        group = agg.get((method, s, p), {})
        out.append("–" if group.get(metric) is None else _text(group[metric], group["n"], scale, digits))
    return out


def strongest_blind(agg, scenario: str, p: float, method: str = "a2maml") -> float | None:
    """The strongest sensor-blind control: the blind method, the method with every sensor blacked out,
    or the metadata trees on the fleet's non-sensor inputs (a2maml/data/metadata_control.py).

    ``blind`` reads no sensor, so corruption cannot reach it: where it has no run at p, its runs at
    any other p of the same folder stand in."""
    blind = [stats["auroc"] for (m, s, q), stats in agg.items() if m == "blind" and s == scenario and stats.get("auroc")
             and (q == p or ("blind", scenario, p) not in agg)]
    values = [*blind, agg.get((method, scenario, p), {}).get("sensors_none_auroc"), metadata_control(agg, scenario, p)]
    values = [v[0] for v in values if v is not None]
    return max(values) if values else None


def _best_baseline(agg, p: float) -> list[str]:
    out = []
    for s in SCENARIOS:
        scored = [(agg[(m, s, p)]["auroc"][0], m) for m in BASELINES if agg.get((m, s, p), {}).get("auroc")]
        if not scored:
            out.append("–")
            continue
        method = max(scored)[1]
        group = agg[(method, s, p)]
        out.append(f"{_text(group['auroc'], group['n'])} ({TITLES.get(method, method)})")
    return out


def _folder_rows(folder: str, agg: dict) -> list[tuple[str, list[str]]]:
    """(row title, cells) of one folder, in the order the README shows them."""
    def auroc(method, p, bold=False):
        title = f"AUROC, {TITLES.get(method, method)}, p = {p}"
        return (f"**{title}**" if bold else title), _cells(agg, method, p, "auroc")

    def control(p):
        values = [strongest_blind(agg, s, p) for s in SCENARIOS]
        return f"AUROC, strongest sensor-blind control, p = {p}", ["–" if v is None else f"{v:.3f}" for v in values]

    def collisions(method):
        return (f"closed-loop collisions %, {TITLES.get(method, method)}, p = 0.3",
                _cells(agg, method, 0.3, "model_collision_rate", scale=100, digits=0))

    if folder == "table1":
        rows = [auroc("a2maml", 0.3, bold=True), ("AUROC, best baseline, p = 0.3", _best_baseline(agg, 0.3)),
                auroc("single_agent", 0.3), control(0.3), *(collisions(m) for m in ("a2maml", "single_agent", "blind"))]
    elif folder == "table2":
        rows = [auroc(m, 0.3) for m in ("a2maml_wo_selection", "a2maml_wo_bayesian", "a2maml_wo_both")]
    else:
        rows = [auroc(m, 0.7) for m in ("a2maml", "v2x_vit", "single_agent")] + [control(0.7)]
    return [(title, cells) for title, cells in rows if any(c != "–" for c in cells)]


def headline_table(results: Path) -> list[str]:
    """The table's markdown lines; empty when no published folder has runs."""
    rows = []
    for folder in FOLDERS:
        runs_dir = results / folder / "runs"
        if runs_dir.is_dir():
            agg = aggregate(gather(runs_dir))
            rows += [f"| {title} | " + " | ".join(cells) + f" | [{folder}/](docs/results/{folder}/) |"
                     for title, cells in _folder_rows(folder, agg)]
    if not rows:
        return []
    head = ["| result (test split, mean ± std over seeds) | " + " | ".join(s.replace("_", " ") for s in SCENARIOS)
            + " | runs |", "|---|" + "---|" * len(SCENARIOS) + "---|"]
    return head + rows


def embed(readme_text: str, table: list[str]) -> str:
    """The README's text with the lines between its headline markers replaced by ``table``."""
    if START not in readme_text or END not in readme_text:
        raise ValueError(f"the README has no headline markers ({START} ... {END})")
    before, rest = readme_text.split(START, 1)
    _, after = rest.split(END, 1)
    return before + START + "\n" + "".join(line + "\n" for line in table) + END + after


def embedded(readme_text: str) -> list[str]:
    """The table lines the README holds between its headline markers."""
    if START not in readme_text or END not in readme_text:
        raise ValueError(f"the README has no headline markers ({START} ... {END})")
    return readme_text.split(START, 1)[1].split(END, 1)[0].strip("\n").splitlines()
