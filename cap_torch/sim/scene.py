"""MJCF for one episode: the room, lights, clutter, the target instance, the robot and the cup.

The scene is laid out in the experiment's frame: the target's near face is at x = 0, the
robot runs its experiments heading along +x, the cup waits far away until the arm uses it.
Only the target, the robot and the cup collide, through contact bits, so physics stays cheap;
decorations (handles, brackets, casters' arms, books, clutter, walls) are visual only. Appearance
follows the instance's properties (eq. 5) with small, visible cues for every exception: casters
on chairs that roll, brackets on bolted boxes, a lock plate, brushed steel on elevator doors,
speckled carpet.

``SimConfig.appearance`` changes how the same world looks, never what is in it
(:mod:`cap_torch.sim.appearance`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cap_torch.sim.appearance import Look, same
from cap_torch.sim.config import SimConfig
from cap_torch.sim.objects import PALETTE, ROBOT, Instance, Robot

# contact bits: floor 1, robot 2, object 4, cup 8
_FLOOR, _ROBOT, _OBJECT, _CUP = 1, 2, 4, 8
CUP_RADIUS, CUP_HALF_HEIGHT = 0.04, 0.05
CUP_PARK = (-40.0, 0.0)
MAX_BEARING = 1.0  # rad, widest angle off the approach axis at which the robot starts
SURFACE_FRICTION = 0.3  # tops the cup stands on; friction angle atan(0.3) = 16.7 degrees
# m between the floor plane's render subdivisions: software GL (llvmpipe) shades every vertex, and
# 0.1 m made the floor ~80% of the render time; 0.5 m changes no pixel by more than 2 of 255
FLOOR_GRID = 0.5
SURROUND = "surround"  # name prefix of target-body geoms that are not the object (a door's wall)


@dataclass(frozen=True)
class Scene:
    """An episode's world: MJCF text and where things are."""

    xml: str
    spot: tuple[float, float]  # robot position at the start of the experiments
    center: tuple[float, float, float]  # target's base centre
    object_body: str  # name of the target's body
    free: bool  # whether the target has a free joint


def _f(*v: float) -> str:
    return " ".join(f"{x:.4g}" for x in v)


def _rgba(c, a: float = 1.0) -> str:
    return _f(*c, a)


def _shade(c, k: float) -> tuple[float, float, float]:
    return tuple(float(np.clip(x * k, 0, 1)) for x in c)


class _Xml:
    """Accumulates geoms; collision geoms get contact bits, the rest are visual only."""

    def __init__(self, paint=same) -> None:
        self.lines: list[str] = []
        self._surround = 0
        self.paint = paint  # the appearance condition's colour transform

    def geom(self, typ, size, pos, rgba=None, *, collide=False, friction=None, euler=None, material=None, extra="", surround=False):
        """One geom; ``surround`` marks a part of the target's body that is not the object
        itself (the wall around a door), named ``SURROUND*`` so visibility leaves it out."""
        attrs = [f'type="{typ}"', f'size="{_f(*size)}"', f'pos="{_f(*pos)}"']
        if surround:
            attrs.insert(0, f'name="{SURROUND}{self._surround}"')
            self._surround += 1
        if material:
            attrs.append(f'material="{material}"')
        elif rgba is not None:
            attrs.append(f'rgba="{_rgba(self.paint(rgba))}"')
        if euler is not None:
            attrs.append(f'euler="{_f(*euler)}"')
        if collide:
            attrs.append(f'contype="{_OBJECT}" conaffinity="{_FLOOR | _ROBOT | _CUP}"')
            attrs.append(f'friction="{_f(friction if friction is not None else 0.6, 0.005, 0.0001)}"')
        else:
            attrs.append('contype="0" conaffinity="0" mass="0"')
        self.lines.append(f"<geom {' '.join(attrs)} {extra}/>")


