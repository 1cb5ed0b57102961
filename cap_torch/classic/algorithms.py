"""The nine CA learning algorithms of Table 4 (C1-C5, F1-F4) as runs over a :class:`CAState`.

=====  ========  =============  ============  ============================================
name   model     maximises      by            fixes strongly labelled categories (eq. 58)
=====  ========  =============  ============  ============================================
C1     CA-chain  LL (eq. 56)    GEM, Alg. 1   yes
C2     CA-chain  LL (eq. 27)    GEM, Alg. 1   no
C3     CA-chain  CLL (eq. 57)   GEM, Alg. 3   yes
C4     CA-chain  CLL (eq. 28)   GEM, Alg. 3   no
C5     CA-chain  CLL (eq. 28)   direct, Alg.4 no
F1-F4  CA-full   as C1-C4, with logistic P(A|C,X) by weighted IRLS
=====  ========  =============  ============  ============================================

Section 6.2's protocol: generative runs start from mixtures fitted to the labelled frames of
each category; discriminative runs start from a C1 model; every run records LL, CLL and the
approximate CLL of Appendix D at each iteration and keeps the iteration with the lowest
training error (eq. 63), the earliest on ties; the best of the random restarts is kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cap_torch.classic import irls
from cap_torch.classic.checks import EmptyCategoryWarning, SmallCategoryWarning, warn
from cap_torch.classic.config import ClassicConfig
from cap_torch.classic.discriminative import Target, subset_sweep
from cap_torch.classic.dp import run_dp
from cap_torch.classic.gmm import VAR_FLOOR, GaussianMixture, Mixture, log_joint, log_posterior, m_step
from cap_torch.classic.logspace import logsumexp, softmax
from cap_torch.classic.models import (
    CAState,
    affordance_terms,
    chain_m_step,
    chain_rate,
    direct_chain_update,
    full_m_step,
    log_marginal,
)
from cap_torch.metrics import average_error


@dataclass(frozen=True)
class Spec:
    """What one row of Table 4 does."""

    model: str  # "chain" | "full" | "dp"
    discriminative: bool
    direct: bool
    fix: bool


SPECS: dict[str, Spec] = {
    "DP": Spec("dp", True, True, False),
    "C1": Spec("chain", False, False, True),
    "C2": Spec("chain", False, False, False),
    "C3": Spec("chain", True, False, True),
    "C4": Spec("chain", True, False, False),
    "C5": Spec("chain", True, True, False),
    "F1": Spec("full", False, False, True),
    "F2": Spec("full", False, False, False),
    "F3": Spec("full", True, False, True),
    "F4": Spec("full", True, False, False),
}


@dataclass
class Run:
    """One run: the statistics and state of every iteration, and the one kept."""

    history: list[dict]
    states: list
    selected: int = 0
    seed: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def state(self):
        return self.states[self.selected]

    @property
    def score(self) -> tuple[float, float]:
        """Sort key of restarts: lower training error, then higher objective."""
        h = self.history[self.selected]
        return (h["train_error"], -h["objective"])


def select(history: list[dict]) -> int:
    """The iteration with the lowest training affordance error; the earliest on ties (section 6.2)."""
    return int(np.argmin([h["train_error"] for h in history]))


def fixed_log_mask(category: np.ndarray, n_categories: int, fix: bool) -> np.ndarray:
    """0 / -inf (F, N): with ``fix``, a labelled frame may only be its own category (eqs. 56-58)."""
    out = np.zeros((category.shape[0], n_categories))
    if fix:
        lab = category >= 0
        out[lab] = -np.inf
        out[np.flatnonzero(lab), category[lab]] = 0.0
    return out


def stats(X, y, mask, category, state: CAState, fix_log: np.ndarray, cfg: ClassicConfig, discriminative: bool):
    """Per-iteration figures of a CA state and the E-step's ingredients.

    Returns ``(stats, L (F, N) log p(c, x), log_h (F, N) log p(a_n | c, x_n))``.
    """
    L, _ = log_joint(X=X, mix=state.mix)  # (F, N)
    logits = state.logits(X)  # (F, N, K)
    terms = affordance_terms(logits=logits, y=y, mask=mask)  # (F, N, K)
    log_h = terms.sum(-1)  # (F, N)
    lse_x = logsumexp(L, axis=1)  # (F,) log p(x)
    ll = float(logsumexp(log_h + L + fix_log, axis=1).sum())  # eq. 27, or eq. 56 with fixing
    cll = ll - float(lse_x.sum())  # eq. 28 / eq. 57, via eq. 29
    # Appendix D: every (frame, affordance) label scored as its own frame
    approx = float(((logsumexp(terms + (L + fix_log)[..., None], axis=1) - lse_x[:, None]) * mask).sum())
    log_post = L - lse_x[:, None]  # (F, N)
    log_p1 = log_marginal(log_post=log_post, logits=logits)  # (F, K) eq. 60
    err = average_error(log_p1 > np.log(0.5), y, mask)  # eq. 63
    lab = category >= 0
    cat_err = float((log_post[lab].argmax(1) != category[lab]).mean()) if lab.any() else float("nan")
    pen = state.penalty(cfg.l2, cfg.l2_bias)
    out = {"LL": ll, "CLL": cll, "approx_CLL": approx, "train_error": err, "train_category_error": cat_err,
           "penalty": pen, "objective": (cll if discriminative else ll) - pen}
    return out, L, log_h


def initial_state(X, y, mask, category, cfg: ClassicConfig, model: str, rng) -> CAState:
    """Step 3 of Algorithms 1-3: each category's mixture fitted by EM to its labelled frames, priors
    from the label counts, and P(A|C) (eq. 67) or the classifiers (IRLS) from the same frames."""
    n, m = cfg.n_categories, cfg.n_components
    d = X.shape[1]
    gvar = np.maximum(X.var(0) + cfg.reg_covar, VAR_FLOOR)
    log_weight, mean, log_var, counts = np.zeros((n, m)), np.zeros((n, m, d)), np.zeros((n, m, d)), np.zeros(n)
    empty = []
    for c in range(n):
        rows = category == c
        counts[c] = rows.sum()
        if not rows.any():
            empty.append(c)
            log_weight[c] = -np.log(m)
            mean[c] = X[rng.choice(X.shape[0], size=m, replace=X.shape[0] < m)]
            log_var[c] = np.log(gvar)
            continue
        if counts[c] < m:
            # EM on fewer frames than components would shrink variances onto single frames
            warn(SmallCategoryWarning,
                 f"category {c} has {int(counts[c])} labelled frame(s) for {m} mixture components; its "
                 "components start on those frames with the overall variance")
            log_weight[c] = -np.log(m)
            pick = X[rows][rng.choice(int(counts[c]), size=m)]
            mean[c] = pick + rng.normal(scale=0.1 * np.sqrt(gvar), size=pick.shape)
            log_var[c] = np.log(gvar)
            continue
        gm = GaussianMixture(m, reg_covar=cfg.reg_covar, max_iter=cfg.init_iter, seed=int(rng.integers(2**31)),
                             warn_convergence=False).fit(X[rows])
        log_weight[c], mean[c], log_var[c] = gm.mixture_.log_weight[0], gm.mixture_.mean[0], gm.mixture_.log_var[0]
    if empty:
        warn(EmptyCategoryWarning,
             f"categories {empty} have no labelled frame; their mixtures start on random frames and "
             "are learned from the weakly labelled data only")
    prior = np.maximum(counts, 1.0) if counts.sum() > 0 else np.ones(n)
    mix = Mixture(np.log(prior / prior.sum()), log_weight, mean, log_var)
    lab = category >= 0
    if lab.any():
        q = np.zeros((X.shape[0], n))
        q[np.flatnonzero(lab), category[lab]] = 1.0  # eq. 58
    else:
        L, _ = log_joint(X=X, mix=mix)
        q = softmax(L, axis=1)
    chain = chain_m_step(q=q, y=y, mask=mask, eps=cfg.eps)  # (N, K) eqs. 67-68
    if model == "chain":
        return CAState(mix, chain_logit=chain)
    return CAState(mix, coef=_full_from(X, q, y, mask, chain, cfg))


def _full_from(X, q, y, mask, chain_logit, cfg: ClassicConfig) -> np.ndarray:
    """CA-full classifiers started at the chain's P(A|C) and fitted by IRLS on weights q."""
    coef = np.zeros(chain_logit.shape + (X.shape[1] + 1,))
    coef[..., -1] = chain_logit
    return full_m_step(X=X, q=q, y=y, mask=mask, coef=coef, l2=cfg.l2, l2_bias=cfg.l2_bias, steps=10)


