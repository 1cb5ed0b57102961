"""What a recording says about itself: its counts, and the dataset card (``README.md``) made of them.

:class:`Counts` adds up episode by episode and chunk by chunk (shards too); ``meta/info.json``
keeps them, and :func:`dataset_card` turns them into the card's tables.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cap_torch import schema
from cap_torch.sim.config import SimConfig
from cap_torch.sim.objects import PROPERTY_FEATURES
from cap_torch.sim.parts import Shard


@dataclass
class Counts:
    """Counts behind the dataset card; chunks add up."""

    episodes: int = 0
    frames: int = 0
    labelled_frames: int = 0
    category_labelled_frames: int = 0
    strong_episodes: int = 0
    episodes_per_category: dict[str, int] = field(default_factory=dict)
    labelled_per_category: dict[str, int] = field(default_factory=dict)
    measured: dict[str, int] = field(default_factory=dict)  # frames with an outcome, per affordance
    positive: dict[str, int] = field(default_factory=dict)  # of those, outcome 1
    wrong: dict[str, int] = field(default_factory=dict)  # of those, outcome != A(Y)
    true_positive_episodes: dict[str, dict[str, int]] = field(default_factory=dict)  # [category][aff]
    timing: dict[str, float] = field(default_factory=dict)  # seconds per stage
    # [quantity][category]: [episodes measured, of those censored, sum, sum of squares of the rest]
    continuous: dict[str, dict[str, list[float]]] = field(default_factory=dict)

    def add_episode(self, ep) -> None:
        cat = ep.instance.category
        self.episodes += 1
        self.frames += len(ep.frames)
        self.strong_episodes += int(ep.strong)
        self.episodes_per_category[cat] = self.episodes_per_category.get(cat, 0) + 1
        mask = np.stack([f[schema.AFFORDANCE_MASK] for f in ep.frames])  # (F, K)
        values = np.stack([f[schema.AFFORDANCE] for f in ep.frames])  # (F, K)
        labelled = int(mask.any(1).sum())
        self.labelled_frames += labelled
        self.labelled_per_category[cat] = self.labelled_per_category.get(cat, 0) + labelled
        self.category_labelled_frames += sum(int(f[schema.CATEGORY][0] >= 0) for f in ep.frames)
        tp = self.true_positive_episodes.setdefault(cat, {})
        for k, a in enumerate(schema.AFFORDANCES):
            m = mask[:, k]
            self.measured[a] = self.measured.get(a, 0) + int(m.sum())
            self.positive[a] = self.positive.get(a, 0) + int((values[m, k] == 1).sum())
            self.wrong[a] = self.wrong.get(a, 0) + int((values[m, k] != ep.truth[k]).sum())
            tp[a] = tp.get(a, 0) + int(ep.truth[k])
        for m in getattr(ep, "measurements", []):
            row = self.continuous.setdefault(m.name, {}).setdefault(cat, [0, 0, 0.0, 0.0])
            row[0] += 1
            row[1] += int(m.censored)
            if not m.censored:
                row[2] += m.value
                row[3] += m.value * m.value

    def merge(self, other: Counts) -> None:
        for name in ("episodes", "frames", "labelled_frames", "category_labelled_frames", "strong_episodes"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        for name in ("episodes_per_category", "labelled_per_category", "measured", "positive", "wrong", "timing"):
            mine = getattr(self, name)
            for k, v in getattr(other, name).items():
                mine[k] = mine.get(k, 0) + v
        for q, per in other.continuous.items():
            mine = self.continuous.setdefault(q, {})
            for c, row in per.items():
                mine[c] = [a + b for a, b in zip(mine.get(c, [0, 0, 0.0, 0.0]), row)]
        for c, d in other.true_positive_episodes.items():
            mine = self.true_positive_episodes.setdefault(c, {})
            for a, v in d.items():
                mine[a] = mine.get(a, 0) + v

    @property
    def noise_rate(self) -> float:
        """Share of recorded outcomes that differ from the true affordance."""
        n = sum(self.measured.values())
        return sum(self.wrong.values()) / n if n else 0.0

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_json(cls, d: dict) -> Counts:
        return cls(**d)


def summary_lines(counts: Counts) -> list[str]:
    """Counts per category and affordance, label noise and category-label share, as text rows."""
    lines = [
        f"episodes {counts.episodes}, frames {counts.frames}, labelled frames {counts.labelled_frames} "
        f"({counts.labelled_frames / max(counts.frames, 1):.1%})",
        f"category labels on {counts.category_labelled_frames} frames "
        f"({counts.category_labelled_frames / max(counts.labelled_frames, 1):.1%} of labelled frames; "
        f"{counts.strong_episodes}/{counts.episodes} episodes strongly labelled)",
        f"label noise (outcome != true affordance): {counts.noise_rate:.2%}",
        "",
        "| category | episodes | labelled frames | " + " | ".join(f"P({a}=1)" for a in schema.AFFORDANCES) + " |",
        "|---" * (3 + len(schema.AFFORDANCES)) + "|",
    ]
    for c in schema.CATEGORIES:
        n = counts.episodes_per_category.get(c, 0)
        if not n:
            continue
        tp = counts.true_positive_episodes.get(c, {})
        probs = " | ".join(f"{tp.get(a, 0) / n:.3f}" for a in schema.AFFORDANCES)
        lines.append(f"| {c} | {n} | {counts.labelled_per_category.get(c, 0)} | {probs} |")
    lines += ["", "| affordance | frames with outcome | outcome = 1 | outcome != truth |", "|---|---|---|---|"]
    for a in schema.AFFORDANCES:
        m = counts.measured.get(a, 0)
        lines.append(
            f"| {a} | {m} | {counts.positive.get(a, 0) / max(m, 1):.1%} | {counts.wrong.get(a, 0) / max(m, 1):.2%} |"
        )
    return lines


def continuous_lines(counts: Counts) -> list[str]:
    """The continuous affordances' features and their per-category figures (per episode)."""
    units = dict(zip(schema.CONTINUOUS, schema.CONTINUOUS_UNITS))
    lines = [
        "## Continuous affordances",
        "",
        f"`{schema.CONTINUOUS_VALUE}` holds, in the order {', '.join(schema.CONTINUOUS)} "
        f"({', '.join(schema.CONTINUOUS_UNITS)}), the probes' measurements on the frames their outcome reaches "
        f"(the rule of `affordance_mask`), 0 elsewhere; `{schema.CONTINUOUS_MASK}` says which are measured and "
        f"`{schema.CONTINUOUS_CENSORED}` which are only a lower bound (right-censored: the true value is above it).",
        "",
        "- `push_force`: the median, over the physics steps the chassis touches the object during the forward drive, "
        "of the horizontal contact force along the heading; censored at the drive's force limit when the object did not "
        "move while the robot stalled against it; unmeasured when the robot did not touch it (driven over, missed) or slid past.",
        "- `rest_height`: where the cup's bottom came to rest after the arm let it go (the floor, about 0, when it fell "
        "off); censored at the top of the arm's height band when the surface is above the arm's reach.",
        "",
        "| quantity | category | episodes measured | censored | mean (uncensored) | std (uncensored) |",
        "|---|---|---|---|---|---|",
    ]
    for q in schema.CONTINUOUS:
        for c in schema.CATEGORIES:
            row = counts.continuous.get(q, {}).get(c)
            if not row:
                continue
            n, cens, s1, s2 = row
            k = n - cens
            mean = f"{s1 / k:.3g}" if k else "-"
            std = f"{max(s2 / k - (s1 / k) ** 2, 0.0) ** 0.5:.3g}" if k else "-"
            lines.append(f"| {q} ({units[q]}) | {c} | {n} | {cens} | {mean} | {std} |")
    return lines