def _box_target(x: _Xml, o: Instance, rng) -> None:
    w, d, h = o.width, o.depth, o.height
    x.geom("box", (d / 2, w / 2, h / 2), (0, 0, h / 2), o.color, collide=True, friction=o.friction)
    tape = _shade(o.color, 0.75 if o.variant else 1.2)
    x.geom("box", (d / 2 + 0.002, 0.03, 0.002), (0, 0, h), tape)  # tape across the lid
    if o.anchoring == "bolted":
        steel = PALETTE["black"]
        for sx in (-1, 1):
            for sy in (-1, 1):
                x.geom("box", (0.018, 0.018, 0.03), (sx * (d / 2 + 0.01), sy * (w / 2 - 0.05), 0.03), steel)


def _cabinet(x: _Xml, o: Instance, rng) -> None:
    w, d, h = o.width, o.depth, o.height
    x.geom("box", (d / 2, w / 2, h / 2), (0, 0, h / 2), o.color, collide=True, friction=o.friction)
    n = 2 + o.variant
    dark = _shade(o.color, 0.55)
    for i in range(n):
        zc = h * (i + 0.5) / n
        x.geom("box", (0.004, w / 2 - 0.02, h / (2 * n) - 0.012), (-d / 2 - 0.004, 0, zc), _shade(o.color, 0.93))
        x.geom("box", (0.012, 0.07, 0.01), (-d / 2 - 0.012, 0, zc + h / (4 * n)), dark)
    if o.lock:
        x.geom("cylinder", (0.018, 0.006), (-d / 2 - 0.01, w / 2 - 0.07, h - 0.06), PALETTE["steel"], euler=(0, math.pi / 2, 0))


def _chair(x: _Xml, o: Instance, rng) -> None:
    w, d, h = o.width, o.depth, o.height
    seat_z = o.top_height
    tilt = math.radians(o.top_slope_deg)
    x.geom("box", (d / 2, w / 2, 0.03), (0, 0, seat_z), o.color, collide=True, friction=0.6, euler=(0, -tilt, 0))
    x.geom("box", (0.03, w / 2, (h - seat_z) / 2), (d / 2 - 0.03, 0, (h + seat_z) / 2), o.color, collide=True)
    dark = PALETTE["black"] if o.material != "wood" else _shade(o.color, 0.7)
    if o.casters:
        x.geom("cylinder", (0.03, seat_z / 2 - 0.04), (0, 0, seat_z / 2 + 0.02), dark, collide=True, friction=o.friction)
        arm = min(w, d) / 2 - 0.02
        for i in range(5):
            a = 2 * math.pi * i / 5
            cx, cy = arm * math.cos(a), arm * math.sin(a)
            x.geom("box", (arm / 2, 0.015, 0.012), (cx / 2, cy / 2, 0.06), dark, euler=(0, 0, a))
            x.geom("sphere", (0.025,), (cx, cy, 0.025), PALETTE["black"], collide=True, friction=o.friction)
    else:
        for sx in (-1, 1):
            for sy in (-1, 1):
                x.geom("box", (0.022, 0.022, seat_z / 2), (sx * (d / 2 - 0.04), sy * (w / 2 - 0.04), seat_z / 2), dark, collide=True, friction=o.friction)


def _door(x: _Xml, o: Instance, rng, wall) -> None:
    w, d, h = o.width, o.depth, o.height
    elevator = o.material == "metal"
    mat = "steel" if elevator else None
    x.geom("box", (d / 2, w / 2, h / 2), (0, 0, h / 2), o.color, collide=True, friction=o.friction, material=mat)
    frame = _shade(wall, 0.8) if not elevator else PALETTE["grey"]
    for sy in (-1, 1):
        x.geom("box", (d / 2 + 0.01, 0.04, h / 2 + 0.02), (0, sy * (w / 2 + 0.04), h / 2), frame)
        x.geom("box", (0.05, 1.8, 1.4), (0.03, sy * (w / 2 + 0.08 + 1.8), 1.4), wall, surround=True)
    x.geom("box", (d / 2 + 0.01, w / 2 + 0.08, 0.04), (0, 0, h + 0.04), frame)
    x.geom("box", (0.05, w / 2 + 0.08, (2.8 - h) / 2), (0.03, 0, (2.8 + h) / 2 + 0.04), wall, surround=True)
    if elevator:
        x.geom("box", (d / 2 + 0.003, 0.004, h / 2), (0, 0, h / 2), _shade(o.color, 0.5))  # seam
        x.geom("box", (0.01, 0.04, 0.07), (-0.06, w / 2 + 0.25, 1.1), PALETTE["black"])  # call buttons
    else:
        side = 1 if o.variant % 2 else -1
        x.geom("box", (0.03, 0.06, 0.012), (-d / 2 - 0.03, side * (w / 2 - 0.1), 1.0), PALETTE["steel"])
        if o.lock:
            x.geom("box", (0.005, 0.02, 0.035), (-d / 2 - 0.005, side * (w / 2 - 0.1), 0.9), PALETTE["steel"])


