"""The report's verdict on each claim of chapters VI-VII that the runs measured.

Each claim is a small function of the results returning ``(claim, evidence, verdict)`` rows; each
threshold it tests is a named constant below. Orderings follow one rule (:func:`verdict`):
*supported* when the predicted ordering holds by more than the sum of the two standard errors,
*not supported* when it is reversed, *inconclusive* otherwise. The comparisons are those of
sections 6.3-6.7, fixed in advance: never the best-on-test of many models.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: DP's group error counts as "close" to the eq. 66 estimate within this many points (section 6.3).
INDEPENDENT_GAP = 0.03
#: With a large training set DP is "as good as" the best CA model when at most this much worse.
DP_MARGIN = 0.01
#: Eq. 86 "gives" the empirical utility when the relative difference is below this.
EQ86_TOLERANCE = 0.02
#: Rounding allowed when a utility must be >= 0 or an error must stay below its bound.
ROUNDING = 1e-9
#: ...and for the oracle's chain error against the eq. 74 bound (both exact fractions).
ORACLE_ROUNDING = 1e-12
#: Training-set sizes that count as "a handful of examples" for a new affordance (section 6.6).
FEW_FRAMES = 30


@dataclass(frozen=True)
class Comparison:
    """One pipeline's learners in the comparisons of sections 6.3-6.4."""

    pipeline: str
    dp: str  # its DP
    scarce: tuple[str, ...]  # expected to beat DP with scarce data
    group: tuple[str, ...]  # expected to have a lower group error than DP


COMPARISONS = (Comparison("classic", "DP", ("C3", "C4", "C5"), ("C3", "C4", "C5", "F3", "F4")),
               Comparison("learned", "CNN-dp_separate", ("CNN-ca_chain",), ("CNN-ca_chain", "CNN-ca_full")))
#: Generative against discriminative classic algorithms (section 6.3-6.4).
GENERATIVE_VS_DISCRIMINATIVE = ((("C1", "C2"), ("C3", "C4")), (("F1", "F2"), ("F3", "F4")))


def pm(vals, pct: bool = True, digits: int = 1) -> str:
    """Mean ± standard deviation of the finite ``vals`` (``_`` when there are none)."""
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


def _yes(ok: bool) -> str:
    return "supported" if ok else "not supported"


def close_to_independent(measured: float, estimate: float) -> str:
    """DP's group error within :data:`INDEPENDENT_GAP` of the eq. 66 estimate."""
    return _yes(abs(measured - estimate) < INDEPENDENT_GAP)


def as_good_as_best(dp: float, best: float) -> str:
    """DP's average error at most :data:`DP_MARGIN` above the best CA model's."""
    return _yes(dp - best < DP_MARGIN)


def eq86_agrees(relative_difference: float) -> str:
    return _yes(relative_difference < EQ86_TOLERANCE)


def _vals(units, learner, split, key):
    return [u[split][key] for u in units if u["learner"] == learner]


def scarce_data(units: dict, c: Comparison) -> list[tuple[str, str, str]]:
    """Section 6.4: with scarce data the CA models beat DP in average test error."""
    small = [x for x in units.get("small", []) if x["pipeline"] == c.pipeline]
    names = {x["learner"] for x in small}
    if c.dp not in names or not names & set(c.scarce):
        return []
    a = [v for n in c.scarce for v in _vals(small, n, "test", "average")]
    d = _vals(small, c.dp, "test", "average")
    return [(f"[{c.pipeline}] With scarce data (section 6.4) {'/'.join(c.scarce)} beat DP in average test error.",
             f"{pm(a)} vs {c.dp} {pm(d)}", verdict(a, d))]


