"""Online traversability learning (section 3.3.2): labels at a time lag, per-label online VQ.

Every observation (a patch's feature vector and its ground cell) enters a ring buffer of fixed
size. When the robot drives over cells (traversable) or is stopped by them (non-traversable),
the label goes back to the buffered observations of those cells taken within the last
``window`` seconds, and each of them updates that label's clusters: it joins its nearest
cluster if the weighted chi-square distance of eq. 2 is below ``new_cluster``, else it starts a
new one. An observation is classified by the clusters of both labels within ``match_radius``,
by the relative frequency of their observations; none within reach means unknown. A cell is
classified by majority over the votes of its latest observations. Memory and time per update
are bounded by the buffer size and the cluster caps, not by the length of the run.
"""

from __future__ import annotations

import numpy as np

from cap_torch.nav.config import LearnerConfig
from cap_torch.nav.features import dim, parts

UNKNOWN, NONTRAV, TRAV = -1, 0, 1


def chi_square(x1: np.ndarray, x2: np.ndarray, *, parts_: tuple[slice, ...], weights) -> np.ndarray:
    """Weighted chi-square distance of eq. 2, summed over feature parts; broadcasts (..., D).

    ``D = sum_p w_p sum_{d in p} (x1_d - x2_d)**2 / (x1_d + x2_d)``, 0/0 terms counted as 0.
    """
    num = (x1 - x2) ** 2
    den = x1 + x2
    term = np.divide(num, den, out=np.zeros(np.broadcast_shapes(num.shape, den.shape), np.float32), where=den > 0)
    return sum(w * term[..., s].sum(-1) for s, w in zip(parts_, weights))  # eq. 2


class OnlineVQ:
    """Clusters of one label: centroids (K, D) and observation counts, at most ``max_clusters``."""

    def __init__(self, d: int, cfg: LearnerConfig) -> None:
        self.cfg = cfg
        self.parts = parts(cfg)
        self.centroids = np.zeros((cfg.max_clusters, d), np.float32)
        self.counts = np.zeros(cfg.max_clusters, np.float32)
        self.n = 0

    def distances(self, x: np.ndarray) -> np.ndarray:
        """(N, K) distances of samples (N, D) to the clusters."""
        return chi_square(x[:, None, :], self.centroids[None, : self.n], parts_=self.parts, weights=self.cfg.weights)

    def add(self, x: np.ndarray) -> str:
        """Learn one sample (D,); returns ``"new"`` or ``"joined"``."""
        if self.n:
            d = self.distances(x[None])[0]
            j = int(d.argmin())
            if d[j] <= self.cfg.new_cluster or self.n == self.cfg.max_clusters:
                self.counts[j] = min(self.counts[j] + 1, self.cfg.count_cap)
                self.centroids[j] += (x - self.centroids[j]) / self.counts[j]  # running mean
                return "joined"
        self.centroids[self.n] = x
        self.counts[self.n] = 1
        self.n += 1
        return "new"


class TraversabilityLearner:
    """Observation buffer, label propagation, the two VQs and per-cell majority votes."""

    def __init__(self, cfg: LearnerConfig, n_cells: int) -> None:
        self.cfg = cfg
        d = dim(cfg)
        self.vq = {TRAV: OnlineVQ(d, cfg), NONTRAV: OnlineVQ(d, cfg)}
        n = cfg.buffer
        self.feat = np.zeros((n, d), np.float32)
        self.cell = np.full(n, -1, np.int64)
        self.time = np.full(n, -np.inf)
        self.label = np.full(n, UNKNOWN, np.int8)
        self.vote = np.full(n, UNKNOWN, np.int8)
        self.head = 0
        self.cell_map = np.full(n_cells, UNKNOWN, np.int8)  # latest majority per cell
        self.n_labelled = {TRAV: 0, NONTRAV: 0}

    # -- classification --------------------------------------------------------------------
    def classify(self, x: np.ndarray) -> np.ndarray:
        """(N,) TRAV / NONTRAV / UNKNOWN of observations (N, D) by the clusters within reach."""
        r = self.cfg.match_radius
        mass = {}
        for lab, vq in self.vq.items():
            if vq.n == 0:
                mass[lab] = np.zeros(len(x))
                continue
            d = vq.distances(x)  # (N, K)
            mass[lab] = np.where(d <= r, vq.counts[None, : vq.n], 0.0).sum(1)
        pos, neg = mass[TRAV], mass[NONTRAV]
        out = np.full(len(x), UNKNOWN, np.int8)
        known = pos + neg > 0
        out[known & (pos > neg)] = TRAV
        out[known & (pos <= neg)] = NONTRAV
        return out

    # -- observations --------------------------------------------------------------------
    def observe(self, feats: np.ndarray, cells: np.ndarray, t: float) -> np.ndarray:
        """Store one frame's observations, classify them, re-vote their cells; returns the cells."""
        n = len(cells)
        if n == 0:
            return cells
        if n > self.cfg.buffer:
            feats, cells, n = feats[-self.cfg.buffer :], cells[-self.cfg.buffer :], self.cfg.buffer
        idx = (self.head + np.arange(n)) % self.cfg.buffer
        self.head = int((self.head + n) % self.cfg.buffer)
        self.feat[idx], self.cell[idx], self.time[idx] = feats, cells, t
        self.label[idx] = UNKNOWN
        self.vote[idx] = self.classify(feats)
        ucells = np.unique(cells)
        self._revote(ucells)
        return ucells

    def _revote(self, cells: np.ndarray) -> None:
        """Majority vote of each cell's latest ``votes`` buffered observations (eq.-free rule)."""
        sel = np.flatnonzero(np.isin(self.cell, cells))
        if len(sel) == 0:
            return
        order = sel[np.lexsort((-self.time[sel], self.cell[sel]))]  # by cell, newest first
        c = self.cell[order]
        first = np.r_[0, np.flatnonzero(np.diff(c)) + 1]
        rank = np.arange(len(order)) - np.repeat(first, np.diff(np.r_[first, len(order)]))
        take = order[rank < self.cfg.votes]
        v, cc = self.vote[take], self.cell[take]
        uc, inv = np.unique(cc, return_inverse=True)
        pos = np.bincount(inv, weights=(v == TRAV), minlength=len(uc))
        neg = np.bincount(inv, weights=(v == NONTRAV), minlength=len(uc))
        res = np.full(len(uc), UNKNOWN, np.int8)
        res[pos > neg] = TRAV
        res[neg > pos] = NONTRAV
        self.cell_map[uc] = res

    # -- labels ----------------------------------------------------------------------------
    def label_cells(self, cells: np.ndarray, label: int, t: float) -> int:
        """Give ``label`` to the unlabelled observations of ``cells`` from the last ``window``
        seconds and learn from them; returns how many observations were labelled."""
        m = np.isin(self.cell, cells) & (self.label == UNKNOWN) & (t - self.time <= self.cfg.window)
        idx = np.flatnonzero(m)
        idx = idx[np.argsort(self.time[idx], kind="stable")]
        self.label[idx] = label
        vq = self.vq[label]
        for i in idx:
            vq.add(self.feat[i])
        self.n_labelled[label] += len(idx)
        if len(idx):
            self.vote[idx] = self.classify(self.feat[idx])
        return len(idx)
