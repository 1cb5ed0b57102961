"""``report.md``: tables 5, 6, 7, 9 and 10 in their published layout with our numbers, the
references from the simulator's truth, and a verdict per claim.

Numbers are means +- standard deviations over seeds (over seeds x draws for learning curves).
Verdicts follow one rule for every claim: *supported* when the predicted ordering holds by more
than the sum of the two standard errors, *not supported* when it is reversed, *inconclusive*
otherwise. Nothing here chooses data or seeds.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from cap_torch.atomic import write_text_atomic
from cap_torch.experiments import plots
from cap_torch.experiments.runner import Results

SHORT = {"traversable": "Traverse", "movable": "Move", "supportive": "Support", "magnetic": "Magnetic",
         "lockable": "Lockable", "flammable": "Flammable"}


def _pm(vals, pct: bool = True, digits: int = 1) -> str:
    v = np.asarray([x for x in vals if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return "_"
    f = 100.0 if pct else 1.0
    unit = "%" if pct else ""
    if v.size == 1:
        return f"{f * v[0]:.{digits}f}{unit}"
    return f"{f * v.mean():.{digits}f} ± {f * v.std(ddof=1):.{digits}f}{unit}"


def _stats(vals) -> tuple[float, float, int]:
    v = np.asarray([x for x in vals if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    se = v.std(ddof=1) / np.sqrt(v.size) if v.size > 1 else 0.0
    return float(v.mean()), float(se), int(v.size)


def verdict(lower, higher) -> str:
    """Whether values ``lower`` are really below values ``higher`` (see module docstring)."""
    a, sa, na = _stats(lower)
    b, sb, nb = _stats(higher)
    if na == 0 or nb == 0:
        return "not measured"
    if a < b - (sa + sb):
        return "supported" if na > 1 and nb > 1 else "supported (one seed: no spread)"
    if a >= b:
        return "not supported"
    return "inconclusive (within noise)"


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


def _vals(units, learner, split, key):
    return [u[split][key] for u in units if u["learner"] == learner]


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
                    data[(aff, plots._curve_label(u, kind))][int(s)].extend(errs)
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
    from cap_torch import features as ft

    return list(ft.AFFORDANCES).index(name)


def claims(res: Results) -> list[tuple[str, str, str]]:
    """(claim, evidence, verdict) for each claim of chapters VI-VII that the runs measured."""
    out = []
    u = res.units
    base = res.config["base_affordances"]
    # the comparisons are those of sections 6.3-6.7, fixed in advance: never the best-on-test of many models
    plan = (("classic", "DP", ("C3", "C4", "C5"), ("C3", "C4", "C5", "F3", "F4")),
            ("learned", "CNN-dp_separate", ("CNN-ca_chain",), ("CNN-ca_chain", "CNN-ca_full")))
    for pipe, dp, scarce, group in plan:
        small = [x for x in u.get("small", []) if x["pipeline"] == pipe]
        names = {x["learner"] for x in small}
        if dp in names and names & set(scarce):
            a = [v for c in scarce for v in _vals(small, c, "test", "average")]
            d = _vals(small, dp, "test", "average")
            out.append((f"[{pipe}] With scarce data (section 6.4) {'/'.join(scarce)} beat DP in average test error.",
                        f"{_pm(a)} vs {dp} {_pm(d)}", verdict(a, d)))
        for proto in ("large", "small"):
            rows = [x for x in u.get(proto, []) if x["pipeline"] == pipe]
            names = {x["learner"] for x in rows}
            if dp not in names or not names & set(group):
                continue
            ga = [v for c in group for v in _vals(rows, c, "test", "group")]
            gd = _vals(rows, dp, "test", "group")
            cas = sorted(n for n in names if n != dp and not n.startswith("CNN-dp"))
            below = sum(np.nanmean(_vals(rows, c, "test", "group")) < np.nanmean(gd) for c in cas)
            out.append((f"[{pipe}] Categories make group predictions consistent: {'/'.join(group)} have a lower "
                        f"group error than DP ({proto} set).",
                        f"{_pm(ga)} vs {dp} {_pm(gd)}; {below} of {len(cas)} CA models below DP", verdict(ga, gd)))
            ind = [x["test"]["independent"] for x in rows if x["learner"] == dp]
            gap = abs(np.nanmean(gd) - np.nanmean(ind))
            out.append((f"[{pipe}] DP's group error is close (within 3 points) to the independent-error estimate "
                        f"of eq. 66 ({proto} set).", f"measured {_pm(gd)}, eq. 66 estimate {_pm(ind)}",
                        "supported" if gap < 0.03 else "not supported"))
            if proto == "large":
                cas_avg = {c: np.nanmean(_vals(rows, c, "test", "average")) for c in cas}
                best = min(cas_avg, key=cas_avg.get)
                dpa = np.nanmean(_vals(rows, dp, "test", "average"))
                out.append((f"[{pipe}] With a large training set DP is as good as the best CA model in average "
                            "error: at most 1 point worse (section 6.3).", f"{dp} {_pm(_vals(rows, dp, 'test', 'average'))}, best CA "
                            f"{best} {_pm(_vals(rows, best, 'test', 'average'))}",
                            "supported" if dpa - cas_avg[best] < 0.01 else "not supported"))
        for proto in ("large", "small"):
            rows = [x for x in u.get(proto, []) if x["pipeline"] == "classic"]
            names = {x["learner"] for x in rows}
            for gen, dis in ((("C1", "C2"), ("C3", "C4")), (("F1", "F2"), ("F3", "F4"))):
                if pipe == "classic" and names >= set(gen + dis):
                    g = [x["test"]["average"] for x in rows if x["learner"] in gen]
                    d = [x["test"]["average"] for x in rows if x["learner"] in dis]
                    out.append((f"[classic] Discriminative training beats generative ({'/'.join(dis)} vs {'/'.join(gen)}, {proto} set).",
                                f"{_pm(d)} vs {_pm(g)} average test error", verdict(d, g)))
    na = u.get("new_affordance", [])
    for pipe in sorted({x["pipeline"] for x in na}):
        curves = [x["curves"] for x in na if x["pipeline"] == pipe]
        sizes = sorted({int(s) for c in curves for aff in c.get("ca_chain", {}).values() for s in aff})
        if not sizes or not any("dp" in c for c in curves):
            continue
        small_s = [s for s in sizes if s <= 30] or sizes[:1]

        def pooled(kind, ss, curves=curves):
            return [np.mean(v) for c in curves for aff in c.get(kind, {}).values() for s in ss for v in [aff.get(str(s), [])] if v]

        a, d = pooled("ca_chain", small_s), pooled("dp", small_s)
        out.append((f"[{pipe}] A new affordance is learned from a handful of examples: CA-chain beats DP at {small_s} frames (section 6.6).",
                    f"CA-chain {_pm(a)} vs DP {_pm(d)}", verdict(a, d)))
        if any("probe" in c for c in curves):
            pr = pooled("probe", small_s)
            out.append((f"[{pipe}] At {small_s} frames CA-chain on the frozen categorization beats a linear probe "
                        "on the frozen DP encoder.", f"CA-chain {_pm(a)} vs probe {_pm(pr)}", verdict(a, pr)))
        big = sizes[-1:]
        out.append((f"[{pipe}] With more data CA-full overtakes CA-chain ({big[0]} frames, section 6.6.3).",
                    f"CA-full {_pm(pooled('ca_full', big))} vs CA-chain {_pm(pooled('ca_chain', big))}",
                    verdict(pooled("ca_full", big), pooled("ca_chain", big))))
    util_units = [x for x in u.get(res.config["utility"]["source"], []) if "utility" in x]
    if util_units:
        g = [x["utility"][s]["gluck"] for x in util_units for s in ("train", "test", "new")]
        out.append(("Claim 1: no categorization is less predictive than the base utility (Gluck utility >= 0).",
                    f"min Gluck utility over {len(g)} measurements: {min(g):.4f}",
                    "supported" if min(g) >= -1e-9 else "not supported"))
        chain = [x for x in util_units if x["family"] == "chain"]
        ok = [x["test"]["average"] <= x["utility"]["test"]["bound"] + 1e-9 for x in chain]
        if chain:
            out.append(("Claim 2 / figure 22: for CA-chain models the test error stays below 1 - U_D/K.",
                        f"{sum(ok)} of {len(ok)} CA-chain runs below their bound",
                        "supported" if all(ok) else "not supported"))
        pairs = [(x["utility"]["eq86_test"], x["utility"]["hard_test"]) for x in util_units if "eq86_test" in x["utility"]]
        if pairs:
            rel = max(abs(a - b) / max(abs(b), 1e-12) for a, b in pairs)
            out.append(("Claim 4 / eq. 86: the confusion matrix and the true P, S give the empirical utility of the "
                        "hard test assignments (agreement within 2%).",
                        f"largest relative difference over {len(pairs)} categorizations: {100 * rel:.2f}%",
                        "supported" if rel < 0.02 else "not supported"))
        c5 = [x["utility"]["new"]["gluck"] for x in util_units if x["learner"] == "C5"]
        rest = [x["utility"]["new"]["gluck"] for x in util_units if x["learner"] in ("C1", "C2", "C3", "C4")]
        if c5 and rest:
            out.append(("Section 7.1.4: C5's re-categorization generalizes worse to the new affordances (lower utility than C1-C4).",
                        f"Gluck utility on the new set: C5 {_pm(c5, pct=False, digits=3)} vs C1-C4 {_pm(rest, pct=False, digits=3)}",
                        verdict(c5, rest)))
    refs = list(res.references.values())
    if refs:
        o = [r["oracle"] for r in refs]
        out.append(("Claim 2 on the true categorization: the chain error is at most 1 - U_M/K (eq. 74).",
                    f"chain error {_pm([x['chain_error'] for x in o])} vs bound {_pm([x['bound'] for x in o])}",
                    "supported" if all(x["chain_error"] <= x["bound"] + 1e-12 for x in o) else "not supported"))
        t = [r["true_categorization"] for r in refs]
        seven = [x["7 categories"]["model"] for x in t]
        two = [x["furniture / other"]["model"] for x in t]
        out.append(("Table 10: the 7 categories have a higher model utility than furniture / non-furniture (6 affordances).",
                    f"U_M {_pm(seven, pct=False, digits=2)} vs {_pm(two, pct=False, digits=2)}", verdict(two, seven)))
    ub = [x for x in u.get("unbalanced", []) if "two_step" in x]
    if ub:
        rare = res.config["unbalanced"]["rare"]
        k = list(base).index(rare)
        for x_name in sorted({x["learner"] for x in ub}):
            two = [x["two_step"]["ca_chain"] for x in ub if x["learner"] == x_name]
            two_full = [x["two_step"]["ca_full"] for x in ub if x["learner"] == x_name]
            joint = [x["test"]["affordance"][k] for x in ub if x["learner"] == x_name]
            dp_name = "DP" if not x_name.startswith("CNN") else "CNN-dp_separate"
            dp = [x["test"]["affordance"][k] for x in u["unbalanced"] if x["learner"] == dp_name]
            out.append((f"Section 6.7: a rare affordance ({rare}) learned as a new one on {x_name}'s categorization beats DP.",
                        f"two-step CA-chain {_pm(two)} (CA-full {_pm(two_full)}; trained jointly {_pm(joint)}) "
                        f"vs {dp_name} {_pm(dp)}", verdict(two, dp)))
    return out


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
    md += ["## Claims", "", "| Claim | Evidence | Verdict |", "|---|---|---|"]
    md += [f"| {c} | {e} | {v} |" for c, e, v in claims(res)]
    md += ["", "Verdict rule: supported when the ordering holds by more than the sum of the two standard errors "
           "(over seeds, and over the listed models or learning-curve draws where several are pooled); not "
           "supported when reversed; inconclusive otherwise. Each comparison is the one its section makes, fixed in advance.", ""]
    if res.notes:
        md += ["## Notes on the draws", ""] + [f"- {n}" for n in dict.fromkeys(res.notes)] + [""]
    md += [f"New affordances: {', '.join(new)}."]
    return write_text_atomic(out / "report.md", "\n".join(md) + "\n")