def _shelf(x: _Xml, o: Instance, rng) -> None:
    w, d, h = o.width, o.depth, o.height
    t = 0.02
    for sy in (-1, 1):
        x.geom("box", (d / 2, t, h / 2), (0, sy * (w / 2 - t), h / 2), o.color, collide=True, friction=o.friction)
    x.geom("box", (0.005, w / 2, h / 2), (d / 2 - 0.005, 0, h / 2), _shade(o.color, 0.8), collide=True)
    boards = 3 + o.variant
    for i in range(boards):
        zb = 0.05 + (h - 0.05) * i / (boards - 1)
        top = i == boards - 1
        x.geom("box", (d / 2, w / 2 - 2 * t, t / 2), (0, 0, min(zb, h - t / 2)), o.color, collide=True, friction=SURFACE_FRICTION)
        if not top:  # books on the lower boards, never on the top one
            y0 = -w / 2 + 3 * t
            while y0 < w / 2 - 0.1 and rng.uniform() < 0.85:
                bw = float(rng.uniform(0.02, 0.06))
                bh = float(rng.uniform(0.12, min(0.26, (h - 0.05) / (boards - 1) - 0.03)))
                col = tuple(float(c) for c in rng.uniform(0.1, 0.9, 3))
                x.geom("box", (d / 2 - 0.05, bw / 2, bh / 2), (0, y0 + bw / 2, zb + t / 2 + bh / 2), col)
                y0 += bw + 0.005


def _table(x: _Xml, o: Instance, rng) -> None:
    w, d, h = o.width, o.depth, o.height
    tilt = math.radians(o.top_slope_deg)
    x.geom("box", (d / 2, w / 2, 0.015), (0, 0, h - 0.015), o.color, collide=True, friction=SURFACE_FRICTION, euler=(0, -tilt, 0))
    leg = _shade(o.color, 0.6) if o.variant == 0 else PALETTE["grey"]
    for sx in (-1, 1):
        for sy in (-1, 1):
            x.geom("box", (0.025, 0.025, (h - 0.03) / 2), (sx * (d / 2 - 0.05), sy * (w / 2 - 0.05), (h - 0.03) / 2), leg, collide=True, friction=o.friction)


def _ground(x: _Xml, o: Instance, rng) -> None:
    mat = "carpet" if o.material == "carpet" else "marble"
    x.geom("box", (o.depth / 2, o.width / 2, o.height / 2), (0, 0, o.height / 2), None, collide=True, friction=0.6, material=mat)


def _inertial(o: Instance) -> str:
    w, d, h = o.width, o.depth, o.height
    m = o.mass
    ixx, iyy, izz = m * (w * w + h * h) / 12, m * (d * d + h * h) / 12, m * (w * w + d * d) / 12
    return f'<inertial pos="0 0 {h / 3:.4g}" mass="{m:.4g}" diaginertia="{_f(ixx, iyy, izz)}"/>'


