"""``report.md``: tables 5, 6, 7, 9 and 10 in their published layout with our numbers, the
references from the simulator's truth, and a verdict per claim.

Numbers are means +- standard deviations over seeds (over seeds x draws for learning curves).
The verdicts are :mod:`.claims`'. Nothing here chooses data or seeds.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from cap_torch import schema
from cap_torch.atomic import write_text_atomic
from cap_torch.experiments import plots
from cap_torch.experiments.claims import claims, verdict
from cap_torch.experiments.claims import pm as _pm
from cap_torch.experiments.runner import Results

__all__ = ["claims", "error_table", "new_affordance_table", "references", "utility_table", "verdict", "write_report"]

SHORT = {"traversable": "Traverse", "movable": "Move", "supportive": "Support", "magnetic": "Magnetic",
         "lockable": "Lockable", "flammable": "Flammable"}


def _by_learner(units: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = defaultdict(list)
    for u in units:
        out[u["learner"]].append(u)
    return dict(out)


def error_table(units: list[dict], split: str, affordances) -> str:
    """Table 5/6 layout: per-affordance, average, group and category error, objective, fixing."""
    head = ["Algorithm", *[SHORT.get(a, a) for a in affordances], "Average", "Group", "Category", "LL/CLL", "Fix C"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, us in _by_learner(units).items():
        cells = [_pm([u[split]["affordance"][k] for u in us]) for k in range(len(affordances))]
        cells += [_pm([u[split]["average"] for u in us]), _pm([u[split]["group"] for u in us]),
                  _pm([u[split]["category"] for u in us])]
        fixed = us[0]["fixed"]
        cells += [us[0]["objective"], "_" if fixed is None else ("Yes" if fixed else "No")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def new_affordance_table(units: list[dict]) -> str:
    """Table 9 layout: test error per new affordance and learner against training-set size."""
    data: dict[tuple[str, str], dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    sizes: set[int] = set()
    affs: list[str] = []
    for u in units:
        for kind, per_aff in u["curves"].items():
            for aff, per_size in per_aff.items():
                affs.append(aff) if aff not in affs else None
                for s, errs in per_size.items():
                    data[(aff, plots.curve_label(u, kind))][int(s)].extend(errs)
                    sizes.add(int(s))
    if not data:
        return "_no new-affordance results_"
    sizes_l = sorted(sizes)
    lines = ["| Affordance | Model | " + " | ".join(str(s) for s in sizes_l) + " |", "|" + "---|" * (2 + len(sizes_l))]
    models = sorted({m for _, m in data})
    for aff in [*affs, "Average of all"]:
        for m in models:
            if aff == "Average of all":
                per = {s: [np.mean(x) for x in zip(*[data[(a, m)][s] for a in affs if data[(a, m)].get(s)])]
                       for s in sizes_l if all(data[(a, m)].get(s) for a in affs)}
            else:
                per = data.get((aff, m), {})
            if not per:
                continue
            lines.append(f"| {SHORT.get(aff, aff)} | {m} | " + " | ".join(_pm(per.get(s, [])) for s in sizes_l) + " |")
    return "\n".join(lines)


def utility_table(units: list[dict]) -> str:
    head = ["Categorization", "U_M (model)", "U_D train", "U_D test", "U_D new", "Gluck train", "Gluck test",
            "Gluck new", "U_D test eq. 86", "bound test 1-U_D/K", "test average error", "new-set chain error"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, us in _by_learner([u for u in units if "utility" in u]).items():
        ut = [u["utility"] for u in us]
        cells = [_pm([x.get("model", np.nan) for x in ut], pct=False, digits=3)]
        cells += [_pm([x[s]["empirical"] for x in ut], pct=False, digits=3) for s in ("train", "test", "new")]
        cells += [_pm([x[s]["gluck"] for x in ut], pct=False, digits=3) for s in ("train", "test", "new")]
        cells += [_pm([x.get("eq86_test", np.nan) for x in ut], pct=False, digits=3)]
        cells += [_pm([x["test"]["bound"] for x in ut]), _pm([u["test"]["average"] for u in us]),
                  _pm([x["new_error"]["average"] for x in ut])]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def references(res: Results, names, oracle_key: str = "oracle", protocols: bool = True) -> str:
    refs = list(res.references.values())
    if not refs:
        return ""
    lines = ["| Reference | " + " | ".join(SHORT.get(a, a) for a in names) + " | Average | Group |", "|" + "---|" * (3 + len(names))]
    def pooled(v) -> float:  # over the shown affordances' measured outcomes
        cols = [_col(res, a) for a in names]
        n = sum(v["n_per"][c] for c in cols)
        return sum(v["wrong_per"][c] for c in cols) / n if n else float("nan")

    rows = [("label_noise", "whole recording")]
    if protocols:
        rows += [(f"label_noise_{p}", f"{p} training sets") for p in ("large", "small", "unbalanced")]
    for key, label in rows:
        if key in refs[0]:
            vals = [r[key] for r in refs[:1] if key == "label_noise"] or [r[key] for r in refs]
            lines.append(f"| label noise, {label} | " + " | ".join(
                _pm([v["affordance"][_col(res, a)] for v in vals]) for a in names)
                + f" | {_pm([pooled(v) for v in vals])} | _ |")
    o = [r[oracle_key] for r in refs]
    lines.append("| oracle: true category, P(A|C) (eq. 73) | "
                 + " | ".join(_pm([x["affordance"][k] for x in o]) for k in range(len(names)))
                 + f" | {_pm([x['average'] for x in o])} | {_pm([x['group'] for x in o])} |")
    return "\n".join(lines)


def _col(res: Results, name: str) -> int:
    return list(schema.AFFORDANCES).index(name)


def _error_sections(res: Results, figs: Path, category_names, base) -> list[str]:
    """Tables 5 and 6 and the unbalanced protocol's errors, with their figures."""
    md = []
    for proto, table in (("large", "Table 5 (section 6.3, large training set)"), ("small", "Table 6 (section 6.4, small training set)"),
                         ("unbalanced", f"Section 6.7, unbalanced ({res.config['unbalanced']['rare']} rare)")):
        units = res.units.get(proto, [])
        if not units:
            continue
        md += [f"## {table}", "", "Training error", "", error_table(units, "train", base), "",
               "Testing error", "", error_table(units, "test", base), ""]
        free = {n: [x["test"]["category_matched"] for x in us] for n, us in _by_learner(units).items()
                if us[0]["fixed"] is False}
        if free:
            md += ["Test category error after matching learned to true categories (Hungarian method), for the "
                   "models trained without fixed labels: " + ", ".join(f"{n} {_pm(v)}" for n, v in free.items()) + ".", ""]
        p = plots.confusions(units, figs / f"confusion_{proto}.png", category_names)
        if p:
            md += [f"![confusion matrices, {proto}](figures/{p.name})", ""]
        p = plots.histories(units, figs / f"history_{proto}.png")
        if p:
            md += [f"LL / CLL per iteration (appendix C): ![history {proto}](figures/{p.name})", ""]
    return md


