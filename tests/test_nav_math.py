"""cap_torch.nav math against hand-worked cases and brute force."""

import math

import numpy as np
import pytest

from cap_torch.errors import CapError
from cap_torch.nav.camera import backproject, camera_pose
from cap_torch.nav.config import CameraConfig, LearnerConfig, PlannerConfig, PreferenceConfig
from cap_torch.nav.features import parts
from cap_torch.nav.planner import MOVES, astar, plan
from cap_torch.nav.preferability import ColourBayes, FeatureMap, colour_bins, demo_labels, learn_from_demo
from cap_torch.nav.traversability import NONTRAV, TRAV, UNKNOWN, OnlineVQ, TraversabilityLearner, chi_square


def test_chi_square_hand_worked():
    x1 = np.array([0.5, 0.5, 0.0], np.float32)
    x2 = np.array([0.25, 0.75, 0.0], np.float32)
    # 0.25**2 / 0.75 + 0.25**2 / 1.25 + 0 (0/0 counts as 0)
    d = chi_square(x1, x2, parts_=(slice(0, 3),), weights=(1.0,))
    assert d == pytest.approx(0.0625 / 0.75 + 0.0625 / 1.25, rel=1e-6)
    # two parts weighted separately: part 2 identical, part 1 as above times 2
    y1, y2 = np.r_[x1, 1.0, 0.0], np.r_[x2, 1.0, 0.0]
    d2 = chi_square(y1, y2, parts_=(slice(0, 3), slice(3, 5)), weights=(2.0, 5.0))
    assert d2 == pytest.approx(2 * (0.0625 / 0.75 + 0.0625 / 1.25), rel=1e-6)
    assert chi_square(x1, x1, parts_=(slice(0, 3),), weights=(1.0,)) == 0


def _cfg(**kw):
    base = dict(use_colour=False, weights=(1.0, 1.0, 1.0), new_cluster=0.1, match_radius=0.3, max_clusters=2,
                count_cap=50)
    base.update(kw)
    return LearnerConfig(**base)


def _vec(h, t=None):
    h = np.asarray(h, np.float32)
    t = np.full(8, 1 / 8, np.float32) if t is None else np.asarray(t, np.float32)
    return np.r_[h, t].astype(np.float32)


def test_clustering_rule_new_join_and_cap():
    cfg = _cfg()
    vq = OnlineVQ(13, cfg)
    a = _vec([1, 0, 0, 0, 0])
    b = _vec([0.9, 0.1, 0, 0, 0])  # chi2 to a: 0.01/1.9 + 0.01/0.1 = 0.1053 > 0.1 -> new
    c = _vec([0.95, 0.05, 0, 0, 0])  # to a: 0.0025/1.95 + 0.0025/0.05 = 0.0513 -> joins a
    assert vq.add(a) == "new"
    assert vq.add(c) == "joined" and vq.n == 1
    np.testing.assert_allclose(vq.centroids[0, :2], [0.975, 0.025], atol=1e-6)  # running mean
    assert vq.counts[0] == 2
    far = _vec([0, 0, 0, 0, 1])
    assert vq.add(far) == "new" and vq.n == 2
    assert vq.add(b) == "joined" and vq.n == 2  # at the cap: joins its nearest anyway
    assert 0.1 <= chi_square(a, b, parts_=parts(cfg), weights=cfg.weights) <= 0.11


def test_classify_by_cluster_frequency_within_radius():
    cfg = _cfg(max_clusters=5)
    lr = TraversabilityLearner(cfg, 10)
    flat, tall = _vec([1, 0, 0, 0, 0]), _vec([0, 0, 0, 1, 0])
    for _ in range(3):
        lr.vq[TRAV].add(flat)
    lr.vq[NONTRAV].add(flat)  # 3 traversable vs 1 non-traversable observation nearby
    lr.vq[NONTRAV].add(tall)
    odd = _vec([0, 0, 0, 0, 1])  # chi2 to everything is 2 > 0.3 -> unknown
    np.testing.assert_array_equal(lr.classify(np.stack([flat, tall, odd])), [TRAV, NONTRAV, UNKNOWN])


