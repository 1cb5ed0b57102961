"""What one unit computes: the evaluation of a fitted learner, and a new-affordance grid.

A *unit* is one learner trained on one protocol's training set for one seed (``base_unit``) or,
for the new-affordance protocol, one pipeline's whole learning-curve grid
(``new_affordance_unit``). Each returns the JSON document the cache stores; fitting is the
caller's (``fit(spec, task, affordances=None) -> Fitted``, memoised per process).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from tqdm.auto import tqdm

from cap_torch import inference, metrics, utility
from cap_torch.data import Frames
from cap_torch.experiments import learners as L
from cap_torch.experiments import protocols as P
from cap_torch.experiments.config import ExperimentsConfig

FitFn = Callable[..., L.Fitted]


def eval_dict(log_post, logits, truth, mask, true_category, n_categories: int) -> dict:
    ev = metrics.evaluate(log_post, logits, truth, mask, true_category, n_categories)
    out = {
        "affordance": ev.affordance_error.tolist(),
        "average": ev.average_error,
        "group": ev.group_error,
        "group_marginal": ev.group_error_marginal,
        "independent": ev.independent_group_error,
        "category": ev.category_error,
        "category_matched": float("nan"),
        "confusion": None if ev.confusion is None else ev.confusion.tolist(),
    }
    if log_post.shape[1] > 1:
        out["category_matched"] = metrics.category_error(true_category, log_post.argmax(1), n_categories, match=True)
    return out


def truth(frames: Frames, names) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's true affordances ``(F, K)`` of the named columns, all known."""
    cols = P.columns(frames, names)
    return frames.gt_affordance[:, cols], np.ones((len(frames), len(cols)), dtype=bool)


def test_errors(model, test: Frames, name: str) -> list[float]:
    """Test error of ``model``'s marginal (eq. 60) on affordance ``name``: ``[error]``."""
    gt, mask = truth(test, [name])
    lp, lg = model.factors(test)
    return metrics.affordance_errors(inference.marginal(lp, lg).numpy() > 0.5, gt, mask).tolist()


def _set_utilities(fitted: L.Fitted, task: P.Task, new_set: Frames, new_names) -> dict:
    """Empirical and Gluck utilities of the categorization on the train, test and new sets."""
    out = {}
    sets = {
        "train": (task.train, *L.targets(task.train, task.affordances)),
        "test": (task.test, *truth(task.test, task.affordances)),
        "new": (new_set, *L.targets(new_set, new_names)),
    }
    for name, (frames, y, mask) in sets.items():
        q = np.exp(fitted.factors(frames)[0])  # (F, N)
        values = np.where(mask, y, -1).round().astype(int)
        ud = utility.empirical_utility(posterior=q, values=values, per_attribute=True)
        u0 = utility.empirical_utility(labels=np.zeros(len(frames), int), values=values, per_attribute=True)
        out[name] = {"empirical": float(np.sum(ud)), "base": float(np.sum(u0)), "gluck": float(np.sum(ud) - np.sum(u0)),
                     "k": len(ud), "bound": float(1 - np.mean(ud))}
    return out


def _chain_error_on_new(fitted: L.Fitted, task: P.Task, new_set: Frames, new_names, eps: float) -> dict:
    """Figure 23: the categorization's chain prediction of the new affordances, P(A|C) from the new set."""
    q_new = np.exp(fitted.factors(new_set)[0])
    y_new, m_new = L.targets(new_set, new_names)
    log_post_test = fitted.factors(task.test)[0]
    logits = []
    for j in range(len(new_names)):
        keep = m_new[:, j]
        p = L.chain_probability(q=q_new[keep], y=y_new[keep, j], eps=eps)
        logits.append(np.log(p) - np.log1p(-p))
    logits = np.broadcast_to(np.stack(logits, -1)[None], (len(task.test), q_new.shape[1], len(new_names))).copy()
    gt, mask = truth(task.test, new_names)
    ev = metrics.evaluate(log_post_test, logits, gt, mask)
    return {"average": ev.average_error, "group": ev.group_error, "affordance": ev.affordance_error.tolist()}


def utilities(fitted: L.Fitted, task: P.Task, new_set: Frames, new_names, eps: float) -> dict:
    """Section 7.1.4: empirical utilities of ``fitted``'s categorization on three sets."""
    out = _set_utilities(fitted, task, new_set, new_names)
    # Claim 4: eq. 86 from the true parameters and the test confusion, against the hard-label data estimate
    test, (gt, _) = task.test, truth(task.test, task.affordances)
    hard = fitted.factors(test)[0].argmax(1)
    present = np.unique(test.gt_category)
    prior_k, dist = utility.estimate_parameters(labels=np.searchsorted(present, test.gt_category),
                                                values=gt.astype(int), n_categories=len(present))
    conf = metrics.confusion_matrix(np.searchsorted(present, test.gt_category), hard, len(present),
                                    fitted.factors(test)[0].shape[1])
    out["eq86_test"] = utility.empirical_utility(prior=prior_k[0], dist=dist, confusion=conf)
    out["hard_test"] = utility.empirical_utility(labels=hard, values=gt.astype(int),
                                                 n_categories=fitted.factors(test)[0].shape[1])
    if fitted.prior is not None and fitted.chain_probability is not None:
        out["model"] = utility.model_utility(prior=fitted.prior, s=fitted.chain_probability)
        out["model_gluck"] = utility.gluck_utility(prior=fitted.prior, s=fitted.chain_probability)
    out["new_error"] = _chain_error_on_new(fitted, task, new_set, new_names, eps)
    return out


