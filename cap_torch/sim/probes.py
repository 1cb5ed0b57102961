"""The robot's affordance probes, run in MuJoCo physics (the seed's "experiments").

- :func:`drive`: the robot drives forward along its heading with a force-limited drive. It
  is a drive-over test (traversable: it covers the distance and the object stays put) and a
  push test (movable: the object is displaced beyond :data:`PUSH_MARGIN`) at once, the way the
  seed's log parser reads both from one forward motion (section 6.1.1).
  While it drives, the horizontal force the chassis exerts on the object along the heading is
  read from the contacts at every physics step (:class:`PushForce`): the push force, a
  continuous affordance (section 8.2.2).
- :func:`place_cup`: the arm lowers a cup from the top of its height band until it touches a
  surface (or reaches the bottom of the band) and lets go; supportive means the cup is still
  up there, upright and at rest, after settling. Where the cup came to rest is the second
  continuous affordance.
- :func:`probe`: magnetic, lockable and flammable have no physics test (the seed labels them
  by hand); a probe returns the affordance function's value, flipped with a small chance.

Outcomes can differ from the true affordance A(Y) (section 3.1): a push at an angle can miss a
narrow object, a cup released near an edge can tip off. Callers record both.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cap_torch import schema
from cap_torch.sim.gl import import_mujoco
from cap_torch.sim.objects import ROBOT, Instance, Robot, affordances
from cap_torch.sim.scene import CUP_HALF_HEIGHT, CUP_PARK, SURROUND, Scene

PUSH_MARGIN = 0.1  # m an object must move for a push to count
DRIVE_SPEED = 0.3  # m/s during experiments; slow, so impacts do not shove heavy objects
DRIVE_DISTANCE = 0.6  # m the drive-over test asks for
PROGRESS_FRACTION = 0.9  # share of DRIVE_DISTANCE the robot must cover to have driven over
CUP_SETTLE = 1.0  # s the cup is left alone before it is checked
MIN_CONTACT = 0.25  # s the chassis must touch the object for a push force to be read
PUSH_QUANTILE = 0.5  # of the in-contact force samples: the impact's spike is a few steps only

FrameHook = Callable[["World", tuple[float, float]], None]


class World:
    """One episode's MuJoCo model and data, with the robot as a planar base."""

    def __init__(self, scene: Scene, fps: float = 4.0) -> None:
        mj = import_mujoco()
        self.mj = mj
        self.scene = scene
        self.model = mj.MjModel.from_xml_string(scene.xml)
        self.data = mj.MjData(self.model)
        jid = lambda n: mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        self._q = [self.model.jnt_qposadr[jid(n)] for n in ("rx", "ry", "rz")]
        self._v = [self.model.jnt_dofadr[jid(n)] for n in ("rx", "ry", "rz")]
        self._cup_q = self.model.jnt_qposadr[jid("cup")]
        self._cup_v = self.model.jnt_dofadr[jid("cup")]
        self.robot_body = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_BODY, "robot")
        self.cup_body = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_BODY, "cup")
        self.target_body = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_BODY, scene.object_body)
        self.object_geoms = self._object_geoms()
        self.steps_per_frame = max(1, round(1.0 / (fps * self.model.opt.timestep)))
        self.physics_seconds = 0.0  # wall time spent in mj_step
        # visual-only geoms go to group 1 so the arm's range finder sees only solid surfaces
        self.model.geom_group[self.model.geom_contype == 0] = 1
        mj.mj_forward(self.model, self.data)

    def _object_geoms(self) -> np.ndarray:
        """Geom ids of the object: those of the target body and its children, but not the
        surroundings built into it (``scene.SURROUND``)."""
        m, mj = self.model, self.mj
        ids = []
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            while b not in (0, self.target_body):
                b = int(m.body_parentid[b])
            name = mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, g) or ""
            if b == self.target_body and not name.startswith(SURROUND):
                ids.append(g)
        return np.asarray(ids, dtype=np.int64)

    # robot state -------------------------------------------------------------------------
    def set_pose(self, x: float, y: float, theta: float, v: float = 0.0, omega: float = 0.0) -> None:
        """Place the robot kinematically (free-space motion needs no physics)."""
        q, dv, d = self._q, self._v, self.data
        d.qpos[q[0]], d.qpos[q[1]], d.qpos[q[2]] = x, y, theta
        d.qvel[dv[0]], d.qvel[dv[1]], d.qvel[dv[2]] = v * math.cos(theta), v * math.sin(theta), omega
        d.ctrl[:] = (d.qvel[dv[0]], d.qvel[dv[1]], theta)
        self.mj.mj_kinematics(self.model, d)
        self.mj.mj_camlight(self.model, d)  # the camera rides on the robot

    def pose(self) -> np.ndarray:
        """(3,) x, y, theta."""
        return np.array([self.data.qpos[i] for i in self._q])

    def state(self) -> np.ndarray:
        """(6,) x, y, theta, forward and lateral speed in the robot frame, yaw rate."""
        x, y, th = self.pose()
        vx, vy, om = (self.data.qvel[i] for i in self._v)
        c, s = math.cos(th), math.sin(th)
        return np.array([x, y, th, c * vx + s * vy, -s * vx + c * vy, om], dtype=np.float32)

    def object_position(self) -> np.ndarray:
        """(3,) world position of the target's body frame."""
        return self.data.xpos[self.target_body].copy()

    # physics -----------------------------------------------------------------------------
    def run(self, seconds: float, action: tuple[float, float], hook: FrameHook | None, heading: float,
            on_step: Callable[[], None] | None = None) -> None:
        """Step physics for ``seconds`` driving at ``action[0]`` along ``heading``; ``hook`` per
        frame, ``on_step`` after every physics step (it must only read the state)."""
        d = self.data
        v = action[0]
        d.ctrl[:] = (v * math.cos(heading), v * math.sin(heading), heading)
        n = int(round(seconds / self.model.opt.timestep))
        k = self.steps_per_frame
        for start in range(0, n, k):
            t0 = time.perf_counter()
            for _ in range(min(k, n - start)):
                self.mj.mj_step(self.model, d)
                if on_step is not None:
                    on_step()
            self.physics_seconds += time.perf_counter() - t0
            if hook is not None:
                hook(self, action)