def _categorization_sections(res: Results, figs: Path, category_names) -> list[str]:
    """Table 7 (re-categorization), table 9 (new affordances), category utility and table 10."""
    md = []
    src = res.units.get("small") or res.units.get("large") or []
    c5 = [x for x in src if x["learner"] == "C5" and "recat_train" in x] or [x for x in src if "recat_train" in x and x["family"] == "chain"]
    if c5:
        md += [f"## Table 7 (section 6.5.2): re-categorization of {c5[0]['learner']} (training set, seed {c5[0]['seed']})", "",
               c5[0]["recat_train"]["table"], ""]
        p = plots.confusions(c5[:1], figs / "recategorization.png", category_names, split="train", regrouped=True)
        if p:
            md += [f"![regrouped confusion](figures/{p.name})", ""]
    if res.units.get("new_affordance"):
        na = res.units["new_affordance"]
        md += ["## Table 9 (section 6.6): new affordances on a frozen categorization", "",
               f"Draws per size: {na[0]['draws']} (learned DP from scratch: {na[0]['learned_dp_draws']}); "
               f"frozen categorization: classic {res.config['new_affordance_base']}, learned CNN-ca_full; "
               "linear probe on the frozen CNN-dp_shared encoder.", "", new_affordance_table(na), ""]
        p = plots.learning_curves(na, figs / "figure20_new_affordances.png")
        if p:
            md += [f"![figure 20](figures/{p.name})", ""]
    util_units = [x for x in res.units.get(res.config["utility"]["source"], []) if "utility" in x]
    if util_units:
        md += [f"## Category utility (section 7.1.4, categorizations learned on the {res.config['utility']['source']} set)", "",
               utility_table(util_units), ""]
        for fn, name in ((plots.utilities, "figure21_utility.png"), (plots.utility_bound, "figure22_bound.png"),
                         (plots.new_utility, "figure23_new_affordances.png")):
            p = fn(util_units, figs / name)
            if p:
                md += [f"![{name}](figures/{p.name})", ""]
    if res.references:
        t = [r["true_categorization"] for r in res.references.values()]
        md += ["## Table 10 on this recording's truth (all six affordances)", "",
               "| Categorization | U_M | Gluck |", "|---|---|---|"]
        for key in t[0]:
            md.append(f"| {key} | {_pm([x[key]['model'] for x in t], pct=False, digits=2)} | "
                      f"{_pm([x[key]['gluck'] for x in t], pct=False, digits=2)} |")
        md.append("")
    return md


def write_report(res: Results, out: Path, category_names, dataset: str) -> Path:
    """Write ``out/report.md`` and its figures under ``out/figures`` (atomically, file by file)."""
    out = Path(out)
    figs = out / "figures"
    base = list(res.config["base_affordances"])
    new = list(res.config["new_affordance"]["affordances"])
    md = ["# cap_torch experiments", "",
          f"Dataset `{dataset}`; seeds {res.config['seeds']}; pipelines {res.config['pipelines']}. "
          f"Units computed {res.computed}, from cache {res.cached}; wall time {res.timing.get('total_s', 0):.0f} s.",
          "Errors are test errors against the simulator's truth unless marked training; "
          "mean ± standard deviation over seeds.", ""]
    md += ["## References from the simulator's truth", "", references(res, base), "",
           "New affordances:", "", references(res, new, "oracle_new", protocols=False), "",
           "Label noise: fraction of measured (frame, affordance) outcomes that differ from the truth. "
           "Oracle: each test frame's true category, affordances predicted by P(A|C) estimated on the "
           "training objects' truth — the CA-chain ceiling.", ""]
    md += _error_sections(res, figs, category_names, base)
    md += _categorization_sections(res, figs, category_names)
    md += ["## Claims", "", "| Claim | Evidence | Verdict |", "|---|---|---|"]
    md += [f"| {c} | {e} | {v} |" for c, e, v in claims(res)]
    md += ["", "Verdict rule: supported when the ordering holds by more than the sum of the two standard errors "
           "(over seeds, and over the listed models or learning-curve draws where several are pooled); not "
           "supported when reversed; inconclusive otherwise. Each comparison is the one its section makes, fixed in advance.", ""]
    if res.notes:
        md += ["## Notes on the draws", ""] + [f"- {n}" for n in dict.fromkeys(res.notes)] + [""]
    md += [f"New affordances: {', '.join(new)}."]
    return write_text_atomic(out / "report.md", "\n".join(md) + "\n")
