"""Each verdict of the report at its threshold: just inside, just outside, and reversed."""

from __future__ import annotations

import pytest

from cap_torch.experiments import claims as C

D = 1e-4  # a step well above rounding and well below every threshold


@pytest.mark.parametrize(
    "measured,estimate,expected",
    [
        (0.20, 0.20 + C.INDEPENDENT_GAP - D, "supported"),  # just inside
        (0.20, 0.20 + C.INDEPENDENT_GAP + D, "not supported"),  # just outside
        (0.20 + C.INDEPENDENT_GAP - D, 0.20, "supported"),  # reversed, inside: the gap is two-sided
        (0.20 + C.INDEPENDENT_GAP + D, 0.20, "not supported"),
    ],
)
def test_dp_close_to_the_eq66_estimate(measured, estimate, expected):
    assert C.close_to_independent(measured, estimate) == expected


@pytest.mark.parametrize(
    "dp,best,expected",
    [
        (0.10 + C.DP_MARGIN - D, 0.10, "supported"),  # DP slightly worse, within the margin
        (0.10 + C.DP_MARGIN + D, 0.10, "not supported"),
        (0.05, 0.10, "supported"),  # reversed: DP better than every CA model
    ],
)
def test_dp_as_good_as_the_best_ca_model(dp, best, expected):
    assert C.as_good_as_best(dp, best) == expected


@pytest.mark.parametrize(
    "rel,expected",
    [(C.EQ86_TOLERANCE - D, "supported"), (C.EQ86_TOLERANCE + D, "not supported"), (0.0, "supported")],
)
def test_eq86_agreement(rel, expected):
    assert C.eq86_agrees(rel) == expected


@pytest.mark.parametrize(
    "lower,higher,expected",
    [
        ([0.10, 0.11, 0.12], [0.20, 0.21, 0.22], "supported"),
        ([0.20, 0.21], [0.10, 0.11], "not supported"),
        ([0.10, 0.30], [0.15, 0.35], "inconclusive (within noise)"),
        ([0.1], [0.2], "supported (one seed: no spread)"),
        ([], [0.2], "not measured"),
        # the sum of the standard errors is the threshold: [x - s, x + s] has standard error s
        ([0.05, 0.15], [0.20 + D - 0.05, 0.20 + D + 0.05], "supported"),
        ([0.05, 0.15], [0.20 - D - 0.05, 0.20 - D + 0.05], "inconclusive (within noise)"),
    ],
)
def test_verdict_rule(lower, higher, expected):
    assert C.verdict(lower, higher) == expected


def _unit(learner, pipeline, average, group, independent=0.0):
    return {"learner": learner, "pipeline": pipeline,
            "test": {"average": average, "group": group, "independent": independent}}


@pytest.mark.parametrize("gap,expected", [(C.INDEPENDENT_GAP - D, "supported"), (C.INDEPENDENT_GAP + D, "not supported")])
def test_group_claims_read_the_thresholds(gap, expected):
    c = C.COMPARISONS[0]
    units = {"large": [_unit("DP", "classic", 0.10, 0.30, independent=0.30 - gap),
                       _unit("C3", "classic", 0.10 - C.DP_MARGIN - D, 0.20)]}
    rows = C.group_consistency(units, c, "large")
    assert [r[2] for r in rows] == ["supported (one seed: no spread)", expected, "not supported"]
    assert "1 of 1 CA models below DP" in rows[0][1]


def test_claims_of_a_small_result_in_order():
    """Every claim function is reached from ``claims`` in the report's order."""

    class Res:
        units = {"small": [_unit("DP", "classic", 0.3, 0.5), _unit("C3", "classic", 0.2, 0.4)]}
        config = {"utility": {"source": "small"}, "base_affordances": ["a"], "unbalanced": {"rare": "a"}}
        references: dict = {}

    rows = C.claims(Res())
    assert [r[0].split(" ")[0] for r in rows] == ["[classic]"] * 3
    assert rows[0][0].startswith("[classic] With scarce data") and rows[0][2] == "supported (one seed: no spread)"