class PushForce:
    """Reads, after each physics step, the force (N) the chassis exerts on the object along
    ``heading``: the sum over their contacts of the contact force (``mj_contactForce``, in the
    contact frame) turned into the world frame. Reading changes neither the state nor any draw."""

    def __init__(self, world: World, heading: float) -> None:
        self.world = world
        self.direction = np.array([math.cos(heading), math.sin(heading), 0.0])
        m = world.model
        self.chassis = world.mj.mj_name2id(m, world.mj.mjtObj.mjOBJ_GEOM, "chassis")
        self.object = set(int(g) for g in world.object_geoms)
        self.samples: list[float] = []  # one per step in contact
        self._f = np.zeros(6)

    def __call__(self) -> None:
        d, mj = self.world.data, self.world.mj
        total, touching = 0.0, False
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if self.chassis not in (g1, g2) or (g2 if g1 == self.chassis else g1) not in self.object:
                continue
            mj.mj_contactForce(self.world.model, d, i, self._f)
            # frame rows: the normal (from geom1 to geom2) and two tangents; the force acts on geom2
            f_world = c.frame.reshape(3, 3).T @ self._f[:3]
            total += float(f_world @ self.direction) * (1.0 if g1 == self.chassis else -1.0)
            touching = True
        if touching:
            self.samples.append(total)

    def value(self) -> float | None:
        """The :data:`PUSH_QUANTILE` of the in-contact samples (N); None below :data:`MIN_CONTACT`."""
        if len(self.samples) * self.world.model.opt.timestep < MIN_CONTACT:
            return None
        return max(0.0, float(np.quantile(self.samples, PUSH_QUANTILE)))


@dataclass(frozen=True)
class DriveResult:
    progress: float  # m covered along the heading
    displacement: float  # m the object moved in the plane
    spot: tuple[float, float]
    contact_force: float | None = None  # N, PushForce.value of the forward drive; None: not touched
    force_limit: float = ROBOT.push_force  # N, the drive's limit

    @property
    def push_force(self) -> tuple[float, bool] | None:
        """The force the push needed (N) and whether it is right-censored, or None (unmeasured).

        The object moved: the force read while pushing it. It stayed put while the chassis
        pressed on it: the drive gave all it had, so the force needed is above the limit
        (censored at ``force_limit``). Not touched, or passed by (driven over, missed): unmeasured."""
        if self.contact_force is None:
            return None
        if self.movable:
            return min(self.contact_force, self.force_limit), False
        if self.progress >= PROGRESS_FRACTION * DRIVE_DISTANCE:  # slid past it: nothing pushed at the limit
            return None
        return self.force_limit, True

    @property
    def traversable(self) -> bool:
        return self.progress >= PROGRESS_FRACTION * DRIVE_DISTANCE and self.displacement < PUSH_MARGIN

    @property
    def movable(self) -> bool:
        return self.displacement >= PUSH_MARGIN


