"""A part of a recipe's episodes (``record --shard I/N``): which episodes it holds, how it is
written on the command line and in ``meta/info.json``. :mod:`cap_torch.sim.merge` joins the parts."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from cap_torch.errors import CapError


@dataclass(frozen=True)
class Shard:
    """Part ``index`` of ``count`` near-equal, contiguous parts of a recipe's episodes."""

    index: int
    """Which part, counted from 1."""

    count: int
    """How many parts the recipe is split into (at most its number of episodes)."""

    def __post_init__(self) -> None:
        for v in (self.index, self.count):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise CapError(f"--shard={self.index}/{self.count} must be two whole numbers, e.g. 1/2")
        if self.count < 1:
            raise CapError(f"--shard={self}: the number of parts must be at least 1")
        if not 1 <= self.index <= self.count:
            raise CapError(f"--shard={self}: the part must lie in 1..{self.count} (parts are counted from 1)")

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"

    @classmethod
    def parse(cls, text: str) -> Shard:
        """``"I/N"`` as a :class:`Shard`."""
        m = re.fullmatch(r"\s*(\d{1,9})\s*/\s*(\d{1,9})\s*", str(text))
        if m is None:
            raise CapError(f"--shard={text!r} must be PART/PARTS, e.g. --shard 1/2 for the first of two parts")
        return cls(int(m[1]), int(m[2]))

    def episodes(self, total: int) -> range:
        """The episode indices of this part of a recipe of ``total`` episodes."""
        if self.count > total:
            raise CapError(
                f"--shard={self} splits {total} episode(s) into {self.count} parts; "
                f"use at most {total} parts, or record more --episodes"
            )
        return range((self.index - 1) * total // self.count, self.index * total // self.count)

    def to_json(self, total: int) -> dict:
        r = self.episodes(total)
        return {"index": self.index, "count": self.count, "episodes": [r.start, r.stop]}
