"""Outdoor terrain worlds: a field of 0.1 m ground cells, seeded layouts, and their MJCF.

A world is a terrain-type grid (:mod:`cap_torch.nav.terrain`: the types, their drag and
drivability, and :class:`~cap_torch.nav.terrain.World`) plus the geoms that give the tall types
their height.

The ``grass`` layout (figure 4) lays a band of tall grass with dense clumps across the field
between two bush walls, and a first, thin strip of tall grass soon after the start; in about
half the seeds (``GAP_SHARE``) a gap at one side of the band gives a way round, a long one, as
the goal then sits just behind the band.

The robot learns none of this directly: the drag map and the rigid geoms only shape what the
physics does to it (:mod:`cap_torch.nav.robot`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from cap_torch.errors import CapError
from cap_torch.nav.config import NavConfig, WorldConfig
from cap_torch.nav.robot import robot_mjcf
from cap_torch.nav.terrain import DRIVABLE, TERRAINS, T, World

ROAD_WIDTH = 1.6  # m, mulch road
GAP_SHARE, GAP_WIDTH = 0.5, 2.0  # grass worlds with a way round the band (a long one), and its width, m
TRAIL_WIDTH = 1.2  # m, muddy trail


def _disk(grid: np.ndarray, cx: float, cy: float, r: float, value: int, c: float, where=None) -> None:
    ny, nx = grid.shape
    ys, xs = (np.mgrid[0:ny, 0:nx] + 0.5) * c
    m = (xs - cx) ** 2 + (ys - cy) ** 2 <= r * r
    if where is not None:
        m &= np.isin(grid, where)
    grid[m] = value


def _ellipse(grid, cx, cy, rx, ry, value, c, where=None) -> None:
    ny, nx = grid.shape
    ys, xs = (np.mgrid[0:ny, 0:nx] + 0.5) * c
    m = ((xs - cx) / rx) ** 2 + ((ys - cy) / ry) ** 2 <= 1
    if where is not None:
        m &= np.isin(grid, where)
    grid[m] = value


def _band(grid, line: np.ndarray, width: float, value: int, c: float) -> None:
    """Paint cells within ``width / 2`` of polyline ``line`` (P, 2)."""
    ny, nx = grid.shape
    ys, xs = (np.mgrid[0:ny, 0:nx] + 0.5) * c
    pts = np.stack([xs.ravel(), ys.ravel()], 1)
    d = distance_to_polyline(pts, line).reshape(ny, nx)
    grid[d <= width / 2] = value


def distance_to_polyline(pts: np.ndarray, line: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """(N,) distance from points (N, 2) to a polyline (P, 2) (P >= 1)."""
    line = np.asarray(line, dtype=np.float64)
    if len(line) == 1:
        return np.linalg.norm(pts - line[0], axis=1)
    a, b = line[:-1], line[1:]
    ab = b - a
    L2 = np.maximum((ab**2).sum(1), 1e-12)
    out = np.empty(len(pts))
    for s in range(0, len(pts), chunk):
        p = pts[s : s + chunk, None, :]  # (n, 1, 2)
        t = np.clip(((p - a) * ab).sum(-1) / L2, 0, 1)  # (n, S)
        q = a + t[..., None] * ab
        out[s : s + chunk] = np.sqrt(((p - q) ** 2).sum(-1)).min(1)
    return out


def _base(rng, grid, c, sx, sy) -> None:
    """Short grass with patches of bare ground."""
    for _ in range(int(sx * sy / 40)):
        _ellipse(grid, rng.uniform(0, sx), rng.uniform(0, sy), rng.uniform(0.6, 2.0), rng.uniform(0.6, 2.0),
                 T["bare"], c, where=[T["short_grass"]])


def _scatter(rng, grid, c, n, kinds, keep_clear: list[tuple[float, float, float]], box) -> None:
    """``n`` obstacles of ``kinds`` (rigid) inside ``box`` (x0, y0, x1, y1), away from ``keep_clear``."""
    x0, y0, x1, y1 = box
    placed = 0
    for _ in range(n * 20):
        if placed >= n:
            break
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        if any((x - a) ** 2 + (y - b) ** 2 < r * r for a, b, r in keep_clear):
            continue
        kind = kinds[rng.integers(len(kinds))]
        r = {"tree": rng.uniform(0.15, 0.25), "pile": rng.uniform(0.4, 0.8), "bush": rng.uniform(0.4, 0.9)}[kind]
        _disk(grid, x, y, r, T[kind], c, where=[T["short_grass"], T["bare"]])
        placed += 1


def make_world(cfg: WorldConfig, seed: int) -> World:
    """The world of layout ``cfg.layout`` drawn from ``seed``."""
    # zlib.crc32, not hash(): str hashes change with every interpreter (PYTHONHASHSEED)
    rng = np.random.default_rng([seed, 11, zlib.crc32(cfg.layout.encode()) % 1000])
    c, sx, sy = cfg.cell, cfg.size_x, cfg.size_y
    nx, ny = int(round(sx / c)), int(round(sy / c))
    grid = np.full((ny, nx), T["short_grass"], dtype=np.int8)
    _base(rng, grid, c, sx, sy)
    start = (sx / 2, 2.0, np.pi / 2)
    goal = (sx / 2, sy - 2.0)
    f = _Field(rng, grid, c, sx, sy, start, goal)
    _LAYOUTS[cfg.layout](f)
    world = World(cfg, seed, grid, f.start, f.goal, f.route)
    world.geoms = _geoms(rng, world)
    return world


@dataclass
class _Field:
    """A layout being drawn: the shared generator, the grid it paints, and what it may move."""

    rng: np.random.Generator
    grid: np.ndarray  # (ny, nx) int8, painted in place
    c: float  # cell size, m
    sx: float
    sy: float
    start: tuple[float, float, float]
    goal: tuple[float, float]
    route: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.clear = [(self.start[0], self.start[1], 2.5), (self.goal[0], self.goal[1], 1.5)]  # kept free of obstacles
        self.ys = np.linspace(-1.0, self.sy + 1.0, 200)  # where a road or trail's centreline is sampled

    def scatter(self, n: int, kinds, keep_clear, box) -> None:
        _scatter(self.rng, self.grid, self.c, n, kinds, keep_clear, box)

    def ellipse(self, cx, cy, rx, ry, value, where=None) -> None:
        _ellipse(self.grid, cx, cy, rx, ry, value, self.c, where=where)

    def route_ends(self) -> None:
        """Start and goal at the two ends of the first route (the demonstrations)."""
        self.start = (float(self.route[0][0, 0]), float(self.route[0][0, 1]), np.pi / 2)
        self.goal = (float(self.route[0][-1, 0]), float(self.route[0][-1, 1]))


def _open(f: _Field) -> None:
    f.scatter(int(f.sx * f.sy / 30), ["pile", "bush", "tree"], f.clear, (0, 0, f.sx, f.sy))


def _walled(f: _Field) -> None:
    """``open`` with a row of piles across the whole field: no way to the goal."""
    _open(f)
    ny = f.grid.shape[0]
    f.grid[int(0.5 * ny) : int(0.5 * ny) + 6, :] = T["pile"]


def _grass(f: _Field) -> None:
    rng, grid, c, sx, sy = f.rng, f.grid, f.c, f.sx, f.sy
    y0, y1 = sy * rng.uniform(0.33, 0.38), sy * rng.uniform(0.62, 0.68)
    grid[int(y0 / c) : int(y1 / c), :] = T["tall_grass"]
    for _ in range(rng.integers(2, 4)):  # dense clumps inside the grass
        f.ellipse(rng.uniform(0.15, 0.85) * sx, rng.uniform(y0 + 0.8, y1 - 0.8), rng.uniform(0.7, 1.3),
                  rng.uniform(0.5, 0.9), T["dense_grass"], where=[T["tall_grass"]])
    grid[:, : int(0.6 / c)] = T["bush"]
    grid[:, -int(0.6 / c) :] = T["bush"]
    f.scatter(int(sx * sy / 60), ["pile", "bush", "tree"], f.clear, (1.0, 3.5, sx - 1.0, y0 - 0.5))
    f.scatter(int(sx * sy / 60), ["pile", "bush", "tree"], f.clear, (1.0, y1 + 0.5, sx - 1.0, sy))
    if rng.random() < GAP_SHARE:  # a gap in the grass at one side and the goal just behind the band
        x0 = 0.5 if rng.random() < 0.5 else sx - 0.5 - GAP_WIDTH  # on the 0.5 m vegetation blocks
        # the gap and its approaches are kept clear of obstacles, so the way round is really open
        grid[int((y0 - 1.5) / c) : int((y1 + 1.5) / c), int(x0 / c) : int((x0 + GAP_WIDTH) / c)] = T["short_grass"]
        f.goal = (sx / 2, y1 + 2.5)
        _disk(grid, f.goal[0], f.goal[1], 1.2, T["short_grass"], c)
    # a first strip of tall grass across the way soon after the start (figure 4's rows 1-2: the
    # robot meets grass before the band), wide enough that the way round it is long
    f.ellipse(sx / 2 + rng.uniform(-1.0, 1.0), f.start[1] + rng.uniform(2.6, 3.2), rng.uniform(4.5, 5.5),
              rng.uniform(0.5, 0.7), T["tall_grass"], where=[T["short_grass"], T["bare"]])


def _mulch(f: _Field) -> None:
    rng, sx, sy, ys = f.rng, f.sx, f.sy, f.ys
    side = rng.choice([-1.0, 1.0])
    amp = rng.uniform(3.6, 4.4)
    xs = sx / 2 + side * amp * np.sin(np.pi * np.clip((ys - f.start[1]) / (f.goal[1] - f.start[1]), 0, 1))
    f.route.append(np.stack([xs, ys], 1))
    _band(f.grid, f.route[0], ROAD_WIDTH, T["mulch"], f.c)
    on_road = [(x, y, ROAD_WIDTH / 2 + 0.8) for x, y in f.route[0][::4]]
    f.scatter(int(sx * sy / 45), ["pile", "bush"], f.clear + on_road, (1.0, 3.5, sx - 1.0, sy - 3.5))


def _mulch_demo(f: _Field) -> None:
    rng, sx, sy, ys = f.rng, f.sx, f.sy, f.ys
    x0, x1 = rng.uniform(0.25, 0.4) * sx, rng.uniform(0.6, 0.75) * sx
    xs = x0 + (x1 - x0) * (0.5 - 0.5 * np.cos(np.pi * np.clip(ys / sy, 0, 1)))
    f.route.append(np.stack([xs, ys], 1)[(ys > 1.5) & (ys < sy - 1.5)])
    _band(f.grid, f.route[0], ROAD_WIDTH, T["mulch"], f.c)
    for _ in range(3):
        f.ellipse(rng.uniform(0.1, 0.9) * sx, rng.uniform(0.2, 0.8) * sy, 1.5, 1.0, T["tall_grass"],
                  where=[T["short_grass"], T["bare"]])
    f.route_ends()


def _trail(f: _Field) -> None:
    rng, sx, sy, ys = f.rng, f.sx, f.sy, f.ys
    amp, period = rng.uniform(2.2, 3.0), rng.uniform(10.0, 13.0)
    xs = sx / 2 + amp * np.sin(2 * np.pi * (ys - f.start[1]) / period)
    f.route.append(np.stack([xs, ys], 1))
    for _ in range(int(sx * sy / 80)):
        f.ellipse(rng.uniform(0, sx), rng.uniform(4, sy - 4), rng.uniform(0.6, 1.5), rng.uniform(0.6, 1.5),
                  T["tall_grass"], where=[T["short_grass"], T["bare"]])
    _band(f.grid, f.route[0], TRAIL_WIDTH + 1.2, T["short_grass"], f.c)  # the trail runs through open ground
    _band(f.grid, f.route[0], TRAIL_WIDTH, T["mud"], f.c)
    f.goal = (float(np.interp(f.goal[1], ys, xs)), f.goal[1])


def _trail_demo(f: _Field) -> None:
    for k, x in enumerate((0.3 * f.sx, 0.7 * f.sx)):
        yy = np.linspace(3.0 + 3 * k, 9.0 + 3 * k, 40)
        seg = np.stack([x + 0.8 * np.sin((yy - yy[0]) / 2.0), yy], 1)
        f.route.append(seg)
        _band(f.grid, seg, TRAIL_WIDTH, T["mud"], f.c)
    f.route_ends()


#: ``WorldConfig.layout`` -> the function that draws it onto a field of short grass and bare ground.
_LAYOUTS = {"open": _open, "walled": _walled, "grass": _grass, "mulch": _mulch, "mulch_demo": _mulch_demo,
            "trail": _trail, "trail_demo": _trail_demo}


def check_goal(world: World, goal: tuple[float, float]) -> None:
    """Raise :class:`CapError` if ``goal`` is off the field or inside an obstacle."""
    ij = world.cell_of(np.array(goal))
    if not world.inside(ij):
        raise CapError(f"goal {goal} lies outside the {world.cfg.size_x} x {world.cfg.size_y} m field")
    t = int(world.terrain[ij[1], ij[0]])
    if not DRIVABLE[t]:
        raise CapError(f"goal {goal} lies inside an obstacle ({TERRAINS[t].name}); choose a goal on open ground")


def _geoms(rng, world: World) -> list[tuple]:
    """Boxes for the tall types: one per ``block`` of vegetation, one per pile or tree blob."""
    cfg, g = world.cfg, world.terrain
    c, b = cfg.cell, cfg.block
    k = max(1, int(round(b / c)))
    ny, nx = g.shape
    out = []
    for ty in range(0, ny, k):
        for tx in range(0, nx, k):
            blk = g[ty : ty + k, tx : tx + k]
            t = int(np.bincount(blk.ravel(), minlength=len(TERRAINS)).argmax())
            ter = TERRAINS[t]
            if ter.height <= 0:
                continue
            h = ter.height * rng.uniform(0.85, 1.15)
            rgb = np.clip(np.array(ter.rgb) * rng.uniform(1 - ter.grain * 1.5, 1 + ter.grain * 1.5), 0, 1)
            if t == T["tree"]:
                h, rgb = ter.height, np.array(ter.rgb)
            out.append(("box", t, (tx + blk.shape[1] / 2) * c, (ty + blk.shape[0] / 2) * c,
                        blk.shape[1] * c / 2, blk.shape[0] * c / 2, h, tuple(rgb)))
    return out


def ground_texture(world: World, rng: np.random.Generator | None = None) -> np.ndarray:
    """(ny * t, nx * t, 3) uint8 ground colours, row 0 at y = 0, with per-type grain."""
    rng = rng if rng is not None else np.random.default_rng(world.seed + 7)
    t = world.cfg.texels
    g = np.repeat(np.repeat(world.terrain, t, 0), t, 1)
    rgb = np.array([tt.rgb for tt in TERRAINS], dtype=np.float32)[g]  # (H, W, 3)
    grain = np.array([tt.grain for tt in TERRAINS], dtype=np.float32)[g]
    shade = 1 + grain * rng.standard_normal(g.shape).astype(np.float32)
    tint = 1 + 0.03 * rng.standard_normal(g.shape + (3,)).astype(np.float32)
    return (np.clip(rgb * shade[..., None] * tint, 0, 1) * 255).astype(np.uint8)


def world_mjcf(world: World, cfg: NavConfig) -> str:
    """MJCF of the field and the robot (bodies named ``robot``; camera ``eye``)."""
    w = world.cfg
    sx, sy = w.size_x, w.size_y
    ny, nx = world.shape
    lines = []
    for i, (_kind, t, x, y, hx, hy, h, rgb) in enumerate(world.geoms):
        col = 'contype="1" conaffinity="2"' if TERRAINS[t].rigid else 'contype="0" conaffinity="0"'
        lines.append(f'<geom name="g{i}" type="box" size="{hx:.3f} {hy:.3f} {h / 2:.3f}" pos="{x:.3f} {y:.3f} {h / 2:.3f}" '
                     f'rgba="{rgb[0]:.3f} {rgb[1]:.3f} {rgb[2]:.3f} 1" {col}/>')
    geoms = "\n    ".join(lines)
    return f"""<mujoco model="nav_field">
  <compiler angle="radian"/>
  <option timestep="{cfg.physics_dt}" gravity="0 0 -9.81" integrator="implicitfast"/>
  <statistic extent="1" center="0 0 0"/>
  <visual>
    <map znear="0.05" zfar="30"/>
    <quality offsamples="0"/>
    <global offwidth="{max(cfg.camera.width, 64)}" offheight="{max(cfg.camera.height, 64)}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <rgba haze="0.6 0.7 0.8 1"/>
  </visual>
  <asset>
    <texture name="ground" type="2d" builtin="flat" width="{nx * w.texels}" height="{ny * w.texels}" rgb1="0.5 0.5 0.5"/>
    <material name="ground" texture="ground" texrepeat="1 1" texuniform="false" specular="0" shininess="0"/>
  </asset>
  <worldbody>
    <light directional="true" pos="0 0 10" dir="0.3 0.2 -1" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="ground" type="plane" size="{sx / 2} {sy / 2} 2" pos="{sx / 2} {sy / 2} 0" material="ground" contype="0" conaffinity="0"/>
    {geoms}
    {robot_mjcf(world.start, cfg)}
  </worldbody>
</mujoco>"""


def mujoco_model(world: World, cfg: NavConfig):
    """Compiled MjModel with the ground texture written in."""
    from cap_torch.sim.gl import import_mujoco

    mj = import_mujoco()
    model = mj.MjModel.from_xml_string(world_mjcf(world, cfg))
    tex = mj.mj_name2id(model, mj.mjtObj.mjOBJ_TEXTURE, "ground")
    img = ground_texture(world)
    h, w = model.tex_height[tex], model.tex_width[tex]
    adr = model.tex_adr[tex]
    # MuJoCo lays a plane's texture with its first row at the +y edge
    model.tex_data[adr : adr + h * w * 3] = img[::-1].reshape(-1)
    return model