def group_consistency(units: dict, c: Comparison, proto: str) -> list[tuple[str, str, str]]:
    """Categories make group predictions consistent; DP's group error is near eq. 66; and with a
    large set DP is as good as the best CA model (section 6.3)."""
    rows = [x for x in units.get(proto, []) if x["pipeline"] == c.pipeline]
    names = {x["learner"] for x in rows}
    if c.dp not in names or not names & set(c.group):
        return []
    ga = [v for n in c.group for v in _vals(rows, n, "test", "group")]
    gd = _vals(rows, c.dp, "test", "group")
    cas = sorted(n for n in names if n != c.dp and not n.startswith("CNN-dp"))
    below = sum(np.nanmean(_vals(rows, n, "test", "group")) < np.nanmean(gd) for n in cas)
    out = [(f"[{c.pipeline}] Categories make group predictions consistent: {'/'.join(c.group)} have a lower "
            f"group error than DP ({proto} set).",
            f"{pm(ga)} vs {c.dp} {pm(gd)}; {below} of {len(cas)} CA models below DP", verdict(ga, gd))]
    ind = [x["test"]["independent"] for x in rows if x["learner"] == c.dp]
    out.append((f"[{c.pipeline}] DP's group error is close (within 3 points) to the independent-error estimate "
                f"of eq. 66 ({proto} set).", f"measured {pm(gd)}, eq. 66 estimate {pm(ind)}",
                close_to_independent(np.nanmean(gd), np.nanmean(ind))))
    if proto == "large":
        cas_avg = {n: np.nanmean(_vals(rows, n, "test", "average")) for n in cas}
        best = min(cas_avg, key=cas_avg.get)
        out.append((f"[{c.pipeline}] With a large training set DP is as good as the best CA model in average "
                    "error: at most 1 point worse (section 6.3).", f"{c.dp} {pm(_vals(rows, c.dp, 'test', 'average'))}, best CA "
                    f"{best} {pm(_vals(rows, best, 'test', 'average'))}",
                    as_good_as_best(np.nanmean(_vals(rows, c.dp, "test", "average")), cas_avg[best])))
    return out


def discriminative_training(units: dict, proto: str) -> list[tuple[str, str, str]]:
    """Classic discriminative training beats generative training."""
    rows = [x for x in units.get(proto, []) if x["pipeline"] == "classic"]
    names = {x["learner"] for x in rows}
    out = []
    for gen, dis in GENERATIVE_VS_DISCRIMINATIVE:
        if names >= set(gen + dis):
            g = [x["test"]["average"] for x in rows if x["learner"] in gen]
            d = [x["test"]["average"] for x in rows if x["learner"] in dis]
            out.append((f"[classic] Discriminative training beats generative ({'/'.join(dis)} vs {'/'.join(gen)}, {proto} set).",
                        f"{pm(d)} vs {pm(g)} average test error", verdict(d, g)))
    return out


def new_affordances(units: dict) -> list[tuple[str, str, str]]:
    """Section 6.6: CA-chain from a handful of examples; CA-full overtakes it with more data."""
    na = units.get("new_affordance", [])
    out = []
    for pipe in sorted({x["pipeline"] for x in na}):
        curves = [x["curves"] for x in na if x["pipeline"] == pipe]
        sizes = sorted({int(s) for c in curves for aff in c.get("ca_chain", {}).values() for s in aff})
        if not sizes or not any("dp" in c for c in curves):
            continue
        small_s = [s for s in sizes if s <= FEW_FRAMES] or sizes[:1]

        def pooled(kind, ss, curves=curves):
            return [np.mean(v) for c in curves for aff in c.get(kind, {}).values() for s in ss for v in [aff.get(str(s), [])] if v]

        a, d = pooled("ca_chain", small_s), pooled("dp", small_s)
        out.append((f"[{pipe}] A new affordance is learned from a handful of examples: CA-chain beats DP at {small_s} frames (section 6.6).",
                    f"CA-chain {pm(a)} vs DP {pm(d)}", verdict(a, d)))
        if any("probe" in c for c in curves):
            pr = pooled("probe", small_s)
            out.append((f"[{pipe}] At {small_s} frames CA-chain on the frozen categorization beats a linear probe "
                        "on the frozen DP encoder.", f"CA-chain {pm(a)} vs probe {pm(pr)}", verdict(a, pr)))
        big = sizes[-1:]
        out.append((f"[{pipe}] With more data CA-full overtakes CA-chain ({big[0]} frames, section 6.6.3).",
                    f"CA-full {pm(pooled('ca_full', big))} vs CA-chain {pm(pooled('ca_chain', big))}",
                    verdict(pooled("ca_full", big), pooled("ca_chain", big))))
    return out


