"""The report's figures drawn from the aggregate (Figure 4: ADR and closed-loop collisions against p)."""
from __future__ import annotations

from pathlib import Path

from trainers.report.paper import SCENARIOS, SCENARIO_TITLES, TITLES


NOISE_ROWS = (("adr", "ADR (%)"), ("model_collision_rate", "closed-loop collision (%)"))


def noise_figure(agg, path: Path, methods=("a2maml", "v2x_vit"), reference="single_agent") -> list[str]:
    """Figure 4: per scenario, each metric of ``NOISE_ROWS`` that the runs have (ADR; the closed-loop
    collision rate once they drove) against p, mean +- std over seeds, with the single agent dashed
    as the reference where it was run at two p or more. Returns the metrics drawn ([] = no figure:
    fewer than two p)."""
    ps = sorted({k[2] for k in agg if k[0] in methods})
    if len(ps) < 2:
        return []
    drawn = [(m, label) for m, label in NOISE_ROWS
             if any(agg.get((k, s, p), {}).get(m) for k in methods for s in SCENARIOS for p in ps)]
    if not drawn:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(drawn), 3, figsize=(12, 3.4 * len(drawn)), squeeze=False)
    lines = [*methods, reference]
    for (metric, label), row in zip(drawn, axes):
        for ax, s in zip(row, SCENARIOS):
            for m in lines:
                pts = [(p, agg[(m, s, p)][metric]) for p in ps if agg.get((m, s, p), {}).get(metric)]
                if len(pts) < (2 if m == reference else 1):
                    continue
                style = dict(linestyle="--", color="0.5") if m == reference else {}
                ax.errorbar([p for p, _ in pts], [a[0] * 100 for _, a in pts], yerr=[a[1] * 100 for _, a in pts],
                            marker="o", capsize=3, label=TITLES.get(m, m), **style)
            ax.set_title(SCENARIO_TITLES[s])
            ax.set_xlabel("corruption probability p")
            ax.set_ylabel(label)
            ax.set_xticks(ps)
            ax.grid(alpha=0.3)
        row[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [m for m, _ in drawn]
