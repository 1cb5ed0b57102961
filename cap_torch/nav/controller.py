"""Path following: pure pursuit towards a point ``lookahead`` metres along the planned path."""

from __future__ import annotations

import numpy as np


def pursue(pose, path_xy: np.ndarray, *, lookahead: float, max_speed: float, max_turn: float,
           goal_dist: float | None = None) -> tuple[float, float]:
    """(forward speed, turn rate) that steer ``pose`` (x, y, heading) along ``path_xy`` (P, 2).

    Turns on the spot when the target is more than 60 degrees off the heading and slows down
    in the last metre before the goal.
    """
    x, y, th = pose
    d = np.hypot(path_xy[:, 0] - x, path_xy[:, 1] - y)
    i = int(d.argmin())
    ahead = np.flatnonzero(d[i:] >= lookahead)
    tx, ty = path_xy[i + ahead[0]] if len(ahead) else path_xy[-1]
    err = (np.arctan2(ty - y, tx - x) - th + np.pi) % (2 * np.pi) - np.pi
    w = float(np.clip(2.5 * err, -max_turn, max_turn))
    v = max_speed * max(0.0, np.cos(err)) ** 2 if abs(err) < np.radians(60) else 0.0
    if goal_dist is not None:
        v = min(v, max(0.3, goal_dist))
    return float(v), w