def test_time_lag_label_propagation_on_a_scripted_drive():
    """A robot sees cells 5 and 7 while approaching, then drives over 5 and is stopped by 7."""
    cfg = _cfg(window=5.0, max_clusters=10, votes=3)
    lr = TraversabilityLearner(cfg, 10)
    flat, tall = _vec([1, 0, 0, 0, 0]), _vec([0, 0, 0, 1, 0])
    lr.observe(flat[None], np.array([5]), t=0.0)  # too old by the time the label comes
    lr.observe(np.stack([flat, tall]), np.array([5, 7]), t=3.0)
    lr.observe(tall[None], np.array([7]), t=4.0)
    assert (lr.cell_map == UNKNOWN).all()  # nothing learnt yet
    assert lr.label_cells(np.array([5]), TRAV, t=6.0) == 1  # only the t=3 observation is within 5 s
    assert lr.label_cells(np.array([5]), TRAV, t=6.5) == 0  # each observation is labelled once
    assert lr.label_cells(np.array([7]), NONTRAV, t=7.0) == 2
    assert lr.vq[TRAV].n == 1 and lr.vq[NONTRAV].n == 1
    # new sightings are classified by what was learnt and vote their cell
    lr.observe(np.stack([flat, tall]), np.array([2, 3]), t=8.0)
    assert lr.cell_map[2] == TRAV and lr.cell_map[3] == NONTRAV


def test_majority_vote_over_latest_observations():
    cfg = _cfg(max_clusters=10, votes=3)
    lr = TraversabilityLearner(cfg, 10)
    flat, tall = _vec([1, 0, 0, 0, 0]), _vec([0, 0, 0, 1, 0])
    lr.vq[TRAV].add(flat)
    lr.vq[NONTRAV].add(tall)
    for t, x in enumerate([tall, tall, flat, flat]):
        lr.observe(x[None], np.array([4]), t=float(t))
    assert lr.cell_map[4] == TRAV  # latest 3: tall, flat, flat
    lr.observe(tall[None], np.array([4]), t=5.0)
    lr.observe(tall[None], np.array([4]), t=6.0)
    assert lr.cell_map[4] == NONTRAV


def test_centre_pixel_projects_to_the_right_cell():
    cam = CameraConfig(width=3, height=3, fovy=60.0, pitch=30.0, mount_height=1.0, mount_forward=0.35, noise=0.0)
    pose = (2.0, 3.0, math.pi / 2)  # facing +y
    p = math.radians(30.0)
    depth = np.full((3, 3), 1.0 / math.sin(p), np.float32)  # planar depth of the centre ray to the ground
    pts = backproject(depth, pose, cam)
    ahead = 0.35 + 1.0 / math.tan(p)  # 2.082 m ahead of the robot centre
    np.testing.assert_allclose(pts[1, 1], [2.0, 3.0 + ahead, 0.0], atol=1e-9)
    cell = np.floor(pts[1, 1, :2] / 0.1).astype(int)
    assert tuple(cell) == (20, 50)
    # rows above the centre look farther away, and the image's right is the robot's right
    assert pts[0, 1, 1] > pts[1, 1, 1] and pts[1, 2, 0] > pts[1, 0, 0]
    pos, R = camera_pose(pose, cam)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def _brute(cost):
    """Bellman-Ford over every move of the grid: costs from cell (0, 0)."""
    ny, nx = cost.shape
    dist = np.full((ny, nx), np.inf)
    dist[0, 0] = 0.0
    for _ in range(ny * nx):
        changed = False
        for y in range(ny):
            for x in range(nx):
                if not np.isfinite(dist[y, x]) or not np.isfinite(cost[y, x]):
                    continue
                for dx, dy, length in MOVES:
                    vx, vy = x + dx, y + dy
                    if not (0 <= vx < nx and 0 <= vy < ny) or not np.isfinite(cost[vy, vx]):
                        continue
                    if dx and dy and not (np.isfinite(cost[y, vx]) or np.isfinite(cost[vy, x])):
                        continue
                    nd = dist[y, x] + length * (cost[y, x] + cost[vy, vx]) / 2
                    if nd < dist[vy, vx] - 1e-12:
                        dist[vy, vx], changed = nd, True
        if not changed:
            break
    return dist


@pytest.mark.parametrize("seed", range(6))
def test_astar_and_plan_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    cost = 1 + 3 * rng.random((9, 11))
    cost[rng.random(cost.shape) < 0.25] = np.inf
    cost[0, 0] = 1.0
    goal = (10, 8)
    cost[goal[1], goal[0]] = 1.0
    ref = _brute(cost)[goal[1], goal[0]]
    path, c = astar(cost, (0, 0), goal)
    path2, c2 = plan(cost, (0, 0), goal, PlannerConfig())
    if not np.isfinite(ref):
        assert path is None and path2 is None
        return
    assert c == pytest.approx(ref) and c2 == pytest.approx(ref)
    # the path is connected by single moves and adds up to its cost
    tot = sum(math.hypot(b[0] - a[0], b[1] - a[1]) * (cost[a[1], a[0]] + cost[b[1], b[0]]) / 2
              for a, b in zip(path2, path2[1:]))
    assert tot == pytest.approx(ref)


