"""Terrain types and the terrain grid of a field, shared by the worlds and the robot.

A field is a terrain-type grid (``terrain[iy, ix]``; cell ``(ix, iy)`` covers
``[ix c, (ix+1) c) x [iy c, (iy+1) c)``). Types differ in appearance (ground texture and geom
colour), height and drivability:

* flat, drivable: short grass, bare ground, mulch road and muddy trail (the last two preferred);
* tall but drivable: tall grass, visual-only geoms the robot pushes through against a drag;
* tall and not drivable: dense tall grass (visual only, drag beyond the motors' force) and
  bushes, trees and piles (rigid geoms that stop the robot at the bumper).

:mod:`cap_torch.nav.world` lays the seeded layouts out on such a grid; :mod:`cap_torch.nav.robot`
feels the drag of the cells under it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cap_torch.nav.config import WorldConfig


@dataclass(frozen=True)
class Terrain:
    """One terrain type."""

    name: str
    rgb: tuple[float, float, float]  # mean colour
    grain: float  # texture contrast (std of per-texel brightness)
    height: float  # height of its geoms, m (0: flat ground)
    drag: float  # resistance to driving through, N (0 for flat ground and rigid types)
    rigid: bool  # stops the robot at the bumper
    drivable: bool  # truth, for evaluation only
    preferred: bool  # truth, for evaluation only


TERRAINS = (
    Terrain("short_grass", (0.33, 0.50, 0.20), 0.14, 0.0, 0.0, False, True, False),
    Terrain("bare", (0.60, 0.50, 0.38), 0.07, 0.0, 0.0, False, True, False),
    Terrain("mulch", (0.55, 0.28, 0.13), 0.22, 0.0, 0.0, False, True, True),
    Terrain("mud", (0.30, 0.22, 0.16), 0.05, 0.0, 10.0, False, True, True),
    Terrain("tall_grass", (0.62, 0.66, 0.30), 0.22, 0.8, 110.0, False, True, False),
    Terrain("dense_grass", (0.30, 0.40, 0.13), 0.12, 0.95, 900.0, False, False, False),
    Terrain("bush", (0.13, 0.30, 0.11), 0.15, 1.1, 0.0, True, False, False),
    Terrain("tree", (0.36, 0.25, 0.15), 0.10, 3.0, 0.0, True, False, False),
    Terrain("pile", (0.47, 0.42, 0.37), 0.20, 0.7, 0.0, True, False, False),
)
T = {t.name: i for i, t in enumerate(TERRAINS)}
DRAG = np.array([t.drag for t in TERRAINS], dtype=np.float64)
DRIVABLE = np.array([t.drivable for t in TERRAINS])
PREFERRED = np.array([t.preferred for t in TERRAINS])
TALL = np.array([t.height > 0 for t in TERRAINS])


@dataclass
class World:
    """A seeded field: terrain grid, start, goal and the centreline of its road or trail."""

    cfg: WorldConfig
    seed: int
    terrain: np.ndarray  # (ny, nx) int8 terrain index
    start: tuple[float, float, float]  # x, y, heading
    goal: tuple[float, float]
    route: list[np.ndarray] = field(default_factory=list)  # (P, 2) centrelines a demonstration drives
    geoms: list[tuple] = field(default_factory=list)  # (kind, type index, x, y, sx, sy, h, rgb)

    @property
    def shape(self) -> tuple[int, int]:
        return self.terrain.shape

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metres -> (..., 2) int (ix, iy), unclipped."""
        return np.floor(np.asarray(xy) / self.cfg.cell).astype(np.int64)

    def inside(self, ij: np.ndarray) -> np.ndarray:
        ny, nx = self.shape
        return (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)

    def type_at(self, xy) -> np.ndarray:
        """Terrain index at points (..., 2); off the field counts as a pile (a wall)."""
        ij = self.cell_of(xy)
        ok = self.inside(ij)
        ny, nx = self.shape
        t = self.terrain[np.clip(ij[..., 1], 0, ny - 1), np.clip(ij[..., 0], 0, nx - 1)]
        return np.where(ok, t, T["pile"])