def _clutter(x: _Xml, rng, n: int, o: Instance, x_spot: float) -> None:
    for _ in range(n):
        side = 1 if rng.uniform() < 0.5 else -1
        cy = side * float(rng.uniform(o.width / 2 + 0.45, o.width / 2 + 1.8))
        cx = float(rng.uniform(x_spot + 0.3, o.depth + 1.5))
        kind = int(rng.integers(0, 3))
        col = tuple(float(c) for c in rng.uniform(0.1, 0.85, 3))
        if kind == 0:  # waste bin
            r, hh = float(rng.uniform(0.12, 0.2)), float(rng.uniform(0.15, 0.25))
            x.geom("cylinder", (r, hh), (cx, cy, hh), col)
        elif kind == 1:  # potted plant
            x.geom("cylinder", (0.13, 0.15), (cx, cy, 0.15), _shade(col, 0.6))
            x.geom("sphere", (float(rng.uniform(0.2, 0.35)),), (cx, cy, 0.55), PALETTE["green"])
        else:  # small carton
            s = rng.uniform(0.1, 0.25, 3)
            x.geom("box", tuple(s / 2), (cx, cy, s[2] / 2), col, euler=(0, 0, float(rng.uniform(0, math.pi))))


_BUILDERS = {"box": _box_target, "cabinet": _cabinet, "chair": _chair, "shelf": _shelf, "table": _table, "ground": _ground}


def _assets(o: Instance, rng, floor_rgb, floor_kind: int, look: Look) -> str:
    c = look.paint(o.color)
    f1, f2 = look.floor(floor_rgb), _shade(look.floor(floor_rgb), float(rng.uniform(0.8, 0.95)))
    floor_tex = (
        f'<texture name="floor" type="2d" builtin="checker" width="64" height="64" rgb1="{_f(*f1)}" rgb2="{_f(*f2)}" '
        f'mark="random" random="{rng.uniform(0.0, 0.08):.3f}" markrgb="{_f(*_shade(f1, 0.7))}"/>'
        if floor_kind
        else f'<texture name="floor" type="2d" builtin="flat" width="64" height="64" rgb1="{_f(*f1)}" '
        f'mark="random" random="{rng.uniform(0.02, 0.12):.3f}" markrgb="{_f(*_shade(f1, 0.8))}"/>'
    )
    return (
        "<asset>"
        + floor_tex
        + f'<material name="floor" texture="floor" texrepeat="{_f(*(rng.uniform(1.5, 4.0, 1).tolist() * 2))}" texuniform="true" specular="0.1"/>'
        f'<texture name="carpet" type="2d" builtin="flat" width="64" height="64" rgb1="{_f(*c)}" mark="random" random="0.35" markrgb="{_f(*_shade(c, 0.72))}"/>'
        f'<material name="carpet" texture="carpet" texrepeat="6 6" texuniform="true" specular="0"/>'
        f'<texture name="marble" type="2d" builtin="checker" width="64" height="64" rgb1="{_f(*c)}" rgb2="{_f(*_shade(c, 0.94))}" '
        f'mark="random" random="0.02" markrgb="{_f(*_shade(c, 0.8))}"/>'
        f'<material name="marble" texture="marble" texrepeat="1.6 1.6" texuniform="true" specular="0.6" shininess="0.8"/>'
        f'<material name="steel" rgba="{_rgba(c)}" specular="0.9" shininess="0.9"/>'
        "</asset>"
    )


def build_scene(
    obj: Instance,
    rng: np.random.Generator,
    cfg: SimConfig | None = None,
    robot: Robot = ROBOT,
    *,
    clutter: bool = True,
    timestep: float = 0.005,
) -> Scene:
    """MJCF for ``obj`` with random room, lights, clutter and camera pitch drawn from ``rng``."""
    cfg = cfg or SimConfig()
    gap = float(rng.uniform(0.15, 0.35))
    x_spot = -(robot.half_length + gap)
    if obj.category == "ground":
        cx = x_spot - 0.3 + obj.depth / 2  # the robot stands on the patch's near end
    else:
        cx = obj.depth / 2
    wall = PALETTE[str(rng.choice(["white", "beige", "grey", "white"]))]
    wall = _shade(wall, float(rng.uniform(0.85, 1.1)))
    floor_rgb = _shade(PALETTE[str(rng.choice(["grey", "beige", "white", "steel"]))], float(rng.uniform(0.6, 1.0)))
    look = Look.of(cfg.appearance)
    body = _Xml(look.paint)
    if obj.category == "door":
        _door(body, obj, rng, wall)
    else:
        _BUILDERS[obj.category](body, obj, rng)
    free = obj.anchoring in ("free", "heavy")
    room = _room(obj, rng, cfg, cx, x_spot, wall, clutter, look)
    view = look.light(_View.draw(rng, cfg))
    assets = _assets(obj, rng, floor_rgb, int(rng.integers(0, 2)), look)
    xml = _mjcf(obj, cfg, robot, timestep, view, assets, room.lines, body.lines, cx, free, look)
    return Scene(xml=xml, spot=(x_spot, 0.0), center=(cx, 0.0, 0.0), object_body="target", free=free)


