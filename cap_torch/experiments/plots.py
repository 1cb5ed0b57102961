"""The report's figures as PNG files (matplotlib, Agg backend, no display needed).

Each function takes the cached unit results (plain dicts, see :mod:`.runner`), writes one PNG
atomically and returns its path, or None when there is nothing to draw.
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)
    return path


def curve_label(unit: dict, kind: str) -> str:
    names = {"ca_chain": "CA-chain", "ca_full": "CA-full", "dp": "DP (from scratch)", "probe": "linear probe (DP encoder)"}
    return f"{unit['pipeline']}: {names.get(kind, kind)}"


def learning_curves(units: list[dict], path: Path) -> Path | None:
    """Figure 20: new-affordance test error against training-set size, mean +- std."""
    if not units:
        return None
    # (label) -> affordance -> size -> errors over seeds and draws
    data: dict[str, dict[str, dict[int, list[float]]]] = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    affs: list[str] = []
    for u in units:
        for kind, per_aff in u["curves"].items():
            for aff, per_size in per_aff.items():
                if aff not in affs:
                    affs.append(aff)
                for size, errs in per_size.items():
                    data[curve_label(u, kind)][aff][int(size)].extend(errs)
    if not data:
        return None
    panels = [*affs, "average", "average (log-log)"]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 3.4), squeeze=False, layout="constrained")
    for label, per_aff in sorted(data.items()):
        for ax, panel in zip(axes[0], panels):
            if panel in per_aff:
                sizes = sorted(per_aff[panel])
                vals = [per_aff[panel][s] for s in sizes]
            else:
                common = sorted(set.intersection(*(set(per_aff[a]) for a in affs if a in per_aff))) if per_aff else []
                sizes = common
                # the average over affordances of each draw's error, paired by position
                vals = [list(np.mean([per_aff[a][s][: min(len(per_aff[b][s]) for b in affs if b in per_aff)]
                                      for a in affs if a in per_aff], axis=0)) for s in sizes]
            if not sizes:
                continue
            mean = np.array([np.mean(v) for v in vals])
            std = np.array([np.std(v) for v in vals])
            ax.errorbar(sizes, 100 * mean, yerr=100 * std, marker="o", capsize=3, label=label)
            ax.set_xscale("log")  # sizes run from 10 to 400
            if panel.endswith("(log-log)"):
                ax.set_yscale("log")
    for ax, panel in zip(axes[0], panels):
        ax.set_title(panel)
        ax.set_xlabel("training frames")
        ax.set_ylabel("test error (%)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    return _save(fig, path)


def _ca_units(units: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = defaultdict(list)
    for u in units:
        if "utility" in u:
            out[u["learner"]].append(u)
    return out


def utilities(units: list[dict], path: Path) -> Path | None:
    """Figure 21: Gluck utility (empirical minus base) of each categorization on three sets."""
    by = _ca_units(units)
    if not by:
        return None
    names = list(by)
    sets = [("train", "training (base affordances)"), ("test", "test (base affordances)"), ("new", "new affordances")]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(names) + 2), 3.6), layout="constrained")
    width = 0.8 / len(sets)
    for j, (key, label) in enumerate(sets):
        vals = [[u["utility"][key]["gluck"] for u in by[n]] for n in names]
        ax.bar(np.arange(len(names)) + j * width, [np.mean(v) for v in vals], width,
               yerr=[np.std(v) for v in vals], capsize=2, label=label)
    ax.set_xticks(np.arange(len(names)) + width, names, rotation=30, ha="right")
    ax.set_ylabel("Gluck utility U_D - U_0")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def utility_bound(units: list[dict], path: Path) -> Path | None:
    """Figure 22: the bound 1 - U_D / K against the measured average error, train and test."""
    by = _ca_units(units)
    if not by:
        return None
    names = list(by)
    fig, axes = plt.subplots(1, 2, figsize=(max(8.0, 1.2 * len(names) + 4), 3.6), squeeze=False, layout="constrained")
    for ax, split in zip(axes[0], ("train", "test")):
        bound = [np.mean([u["utility"][split]["bound"] for u in by[n]]) for n in names]
        err = [np.nanmean([u[split]["average"] for u in by[n]]) for n in names]
        x = np.arange(len(names))
        ax.bar(x - 0.2, 100 * np.array(bound), 0.4, label="1 - U_D / K (bound)")
        ax.bar(x + 0.2, 100 * np.array(err), 0.4, label="average error")
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.set_title(split)
        ax.set_ylabel("%")
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    return _save(fig, path)


def new_utility(units: list[dict], path: Path) -> Path | None:
    """Figure 23: utility on the new affordances against their chain prediction error."""
    by = _ca_units(units)
    if not by:
        return None
    names = list(by)
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.9 * len(names) + 2), 6.0), layout="constrained")
    x = np.arange(len(names))
    ud = [np.mean([u["utility"]["new"]["empirical"] / u["utility"]["new"]["k"] for u in by[n]]) for n in names]
    avg = [np.nanmean([u["utility"]["new_error"]["average"] for u in by[n]]) for n in names]
    grp = [np.nanmean([u["utility"]["new_error"]["group"] for u in by[n]]) for n in names]
    axes[0].bar(x - 0.2, ud, 0.4, label="U_D / K on the new set")
    axes[0].bar(x + 0.2, avg, 0.4, label="average error (fraction)")
    axes[1].bar(x - 0.2, 100 * np.array(avg), 0.4, label="average error")
    axes[1].bar(x + 0.2, 100 * np.array(grp), 0.4, label="group error")
    axes[1].set_ylabel("%")
    for ax in axes:
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.legend(fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def confusions(units: list[dict], path: Path, category_names, split: str = "test", regrouped: bool = False) -> Path | None:
    """Row-normalised category confusion matrices of every CA learner (first seed).

    ``regrouped`` draws section 6.5.2's view: columns grouped by affordance signature.
    """
    seen: dict[str, dict] = {}
    for u in units:
        if u.get(split, {}).get("confusion") is not None and u["learner"] not in seen:
            seen[u["learner"]] = u
    if not seen:
        return None
    n = len(seen)
    cols = min(n, 5)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 3.0 * rows), squeeze=False, layout="constrained")
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (name, u) in zip(axes.ravel(), seen.items()):
        if regrouped and f"recat_{split}" in u:
            rc = u[f"recat_{split}"]
            conf = np.asarray(rc["regrouped"], dtype=float)
            ylabels = [category_names[i] for i in rc["row_order"]]
            xlabels = [str(c + 1) for c in rc["column_order"]]
        else:
            conf = np.asarray(u[split]["confusion"], dtype=float)
            ylabels = list(category_names)[: conf.shape[0]]
            xlabels = [str(c + 1) for c in range(conf.shape[1])]
        conf = conf / np.maximum(conf.sum(1, keepdims=True), 1)
        ax.axis("on")
        ax.imshow(conf, vmin=0, vmax=1, cmap="Blues")
        ax.set_xticks(range(len(xlabels)), xlabels, fontsize=7)
        ax.set_yticks(range(len(ylabels)), ylabels, fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("learned category", fontsize=7)
    return _save(fig, path)


def histories(units: list[dict], path: Path) -> Path | None:
    """Appendix C: LL and CLL (and training error) per iteration of each learner (first seed)."""
    seen: dict[str, dict] = {}
    for u in units:
        h = u.get("history") or []
        if h and any("ll" in r or "cll" in r for r in h) and u["learner"] not in seen:
            seen[u["learner"]] = u
    if not seen:
        return None
    keys = [("ll", "LL"), ("cll", "CLL"), ("train_error", "training error")]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4), squeeze=False, layout="constrained")
    for name, u in seen.items():
        h = u["history"]
        for ax, (k, title) in zip(axes[0], keys):
            pts = [(r.get("iter", i), r[k]) for i, r in enumerate(h) if k in r and np.isfinite(r[k])]
            if pts:
                ax.plot(*zip(*pts), label=name)
                ax.set_title(title)
    for ax in axes[0]:
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    return _save(fig, path)
