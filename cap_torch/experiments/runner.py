"""Run the protocols: seeds, the results cache, progress bars, as plain functions.

``run(cfg, frames, out, protocols) -> Results`` goes through every seed and protocol; each unit
(:mod:`.units`) comes from the cache (:mod:`.cache`) or is computed and stored there. With
``cfg.jobs > 1`` (or another ``cfg.executor``) a look-up pass finds the missing units, :func:`.parallel.fill_cache` computes
them in worker processes (each running :func:`work`), and a second pass reads everything back.
References that cost nothing (label noise, the true-category oracle, the utilities of the true
categorization) are recomputed every time.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm.auto import tqdm

from cap_torch.config import to_dict
from cap_torch.data import Frames
from cap_torch.experiments import learners as L
from cap_torch.experiments import parallel
from cap_torch.experiments import protocols as P
from cap_torch.experiments import units as U
from cap_torch.experiments.cache import Cache, code_version, fingerprint, key
from cap_torch.experiments.config import ExperimentsConfig
from cap_torch.experiments.references import label_noise, oracle, true_categorization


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


@dataclass
class Session:
    """One pass over the protocols: the settings, the recording, the cache and the fits made."""

    cfg: ExperimentsConfig
    frames: Frames
    cache: Cache
    dry: bool = False  # only look units up: a miss is noted in ``misses``, not computed
    on_unit: object = None  # called with each finished unit's label (the worker processes report)
    code: str = ""  # the code version in the unit keys (default: this process's)
    misses: set[tuple[int, str]] = field(default_factory=set)  # (seed, pipeline) of the units missed
    fitted: dict[str, L.Fitted] = field(default_factory=dict)  # in-process memo: new affordances reuse base models
    features: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.code = self.code or code_version()
        self.data_fp = fingerprint(self.frames)


def base_protocols(cfg: ExperimentsConfig, protocols) -> list[str]:
    """The protocols whose units train every learner: those asked for, and utility's source."""
    base = [p for p in ("large", "small", "unbalanced") if p in protocols]
    if "utility" in protocols and cfg.utility.source not in base:
        base.append(cfg.utility.source)
    return base


def unit_count(cfg: ExperimentsConfig, protocols) -> int:
    """Units a run of ``protocols`` under ``cfg`` goes through (computed or from the cache)."""
    per_seed = len(base_protocols(cfg, protocols)) * len(L.specs(cfg)) + ("new_affordance" in protocols) * len(cfg.pipelines)
    return len(cfg.seeds) * per_seed


def run(cfg: ExperimentsConfig, frames: Frames, out: Path, protocols) -> Results:
    """Every unit of ``protocols`` from ``out/cache`` or computed (in ``cfg.jobs`` processes)."""
    protocols = list(protocols)
    t_start = time.perf_counter()
    # one BLAS thread in this process as in the workers: a BLAS that splits a product over
    # threads rounds differently, and a restart's tie can then go the other way
    with threadpool_limits(limits=1, user_api="blas"):
        if cfg.jobs > 1 or cfg.executor != "local":
            res = _run_parallel(cfg, frames, Path(out), protocols)
        else:
            res = run_pass(Session(cfg, frames, Cache(Path(out) / "cache")), protocols)
    res.timing["total_s"] = time.perf_counter() - t_start
    return res


def work(cfg: ExperimentsConfig, frames: Frames, out: str, protocols: list[str], on_unit, code: str) -> int:
    """One worker's job (one seed, one pipeline): the units it computed, under the caller's
    code version ``code``, so that the caller finds them (even if a source changed meanwhile)."""
    with threadpool_limits(limits=1, user_api="blas"):
        return run_pass(Session(cfg, frames, Cache(Path(out) / "cache"), on_unit=on_unit, code=code), protocols).computed


def _run_parallel(cfg: ExperimentsConfig, frames: Frames, out: Path, protocols: list[str]) -> Results:
    serial = replace(cfg, jobs=1, progress=False)
    look = Session(serial, frames, Cache(out / "cache"), dry=True)
    res = run_pass(look, protocols)  # complete when nothing is missing
    computed = 0
    if look.misses:
        computed = parallel.fill_cache(cfg, frames, out, protocols, look.misses, work=partial(work, code=look.code),
                                       count=unit_count)
        res = run_pass(Session(serial, frames, Cache(out / "cache"), code=look.code), protocols)  # all cached
    res.computed, res.cached = computed, unit_count(cfg, protocols) - computed
    res.config = to_dict(cfg)
    return res


def run_pass(s: Session, protocols: list[str]) -> Results:
    """One pass over the seeds: references, then every unit (from the cache, or computed unless dry)."""
    cfg = s.cfg
    res = Results(config=to_dict(cfg))
    bar = tqdm(total=unit_count(cfg, protocols), desc="experiments", unit="unit", disable=not cfg.progress)
    noise = label_noise(s.frames)  # of the whole recording: the same for every seed
    for seed in cfg.seeds:
        _run_seed(s, seed, protocols, res, bar, noise)
    bar.close()
    return res


