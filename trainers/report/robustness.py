"""The robustness tables of the report: each model under the trained, validation-held-out and
test-held-out fault families (a2maml/heldout.py, docs/corruption.md "Held-out faults"), per
scenario and p, and the faults of the messages' content in their own rows.

AUROC and the matched-rate ADR (at the brake rate of the expert on validation) per set; the
corruption error normalised by the single agent's, as ImageNet-C normalises by AlexNet's:
CE = (1 - AUROC of the model) / (1 - AUROC of the single agent) under the same faults (below 1:
the model errs less than the ego alone; mCE: the mean of the per-family CEs where every family
was scored alone, ``eval.heldout_per_family``). A run's keys come from its metrics.json, else from
its controls.json (``python -m trainers.evaluate run=<dir> eval.heldout=true``) when that file's
fingerprint is the run's.
"""
from __future__ import annotations

import math
import re
import statistics
from collections import defaultdict
from pathlib import Path

from a2maml.data.consistency import CONSISTENCY_PREFIX
from a2maml.data.health import HEALTH_PREFIX, HEALTH_TOKEN_PREFIX
from a2maml.heldout import CLEAN_PREFIX
from a2maml.identity import RunKey
from a2maml.mc_dropout import MC_DROPOUT_PREFIX
from a2maml.modalities.faults import FAULT_FAMILIES
from a2maml.results import ResultFileError, read_result
from trainers.report.paper import SCENARIOS, SCENARIO_TITLES, TITLES

# the keys controls.json adds: the held-out protocol's, the message faults', the gates', the health
# token's, MC dropout's and the clean split's (each prefix written once, where its metrics are made)
HELDOUT_KEY = re.compile(rf"(heldout_(val|test)|message|val_message|{HEALTH_PREFIX}|val_{HEALTH_PREFIX}|"
                         rf"{HEALTH_TOKEN_PREFIX}|val_{HEALTH_TOKEN_PREFIX}|{MC_DROPOUT_PREFIX}|val_{MC_DROPOUT_PREFIX}|"
                         rf"{CONSISTENCY_PREFIX}|{CLEAN_PREFIX})_.+")
TOKEN_KEY = f"{HEALTH_TOKEN_PREFIX}_"  # the health token's metrics: <set>htoken_auroc
REFERENCE = "single_agent"
SETS = (("trained", ""), ("val-held-out", "heldout_val_"), ("test-held-out", "heldout_test_"))
CONTENT_KINDS = ("stale", "replay", "latency")
# ROBOSAC's bracket of a selection: the ego alone, every source accepted, the oracle that drops
# exactly the faulty ones, and the method; the method's share of the oracle's gap over accept-all
BRACKET = (("ego only", "single_agent"), ("accept-all", "a2maml_wo_selection"),
           ("oracle", "a2maml_oracle"), ("A2MAML", "a2maml"))
# an oracle gap below this is within what another seed moves: a share of it would be noise
MIN_GAP = 0.005


def with_heldout_keys(runs: list[dict]) -> list[dict]:
    """The runs, each with the held-out keys its controls.json adds (fingerprint checked)."""
    out = []
    for r in runs:
        path = Path(r.get("_dir", "")) / "controls.json"
        extra = {}
        if r.get("_dir") and path.is_file():
            try:
                stored = read_result(path)
            except ResultFileError:  # the report lists damaged files elsewhere (gather)
                stored = {}
            if stored.get("fingerprint") == r.get("fingerprint"):
                extra = {k: v for k, v in stored.items() if HELDOUT_KEY.fullmatch(k) and k not in r}
        out.append({**r, **extra})
    return out


def _stats(runs: list[dict]) -> dict:
    """(method, scenario, p) -> {key: (mean, std, n)} over seeds for the keys robustness reads."""
    groups = defaultdict(list)
    for r in runs:
        groups[RunKey.of(r).group].append(r)
    out = {}
    for key, rs in groups.items():
        names = {k for r in rs for k in r if HELDOUT_KEY.fullmatch(k) or k.startswith("rho_auroc_")} | {
            "auroc", "matched_adr", "accept_rate_clean", "bytes_per_frame"}
        stats = {}
        for k in names:
            vals = [float(r[k]) for r in rs if isinstance(r.get(k), (int, float)) and not math.isnan(float(r[k]))]
            if vals:
                stats[k] = (statistics.mean(vals), statistics.stdev(vals) if len(vals) > 1 else 0.0, len(vals))
        out[key] = stats
    return out