def _recategorization(lp, lg, frames: Frames, task: P.Task, prior, eps: float) -> dict:
    n_cat = len(task.train.category_names)
    rc = metrics.recategorization(lp, lg, frames.gt_category, n_cat, prior=prior)
    return {
        "prior": rc.prior.tolist(), "affordance_prob": rc.affordance_prob.tolist(),
        "posterior_frequency": rc.posterior_frequency.tolist(), "groups": rc.groups,
        "correspondence": rc.correspondence, "regrouped": rc.regrouped.tolist(),
        "row_order": rc.row_order.tolist(), "column_order": rc.column_order.tolist(),
        "table": rc.table(frames.category_names, task.affordances, eps),
    }


def base_unit(fitted: L.Fitted, task: P.Task, new_set: Frames, new_names, eps: float) -> dict:
    """Training and test errors of ``fitted`` on ``task``; for a CA model also its
    re-categorization (section 6.5) and utilities (section 7.1.4)."""
    n_cat = len(task.train.category_names)
    y, mask = L.targets(task.train, task.affordances)
    res = {"learner": fitted.spec.label, "pipeline": fitted.spec.pipeline, "family": fitted.spec.family,
           "objective": fitted.objective, "fixed": fitted.fixed, "history": fitted.history}
    lp_tr, lg_tr = fitted.factors(task.train)
    res["train"] = eval_dict(lp_tr, lg_tr, y, mask, task.train.gt_category, n_cat)
    lp_te, lg_te = fitted.factors(task.test)
    gt, tmask = truth(task.test, task.affordances)
    res["test"] = eval_dict(lp_te, lg_te, gt, tmask, task.test.gt_category, n_cat)
    if fitted.spec.family != "dp":
        for split, lp, lg, fr in (("train", lp_tr, lg_tr, task.train), ("test", lp_te, lg_te, task.test)):
            res[f"recat_{split}"] = _recategorization(lp, lg, fr, task, fitted.prior, eps)
        res["utility"] = utilities(fitted, task, new_set, new_names, eps)
    return res


def two_step(fit: FitFn, spec: L.Spec, task: P.Task, cfg: ExperimentsConfig) -> dict:
    """Section 6.7: learn the others, then the rare affordance as a new one."""
    rare = cfg.unbalanced.rare
    others = tuple(a for a in task.affordances if a != rare)
    fitted = fit(spec, task, others)
    out = {}
    for kind in ("ca_chain", "ca_full"):
        m = L.new_affordance_model(kind, fitted, task.train, rare, eps=cfg.new_affordance.eps,
                                   l2=cfg.new_affordance.l2, standardise_on=task.train)
        out[kind] = test_errors(m, task.test, rare)[0]
    return out


def new_affordance_unit(fit: FitFn, pipeline: str, large: P.Task, draws: P.NewAffordanceDraws,
                        cfg: ExperimentsConfig) -> dict:
    """Section 6.6: every new-affordance learner on every draw of the learning curves, on
    ``pipeline``'s categorization frozen after the large protocol."""
    na = cfg.new_affordance
    pipe = L.pipeline(pipeline)
    t0 = time.perf_counter()
    base_spec = L.Spec(pipeline, pipe.new_affordance_base(cfg))
    base = fit(base_spec, large)
    has_probe = pipe.probe_base is not None and "probe" in na.learners
    probe_base = fit(L.Spec(pipeline, pipe.probe_base), large) if has_probe else None
    kinds = [k for k in na.learners if k != "probe" or pipe.probe_base is not None]
    scratch_draws = pipe.scratch_draws(cfg)
    curves: dict[str, dict[str, dict[str, list[float]]]] = {k: {} for k in kinds}
    for (name, size, d), idx in tqdm(sorted(draws.sets.items()), desc=f"new affordances ({pipeline})",
                                     leave=False, disable=not cfg.progress):
        train = draws.pool.subset(idx)
        for kind in kinds:
            if kind == "dp" and scratch_draws is not None and d >= scratch_draws:
                continue
            model = L.new_affordance_model(
                kind, probe_base if kind == "probe" else base, train, name, eps=na.eps, l2=na.l2,
                standardise_on=large.train,
                dp_fit=lambda fr, nm=name, dd=d: L.fit(
                    L.Spec(pipeline, pipe.scratch), fr, (nm,), cfg, seed=large.seed * 1000 + dd,
                    features=base.appearance_fn, steps=na.learned_dp_steps),
            )
            err = test_errors(model, draws.test, name)[0]
            curves[kind].setdefault(name, {}).setdefault(str(size), []).append(float(err))
    return {"pipeline": pipeline, "base": base_spec.label, "curves": curves, "seed": large.seed,
            "seconds": time.perf_counter() - t0, "learned_dp_draws": na.learned_dp_draws, "draws": na.draws}
