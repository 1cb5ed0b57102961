"""The differential-drive robot: MuJoCo chassis on planar joints, wheel motors, failure signals.

MuJoCo integrates the chassis (x, y, yaw) and its contacts with the rigid obstacles; the wheels
are a quasi-static model on top: each wheel's motor pushes towards its commanded rim speed with
a force limited to ``wheel_force``, the ground passes on at most ``traction * weight / 2`` of it
(beyond that the wheel spins), a side force holds the tyres against sliding, and vegetation
under the footprint resists with its drag (:data:`cap_torch.nav.terrain.DRAG`). The signals a
LAGR robot has come out of this: bumper force from the contacts, motor current from the motor
force, wheel slip from commanded versus ground speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cap_torch.nav.config import NavConfig
from cap_torch.nav.terrain import DRAG, World

G = 9.81


def robot_mjcf(start, cfg: NavConfig) -> str:
    r, cam = cfg.robot, cfg.camera
    x, y, _ = start  # the heading is the yaw joint's value, set by Robot
    hl, hw = r.length / 2, r.width / 2
    p = np.radians(cam.pitch)
    body_h = 0.45
    yaw_inertia = r.mass * (r.length**2 + r.width**2) / 12
    return f"""<body name="robot" pos="{x} {y} 0">
      <joint name="px" type="slide" axis="1 0 0" pos="0 0 0" damping="0"/>
      <joint name="py" type="slide" axis="0 1 0" pos="0 0 0" damping="0"/>
      <joint name="yaw" type="hinge" axis="0 0 1" pos="0 0 0" damping="0"/>
      <inertial pos="0 0 0.4" mass="{r.mass}" diaginertia="{yaw_inertia} {yaw_inertia} {yaw_inertia}"/>
      <geom name="chassis" type="box" size="{hl - 0.05} {hw} {body_h / 2}" pos="0 0 {0.15 + body_h / 2}" rgba="0.8 0.5 0.1 1" contype="2" conaffinity="1"/>
      <geom name="bumper" type="box" size="0.04 {hw} 0.08" pos="{hl - 0.04} 0 0.3" rgba="0.1 0.1 0.1 1" contype="2" conaffinity="1"/>
      <geom name="mast" type="box" size="0.05 0.05 {(r.height - 0.6) / 2}" pos="{cam.mount_forward - 0.1} 0 {0.6 + (r.height - 0.6) / 2}"
        rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>
      <geom name="wl" type="cylinder" size="0.19 0.05" pos="0.1 {hw} 0.19" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1" contype="0" conaffinity="0"/>
      <geom name="wr" type="cylinder" size="0.19 0.05" pos="0.1 {-hw} 0.19" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1" contype="0" conaffinity="0"/>
      <camera name="eye" pos="{cam.mount_forward} 0 {cam.mount_height}" xyaxes="0 -1 0 {np.sin(p):.6f} 0 {np.cos(p):.6f}" fovy="{cam.fovy}"/>
    </body>"""


@dataclass
class Signals:
    """What the robot's own sensors say after one control period."""

    bumper: float  # N, peak front contact force
    current: float  # peak motor current, fraction of stall current
    slip: float  # peak wheel slip in [0, 1]
    speed: float  # m/s forward


def wheel_forces(cmd_l, cmd_r, ground_l, ground_r, *, gain, f_max, f_traction):
    """Quasi-static wheel model for one wheel pair: (force_l, force_r, current, slip).

    Motor force ``clip(gain * (cmd - ground), +-f_max)``; the ground transmits at most
    ``f_traction``; current is motor force over stall force; slip is 1 - ground / cmd for a
    wheel commanded to turn (0 otherwise).
    """
    cmd = np.array([cmd_l, cmd_r])
    ground = np.array([ground_l, ground_r])
    motor = np.clip(gain * (cmd - ground), -f_max, f_max)
    force = np.clip(motor, -f_traction, f_traction)
    moving = np.abs(cmd) > 0.1
    slip = np.where(moving, np.clip(1 - ground / np.where(moving, cmd, 1.0), 0, 1), 0.0)
    return force[0], force[1], float(np.abs(motor).max() / f_max), float(slip.max())


