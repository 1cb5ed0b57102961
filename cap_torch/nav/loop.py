"""The perception-learning-planning loop of one run, at ``fps`` in simulated time.

Each step: drive one period and read the robot's signals (:meth:`Navigator.drive`), turn them
into traversability labels (:meth:`Navigator.label`), render and project the camera every
``perceive_every`` steps (:meth:`Navigator.perceive`), rebuild the cost map and replan when due
(:meth:`Navigator.plan`), and steer along the path (:meth:`Navigator.steer`). ``method="learned"`` plans with the online
learner of section 3.3; ``method="height"`` with a fixed stereo height threshold (the baseline of
figure 4); ``method="untrained"`` with the learner's cost rule but no observations learnt, so
only bumps and stalls inform it. Either may add the preferability of eq. 3 from a model learned from a demonstration.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from cap_torch.errors import CapError
from cap_torch.nav.camera import Camera, backproject
from cap_torch.nav.config import NavConfig
from cap_torch.nav.controller import pursue
from cap_torch.nav.features import patch_features
from cap_torch.nav.planner import inflate, learner_costs, plan
from cap_torch.nav.preferability import ColourBayes, FeatureMap, colour_bins
from cap_torch.nav.robot import Robot, StopDetector
from cap_torch.nav.terrain import World
from cap_torch.nav.traversability import NONTRAV, TRAV, TraversabilityLearner
from cap_torch.nav.world import check_goal, mujoco_model

LABEL_DROVE, LABEL_STOPPED = 1, -1
RECOVER_STEPS = 20  # loop steps of backing off after a hit
TALL_CONTACT = 0.15  # m: stereo height of a cell that can have stopped the robot


@dataclass
class RunResult:
    """Outcome of one run."""

    success: bool
    reason: str  # "goal", "timeout" or "no path"
    time: float  # simulated seconds
    path_length: float  # metres driven
    collisions: int  # bumper hits and stalls
    trajectory: np.ndarray  # (T, 3) poses
    straight: float  # straight-line start-goal distance
    cost: np.ndarray | None = None  # final cost map (ny, nx)
    pref: np.ndarray | None = None  # final preferability map (ny, nx), NaN where unseen
    trav: np.ndarray | None = None  # final learner map (ny, nx) in {-1, 0, 1}
    stage_ms: dict = field(default_factory=dict)  # median ms per stage
    steps: int = 0
    wall: float = 0.0
    frames: list = field(default_factory=list)  # per-camera-frame records when recording


class Navigator:
    """One robot in one world."""

    def __init__(self, world: World, cfg: NavConfig, method: str = "learned", pref: ColourBayes | None = None,
                 goal=None, record: bool = False, drive_route: np.ndarray | None = None) -> None:
        from cap_torch.sim.gl import import_mujoco

        mj = import_mujoco()
        self.world, self.cfg, self.method, self.pref = world, cfg, method, pref
        self.goal = tuple(goal) if goal is not None else world.goal
        check_goal(world, self.goal)
        self.model = mujoco_model(world, cfg)
        self.data = mj.MjData(self.model)
        mj.mj_forward(self.model, self.data)
        self.robot = Robot(self.model, self.data, world, cfg)
        self.stop = StopDetector(cfg)
        self.camera = Camera(self.model, cfg.camera, seed=world.seed)
        ny, nx = world.shape
        self.learner = TraversabilityLearner(cfg.learner, ny * nx)
        self.height = np.zeros((ny, nx), np.float32)
        self.hits = np.zeros((ny, nx), bool)
        self.fmap = FeatureMap((ny, nx), world.cfg.cell)
        self.pref_table = pref.table() if pref is not None else None
        self.path_xy: np.ndarray | None = None
        self.cmd = (0.0, 0.0)
        self.t = 0.0
        self.step_i = 0
        self.recover = 0
        self.no_path = 0
        self.collisions = 0
        self.record = record
        self.frames: list = []
        self.times = defaultdict(list)
        self.drive_route = drive_route  # a demonstration follows this line instead of planning
        self.cost = None

    # -- one step --------------------------------------------------------------------------
    def drive(self):
        s = self.robot.step(*self.cmd)
        return s, self.stop.update(s, self.cmd[0])

    def label(self, signals, event) -> int:
        """Traversable under the chassis while driving freely; non-traversable ahead when stopped."""
        r = self.cfg.robot
        if event is not None:
            self.collisions += 1
            x, y, th = self.robot.pose
            ahead = np.stack(np.meshgrid(np.linspace(r.length / 2, r.length / 2 + 0.3, 4),
                                         np.linspace(-r.width / 2, r.width / 2, 7)), -1).reshape(-1, 2)
            c, s = np.cos(th), np.sin(th)
            pts = ahead @ np.array([[c, s], [-s, c]]) + np.array([x, y])
            cells = self._cells(pts)
            # what stopped the robot occupies space: of the cells ahead, label those the stereo
            # saw standing up (all of them if none did)
            tall = cells[self.height.reshape(-1)[cells] > TALL_CONTACT]
            cells = tall if len(tall) else cells
            self.hits.reshape(-1)[cells] = True
            self.learner.label_cells(cells, NONTRAV, self.t)
            self.recover = RECOVER_STEPS
            self.path_xy = None
            return LABEL_STOPPED
        if self.cmd[0] > 0.2 and signals.speed > 0.3 * self.cmd[0] and signals.slip < r.slip_limit:
            self.learner.label_cells(self._cells(self.robot.footprint_world()), TRAV, self.t)
            return LABEL_DROVE
        return 0

    def _cells(self, pts: np.ndarray) -> np.ndarray:
        ij = self.world.cell_of(pts)
        ij = ij[self.world.inside(ij)]
        return np.unique(ij[:, 1] * self.world.shape[1] + ij[:, 0])

    def perceive(self):
        pose = self.robot.pose
        t0 = time.perf_counter()
        rgb, depth = self.camera.render(self.data, pose)
        t1 = time.perf_counter()
        pts = backproject(depth, pose, self.cfg.camera, self.camera.rays)
        ny, nx = self.world.shape
        # stereo height map: the highest return of this frame overwrites each observed cell
        ok = np.isfinite(pts[..., 0])
        p = pts[ok]
        ij = np.floor(p[:, :2] / self.world.cfg.cell).astype(np.int64)
        inb = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
        flat = ij[inb, 1] * nx + ij[inb, 0]
        hz = p[inb, 2]
        frame_h = np.full(ny * nx, -np.inf, np.float32)
        np.maximum.at(frame_h, flat, hz)
        seen = np.unique(flat)
        self.height.reshape(-1)[seen] = frame_h[seen]
        if self.method == "learned":
            obs = patch_features(rgb, pts, self.cfg.learner, cell=self.world.cfg.cell, shape=(ny, nx), robot_xy=pose[:2])
            self.learner.observe(obs.features, obs.cells, self.t)
        if self.pref_table is not None or self.record:
            self.fmap.update(rgb, pts, pose[:2])
        t2 = time.perf_counter()
        self.times["render"].append((t1 - t0) * 1e3)
        self.times["perceive"].append((t2 - t1) * 1e3)
        return rgb, depth

    def cost_map(self) -> np.ndarray:
        pc, cfg = self.cfg.planner, self.cfg
        ny, nx = self.world.shape
        tall = self.height > pc.height_threshold
        if self.method == "height":
            lethal, base = self.hits | tall, np.ones((ny, nx))
        else:
            lethal, base = learner_costs(self.learner.cell_map.reshape(ny, nx), tall, self.hits, pc,
                                         self.world.cfg.cell)
        if self.pref_table is not None:
            p = np.full((ny, nx), cfg.preference.unseen)
            seen = self.fmap.seen
            p[seen] = self.pref_table[colour_bins(self.fmap.rgb[seen], cfg.preference.bins)]
            base += cfg.preference.weight * (1 - p)
        cost = inflate(lethal, base, pc, self.world.cfg.cell)
        # the robot's own cells are never lethal: it is standing there
        x, y, _ = self.robot.pose
        c = self.world.cfg.cell
        r = int(np.ceil(0.45 / c))
        ix, iy = int(x / c), int(y / c)
        sl = (slice(max(iy - r, 0), iy + r + 1), slice(max(ix - r, 0), ix + r + 1))
        cost[sl] = np.where(np.isfinite(cost[sl]), cost[sl], base[sl] + pc.margin_cost)
        return cost

    def plan(self) -> None:
        t0 = time.perf_counter()
        self.cost = self.cost_map()
        c = self.world.cfg.cell
        ny, nx = self.world.shape
        x, y, _ = self.robot.pose
        start = (int(np.clip(x / c, 0, nx - 1)), int(np.clip(y / c, 0, ny - 1)))
        goal = (int(self.goal[0] / c), int(self.goal[1] / c))
        if not np.isfinite(self.cost[goal[1], goal[0]]):
            self.cost[goal[1], goal[0]] = 1.0  # a goal seen as an obstacle is still where to go
        path, _ = plan(self.cost, start, goal, self.cfg.planner)
        if path is None:
            self.path_xy = None
            self.no_path += 1
        else:
            self.path_xy = (np.asarray(path, dtype=np.float64) + 0.5) * c
            self.no_path = 0
        self.times["plan"].append((time.perf_counter() - t0) * 1e3)

    def steer(self) -> None:
        r = self.cfg.robot
        if self.recover > 0:
            self.recover -= 1
            self.cmd = (-0.5, 0.0)
            return
        route = self.drive_route if self.drive_route is not None else self.path_xy
        if route is None:
            self.cmd = (0.0, 0.4)  # look around for a way
            return
        gd = float(np.hypot(self.goal[0] - self.robot.pose[0], self.goal[1] - self.robot.pose[1]))
        self.cmd = pursue(self.robot.pose, route, lookahead=self.cfg.planner.lookahead, max_speed=r.max_speed,
                          max_turn=r.max_turn, goal_dist=gd)

    # -- the run ---------------------------------------------------------------------------
    def run(self, progress=None) -> RunResult:
        cfg = self.cfg
        sx, sy, _ = self.world.start
        straight = float(np.hypot(self.goal[0] - sx, self.goal[1] - sy))
        t_max = cfg.time_factor * straight / cfg.robot.max_speed + 20.0
        dt = 1 / cfg.fps
        traj = [self.robot.pose.copy()]
        reason = "timeout"
        rgb = depth = None
        pending: list = []  # (label, signals) of the loop steps since the last camera frame
        wall0 = time.perf_counter()
        while self.t < t_max:
            t0 = time.perf_counter()
            signals, event = self.drive()
            lab = self.label(signals, event)
            t1 = time.perf_counter()
            self.times["physics+label"].append((t1 - t0) * 1e3)
            self.t += dt
            self.step_i += 1
            pending.append((lab, signals))
            fresh = rgb is None or self.step_i % cfg.perceive_every == 0
            if fresh:
                rgb, depth = self.perceive()
            pose = self.robot.pose
            traj.append(pose.copy())
            if np.hypot(self.goal[0] - pose[0], self.goal[1] - pose[1]) < cfg.planner.goal_tolerance:
                reason = "goal"
                break
            if self.drive_route is None and self.recover == 0 and (
                self.path_xy is None or self.step_i % cfg.planner.replan_every == 0
            ):
                self.plan()
                if self.no_path >= cfg.no_path_limit:
                    reason = "no path"
                    break
            t2 = time.perf_counter()
            self.steer()
            self.times["control"].append((time.perf_counter() - t2) * 1e3)
            self.times["step"].append((time.perf_counter() - t0) * 1e3)
            if fresh:
                if self.record:
                    self.frames.append(frame_record(rgb, depth, pose, self.cmd, pending))
                pending = []
            if progress is not None:
                progress(self)
        self.camera.close()
        return self.result(reason, np.array(traj), straight, wall0)

    def result(self, reason: str, traj: np.ndarray, straight: float, wall0: float) -> RunResult:
        """The run's outcome and final maps, from its ``(T, 3)`` trajectory (``wall0``: when it began)."""
        length = float(np.linalg.norm(np.diff(traj[:, :2], axis=0), axis=1).sum())
        ny, nx = self.world.shape
        return RunResult(
            success=reason == "goal", reason=reason, time=self.t, path_length=length, collisions=self.collisions,
            trajectory=traj, straight=straight, cost=self.cost if self.cost is not None else self.cost_map(),
            pref=self.preferability_map(), trav=self.learner.cell_map.reshape(ny, nx).copy(),
            stage_ms={k: float(np.median(v)) for k, v in self.times.items() if v}, steps=self.step_i,
            wall=time.perf_counter() - wall0, frames=self.frames,
        )

    def preferability_map(self) -> np.ndarray | None:
        """``(ny, nx)`` eq. 3's preferability of every cell seen so far, NaN elsewhere; None without a model."""
        if self.pref_table is None:
            return None
        pref = np.full(self.world.shape, np.nan)
        seen = self.fmap.seen
        pref[seen] = self.pref_table[colour_bins(self.fmap.rgb[seen], self.cfg.preference.bins)]
        return pref


