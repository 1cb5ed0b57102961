"""Classic pipeline speed: our mixture EM and weighted IRLS vs scikit-learn on the same model and
iterations, and all ten algorithms of Table 4 on the large protocol (1,400 frames, 15-D, 3
affordances, half with category labels).

    .venv/bin/python benchmarks/bench_classic.py [--repeats 7] [--skip-all]

Prints medians over repeats; every ratio is ours / scikit-learn measured in this run.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
from _timing import median_seconds


def bench_gmm(X, n_components, max_iter, repeats):
    from sklearn.mixture import GaussianMixture as SkGMM

    from cap_torch.classic.gmm import GaussianMixture

    rng = np.random.default_rng(0)
    w0 = np.full(n_components, 1.0 / n_components)
    mu0 = X[rng.choice(len(X), n_components, replace=False)]
    var0 = np.tile(X.var(0), (n_components, 1))

    def ours():
        GaussianMixture(n_components, reg_covar=1e-6, tol=0.0, max_iter=max_iter, weights_init=w0,
                        means_init=mu0, variances_init=var0).fit(X)

    def sk():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            SkGMM(n_components, covariance_type="diag", reg_covar=1e-6, tol=0.0, max_iter=max_iter, weights_init=w0,
                  means_init=mu0, precisions_init=1.0 / var0).fit(X)

    return median_seconds(ours, repeats, warmup=1), median_seconds(sk, repeats, warmup=1)


def bench_logistic(X, y, w, n_iter, repeats, n_models=1):
    from sklearn.linear_model import LogisticRegression

    from cap_torch.classic.irls import irls

    Y = np.repeat(y[:, None], n_models, 1)
    W = np.repeat(w[:, None], n_models, 1) * np.linspace(0.5, 1.5, n_models)[None]

    def ours():
        irls(X=X, y=Y, w=W, l2=1.0, l2_bias=0.0, max_iter=n_iter, tol=0.0, warn_convergence=False)

    def sk():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for b in range(n_models):
                LogisticRegression(C=1.0, solver="newton-cholesky", tol=0.0, max_iter=n_iter).fit(
                    X, Y[:, b], sample_weight=W[:, b])

    return median_seconds(ours, repeats, warmup=1), median_seconds(sk, repeats, warmup=1)


def bench_all_ten(repeats: int):
    from cap_torch.classic import ALGORITHMS, ClassicCA, ClassicConfig
    from cap_torch.classic.__main__ import format_table
    from cap_torch.classic.synthetic import make_category_data

    data = make_category_data(200 + 600, separation=1.0, seed=1)
    idx = np.arange(len(data.X))
    train, test = data.subset(idx[:1400]), data.subset(idx[1400:])
    cfg = ClassicConfig()  # the default preset: 3 restarts, 60 iterations, 60 DP iterations
    per_alg = {a: [] for a in ALGORITHMS}
    totals, rows = [], {}
    for _ in range(repeats):
        c1 = None
        t_all = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for alg in ("C1",) + tuple(a for a in ALGORITHMS if a != "C1"):
                t0 = time.perf_counter()
                model = ClassicCA(alg, cfg).fit(train.X, train.affordance, train.mask, train.category, init=c1)
                per_alg[alg].append(time.perf_counter() - t0)
                c1 = model if alg == "C1" else c1
                ev = model.evaluate(test.X, test.true_affordance, None, test.true_category)
                rows[alg] = {"affordance_error": list(ev.affordance_error), "average": ev.average_error,
                             "group": ev.group_error, "category": ev.category_error}
        totals.append(time.perf_counter() - t_all)
    print(f"\nall ten algorithms, large protocol ({len(train.X)} training frames, 15-D, K=3, "
          f"{(train.category >= 0).mean():.0%} labelled; {cfg.n_restarts} restarts x {cfg.max_iter} iterations)")
    for alg in ALGORITHMS:
        print(f"  {alg:<3} {np.median(per_alg[alg]):7.2f} s")
    print(f"  total {np.median(totals):7.2f} s (median of {repeats}; target < 300 s on 2 cores)")
    order = {a: rows[a] for a in ALGORITHMS}
    print(format_table(f"Test error (%) on {len(test.X)} held-out synthetic frames", order,
                       ["traversable", "movable", "supportive"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--all-repeats", type=int, default=1)
    parser.add_argument("--skip-all", action="store_true", help="skip the ten-algorithm timing")
    args = parser.parse_args()

    from cap_torch.classic.synthetic import make_category_data

    data = make_category_data(200, seed=0)
    X = data.X  # (1400, 15)
    print(f"{'benchmark':<58} {'ours':>9} {'sklearn':>9} {'ratio':>6}")
    for n_comp, frames, iters in ((2, 200, 100), (14, 1400, 100)):
        ours, sk = bench_gmm(X[:frames], n_comp, iters, args.repeats)
        name = f"GaussianMixture diag, {frames}x15, M={n_comp}, {iters} EM iterations"
        print(f"{name:<58} {1e3 * ours:7.2f}ms {1e3 * sk:7.2f}ms {ours / sk:6.2f}")
    rng = np.random.default_rng(0)
    y = (X[:, 0] + rng.normal(size=len(X)) > 0).astype(float)
    w = rng.uniform(0.0, 1.0, len(X))
    for n_models, iters in ((1, 10), (21, 10)):
        ours, sk = bench_logistic(X, y, w, iters, args.repeats, n_models)
        name = f"weighted logistic, 1400x15, {n_models} model(s), {iters} Newton steps"
        print(f"{name:<58} {1e3 * ours:7.2f}ms {1e3 * sk:7.2f}ms {ours / sk:6.2f}")
    if not args.skip_all:
        bench_all_ten(args.all_repeats)


if __name__ == "__main__":
    main()