def dataset_card(name: str, cfg: SimConfig, seed: int, counts: Counts, shard: Shard | None = None) -> str:
    feats = ", ".join(f"`gt.{k}`" for k in PROPERTY_FEATURES)
    part = []
    if shard is not None:
        r = shard.episodes(cfg.episodes)
        part = [
            f"This is part {shard} of the recipe: episodes {r.start}..{r.stop - 1} of {cfg.episodes}. "
            "`python -m cap_torch.sim merge OUT SHARD...` joins the parts into the recipe's dataset.",
            "",
        ]
    command = f"--seed {seed}" + ("" if shard is None else f" --shard {shard}")
    look = []
    if cfg.appearance != "default":
        command += f" --appearance={cfg.appearance}"
        look = [
            f"Appearance condition `{cfg.appearance}`: the same world as the default recipe for this seed (objects, "
            "poses, labels, physics), seen in faded, cooler colours on a pale floor under a dim, cold, low light.",
            "",
        ]
    if cfg.bumper:
        command += " --bumper=true"
    if cfg.fovea:
        command += " --fovea=true"
    look += [
        f"Cameras ({cfg.image_size}x{cfg.image_size} RGB, {cfg.fps} Hz, Gaussian pixel noise of {cfg.camera_noise_std:g}/255):",
        *(f"- `{key}`: {schema.CAMERA_MOUNTS[key]}" for key in schema.CAMERAS if key in (schema.IMAGE, cfg.second_camera)),
        "",
    ]
    return "\n".join(
        [
            f"# cap_torch/{name}",
            "",
            "Office-robot affordance experiments recorded by `cap_torch.sim` (MuJoCo physics).",
            f"Recorded with `python -m cap_torch.sim record {command}`; image size {cfg.image_size}, {cfg.fps} Hz.",
            "",
            *part,
            *look,
            f"Affordances (index order of `affordance`, `affordance_mask`, `gt.affordance`): {', '.join(schema.AFFORDANCES)}.",
            f"Categories (index order of `category`, `gt.category`): {', '.join(schema.CATEGORIES)}.",
            f"`affordance` holds experiment outcomes, {schema.UNKNOWN_AFFORDANCE} where not measured; "
            f"`category` is {schema.UNKNOWN_CATEGORY} where not given. `gt.*` features are the simulator's truth "
            f"(evaluation only): `gt.affordance`, `gt.category`, `gt.object_id`, {feats}.",
            "`observation.state` is (x, y, theta, forward speed, lateral speed, yaw rate); `action` is (linear, angular) velocity.",
            "",
            "## Contents",
            "",
            *summary_lines(counts),
            "",
            *continuous_lines(counts),
            "",
            *validator_notes(cfg, counts),
            "",
        ]
    )


