"""Appearance conditions of the office world (``SimConfig.appearance``): how the same scene is
painted and lit, never what is in it.

Under "winter" every colour is faded and cooled, the floor is pale like trodden snow, and the light
is dimmer, bluer and comes from a low sun. The scene applies these transforms after every draw
from the episode's generator, so a seed gives the same objects, poses, labels and physics under
every appearance; "default" is the identity, so the default world's MJCF is what it always was.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


def same(c):
    return c


def _faded(c) -> tuple[float, float, float]:
    """A winter colour: two thirds of its saturation gone, then a fifth of the way to a cold pale blue."""
    c = np.asarray(c, float)
    grey = float(c @ _LUMA)
    return tuple(float(x) for x in np.clip(0.8 * (grey + _KEEP_SATURATION * (c - grey)) + 0.2 * _COLD, 0, 1))


def _snow(c) -> tuple[float, float, float]:
    """A winter floor: most of the way to the bluish white of trodden snow, its own shade kept a little."""
    c = np.asarray(_faded(c))
    return tuple(float(x) for x in np.clip(0.3 * c + 0.7 * _SNOW, 0, 1))


_LUMA = np.array([0.299, 0.587, 0.114])  # Rec. 601 luma weights
_KEEP_SATURATION = 0.35
_COLD = np.array([0.85, 0.9, 1.0])
_SNOW = np.array([0.9, 0.93, 0.97])


@dataclass(frozen=True)
class Look:
    """How an appearance condition paints colours (objects and room, the floor) and sets the lights."""

    paint: object  # colour (3,) -> colour (3,)
    floor: object  # the floor's colour (3,) -> colour (3,)
    winter: bool

    @classmethod
    def of(cls, appearance: str) -> Look:
        if appearance == "winter":
            return cls(_faded, _snow, True)
        return cls(same, same, False)

    def light(self, v):
        """The episode's drawn camera and lights ``v`` (the scene's ``_View``) under this condition:
        winter light is a low, cold, dim sun."""
        if not self.winter:
            return v
        cold = np.array([0.75, 0.85, 1.05])
        ldir = np.array([v.light_dir[0] + 1.2, v.light_dir[1], -0.45])  # from behind the robot, 20-25 deg up
        return dataclasses.replace(
            v, ambient=tuple(float(a) * 0.7 * c for a, c in zip(v.ambient, cold)),
            headlight=tuple(float(h) * 0.6 * c for h, c in zip(v.headlight, cold)), light_dir=ldir, light_rgb=v.light_rgb * 0.85 * cold,
        )