class Robot:
    """Chassis state and one-period stepping of the robot in ``model`` / ``data``."""

    def __init__(self, model, data, world: World, cfg: NavConfig) -> None:
        from cap_torch.sim.gl import import_mujoco

        self.mj = import_mujoco()
        self.model, self.data, self.world, self.cfg = model, data, world, cfg
        mj = self.mj
        self.bumper_id = mj.mj_name2id(model, mj.mjtObj.mjOBJ_GEOM, "bumper")
        self.chassis_id = mj.mj_name2id(model, mj.mjtObj.mjOBJ_GEOM, "chassis")
        self.substeps = max(1, int(round(1 / (cfg.fps * cfg.physics_dt))))
        r = cfg.robot
        gx, gy = np.meshgrid(np.linspace(-r.length / 2 + 0.05, r.length / 2 - 0.05, 10),
                             np.linspace(-r.width / 2 + 0.05, r.width / 2 - 0.05, 6))
        self.footprint = np.stack([gx.ravel(), gy.ravel()], 1)  # (60, 2) body frame, one per cell
        self._force6 = np.zeros(6)
        self.front = self.footprint[self.footprint[:, 0] > 0]
        self.rear = self.footprint[self.footprint[:, 0] < 0]
        # joints run along world axes from the start position; the yaw joint holds the heading
        data.qpos[:3] = 0.0, 0.0, world.start[2]
        self.mj.mj_forward(model, data)

    @property
    def pose(self) -> np.ndarray:
        """(3,) x, y, heading."""
        x0, y0, _ = self.world.start
        q = self.data.qpos
        return np.array([x0 + q[0], y0 + q[1], q[2]])

    @property
    def velocity(self) -> np.ndarray:
        """(3,) forward speed, lateral speed, turn rate in the body frame."""
        th = self.pose[2]
        vx, vy, w = self.data.qvel[:3]
        c, s = np.cos(th), np.sin(th)
        return np.array([c * vx + s * vy, -s * vx + c * vy, w])

    def footprint_world(self, pose=None, points=None) -> np.ndarray:
        """(60, 2) points covering the chassis (or body-frame ``points``) in world metres."""
        x, y, th = self.pose if pose is None else pose
        c, s = np.cos(th), np.sin(th)
        R = np.array([[c, -s], [s, c]])
        return (self.footprint if points is None else points) @ R.T + np.array([x, y])

    def _bumper_force(self) -> float:
        d, mj = self.data, self.mj
        peak = 0.0
        for i in range(d.ncon):
            con = d.contact[i]
            if self.bumper_id in (con.geom1, con.geom2) or self.chassis_id in (con.geom1, con.geom2):
                mj.mj_contactForce(self.model, d, i, self._force6)
                peak = max(peak, abs(self._force6[0]))
        return peak

    def step(self, v_cmd: float, w_cmd: float) -> Signals:
        """Drive with forward speed ``v_cmd`` and turn rate ``w_cmd`` for one loop period."""
        r, d = self.cfg.robot, self.data
        v_cmd = float(np.clip(v_cmd, -r.max_speed, r.max_speed))
        w_cmd = float(np.clip(w_cmd, -r.max_turn, r.max_turn))
        half = r.width / 2
        f_trac = r.traction * r.mass * G / 2
        bump = cur = slip = 0.0
        for _ in range(self.substeps):
            v, vlat, w = self.velocity
            fl, fr, c_, s_ = wheel_forces(v_cmd - w_cmd * half, v_cmd + w_cmd * half, v - w * half, v + w * half,
                                          gain=r.gain, f_max=r.wheel_force, f_traction=f_trac)
            # vegetation drag: Coulomb-like, smoothed near standstill
            # vegetation resists the half of the chassis that pushes into it
            half_pts = self.front if v >= 0 else self.rear
            drag = DRAG[self.world.type_at(self.footprint_world(points=half_pts))].mean()
            f_drag = -drag * np.tanh(v / 0.05)
            f_lat = float(np.clip(-4000.0 * vlat, -2 * f_trac, 2 * f_trac))
            tq = (fr - fl) * half - 30.0 * w
            th = self.pose[2]
            fx, fy = fl + fr + f_drag, f_lat
            d.qfrc_applied[0] = np.cos(th) * fx - np.sin(th) * fy
            d.qfrc_applied[1] = np.sin(th) * fx + np.cos(th) * fy
            d.qfrc_applied[2] = tq
            self.mj.mj_step(self.model, d)
            bump = max(bump, self._bumper_force())
            cur, slip = max(cur, c_), max(slip, s_)
        return Signals(bump, cur, slip, float(self.velocity[0]))


class StopDetector:
    """Turns the signals into 'stopped by the terrain ahead' (bumper hit, or overload with slip)."""

    def __init__(self, cfg: NavConfig) -> None:
        self.r = cfg.robot
        self.dt = 1 / cfg.fps
        self.overload = 0.0

    def update(self, s: Signals, v_cmd: float) -> str | None:
        """``"bumper"``, ``"stall"`` or None."""
        if s.bumper > self.r.bumper_force and v_cmd > 0:
            self.overload = 0.0
            return "bumper"
        if v_cmd > 0.1 and s.current > self.r.current_spike and s.slip > self.r.slip_limit:
            self.overload += self.dt
        else:
            self.overload = 0.0
        if self.overload >= self.r.stall_time:
            self.overload = 0.0
            return "stall"
        return None