def _room(obj: Instance, rng, cfg: SimConfig, cx: float, x_spot: float, wall, clutter: bool, look: Look) -> _Xml:
    """The back wall (none behind a door, whose wall is its own), the side walls and the clutter."""
    room = _Xml(look.paint)
    back = 0.0 if obj.category == "door" else cx + obj.depth / 2 + float(rng.uniform(0.6, 2.5))
    if obj.category != "door":
        room.geom("box", (0.05, 6.0, 1.4), (back + 0.05, 0, 1.4), wall)
    side = max(float(rng.uniform(3.2, 4.5)), cfg.start_distance[1] * math.sin(MAX_BEARING) + 0.8)  # robot starts inside
    for sy in (-1, 1):
        room.geom("box", (6.0, 0.05, 1.4), (back - 6.0, sy * side, 1.4), _shade(wall, 0.92))
    if clutter and cfg.clutter_max:
        _clutter(room, rng, int(rng.integers(0, cfg.clutter_max + 1)), obj, x_spot)
    return room


@dataclass(frozen=True)
class _View:
    """The episode's camera and lights."""

    pitch: float  # rad, camera pitch down
    fovy: float  # deg
    ambient: tuple[float, float, float]
    headlight: tuple[float, float, float]
    light_dir: np.ndarray  # (3,)
    light_rgb: np.ndarray  # (3,)

    @classmethod
    def draw(cls, rng: np.random.Generator, cfg: SimConfig) -> _View:
        pitch = math.radians(float(rng.uniform(*cfg.camera_pitch_deg)))
        fovy = float(rng.uniform(52, 62))
        amb = float(rng.uniform(0.2, 0.45))
        head = float(rng.uniform(0.15, 0.4))
        ldir = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
        tint = np.clip(1 + rng.normal(0, 0.06, 3), 0.8, 1.1) * float(rng.uniform(0.35, 0.75))
        return cls(pitch, fovy, (amb,) * 3, (head,) * 3, ldir, tint)


#: The ``sim.bumper`` camera's mount, fixed on the chassis: its height above the floor (m), its
#: downward pitch and its vertical field of view (degrees). From 0.3 m, pitched 30 degrees down
#: with a 70-degree view, it sees the floor from 0.15 m ahead of the bumper to above the horizon:
#: the foot of what the robot approaches stays in view to the experiment spot (0.15-0.35 m away),
#: seen from the side at close range, where the front camera (1.2 m up) has lost it.
BUMPER_HEIGHT, BUMPER_PITCH_DEG, BUMPER_FOVY_DEG = 0.3, 30.0, 70.0


def _second_camera(robot: Robot, cfg: SimConfig) -> str:
    """The second camera of the rig, if any.

    ``sim.bumper``: fixed low on the chassis' front face (:data:`BUMPER_HEIGHT`), nothing about it
    depends on the object. ``sim.fovea``, the oracle kept as a reference: at the front camera's
    place, always turned to the target body's origin (its foot, on the floor), its field of view
    set per frame from the object's true footprint (``episodes._Camera``): no robot has it.
    """
    if cfg.bumper:
        pitch = math.radians(BUMPER_PITCH_DEG)
        return (f'<camera name="bumper" pos="{_f(robot.half_length + 0.005, 0, BUMPER_HEIGHT)}" '
                f'xyaxes="{_f(0, -1, 0, math.sin(pitch), 0, math.cos(pitch))}" fovy="{BUMPER_FOVY_DEG:.4g}"/>\n')
    if cfg.fovea:
        return (f'<camera name="fovea" mode="targetbody" target="target" pos="{_f(robot.half_length - 0.01, 0, cfg.camera_height)}" '
                'fovy="45"/>\n')
    return ""