def _fmt(stat, scale: float = 1.0, digits: int = 3) -> str:
    if stat is None:
        return "–"
    mean, std, n = stat
    return f"{mean * scale:.{digits}f}" + (f"±{std * scale:.{digits}f}" if n > 1 else "")


def corruption_error(model: tuple | None, reference: tuple | None) -> float | None:
    """ImageNet-C's normalised corruption error of an AUROC: (1 - model) / (1 - reference)."""
    if model is None or reference is None or reference[0] >= 1.0:
        return None
    return (1.0 - model[0]) / (1.0 - reference[0])


def _families(stats: dict, split: str) -> list[str]:
    pattern = re.compile(rf"heldout_{split}_(.+)_auroc")
    # a registered family's name, not the prefix of a gate, the token or a metric (rho_auroc_<m>, ...)
    return sorted({m.group(1) for st in stats.values() for k in st if (m := pattern.fullmatch(k))
                   and m.group(1) in FAULT_FAMILIES})


def _mce(st: dict, ref: dict, families: list[str]) -> float | None:
    ces = [corruption_error(st.get(f"heldout_test_{f}_auroc"), ref.get(f"heldout_test_{f}_auroc")) for f in families]
    ces = [c for c in ces if c is not None]
    return sum(ces) / len(ces) if ces and len(ces) == len(families) else None


