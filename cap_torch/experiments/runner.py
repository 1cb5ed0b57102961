"""Run the protocols: seeds, a results cache, progress bars.

A *unit* is one learner trained on one protocol's training set for one seed (or, for the new
affordance protocol, one pipeline's whole learning-curve grid). Its result is a JSON document
cached under ``OUT/cache/<key>.json``, where the key hashes the unit's settings, a fingerprint of
the frames it uses and the source of the code that computes it; a re-run recomputes only units
whose inputs changed. References that cost nothing (label noise, the true-category oracle, the
utilities of the true categorization) are recomputed every time.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm.auto import tqdm

import cap_torch
from cap_torch import inference, metrics, utility
from cap_torch.config import to_dict
from cap_torch.data import Frames
from cap_torch.experiments import learners as L
from cap_torch.experiments import protocols as P
from cap_torch.experiments.config import ExperimentsConfig
from cap_torch.experiments.references import label_noise, oracle, true_categorization

_PKG = Path(cap_torch.__file__).resolve().parent
#: Sources whose change invalidates cached results.
CODE_PATHS = ("classic", "models", "experiments", "metrics.py", "inference.py", "utility.py", "data.py")
#: ...except those that only render cached results (tables and figures are remade on every run).
RENDERING = ("experiments/report.py", "experiments/plots.py")
#: Bumped whenever what a cached unit means changes (2: new affordances by the libraries' learners).
CACHE_SCHEMA = 2


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """Hash of the sources, taken once per process: the code that was imported computes the results."""
    h = hashlib.sha256(f"{cap_torch.__version__}/schema{CACHE_SCHEMA}".encode())
    for rel in CODE_PATHS:
        path = _PKG / rel
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            if f.is_file() and f.relative_to(_PKG).as_posix() not in RENDERING:
                h.update(str(f.relative_to(_PKG)).encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:16]


def fingerprint(frames: Frames) -> str:
    """Hash of everything a learner or an evaluation reads from ``frames``."""
    h = hashlib.sha256()
    for a in (frames.images, frames.affordance, frames.affordance_mask, frames.category,
              frames.gt_affordance, frames.gt_category, frames.object_id):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((frames.affordance_names, frames.category_names)).encode())
    return h.hexdigest()[:16]


def _key(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:20]


class Cache:
    """JSON results under ``root``, written atomically."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def get(self, key: str) -> dict | None:
        path = self.root / f"{key}.json"
        if not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError:
            return None

    def put(self, key: str, value: dict) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".{key}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(value, default=_json_default))
        os.replace(tmp, self.root / f"{key}.json")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"cannot store {type(o)} in the results cache")


# -- evaluation of one fitted learner ---------------------------------------------------------------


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


def _gt(frames: Frames, names) -> tuple[np.ndarray, np.ndarray]:
    cols = P.columns(frames, names)
    return frames.gt_affordance[:, cols], np.ones((len(frames), len(cols)), dtype=bool)


