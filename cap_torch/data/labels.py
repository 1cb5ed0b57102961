"""What the label columns of a dataset may hold, checked on reading (:func:`cap_torch.data.load_frames`
refuses a dataset before it is used): affordance outcomes 0 or 1 and categories in range
(:func:`label_problem`); a flag (a ``bool`` feature, or a mask or censoring column stored as
numbers) exactly 0 or 1 (:func:`flag_problem`); a continuous affordance a finite number, within
its physical range where it is measured (:func:`continuous_problem`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from cap_torch import schema

#: Where a measured continuous affordance can lie, in its unit (:data:`schema.CONTINUOUS_UNITS`):
#: the force the robot's drive needs to move an object (the drive gives at most 60 N, so 10 kN is
#: no measurement of it), and the height a cup comes to rest at (10 cm below the floor is far past
#: contact penetration, 10 m above any ceiling).
PHYSICAL_RANGE: dict[str, tuple[float, float]] = {"push_force": (0.0, 1e4), "rest_height": (-0.1, 10.0)}
#: The range of a quantity :data:`PHYSICAL_RANGE` does not list.
OTHER_RANGE = (-1e6, 1e6)


def number(v) -> str:
    """A stored number as an ``error:`` line names it (``0.25``, ``3e+38``, ``nan``)."""
    return f"{float(v):g}"


def flag_problem(values: np.ndarray) -> str | None:
    """What keeps ``values (F, C)`` (a flag column's stored numbers) from being flags, or None."""
    v = np.asarray(values)
    if v.dtype == bool:
        return None
    flat = v.reshape(len(v), -1)
    bad = ~((flat == 0) | (flat == 1))  # a NaN is neither
    if not bad.any():
        return None
    i, k = np.argwhere(bad)[0]
    return f"holds {number(flat[i, k])} at frame {i} (value {k}), but a flag is 0 or 1 (false or true)"


def continuous_problem(cols: Mapping[str, np.ndarray], names: Sequence[str]) -> str | None:
    """What is wrong with the continuous-affordance columns ``cols`` (by feature key; ``names``
    the quantities in column order), or None; a dataset without them has nothing wrong."""
    if schema.CONTINUOUS_VALUE not in cols:
        return None
    value = np.asarray(cols[schema.CONTINUOUS_VALUE], dtype=np.float64)
    value = value.reshape(len(value), -1)  # (F, C)
    if value.shape[1] != len(names):
        return f"column {schema.CONTINUOUS_VALUE!r} holds {value.shape[1]} values a frame but names {len(names)} quantities"
    for key in (schema.CONTINUOUS_MASK, schema.CONTINUOUS_CENSORED):
        problem = flag_problem(cols[key]) if key in cols else None
        if problem:
            return f"column {key!r} {problem}"
    bad = ~np.isfinite(value)
    if bad.any():
        i, k = np.argwhere(bad)[0]
        return f"column {schema.CONTINUOUS_VALUE!r} ({names[k]!r}) holds {number(value[i, k])} at frame {i}, but a value is a finite number"
    mask = np.asarray(cols.get(schema.CONTINUOUS_MASK, np.zeros(value.shape)), dtype=np.float64).reshape(value.shape) != 0
    for k, name in enumerate(names):
        lo, hi = PHYSICAL_RANGE.get(name, OTHER_RANGE)
        out = mask[:, k] & ((value[:, k] < lo) | (value[:, k] > hi))
        if out.any():
            i = int(np.flatnonzero(out)[0])
            unit = schema.CONTINUOUS_UNITS[schema.CONTINUOUS.index(name)] if name in schema.CONTINUOUS else ""
            return (f"column {schema.CONTINUOUS_VALUE!r} ({name!r}) holds {number(value[i, k])} {unit} at frame {i}, outside "
                    f"the physical range {lo:g}..{hi:g} {unit}")
    return None


def label_problem(cols: Mapping[str, np.ndarray], names: Sequence[str], categories: Sequence[str]) -> str | None:
    """What is wrong with the label columns ``cols`` (by feature key), or None: a measured
    affordance outcome not 0 or 1, a category outside ``-1..N-1`` (-1: not given), a true
    category outside ``0..N-1``, a true affordance not 0 or 1 (a NaN one included)."""
    aff = np.asarray(cols[schema.AFFORDANCE], dtype=np.float64).reshape(len(cols[schema.AFFORDANCE]), -1)
    mask = np.asarray(cols[schema.AFFORDANCE_MASK]).reshape(aff.shape)
    gt = np.asarray(cols[schema.GT_AFFORDANCE], dtype=np.float64).reshape(aff.shape)
    checks = [
        (schema.AFFORDANCE_MASK, (mask != 0) & (mask != 1), mask, "a measured flag is 0 or 1"),
        (schema.AFFORDANCE, (mask != 0) & (aff != 0) & (aff != 1), aff, "a measured outcome is 0 or 1"),
        (schema.GT_AFFORDANCE, (gt != 0) & (gt != 1), gt, "a true outcome is 0 or 1"),
    ]
    for key, bad, values, rule in checks:
        if bad.any():
            i, k = np.argwhere(bad)[0]
            return f"column {key!r} ({names[k]!r}) holds {float(values[i, k])!r} at frame {i}, but {rule}"
    n = len(categories)
    for key, low in ((schema.CATEGORY, -1), (schema.GT_CATEGORY, 0)):
        c = np.asarray(cols[key]).reshape(-1)
        bad = (c < low) | (c >= n)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            return f"column {key!r} holds {int(c[i])} at frame {i}, outside {low}..{n - 1} ({n} categories)"
    return None