def drive(world: World, *, heading: float, hook: FrameHook | None = None, robot: Robot = ROBOT) -> DriveResult:
    """Drive forward ``DRIVE_DISTANCE`` along ``heading`` from where the robot stands."""
    start = world.pose()[:2].copy()
    obj0 = world.object_position()[:2]
    seconds = DRIVE_DISTANCE / DRIVE_SPEED + 0.3
    force = PushForce(world, heading)
    world.run(seconds, (DRIVE_SPEED, 0.0), hook, heading, on_step=force)
    world.run(0.5, (0.0, 0.0), hook, heading)  # stop and let the object come to rest
    end = world.pose()[:2]
    direction = np.array([math.cos(heading), math.sin(heading)])
    progress = float((end - start) @ direction)
    displacement = float(np.linalg.norm(world.object_position()[:2] - obj0))
    return DriveResult(progress=progress, displacement=displacement, spot=(float(start[0]), float(start[1])),
                       contact_force=force.value(), force_limit=robot.push_force)


@dataclass(frozen=True)
class CupResult:
    surface: float  # height of the surface the range finder saw (m)
    released: bool  # False when the surface is above the arm's reach
    final_height: float  # cup bottom after settling (m)
    upright: bool
    spot: tuple[float, float]
    supportive: bool
    band_top: float = ROBOT.band[1]  # m, the highest the arm reaches

    @property
    def rest_height(self) -> tuple[float, bool]:
        """Where the cup came to rest (m, its bottom) and whether that is right-censored: the
        arm could not release it, the surface being above ``band_top``."""
        if not self.released:
            return self.band_top, True
        return self.final_height, False


def place_cup(
    world: World,
    *,
    offset: tuple[float, float] = (0.0, 0.0),
    robot: Robot = ROBOT,
    hook: FrameHook | None = None,
) -> CupResult:
    """Set the cup down over the target's centre shifted by ``offset`` (m) and watch it."""
    mj, m, d = world.mj, world.model, world.data
    spot = tuple(float(v) for v in world.pose()[:2])
    obj = world.object_position()
    x, y = float(obj[0] + offset[0]), float(obj[1] + offset[1])
    geomid = np.zeros(1, dtype=np.int32)
    group = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)
    dist = mj.mj_ray(m, d, np.array([x, y, 3.0]), np.array([0.0, 0.0, -1.0]), group, 1, world.robot_body, geomid)
    surface = 3.0 - dist if dist >= 0 else 0.0
    lo, hi = robot.band
    if surface > hi:  # the arm meets the object's side before any top it could reach
        world.run(0.5, (0.0, 0.0), hook, float(world.pose()[2]))
        return CupResult(surface, False, 0.0, False, spot, False, hi)
    release = max(surface, lo) + 0.005
    qa, va = world._cup_q, world._cup_v
    d.qpos[qa : qa + 7] = (x, y, release + CUP_HALF_HEIGHT, 1, 0, 0, 0)
    d.qvel[va : va + 6] = 0
    world.run(CUP_SETTLE, (0.0, 0.0), hook, float(world.pose()[2]))
    pos = d.xpos[world.cup_body]
    axis_z = d.xmat[world.cup_body].reshape(3, 3)[2, 2]
    speed = float(np.linalg.norm(d.qvel[va : va + 3]))
    bottom = float(pos[2] - CUP_HALF_HEIGHT)
    upright = bool(axis_z > 0.95)
    ok = bottom >= lo - 0.05 and upright and speed < 0.05
    d.qpos[qa : qa + 7] = (*CUP_PARK, CUP_HALF_HEIGHT, 1, 0, 0, 0)  # the arm takes the cup back
    d.qvel[va : va + 6] = 0
    return CupResult(surface, True, bottom, upright, spot, bool(ok), hi)


def probe(obj: Instance, affordance: str, rng: np.random.Generator, error: float) -> bool:
    """Outcome of a hand probe for a non-physical affordance: A(Y), flipped with prob. ``error``."""
    k = schema.AFFORDANCES.index(affordance)
    truth = bool(affordances(obj)[k])
    return truth != bool(rng.uniform() < error)