def validator_notes(cfg: SimConfig, counts: Counts) -> list[str]:
    """What a dataset-quality validator for policy learning will warn about, and why it is expected."""
    per_episode = counts.frames / max(counts.episodes, 1)
    return [
        "## What dataset-quality validators will warn about",
        "",
        "The episodes are scripted experiments for learning affordances and categories from images, not "
        "demonstrations for imitation; these warnings are expected:",
        "",
        f"- constant actions: `action` is the scripted velocity command (straight drives at {cfg.speed} m/s, "
        f"point turns at {cfg.turn_rate} rad/s, standing still), so most frames repeat the previous frame's action;",
        f"- short episodes: {per_episode:.0f} frames per episode on average at {cfg.fps} Hz, shorter than the "
        "action chunks of some policies (ACT's default chunk_size is 100);",
        "- near-duplicate episodes: episodes of one category follow the same script and differ in the object "
        "instance, start pose, camera pitch and pixel noise; split by object (`cap_torch.data.split_by_object`), "
        "never by frame or episode;",
        "- extreme values of `observation.state[4]`, the lateral speed: the wheeled base does not move sideways, so "
        "it is 0 on most frames and the standard deviation is tiny; the few frames where a push or a contact "
        "makes the base slide lie more than 10 standard deviations out (a real reading, not a glitch);",
        "- abnormally short episodes: an episode's length is its approach (the robot starts "
        f"{cfg.start_distance[0]:g}-{cfg.start_distance[1]:g} m from the experiment spot) plus its experiments, so an approach "
        "from a near start, or an object whose probes end early, makes an "
        "episode about three standard deviations shorter than the mean; nothing is missing from it.",
    ]