def chain_to_full(state: CAState) -> CAState:
    """A CA-full state equal to a CA-chain one: zero weights, intercepts logit P(a^k|c)."""
    coef = np.zeros(state.chain_logit.shape + (state.mix.mean.shape[-1] + 1,))
    coef[..., -1] = state.chain_logit
    return CAState(state.mix.copy(), coef=coef)


def run_ca(X, y, mask, category, state0: CAState, spec: Spec, cfg: ClassicConfig, rng) -> Run:
    """One GEM (Algorithms 1 and 3) or direct-search (Algorithm 4) run from ``state0``."""
    n = cfg.n_categories
    fix_log = fixed_log_mask(category, n, spec.fix)
    state = state0.copy()
    steps = np.ones(n)
    history, states = [], []
    for t in range(cfg.max_iter + 1):
        st, L, log_h = stats(X, y, mask, category, state, fix_log, cfg, spec.discriminative)
        st["iteration"] = t
        history.append(st)
        states.append(state.copy())
        if t == cfg.max_iter:
            break
        if t > 0 and cfg.tol > 0 and history[-1]["objective"] - history[-2]["objective"] < cfg.tol * X.shape[0]:
            break
        q = softmax(log_h + L + fix_log, axis=1)  # (F, N) eq. 32, with eq. 58 on fixed frames
        order = rng.permutation(n)
        if spec.direct:  # Algorithm 4
            mix, _, steps = subset_sweep(X=X, mix=state.mix, target=Target(log_h=log_h + fix_log), steps=steps,
                                         order=order, n_sweeps=cfg.subset_steps, min_log_var=cfg.min_log_var)
            log_g = log_posterior(X=X, mix=mix)  # eq. 50
            pairs = [(c, k) for c in order for k in rng.permutation(y.shape[1])]
            chain = direct_chain_update(log_g=log_g, chain_logit=state.chain_logit, y=y, mask=mask, eps=cfg.eps,
                                        allowed=np.isfinite(fix_log), order=pairs)  # eq. 53
            state = CAState(mix, chain_logit=chain)
            continue
        if spec.discriminative:  # Algorithms 2-3, eq. 47
            mix, _, steps = subset_sweep(X=X, mix=state.mix, target=Target(q=q), steps=steps, order=order,
                                         n_sweeps=cfg.subset_steps, min_log_var=cfg.min_log_var)
        else:  # Algorithm 1, eqs. 36-37
            mix = state.mix
            for _ in range(cfg.gmm_steps):
                _, log_resp = log_joint(X=X, mix=mix)
                mix = m_step(X=X, weights=q, log_resp=log_resp, mix=mix, reg_covar=cfg.reg_covar)
        if state.kind == "chain":
            state = CAState(mix, chain_logit=chain_m_step(q=q, y=y, mask=mask, eps=cfg.eps))  # eqs. 67-68
        else:
            coef = full_m_step(X=X, q=q, y=y, mask=mask, coef=state.coef, l2=cfg.l2, l2_bias=cfg.l2_bias,
                               steps=cfg.irls_steps)  # eqs. 39, 43 (= eq. 48)
            state = CAState(mix, coef=coef)
    return Run(history, states, select(history))