def utilities(util_units: list[dict]) -> list[tuple[str, str, str]]:
    """Claims 1, 2 and 4 of chapter VII and section 7.1.4 on the learned categorizations."""
    if not util_units:
        return []
    g = [x["utility"][s]["gluck"] for x in util_units for s in ("train", "test", "new")]
    out = [("Claim 1: no categorization is less predictive than the base utility (Gluck utility >= 0).",
            f"min Gluck utility over {len(g)} measurements: {min(g):.4f}", _yes(min(g) >= -ROUNDING))]
    chain = [x for x in util_units if x["family"] == "chain"]
    ok = [x["test"]["average"] <= x["utility"]["test"]["bound"] + ROUNDING for x in chain]
    if chain:
        out.append(("Claim 2 / figure 22: for CA-chain models the test error stays below 1 - U_D/K.",
                    f"{sum(ok)} of {len(ok)} CA-chain runs below their bound", _yes(all(ok))))
    pairs = [(x["utility"]["eq86_test"], x["utility"]["hard_test"]) for x in util_units if "eq86_test" in x["utility"]]
    if pairs:
        rel = max(abs(a - b) / max(abs(b), 1e-12) for a, b in pairs)
        out.append(("Claim 4 / eq. 86: the confusion matrix and the true P, S give the empirical utility of the "
                    "hard test assignments (agreement within 2%).",
                    f"largest relative difference over {len(pairs)} categorizations: {100 * rel:.2f}%", eq86_agrees(rel)))
    c5 = [x["utility"]["new"]["gluck"] for x in util_units if x["learner"] == "C5"]
    rest = [x["utility"]["new"]["gluck"] for x in util_units if x["learner"] in ("C1", "C2", "C3", "C4")]
    if c5 and rest:
        out.append(("Section 7.1.4: C5's re-categorization generalizes worse to the new affordances (lower utility than C1-C4).",
                    f"Gluck utility on the new set: C5 {pm(c5, pct=False, digits=3)} vs C1-C4 {pm(rest, pct=False, digits=3)}",
                    verdict(c5, rest)))
    return out


def true_categorization(refs: list[dict]) -> list[tuple[str, str, str]]:
    """Claim 2 (eq. 74) and table 10 on the recording's true categories."""
    if not refs:
        return []
    o = [r["oracle"] for r in refs]
    t = [r["true_categorization"] for r in refs]
    seven = [x["7 categories"]["model"] for x in t]
    two = [x["furniture / other"]["model"] for x in t]
    return [("Claim 2 on the true categorization: the chain error is at most 1 - U_M/K (eq. 74).",
             f"chain error {pm([x['chain_error'] for x in o])} vs bound {pm([x['bound'] for x in o])}",
             _yes(all(x["chain_error"] <= x["bound"] + ORACLE_ROUNDING for x in o))),
            ("Table 10: the 7 categories have a higher model utility than furniture / non-furniture (6 affordances).",
             f"U_M {pm(seven, pct=False, digits=2)} vs {pm(two, pct=False, digits=2)}", verdict(two, seven))]


def rare_affordance(units: dict, base, rare: str) -> list[tuple[str, str, str]]:
    """Section 6.7: a rare affordance learned as a new one beats DP."""
    ub = [x for x in units.get("unbalanced", []) if "two_step" in x]
    if not ub:
        return []
    k = list(base).index(rare)
    out = []
    for name in sorted({x["learner"] for x in ub}):
        two = [x["two_step"]["ca_chain"] for x in ub if x["learner"] == name]
        two_full = [x["two_step"]["ca_full"] for x in ub if x["learner"] == name]
        joint = [x["test"]["affordance"][k] for x in ub if x["learner"] == name]
        pipe = next(x["pipeline"] for x in ub if x["learner"] == name)
        dp_name = {c.pipeline: c.dp for c in COMPARISONS}.get(pipe, "DP")
        dp = [x["test"]["affordance"][k] for x in units["unbalanced"] if x["learner"] == dp_name]
        out.append((f"Section 6.7: a rare affordance ({rare}) learned as a new one on {name}'s categorization beats DP.",
                    f"two-step CA-chain {pm(two)} (CA-full {pm(two_full)}; trained jointly {pm(joint)}) "
                    f"vs {dp_name} {pm(dp)}", verdict(two, dp)))
    return out


def claims(res) -> list[tuple[str, str, str]]:
    """(claim, evidence, verdict) for each claim the runs of ``res`` (a ``Results``) measured."""
    u, cfg = res.units, res.config
    out = []
    for c in COMPARISONS:
        out += scarce_data(u, c)
        for proto in ("large", "small"):
            out += group_consistency(u, c, proto)
        if c.pipeline == "classic":
            for proto in ("large", "small"):
                out += discriminative_training(u, proto)
    out += new_affordances(u)
    out += utilities([x for x in u.get(cfg["utility"]["source"], []) if "utility" in x])
    out += true_categorization(list(res.references.values()))
    out += rare_affordance(u, cfg["base_affordances"], cfg["unbalanced"]["rare"]) if u.get("unbalanced") else []
    return out