def frame_record(rgb, depth, pose, cmd, steps: list) -> dict:
    """One recorded camera frame with the robot's signals of the loop ``steps`` (label, Signals)
    since the previous frame: the label is -1 if any step was stopped, else 1 if any drove
    freely, else 0; bumper force, current and slip are their peaks."""
    labs = [lab for lab, _ in steps]
    label = LABEL_STOPPED if LABEL_STOPPED in labs else LABEL_DROVE if LABEL_DROVE in labs else 0
    return {"rgb": rgb, "depth": depth, "pose": np.asarray(pose).copy(), "cmd": np.array(cmd), "label": label,
            "bumper": max(s.bumper for _, s in steps), "current": max(s.current for _, s in steps),
            "slip": max(s.slip for _, s in steps)}


def run_world(world: World, cfg: NavConfig, method: str = "learned", pref: ColourBayes | None = None,
              goal=None, record: bool = False) -> RunResult:
    """Run the loop once in ``world``."""
    return Navigator(world, cfg, method, pref, goal, record).run()


def demonstrate(world: World, cfg: NavConfig) -> list[RunResult]:
    """A teacher's drive along each of the world's routes (one episode per route), recorded."""
    if not world.route:
        raise CapError(f"layout {world.cfg.layout!r} has no route to demonstrate; use mulch_demo or trail_demo")
    out = []
    for line in world.route:
        w = World(world.cfg, world.seed, world.terrain, (float(line[0, 0]), float(line[0, 1]),
                  float(np.arctan2(line[1, 1] - line[0, 1], line[1, 0] - line[0, 0]))),
                  (float(line[-1, 0]), float(line[-1, 1])), world.route, world.geoms)
        nav = Navigator(w, cfg, "height", None, record=True, drive_route=line)
        out.append(nav.run())
    return out