def _mjcf(obj: Instance, cfg: SimConfig, robot: Robot, timestep: float, v: _View, assets: str, room: list[str],
          body: list[str], cx: float, free: bool, look: Look) -> str:
    """The scene's MJCF text from its drawn parts (no draws here)."""
    size = cfg.image_size
    joint = "<freejoint/>" if free else ""
    chassis_h = 0.49
    # MuJoCo scales znear by the model's extent (~49 with a 14 m floor), which would clip
    # everything within a metre of the camera: pin the extent to 1 so znear is 0.02 m. The
    # camera sits over the chassis' front edge so the chassis stays out of the view.
    return f"""<mujoco model="office">
<compiler angle="radian" balanceinertia="true"/>
<statistic extent="1" center="0 0 1"/>
<option timestep="{timestep}" integrator="implicitfast"/>
<visual><quality shadowsize="0" offsamples="0"/><global offwidth="{max(size, 64)}" offheight="{max(size, 64)}"/>
<headlight ambient="{_f(*v.ambient)}" diffuse="{_f(*v.headlight)}" specular="0.05 0.05 0.05"/><map znear="0.02"/></visual>
{assets}
<worldbody>
<light directional="true" castshadow="false" pos="0 0 4" dir="{_f(*v.light_dir)}" diffuse="{_f(*v.light_rgb)}" specular="0.1 0.1 0.1"/>
<geom name="floor" type="plane" size="14 14 {FLOOR_GRID}" material="floor" contype="{_FLOOR}" conaffinity="{_OBJECT | _CUP}" friction="0.01 0.005 0.0001"/>
{"".join(room)}
<body name="target" pos="{_f(cx, 0, 0)}">{joint}{_inertial(obj)}
{"".join(body)}
</body>
<body name="robot" pos="0 0 0">
<joint name="rx" type="slide" axis="1 0 0"/><joint name="ry" type="slide" axis="0 1 0"/><joint name="rz" type="hinge" axis="0 0 1"/>
<geom name="chassis" type="box" size="{_f(robot.half_length, robot.half_width, chassis_h)}" pos="{_f(0, 0, robot.clearance + chassis_h)}" mass="{robot.mass}" contype="{_ROBOT}" conaffinity="{_OBJECT}" friction="0.2 0.005 0.0001" rgba="{_rgba(look.paint((0.2, 0.2, 0.22)))}"/>
<camera name="front" pos="{_f(robot.half_length - 0.01, 0, cfg.camera_height)}" xyaxes="{_f(0, -1, 0, math.sin(v.pitch), 0, math.cos(v.pitch))}" fovy="{v.fovy:.4g}"/>
{_second_camera(robot, cfg)}</body>
<body name="cup" pos="{_f(*CUP_PARK, CUP_HALF_HEIGHT)}"><freejoint name="cup"/>
<geom name="cup" type="cylinder" size="{_f(CUP_RADIUS, CUP_HALF_HEIGHT)}" mass="0.25" rgba="{_rgba(look.paint((0.95, 0.95, 0.95)))}" contype="{_CUP}" conaffinity="{_FLOOR | _OBJECT}" friction="{SURFACE_FRICTION} 0.005 0.0001"/>
</body>
</worldbody>
<actuator>
<velocity name="vx" joint="rx" kv="4000" forcelimited="true" forcerange="{_f(-robot.push_force, robot.push_force)}"/>
<velocity name="vy" joint="ry" kv="4000" forcelimited="true" forcerange="{_f(-robot.push_force, robot.push_force)}"/>
<position name="yaw" joint="rz" kp="3000" kv="400"/>
</actuator>
</mujoco>"""