def test_coarse_to_fine_plan_close_to_optimal_on_a_larger_grid():
    rng = np.random.default_rng(3)
    cost = 1 + rng.random((120, 120))
    cost[30:34, 0:100] = np.inf
    cost[70:74, 20:120] = np.inf
    ref_path, ref = astar(cost, (2, 2), (117, 117))
    path, c = plan(cost, (2, 2), (117, 117), PlannerConfig(block=5, corridor=2))
    assert path is not None and ref <= c <= 1.05 * ref


def test_eq3_against_counts():
    cfg = PreferenceConfig(bins=16, alpha=1.0, eta=2.0)
    rgb = np.array([[0, 0, 0]] * 3 + [[255, 255, 255]] * 1 + [[0, 0, 0]] * 1 + [[255, 255, 255]] * 5, np.uint8)
    lab = np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0])
    m = ColourBayes.fit(rgb, lab, cfg)
    B = 16**3
    p1_black, p0_black = (3 + 1) / (4 + B), (1 + 1) / (6 + B)
    expect = p1_black / (p1_black + 2.0 * p0_black)
    assert m.predict(np.array([0, 0, 0], np.uint8)) == pytest.approx(expect)
    p1_w, p0_w = (1 + 1) / (4 + B), (5 + 1) / (6 + B)
    assert m.predict(np.array([255, 255, 255], np.uint8)) == pytest.approx(p1_w / (p1_w + 2.0 * p0_w))
    assert colour_bins(np.array([17, 0, 255], np.uint8), 16) == (1 * 16 + 0) * 16 + 15


def test_demo_labels_close_far_and_ignored():
    cfg = PreferenceConfig()
    fmap = FeatureMap((100, 100), 0.1)
    fmap.dist[:] = 1.0  # everything seen
    lab = demo_labels(fmap, [np.array([[5.0, 0.0], [5.0, 9.99]])], cfg)
    xs = (np.arange(100) + 0.5) * 0.1
    row = lab[50]
    assert (row[np.abs(xs - 5.05) <= 1.1] == 1).all()
    assert (row[np.abs(xs - 5.05) > 4.1] == 0).all()
    assert (row[(np.abs(xs - 5.05) > 1.35) & (np.abs(xs - 5.05) < 3.9)] == -1).all()


def test_empty_demonstration_is_a_clear_error():
    with pytest.raises(CapError, match="empty"):
        demo_labels(FeatureMap((10, 10), 0.1), [np.zeros((0, 2))], PreferenceConfig())
    with pytest.raises(CapError, match="empty"):
        learn_from_demo([[]], PreferenceConfig(), (10, 10), 0.1, CameraConfig())


def test_chroma_histogram_bins_and_ignores_shading():
    from cap_torch.nav.features import CHROMA_BINS, CHROMA_G, CHROMA_R, chroma_histogram

    # (R, G, B) = (2, 3, 5) / 10 * 255: chromaticity r = 0.2, g = 0.3
    px = np.array([51.0, 76.5, 127.5], np.float32)
    r_bin = int((0.2 - CHROMA_R[0]) / (CHROMA_R[1] - CHROMA_R[0]) * CHROMA_BINS)
    g_bin = int((0.3 - CHROMA_G[0]) / (CHROMA_G[1] - CHROMA_G[0]) * CHROMA_BINS)
    assert (r_bin, g_bin) == (1, 2)
    patch = np.stack([px, 0.5 * px, 0.25 * px, np.array([255.0, 0.0, 0.0], np.float32)])[None]  # (1, 4, 3)
    h = chroma_histogram(patch)[0]
    assert h.sum() == pytest.approx(1.0)
    # the three shades of one colour share a bin; pure red (r = 1 > range) clips to the last r bin
    assert h[r_bin * CHROMA_BINS + g_bin] == pytest.approx(0.75)
    assert h[(CHROMA_BINS - 1) * CHROMA_BINS + 0] == pytest.approx(0.25)
    # two patches of disjoint colours are at the chi-square maximum of 2
    other = chroma_histogram(np.array([[[255.0, 0.0, 0.0]] * 4], np.float32))[0]
    one = chroma_histogram(np.array([[px] * 4], np.float32))[0]
    assert chi_square(one, other, parts_=(slice(0, len(one)),), weights=(1.0,)) == pytest.approx(2.0)