def fit_restarts(X, y, mask, category, algorithm: str, cfg: ClassicConfig, init_runs: list[Run] | None = None):
    """All restarts of one algorithm, best first by training error; DP and C1/C2/F1/F2 start from
    labelled frames, C3-C5/F3/F4 from the matching C1 restart's kept model (``init_runs``)."""
    spec = SPECS[algorithm]
    runs = []
    n_restarts = 1 if algorithm == "DP" and cfg.dp_model == "logistic" else cfg.n_restarts
    for r in range(n_restarts):
        seed = int(np.random.SeedSequence([cfg.seed, r, ALGORITHM_INDEX[algorithm]]).generate_state(1)[0])
        rng = np.random.default_rng(seed)
        if spec.model == "dp":
            history, states = run_dp(X, y, mask, cfg, rng)
            run = Run(history, states, select(history))
        else:
            if spec.discriminative:
                start = init_runs[r % len(init_runs)].state
                start = chain_to_full(start) if spec.model == "full" else start.copy()
            else:
                init_rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, r]))  # shared by C1/C2/F1/F2
                start = initial_state(X, y, mask, category, cfg, spec.model, init_rng)
            run = run_ca(X, y, mask, category, start, spec, cfg, rng)
        run.seed = seed
        run.extra["restart"] = r
        runs.append(run)
    runs.sort(key=lambda run: run.score)
    return runs


ALGORITHM_INDEX = {name: i for i, name in enumerate(SPECS)}


def new_affordance_classifiers(X, q, y, mask, eps: float, cfg: ClassicConfig):
    """Section 6.6.4 on a frozen categorisation: P(a|c) by eq. 67 (clipped by eq. 68), then a
    weighted IRLS classifier only for the pairs whose P is not within ``eps`` of 0 or 1.

    Returns ``(p_hat (N, K), classifier (N, K) bool, coef (N, K, D+1))``.
    """
    p_hat, den = chain_rate(q=q, y=y, mask=mask)  # eq. 67
    p = np.clip(p_hat, eps, 1.0 - eps)  # eq. 68
    need = (p_hat > eps) & (p_hat < 1.0 - eps) & (den > 0)  # (N, K)
    coef = np.zeros(p.shape + (X.shape[1] + 1,))
    coef[..., -1] = np.log(p) - np.log1p(-p)
    if need.any():
        c_idx, k_idx = np.nonzero(need)
        w = q[:, c_idx] * mask[:, k_idx]  # (F, B)
        fitted, _ = irls.irls(X=X, y=y[:, k_idx], w=w, coef=coef[c_idx, k_idx], l2=cfg.l2, l2_bias=cfg.l2_bias,
                              max_iter=50, tol=1e-8, warn_convergence=False)
        coef[c_idx, k_idx] = fitted
    return p_hat, need, coef