def utilities(fitted: L.Fitted, task: P.Task, new_set: Frames, new_names, eps: float) -> dict:
    """Section 7.1.4: empirical utilities of ``fitted``'s categorization on three sets."""
    out = {}
    sets = {
        "train": (task.train, *L.targets(task.train, task.affordances)),
        "test": (task.test, *_gt(task.test, task.affordances)),
        "new": (new_set, *L.targets(new_set, new_names)),
    }
    for name, (frames, y, mask) in sets.items():
        q = np.exp(fitted.factors(frames)[0])  # (F, N)
        values = np.where(mask, y, -1).round().astype(int)
        ud = utility.empirical_utility(posterior=q, values=values, per_attribute=True)
        u0 = utility.empirical_utility(labels=np.zeros(len(frames), int), values=values, per_attribute=True)
        out[name] = {"empirical": float(np.sum(ud)), "base": float(np.sum(u0)), "gluck": float(np.sum(ud) - np.sum(u0)),
                     "k": len(ud), "bound": float(1 - np.mean(ud))}
    # Claim 4: eq. 86 from the true parameters and the test confusion, against the hard-label data estimate
    test, (truth, _) = task.test, _gt(task.test, task.affordances)
    hard = fitted.factors(test)[0].argmax(1)
    present = np.unique(test.gt_category)
    prior_k, dist = utility.estimate_parameters(labels=np.searchsorted(present, test.gt_category),
                                                values=truth.astype(int), n_categories=len(present))
    conf = metrics.confusion_matrix(np.searchsorted(present, test.gt_category), hard, len(present),
                                    fitted.factors(test)[0].shape[1])
    out["eq86_test"] = utility.empirical_utility(prior=prior_k[0], dist=dist, confusion=conf)
    out["hard_test"] = utility.empirical_utility(labels=hard, values=truth.astype(int),
                                                 n_categories=fitted.factors(test)[0].shape[1])
    if fitted.prior is not None and fitted.chain_prob is not None:
        out["model"] = utility.model_utility(prior=fitted.prior, s=fitted.chain_prob)
        out["model_gluck"] = utility.gluck_utility(prior=fitted.prior, s=fitted.chain_prob)
    # figure 23: the categorization's chain prediction of the new affordances, P(A|C) from the new set
    q_new = np.exp(fitted.factors(new_set)[0])
    y_new, m_new = L.targets(new_set, new_names)
    log_post_test = fitted.factors(task.test)[0]
    logits = []
    for j in range(len(new_names)):
        keep = m_new[:, j]
        p = L.chain_probability(q=q_new[keep], y=y_new[keep, j], eps=eps)
        logits.append(np.log(p) - np.log1p(-p))
    logits = np.broadcast_to(np.stack(logits, -1)[None], (len(task.test), q_new.shape[1], len(new_names))).copy()
    truth, mask = _gt(task.test, new_names)
    ev = metrics.evaluate(log_post_test, logits, truth, mask)
    out["new_error"] = {"average": ev.average_error, "group": ev.group_error, "affordance": ev.affordance_error.tolist()}
    return out


def base_unit(fitted: L.Fitted, task: P.Task, new_set: Frames, new_names, eps: float) -> dict:
    n_cat = len(task.train.category_names)
    y, mask = L.targets(task.train, task.affordances)
    res = {"learner": fitted.spec.label, "pipeline": fitted.spec.pipeline, "family": fitted.spec.family,
           "objective": fitted.objective, "fixed": fitted.fixed, "history": fitted.history}
    lp_tr, lg_tr = fitted.factors(task.train)
    res["train"] = eval_dict(lp_tr, lg_tr, y, mask, task.train.gt_category, n_cat)
    lp_te, lg_te = fitted.factors(task.test)
    truth, tmask = _gt(task.test, task.affordances)
    res["test"] = eval_dict(lp_te, lg_te, truth, tmask, task.test.gt_category, n_cat)
    if fitted.spec.family != "dp":
        for split, lp, lg, fr in (("train", lp_tr, lg_tr, task.train), ("test", lp_te, lg_te, task.test)):
            rc = metrics.recategorization(lp, lg, fr.gt_category, n_cat, prior=fitted.prior)
            res[f"recat_{split}"] = {
                "prior": rc.prior.tolist(), "affordance_prob": rc.affordance_prob.tolist(),
                "posterior_frequency": rc.posterior_frequency.tolist(), "groups": rc.groups,
                "correspondence": rc.correspondence, "regrouped": rc.regrouped.tolist(),
                "row_order": rc.row_order.tolist(), "column_order": rc.column_order.tolist(),
                "table": rc.table(fr.category_names, task.affordances, eps),
            }
        res["utility"] = utilities(fitted, task, new_set, new_names, eps)
    return res


# -- the runner -------------------------------------------------------------------------------------


@dataclass
class Results:
    """Everything the report needs, per protocol and seed."""

    config: dict
    units: dict[str, list[dict]] = field(default_factory=dict)  # protocol -> unit results
    references: dict[int, dict] = field(default_factory=dict)  # seed -> references
    notes: list[str] = field(default_factory=list)
    timing: dict[str, float] = field(default_factory=dict)
    cached: int = 0
    computed: int = 0