def test_predicted_obstacles_are_expensive_and_only_hits_are_lethal():
    from cap_torch.nav.planner import learner_costs

    cfg = PlannerConfig(radius=0.1, unknown_tall=2.0, predicted_obstacle=25.0)
    cm = np.array([[TRAV, NONTRAV, UNKNOWN, UNKNOWN, NONTRAV, TRAV, TRAV]], np.int8)
    tall = np.array([[True, True, True, False, True, True, False]])
    hits = np.array([[False, False, False, False, True, False, False]])
    lethal, base = learner_costs(cm, tall, hits, cfg, cell=0.1)
    # cell 1 predicted (and its neighbours within radius 0.1 m), 2 unknown tall, 3 unknown flat,
    # 4 hit: lethal whatever it is predicted, not an extra soft obstacle
    np.testing.assert_array_equal(lethal, hits)
    np.testing.assert_allclose(base, [[25.0, 25.0, 25.0, 1.0, 1.0, 1.0, 1.0]])
    # a corridor closed by a predicted obstacle is still passable; closed by a hit it is not
    corridor = np.full((3, 9), TRAV, np.int8)
    corridor[:, 4] = NONTRAV
    no_hits, flat = np.zeros((3, 9), bool), np.zeros((3, 9), bool)
    lethal, base = learner_costs(corridor, flat, no_hits, PlannerConfig(radius=0.05), cell=0.1)
    path, c = astar(np.where(lethal, np.inf, base), (0, 1), (8, 1))
    assert path is not None and (4, 1) in path and c == pytest.approx(6 + 2 * (1 + 25) / 2)
    hit_col = no_hits.copy()
    hit_col[:, 4] = True
    lethal, base = learner_costs(corridor, flat, hit_col, PlannerConfig(radius=0.05), cell=0.1)
    assert astar(np.where(lethal, np.inf, base), (0, 1), (8, 1))[0] is None


@pytest.mark.parametrize("ratio, blocked", [(1.29, False), (1.31, True)])
def test_baseline_detour_verdict_around_its_threshold(ratio, blocked):
    from cap_torch.nav.experiments import DETOUR_LIMIT, baseline_blocked
    from cap_torch.nav.loop import RunResult

    assert DETOUR_LIMIT == pytest.approx(1.3)
    r = RunResult(True, "goal", 20.0, ratio * 10.0, 0, np.zeros((2, 3)), 10.0)
    assert baseline_blocked(r) is blocked
    assert baseline_blocked(RunResult(False, "no path", 5.0, 2.0, 0, np.zeros((2, 3)), 10.0))


@pytest.mark.parametrize("success, grass_m, expect", [(True, 0.99, False), (True, 1.01, True), (False, 5.0, False)])
def test_through_grass_verdict_around_its_threshold(success, grass_m, expect):
    from cap_torch.nav.experiments import GRASS_MIN_M, through_grass

    assert GRASS_MIN_M == pytest.approx(1.0)
    assert through_grass(success, grass_m) is expect


@pytest.mark.parametrize("labels, expect", [([0, 1, 0], 1), ([1, -1], -1), ([0, 0], 0)])
def test_recorded_frame_keeps_the_strongest_label_and_peak_signals(labels, expect):
    from cap_torch.nav.loop import frame_record
    from cap_torch.nav.robot import Signals

    steps = [(lab, Signals(bumper=float(i), current=0.1 * i, slip=0.5 - 0.1 * i, speed=1.0))
             for i, lab in enumerate(labels)]
    f = frame_record(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2)), (1.0, 2.0, 0.5), (0.3, 0.1), steps)
    assert f["label"] == expect
    assert f["bumper"] == len(labels) - 1 and f["current"] == pytest.approx(0.1 * (len(labels) - 1))
    assert f["slip"] == pytest.approx(0.5)


def test_coarsen_block_costs_hand_worked():
    from cap_torch.nav.planner import coarsen

    inf = np.inf
    cost = np.array([[1, 3, inf, inf], [1, 3, inf, inf], [2, 2, 1, 1], [2, inf, 1, 1]], float)
    # block mean of finite cells, times 1 + (blocked share): 3 of 4 finite -> 2 * 1.25
    np.testing.assert_array_equal(coarsen(cost, 2), [[2.0, inf], [2.5, 1.0]])
    # a ragged edge is padded with lethal cells: the corner block holds one finite cell of four
    np.testing.assert_array_equal(coarsen(np.ones((3, 3)), 2), [[1.0, 1.5], [1.5, 1.75]])