def robustness_table(stats: dict, scenario: str, p: float, methods: list[str]) -> list[str]:
    """One scenario and p: each method's AUROC and matched ADR per set, CE and mCE, rho AUROC and
    accept rates on the test-held-out families."""
    rows = [m for m in methods if "heldout_test_auroc" in stats.get((m, scenario, p), {})]
    if not rows:
        return []
    ref = stats.get((REFERENCE, scenario, p), {})
    # clean: the same model without any fault (eval.clean, scored by eval.heldout), else the method's p = 0 run
    clean = {m: stats[(m, scenario, p)].get("clean_auroc") or stats.get((m, scenario, 0.0), {}).get("auroc") for m in rows}
    families = _families(stats, "test")
    head = ["method", "seeds", "AUROC clean", *(f"AUROC {s}" for s, _ in SETS),
            *(f"matched ADR {s}" for s, _ in SETS), "CE test-held-out", "mCE (per family)",
            "rho AUROC RGB / LiDAR, test-held-out", "accepted: broken / clean, test-held-out"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in rows:
        st = stats[(m, scenario, p)]
        n = max(v[2] for v in st.values())
        ce = corruption_error(st.get("heldout_test_auroc"), ref.get("heldout_test_auroc"))
        mce = _mce(st, ref, families) if families else None
        cells = [TITLES.get(m, m), str(n), _fmt(clean[m]), *(_fmt(st.get(f"{pre}auroc")) for _, pre in SETS),
                 *(_fmt(st.get(f"{pre}matched_adr"), 100, 1) for _, pre in SETS),
                 "–" if ce is None else f"{ce:.2f}", "–" if mce is None else f"{mce:.2f}",
                 f"{_fmt(st.get('heldout_test_rho_auroc_rgb'), 1, 2)} / {_fmt(st.get('heldout_test_rho_auroc_lidar'), 1, 2)}",
                 f"{_fmt(st.get('heldout_test_accept_rate_corrupted'), 100, 0)} / "
                 f"{_fmt(st.get('heldout_test_accept_rate_clean'), 100, 0)}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def family_table(stats: dict, scenario: str, p: float, methods: list[str]) -> list[str]:
    """Test AUROC per test-held-out family (each family alone) and its CE against the single agent."""
    families = _families(stats, "test")
    rows = [m for m in methods if any(f"heldout_test_{f}_auroc" in stats.get((m, scenario, p), {}) for f in families)]
    if not rows:
        return []
    ref = stats.get((REFERENCE, scenario, p), {})
    lines = ["| method | " + " | ".join(families) + " |", "|---|" + "---|" * len(families)]
    for m in rows:
        st = stats[(m, scenario, p)]
        cells = []
        for f in families:
            ce = corruption_error(st.get(f"heldout_test_{f}_auroc"), ref.get(f"heldout_test_{f}_auroc"))
            cells.append(_fmt(st.get(f"heldout_test_{f}_auroc"), 1, 3) + ("" if ce is None or m == REFERENCE
                                                                          else f" (CE {ce:.2f})"))
        lines.append(f"| {TITLES.get(m, m)} | " + " | ".join(cells) + " |")
    return lines


def message_rows(stats: dict, scenario: str, p: float, methods: list[str]) -> list[str]:
    """The faults of the messages' content, each in its own row: test AUROC against the clean-message
    AUROC (the trained corruption alone), matched ADR, the faulted messages' accept rate against
    the honest ones'; where a run was scored behind the consistency gate (``eval.consistency_gate``),
    its AUROC there and the share of faulted and honest messages the gate drops."""
    gated = any(f"message_{kind}_consistency_auroc" in stats.get((m, scenario, p), {})
                for m in methods for kind in CONTENT_KINDS)
    lines = []
    for m in methods:
        st = stats.get((m, scenario, p), {})
        for kind in CONTENT_KINDS:
            if f"message_{kind}_auroc" not in st:
                continue
            if not lines:
                head = ["method", "message fault", "AUROC", "AUROC, honest messages", "matched ADR",
                        "accepted: faulted / honest"]
                head += ["AUROC behind the consistency gate", "gate drops: faulted / honest"] if gated else []
                lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            row = (f"| {TITLES.get(m, m)} | {kind} | {_fmt(st.get(f'message_{kind}_auroc'))} | {_fmt(st.get('auroc'))} | "
                   f"{_fmt(st.get(f'message_{kind}_matched_adr'), 100, 1)} | "
                   f"{_fmt(st.get(f'message_{kind}_accept_rate_message_fault'), 100, 0)} / "
                   f"{_fmt(st.get(f'message_{kind}_accept_rate_clean'), 100, 0)} |")
            if gated:
                pre = f"message_{kind}_consistency"
                row += (f" {_fmt(st.get(f'{pre}_auroc'))} | {_fmt(st.get(f'{pre}_drop_rate_faulted'), 100, 0)} / "
                        f"{_fmt(st.get(f'{pre}_drop_rate_honest'), 100, 0)} |")
            lines.append(row)
    return lines


def gate_table(stats: dict, scenario: str, p: float, methods: list[str]) -> list[str]:
    """Each method without and behind the sensor health gate (``eval.health_gate``, a2maml/data/health.py):
    AUROC per set, bytes per frame, and the gate's own detection on the test-held-out families."""
    rows = [m for m in methods if "gate_auroc" in stats.get((m, scenario, p), {})]
    if not rows:
        return []
    head = ["method", *(f"AUROC {s}: without / with gate" for s, _ in SETS), "bytes per frame: without / with gate",
            "gate AUROC (broken vs clean) RGB / LiDAR, test-held-out", "dropped: broken / clean, test-held-out RGB / LiDAR"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in rows:
        st = stats[(m, scenario, p)]
        sets = [f"{_fmt(st.get(f'{pre}auroc'))} / {_fmt(st.get(f'{pre}gate_auroc' if pre else 'gate_auroc'))}"
                for _, pre in SETS]
        drops = " / ".join(f"{_fmt(st.get(f'heldout_test_gate_drop_rate_{mod}_corrupted'), 100, 0)}-"
                           f"{_fmt(st.get(f'heldout_test_gate_drop_rate_{mod}_clean'), 100, 0)}" for mod in ("rgb", "lidar"))
        cells = [TITLES.get(m, m), *sets,
                 f"{_fmt(st.get('bytes_per_frame'), 1, 0)} / {_fmt(st.get('gate_bytes_per_frame'), 1, 0)}",
                 f"{_fmt(st.get('heldout_test_gate_detect_auroc_rgb'), 1, 2)} / "
                 f"{_fmt(st.get('heldout_test_gate_detect_auroc_lidar'), 1, 2)}", drops]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def token_table(stats: dict, scenario: str, p: float, methods: list[str]) -> list[str]:
    """Each method with its own token and with the health check raising it (``eval.health_token``,
    health.HealthToken): AUROC per set, and on the test-held-out families how rho tells broken from
    clean and how often the policy accepts each."""
    rows = [m for m in methods if f"{TOKEN_KEY}auroc" in stats.get((m, scenario, p), {})]
    if not rows:
        return []
    head = [*(f"AUROC {s}: token / health token" for s, _ in SETS),
            "rho AUROC (broken vs clean), test-held-out RGB / LiDAR: token -> health token",
            "accepted: broken / clean, test-held-out LiDAR: token -> health token"]
    lines = ["| method | " + " | ".join(head) + " |", "|" + "---|" * (len(head) + 1)]
    for m in rows:
        st = stats[(m, scenario, p)]
        sets = [f"{_fmt(st.get(f'{pre}auroc'))} / {_fmt(st.get(f'{pre}{TOKEN_KEY}auroc'))}" for _, pre in SETS]
        rho = " -> ".join(" / ".join(_fmt(st.get(f"heldout_test_{pre}rho_auroc_{mod}"), 1, 2) for mod in ("rgb", "lidar"))
                          for pre in ("", TOKEN_KEY))
        accepted = " -> ".join(f"{_fmt(st.get(f'heldout_test_{pre}accept_rate_lidar_corrupted'), 100, 0)} / "
                               f"{_fmt(st.get(f'heldout_test_{pre}accept_rate_lidar_clean'), 100, 0)}"
                               for pre in ("", TOKEN_KEY))
        lines.append("| " + " | ".join([TITLES.get(m, m), *sets, rho, accepted]) + " |")
    return lines


def mc_dropout_table(stats: dict, scenario: str, p: float, methods: list[str]) -> list[str]:
    """Each method trained with encoder.dropout, its token beside MC dropout's feature variance
    (``eval.mc_dropout_passes``, a2maml/mc_dropout.py): rho AUROC for broken against clean sources,
    per modality and set."""
    mc = f"{MC_DROPOUT_PREFIX}_"
    rows = [m for m in methods if f"heldout_test_{mc}rho_auroc_lidar" in stats.get((m, scenario, p), {})]
    if not rows:
        return []
    head = [f"rho AUROC {s}, RGB / LiDAR: token -> MC dropout" for s, _ in SETS]
    lines = ["| method | " + " | ".join(head) + " |", "|" + "---|" * (len(head) + 1)]
    for m in rows:
        st = stats[(m, scenario, p)]
        cells = [" -> ".join(" / ".join(_fmt(st.get(f"{pre}{kind}rho_auroc_{mod}"), 1, 2) for mod in ("rgb", "lidar"))
                             for kind in ("", mc)) for _, pre in SETS]
        lines.append("| " + " | ".join([TITLES.get(m, m), *cells]) + " |")
    return lines


def bracket_rows(runs: list[dict], scenario: str, p: float) -> list[dict]:
    """Per fault set (trained, val-held-out, test-held-out), over the seeds that have every member
    of ``BRACKET``: each member's mean AUROC, and A2MAML's share of the oracle's gap over accept-all,
    (A2MAML - accept-all) / (oracle - accept-all), where the oracle is at least ``MIN_GAP`` above
    accept-all (None where it is not: selection then has nothing measurable to win)."""
    by = defaultdict(dict)
    for r in runs:
        key = RunKey.of(r)
        if key.scenario == scenario and key.group[2] == p:
            by[key.method][key.seed] = r
    rows = []
    for name, pre in SETS:
        seeds = set.intersection(*(set(s for s, r in by.get(m, {}).items() if _number(r.get(f"{pre}auroc")))
                                   for _, m in BRACKET))
        if not seeds:
            continue
        means = {m: statistics.mean(float(by[m][s][f"{pre}auroc"]) for s in seeds) for _, m in BRACKET}
        token = [by["a2maml"][s].get(f"{pre}{TOKEN_KEY}auroc") for s in seeds]
        if all(_number(t) for t in token):  # A2MAML with the health token, where every seed has it
            means[TOKEN_KEY] = statistics.mean(float(t) for t in token)
        gap = means["a2maml_oracle"] - means["a2maml_wo_selection"]
        shares = {m: (means[m] - means["a2maml_wo_selection"]) / gap if gap >= MIN_GAP else None
                  for m in ("a2maml", TOKEN_KEY) if m in means}
        rows.append({"set": name, "seeds": len(seeds), "means": means, "gap": gap, "share": shares["a2maml"],
                     "token_share": shares.get(TOKEN_KEY)})
    return rows



def _number(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(float(x))


def bracket_table(runs: list[dict], scenario: str, p: float) -> list[str]:
    """The markdown of ``bracket_rows`` ([] where no seed has the whole bracket)."""
    rows = bracket_rows(runs, scenario, p)
    if not rows:
        return []
    token = any(TOKEN_KEY in r["means"] for r in rows)  # a column for A2MAML with the health token
    head = [*(f"AUROC {n}" for n, _ in BRACKET), *(["AUROC A2MAML, health token"] if token else []),
            "oracle - accept-all", "A2MAML's share of that gap", *(["with the health token"] if token else [])]
    lines = ["| faults | seeds | " + " | ".join(head) + " |", "|" + "---|" * (len(head) + 2)]
    nothing = f"oracle less than {MIN_GAP} above accept-all: nothing measurable for a selection to win"
    members = [m for _, m in BRACKET] + ([TOKEN_KEY] if token else [])
    for r in rows:
        shares = [r["share"]] + ([r["token_share"]] if token else [])
        cells = [f"{r['means'][m]:.3f}" if m in r["means"] else "–" for m in members] + [f"{r['gap']:+.3f}"]
        if r["share"] is None:
            cells += [nothing] + (["–"] if token else [])
        else:
            cells += ["–" if x is None else f"{x * 100:.0f} %" for x in shares]
        lines.append(f"| {r['set']} | {r['seeds']} | " + " | ".join(cells) + " |")
    return lines


# the held-out check: A2MAML may lose at most this much more than the single agent from clean to the
# test-held-out families, and must keep at least this share of its trained-family gain there
DROP_MARGIN, GAIN_SHARE = 0.02, 0.5


def _clean_auroc(run: dict, clean_run: dict | None) -> float | None:
    """The AUROC a drop is measured from: the same model without faults (``clean_auroc``), else the
    seed's p = 0 run's."""
    for value in (run.get("clean_auroc"), (clean_run or {}).get("auroc")):
        if _number(value):
            return float(value)
    return None


def heldout_check(runs: list[dict], scenario: str, p: float, method: str = "a2maml") -> dict | None:
    """Seed by seed, ``method`` against the single agent on the test-held-out families: its drop from
    clean (``_clean_auroc``) is at most the single agent's + ``DROP_MARGIN``, and its gain over
    the single agent keeps at least ``GAIN_SHARE`` of its gain under the trained families. The seeds
    with every run needed, how many pass both, and whether at least three quarters (3 of 4) do;
    None where no seed has them."""
    by = defaultdict(dict)
    for r in runs:
        key = RunKey.of(r)
        if key.scenario == scenario and key.method in (method, REFERENCE) and key.group[2] in (p, 0.0):
            by[(key.method, key.group[2])][key.seed] = r
    seeds = []
    for seed in sorted(by.get((method, p), {})):
        ours, ref = by[(method, p)][seed], by.get((REFERENCE, p), {}).get(seed)
        if ref is None or not all(_number(r.get(k)) for r in (ours, ref) for k in ("heldout_test_auroc", "auroc")):
            continue
        ours_clean = _clean_auroc(ours, by.get((method, 0.0), {}).get(seed))
        ref_clean = _clean_auroc(ref, by.get((REFERENCE, 0.0), {}).get(seed))
        if ours_clean is not None and ref_clean is not None:
            drop = ours_clean - float(ours["heldout_test_auroc"])
            ref_drop = ref_clean - float(ref["heldout_test_auroc"])
            gain = float(ours["heldout_test_auroc"]) - float(ref["heldout_test_auroc"])
            trained_gain = float(ours["auroc"]) - float(ref["auroc"])
            seeds.append({"seed": seed, "drop": drop, "ref_drop": ref_drop, "gain": gain, "trained_gain": trained_gain,
                          "passes": drop <= ref_drop + DROP_MARGIN and gain >= GAIN_SHARE * trained_gain})
    if not seeds:
        return None
    passing = sum(s["passes"] for s in seeds)
    return {"seeds": seeds, "passing": passing, "holds": passing >= math.ceil(0.75 * len(seeds))}  # 3 of 4


def heldout_check_lines(runs: list[dict], scenario: str, p: float) -> list[str]:
    """The check of ``heldout_check`` as a sentence and a per-seed table ([] where no seed has it)."""
    check = heldout_check(runs, scenario, p)
    if check is None:
        return []
    verdict = "holds" if check["holds"] else "**does not hold**"
    lines = [f"A2MAML against the single agent on the test-held-out families, seed by seed: its drop from clean "
             f"(the same model without faults, else the seed's p = 0 run) at most the single agent's + {DROP_MARGIN}, and its gain over the single "
             f"agent at least {GAIN_SHARE:.0%} of its gain under the trained families: {check['passing']} of "
             f"{len(check['seeds'])} seeds pass both: {verdict} (three quarters asked).", "",
             "| seed | drop from clean: A2MAML / single agent | gain over the single agent: test-held-out / trained | passes |",
             "|---|---|---|---|"]
    for s in check["seeds"]:
        lines.append(f"| {s['seed']} | {s['drop']:+.3f} / {s['ref_drop']:+.3f} | {s['gain']:+.3f} / {s['trained_gain']:+.3f} | "
                     f"{'yes' if s['passes'] else 'no'} |")
    return lines


def robustness_sections(runs: list[dict], methods: list[str]) -> list[str]:
    """The report's robustness sections: per p and scenario, the held-out table, the per-family
    table and the message rows; nothing where no run has the held-out keys."""
    runs = with_heldout_keys(runs)
    stats = _stats(runs)
    ps = sorted({p for (_, _, p), st in stats.items() if "heldout_test_auroc" in st or "gate_auroc" in st or
                 f"{TOKEN_KEY}auroc" in st or any(k.startswith("message_") for k in st)})
    lines = []
    for p in ps:
        for sc in SCENARIOS:
            table = robustness_table(stats, sc, p, methods)
            families = family_table(stats, sc, p, methods)
            messages = message_rows(stats, sc, p, methods)
            gated = gate_table(stats, sc, p, methods)
            tokened = token_table(stats, sc, p, methods)
            sampled = mc_dropout_table(stats, sc, p, methods)
            bracket = bracket_table(runs, sc, p)
            if not (table or families or messages or gated or tokened or sampled):
                continue
            lines += [f"## Robustness to unseen faults, {SCENARIO_TITLES[sc]}, p = {p} (eval.heldout; docs/corruption.md)",
                      "", "Test AUROC and matched-rate ADR (%) under the trained families (the run's own test "
                      "metrics), the validation-held-out families (validation split: where choices are made) and "
                      "the test-held-out families (test split: only reported); the same instances fail in each, "
                      "only the family differs. CE = (1 - AUROC) / (1 - the single agent's AUROC) on the "
                      "test-held-out families (ImageNet-C's normalisation; below 1 = fewer errors than the ego "
                      "alone); mCE = the mean CE over the families scored alone. Clean = the same model on the test "
                      "split without any fault (eval.clean), else the method's p = 0 run where there is one.", ""]
            lines += table + ([""] if table else [])
            checked = heldout_check_lines(runs, sc, p)
            lines += checked + ([""] if checked else [])
            if bracket:
                lines += ["The selection's bracket (ROBOSAC's): the ego alone, accept-all, the oracle that drops "
                          "exactly the faulty sources (it reads the corruption flags) and A2MAML, on the seeds that "
                          "have all four; A2MAML's share of the oracle's gap over accept-all is what its selection "
                          "recovers (and with the health token, eval.health_token, where its runs have it).", "",
                          *bracket, ""]
            if families:
                lines += ["Test AUROC per test-held-out family, each alone (CE against the single agent):", "",
                          *families, ""]
            if gated:
                lines += ["Behind the sensor health gate (eval.health_gate; docs/method.md): a collaborator's source "
                          "is dropped where its raw-sensor statistics lie beyond the 95th percentile of clean "
                          "validation sources. Dropped: the share of broken and of clean collaborator sources "
                          "the gate drops.", "", *gated, ""]
            if tokened:
                lines += ["With the health token (eval.health_token; docs/method.md): the same check keeps the source "
                          "but raises its u until its rho reads as a broken source's (the median rho of the sources "
                          "the trained corruption breaks on validation), so the policy and the inverse-variance "
                          "fusion judge it. Accepted: the share of broken and of clean LiDAR sources the policy "
                          "accepts.", "", *tokened, ""]
            if sampled:
                lines += ["MC dropout as the reference uncertainty (models trained with encoder.dropout, scored with "
                          "eval.mc_dropout_passes; docs/method.md): how well each source's token, and the variance of "
                          "its feature over stochastic dropout passes, tell broken from clean sources.", "", *sampled, ""]
            if messages:
                lines += [f"Faults of the messages' content (test split; each alone on top of the trained "
                          f"corruption):", "", *messages, ""]
    return lines