def _run_seed(s: Session, seed: int, protocols: list[str], res: Results, bar, noise: dict) -> None:
    cfg = s.cfg
    pool, test_all = P.object_split(s.frames, cfg.test_fraction, seed)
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
    for name in base_protocols(cfg, protocols):
        tasks[name] = make_task(cfg, name, pool, test, seed)
        res.notes += [f"seed {seed}: {n}" for n in tasks[name].notes]
        res.references[seed][f"label_noise_{name}"] = label_noise(tasks[name].train)
        for spec in L.specs(cfg):
            bar.set_postfix_str(f"{name} {spec.label} seed {seed}")
            res.units.setdefault(name, []).append(base_unit(s, spec, tasks[name], new_set, res))
            _done(s, bar, f"{name} {spec.label} seed {seed}")
    if "new_affordance" in protocols:
        large = tasks.get("large") or make_task(cfg, "large", pool, test, seed)
        draws = P.new_affordance_draws(pool, test, affordances=new_names, sizes=cfg.new_affordance.sizes,
                                       draws=cfg.new_affordance.draws, seed=seed)
        res.notes += [f"seed {seed}: {n}" for n in draws.notes]
        for pipeline in cfg.pipelines:
            bar.set_postfix_str(f"new_affordance {pipeline} seed {seed}")
            res.units.setdefault("new_affordance", []).append(new_affordance_unit(s, pipeline, large, draws, res))
            _done(s, bar, f"new_affordance {pipeline} seed {seed}")


def _done(s: Session, bar, label: str) -> None:
    bar.update(1)
    if s.on_unit is not None:
        s.on_unit(label)


def make_task(cfg: ExperimentsConfig, name: str, pool: Frames, test: Frames, seed: int) -> P.Task:
    """Protocol ``name``'s training set drawn from ``pool`` for ``seed``, with ``test``."""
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


def fit(s: Session, spec: L.Spec, task: P.Task, affordances=None) -> L.Fitted:
    """``spec`` trained on ``task`` (for ``affordances``, default the task's), once per session."""
    affordances = tuple(affordances or task.affordances)
    k = key({"fit": spec.label, "task": task.protocol, "seed": task.seed, "aff": affordances,
             "rows": hashlib.sha256(task.train_index.tobytes()).hexdigest(),
             "labels": fingerprint(task.train), "settings": L.pipeline(spec.pipeline).settings(s.cfg)})
    if k not in s.fitted:
        start = L.starts_from(spec)
        init = fit(s, start, task, affordances) if start is not None else None
        s.fitted[k] = L.fit(spec, task.train, affordances, s.cfg, seed=task.seed, feature_cache=s.features, init=init)
    return s.fitted[k]


def unit_key(s: Session, kind: str, label: str, task: P.Task, extra: dict) -> str:
    """The cache key of a unit: what it is, the frames it reads, the code and ``extra`` settings."""
    return key({"kind": kind, "learner": label, "protocol": task.protocol, "seed": task.seed,
                "data": s.data_fp, "train": fingerprint(task.train), "test": fingerprint(task.test),
                "code": s.code, **extra})


def _cached(s: Session, k: str, seed: int, pipeline: str, res: Results, compute) -> dict:
    hit = s.cache.get(k)
    if hit is not None:
        res.cached += 1
        return hit
    if s.dry:
        s.misses.add((seed, pipeline))
        return {}
    out = compute()
    s.cache.put(k, out)
    res.computed += 1
    return out


def base_unit(s: Session, spec: L.Spec, task: P.Task, new_set: Frames, res: Results) -> dict:
    """One learner on one protocol's training set, from the cache or computed."""
    cfg = s.cfg
    extra = {"settings": L.pipeline(spec.pipeline).settings(cfg), "new": fingerprint(new_set),
             "new_names": cfg.new_affordance.affordances, "eps": cfg.new_affordance.eps}
    two_step = task.protocol == "unbalanced" and spec.name == L.pipeline(spec.pipeline).new_affordance_base(cfg)
    if two_step:
        extra["unbalanced"] = to_dict(cfg.unbalanced)

    def compute() -> dict:
        t0 = time.perf_counter()
        out = U.base_unit(fit(s, spec, task), task, new_set, cfg.new_affordance.affordances, cfg.new_affordance.eps)
        if two_step:
            out["two_step"] = U.two_step(lambda *a: fit(s, *a), spec, task, cfg)
        out.update(seed=task.seed, protocol=task.protocol, seconds=time.perf_counter() - t0)
        return out

    return _cached(s, unit_key(s, "base", spec.label, task, extra), task.seed, spec.pipeline, res, compute)


def new_affordance_unit(s: Session, pipeline: str, large: P.Task, draws: P.NewAffordanceDraws, res: Results) -> dict:
    """One pipeline's new-affordance grid, from the cache or computed."""
    cfg = s.cfg
    k = unit_key(s, "new_affordance", pipeline, large, {
        "settings": L.pipeline(pipeline).settings(cfg), "na": to_dict(cfg.new_affordance),
        "sets": hashlib.sha256(b"".join(np.asarray(v).tobytes() for v in draws.sets.values())).hexdigest(),
        "set_keys": sorted(map(str, draws.sets))})
    return _cached(s, k, large.seed, pipeline, res,
                   lambda: U.new_affordance_unit(lambda *a: fit(s, *a), pipeline, large, draws, cfg))