def base_protocols(cfg: ExperimentsConfig, protocols) -> list[str]:
    """The protocols whose units train every learner: those asked for, and utility's source."""
    base = [p for p in ("large", "small", "unbalanced") if p in protocols]
    if "utility" in protocols and cfg.utility.source not in base:
        base.append(cfg.utility.source)
    return base


def unit_count(cfg: ExperimentsConfig, protocols) -> int:
    """Units a run of ``protocols`` under ``cfg`` goes through (computed or from the cache)."""
    n_specs = len(cfg.algorithms) * ("classic" in cfg.pipelines) + len(cfg.learned) * ("learned" in cfg.pipelines)
    per_seed = len(base_protocols(cfg, protocols)) * n_specs + ("new_affordance" in protocols) * len(cfg.pipelines)
    return len(cfg.seeds) * per_seed


class Runner:
    """Runs the requested protocols of ``cfg`` on ``frames``; results cached under ``out/cache``."""

    def __init__(self, cfg: ExperimentsConfig, frames: Frames, out: Path) -> None:
        self.cfg, self.frames, self.out = cfg, frames, Path(out)
        self.cache = Cache(self.out / "cache")
        self.code = code_version()
        self.data_fp = fingerprint(frames)
        self.fitted: dict[str, L.Fitted] = {}  # in-process memo, so new affordances reuse base models
        self.features: dict = {}
        self.on_unit = None  # called with each finished unit's label (the worker processes report)
        self.dry = False  # only look units up: a miss is noted in ``misses``, not computed
        self.misses: set[tuple[int, str]] = set()  # (seed, pipeline) of the units a dry run missed

    def specs(self) -> list[L.Spec]:
        out = []
        if "classic" in self.cfg.pipelines:
            out += [L.Spec("classic", a) for a in self.cfg.algorithms]
        if "learned" in self.cfg.pipelines:
            out += [L.Spec("learned", m) for m in self.cfg.learned]
        return out

    def _settings(self, spec: L.Spec) -> dict:
        c = to_dict(self.cfg)
        return c["classic"] if spec.pipeline == "classic" else {"model": c["model"], "fit": c["fit"]}

    def _fit(self, spec: L.Spec, task: P.Task, affordances=None) -> L.Fitted:
        affordances = tuple(affordances or task.affordances)
        key = _key({"fit": spec.label, "task": task.protocol, "seed": task.seed, "aff": affordances,
                    "rows": hashlib.sha256(task.train_index.tobytes()).hexdigest(),
                    "labels": fingerprint(task.train), "settings": self._settings(spec)})
        if key not in self.fitted:
            init = self._fit(L.Spec("classic", "C1"), task, affordances) if L.needs_c1(spec) else None
            self.fitted[key] = L.fit(spec, task.train, affordances, self.cfg, seed=task.seed,
                                     feature_cache=self.features, init=init)
        return self.fitted[key]

    def run(self, protocols) -> Results:
        cfg = self.cfg
        protocols = list(protocols)
        n_units = unit_count(cfg, protocols)
        t_start = time.perf_counter()
        if cfg.jobs > 1 and not self.dry:
            from cap_torch.experiments.parallel import fill_cache

            look = Runner(replace(cfg, jobs=1, progress=False), self.frames, self.out)
            look.dry = True
            res = look.run(protocols)  # complete when nothing is missing
            computed = 0
            if look.misses:
                computed = fill_cache(cfg, self.frames, self.out, protocols, look.misses)
                res = Runner(replace(cfg, jobs=1, progress=False), self.frames, self.out).run(protocols)  # all cached
            res.computed, res.cached = computed, n_units - computed
            res.config = to_dict(cfg)
            res.timing["total_s"] = time.perf_counter() - t_start
            return res
        # one BLAS thread in this process as in the workers: a BLAS that splits a product over
        # threads rounds differently, and a restart's tie can then go the other way
        with threadpool_limits(limits=1, user_api="blas"):
            res = self._run(protocols, n_units)
        res.timing["total_s"] = time.perf_counter() - t_start
        return res

    def _run(self, protocols: list[str], n_units: int) -> Results:
        cfg = self.cfg
        base = base_protocols(cfg, protocols)
        specs = self.specs()
        res = Results(config=to_dict(cfg))
        bar = tqdm(total=n_units, desc="experiments", unit="unit", disable=not cfg.progress)
        noise = label_noise(self.frames)  # of the whole recording: the same for every seed
        for seed in cfg.seeds:
            pool, test_all = P.object_split(self.frames, cfg.test_fraction, seed)
            test = P.test_set(test_all, cfg.max_test_frames, np.random.default_rng([seed, 7]))
            new_names = cfg.new_affordance.affordances
            new_set = P.new_set(pool, affordances=new_names, per_category=cfg.utility.new_per_category, seed=seed)
            res.references[seed] = {
                "label_noise": noise,
                "oracle": oracle(pool, test, cfg.base_affordances),
                "oracle_new": oracle(pool, test, new_names),
                "true_categorization": true_categorization(pool, tuple(cfg.base_affordances) + tuple(new_names)),
                "n_pool": len(pool), "n_test": len(test),
            }
            tasks = {}
            for name in base:
                tasks[name] = self._task(name, pool, test, seed)
                res.notes += [f"seed {seed}: {n}" for n in tasks[name].notes]
                res.references[seed][f"label_noise_{name}"] = label_noise(tasks[name].train)
                for spec in specs:
                    bar.set_postfix_str(f"{name} {spec.label} seed {seed}")
                    res.units.setdefault(name, []).append(self._base_unit(spec, tasks[name], new_set, res))
                    self._done(bar, f"{name} {spec.label} seed {seed}")
            if "new_affordance" in protocols:
                large = tasks.get("large") or self._task("large", pool, test, seed)
                draws = P.new_affordance_draws(pool, test, affordances=new_names, sizes=cfg.new_affordance.sizes,
                                               draws=cfg.new_affordance.draws, seed=seed)
                res.notes += [f"seed {seed}: {n}" for n in draws.notes]
                for pipeline in cfg.pipelines:
                    bar.set_postfix_str(f"new_affordance {pipeline} seed {seed}")
                    res.units.setdefault("new_affordance", []).append(self._new_unit(pipeline, large, draws, res))
                    self._done(bar, f"new_affordance {pipeline} seed {seed}")
        bar.close()
        return res

    def _done(self, bar, label: str) -> None:
        bar.update(1)
        if self.on_unit is not None:
            self.on_unit(label)

    def _task(self, name: str, pool: Frames, test: Frames, seed: int) -> P.Task:
        cfg = self.cfg
        aff = cfg.base_affordances
        if name == "large":
            return P.large(pool, test, affordances=aff, per_category=cfg.large.per_category,
                           label_fraction=cfg.large.label_fraction, seed=seed)
        if name == "small":
            return P.small(pool, test, affordances=aff, per_category=cfg.small.per_category,
                           label_fraction=cfg.small.label_fraction, seed=seed)
        u = cfg.unbalanced
        return P.unbalanced(pool, test, affordances=aff, rare=u.rare, rare_labels=u.rare_labels,
                            per_category=u.per_category, label_fraction=u.label_fraction, seed=seed)

    def _unit_key(self, kind: str, spec_label: str, task: P.Task, extra: dict) -> str:
        return _key({"kind": kind, "learner": spec_label, "protocol": task.protocol, "seed": task.seed,
                     "data": self.data_fp, "train": fingerprint(task.train), "test": fingerprint(task.test),
                     "code": self.code, **extra})

    def _base_unit(self, spec: L.Spec, task: P.Task, new_set: Frames, res: Results) -> dict:
        cfg = self.cfg
        extra = {"settings": self._settings(spec), "new": fingerprint(new_set),
                 "new_names": cfg.new_affordance.affordances, "eps": cfg.new_affordance.eps}
        two_step = task.protocol == "unbalanced" and spec.label in (cfg.new_affordance_base, "CNN-ca_full")
        if two_step:
            extra["unbalanced"] = to_dict(cfg.unbalanced)
        key = self._unit_key("base", spec.label, task, extra)
        hit = self.cache.get(key)
        if hit is not None:
            res.cached += 1
            return hit
        if self.dry:
            self.misses.add((task.seed, spec.pipeline))
            return {}
        t0 = time.perf_counter()
        fitted = self._fit(spec, task)
        out = base_unit(fitted, task, new_set, cfg.new_affordance.affordances, cfg.new_affordance.eps)
        if two_step:
            out["two_step"] = self._two_step(spec, task)
        out.update(seed=task.seed, protocol=task.protocol, seconds=time.perf_counter() - t0)
        self.cache.put(key, out)
        res.computed += 1
        return out

    def _two_step(self, spec: L.Spec, task: P.Task) -> dict:
        """Section 6.7: learn the others, then the rare affordance as a new one."""
        rare = self.cfg.unbalanced.rare
        others = tuple(a for a in task.affordances if a != rare)
        fitted = self._fit(spec, task, others)
        truth, mask = _gt(task.test, [rare])
        out = {}
        for kind in ("ca_chain", "ca_full"):
            m = L.learn_new_affordance(kind, fitted, task.train, rare, eps=self.cfg.new_affordance.eps,
                                       l2=self.cfg.new_affordance.l2, standardise_on=task.train)
            lp, lg = m.factors(task.test)
            out[kind] = metrics.affordance_errors(inference.marginal(lp, lg).numpy() > 0.5, truth, mask).tolist()[0]
        return out

    def _new_unit(self, pipeline: str, large: P.Task, draws: P.NewAffordanceDraws, res: Results) -> dict:
        cfg = self.cfg
        na = cfg.new_affordance
        base_spec = L.Spec("classic", cfg.new_affordance_base) if pipeline == "classic" else L.Spec("learned", "ca_full")
        probe_spec = L.Spec("learned", "dp_shared")
        settings = self._settings(base_spec)
        key = self._unit_key("new_affordance", pipeline, large, {
            "settings": settings, "na": to_dict(na), "sets": hashlib.sha256(
                b"".join(np.asarray(v).tobytes() for v in draws.sets.values())).hexdigest(),
            "set_keys": sorted(map(str, draws.sets))})
        hit = self.cache.get(key)
        if hit is not None:
            res.cached += 1
            return hit
        if self.dry:
            self.misses.add((large.seed, pipeline))
            return {}
        t0 = time.perf_counter()
        base = self._fit(base_spec, large)
        probe_base = self._fit(probe_spec, large) if pipeline == "learned" and "probe" in na.learners else None
        kinds = [k for k in na.learners if k != "probe" or pipeline == "learned"]
        curves: dict[str, dict[str, dict[str, list[float]]]] = {k: {} for k in kinds}
        test = draws.test
        for (name, size, d), idx in tqdm(sorted(draws.sets.items()), desc=f"new affordances ({pipeline})",
                                         leave=False, disable=not cfg.progress):
            train = draws.pool.subset(idx)
            truth, mask = _gt(test, [name])
            for kind in kinds:
                if kind == "dp" and pipeline == "learned" and d >= na.learned_dp_draws:
                    continue
                model = L.learn_new_affordance(
                    kind, probe_base if kind == "probe" else base, train, name, eps=na.eps, l2=na.l2,
                    standardise_on=large.train,
                    dp_fit=lambda fr, nm=name, dd=d: L.fit(
                        L.Spec(pipeline, "DP" if pipeline == "classic" else "dp_shared"), fr, (nm,), cfg,
                        seed=large.seed * 1000 + dd, features=base.features_fn if pipeline == "classic" else None,
                        steps=na.learned_dp_steps),
                )
                lp, lg = model.factors(test)
                err = metrics.affordance_errors(inference.marginal(lp, lg).numpy() > 0.5, truth, mask)[0]
                curves[kind].setdefault(name, {}).setdefault(str(size), []).append(float(err))
        out = {"pipeline": pipeline, "base": base_spec.label, "curves": curves, "seed": large.seed,
               "seconds": time.perf_counter() - t0, "learned_dp_draws": na.learned_dp_draws, "draws": na.draws}
        self.cache.put(key, out)
        res.computed += 1
        return out
