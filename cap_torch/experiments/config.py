"""Settings of ``python -m cap_torch.experiments``: the ``[experiments]`` table of a preset.

One sub-table per protocol (``[experiments.large]``, ``[experiments.small]``, ...) plus the
settings of the two pipelines it runs (``[experiments.classic]`` is a
:class:`~cap_torch.classic.config.ClassicConfig`, ``[experiments.model]`` /
``[experiments.fit]`` are the learned models' :class:`~cap_torch.models.config.ModelConfig` /
:class:`~cap_torch.models.config.TrainConfig`). ``--quick`` shrinks every protocol with
:meth:`ExperimentsConfig.quickened` before the command-line overrides apply.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from cap_torch import schema
from cap_torch.classic.config import ALGORITHMS, ClassicConfig
from cap_torch.config import check_count, check_positive, check_range
from cap_torch.errors import ConfigError
from cap_torch.executors import check_executor
from cap_torch.experiments import registry
from cap_torch.models.config import ModelConfig, TrainConfig

PROTOCOLS: tuple[str, ...] = ("large", "small", "new_affordance", "unbalanced", "utility")

#: The learned models: DP one network per affordance, DP with a shared encoder, CA-chain, CA-full.
LEARNED: tuple[str, ...] = ("dp_separate", "dp_shared", "ca_chain", "ca_full")

#: Learners of the new-affordance protocol (section 6.6) and where each one comes from.
NEW_AFFORDANCE_LEARNERS: tuple[str, ...] = ("ca_chain", "ca_full", "dp", "probe")

#: Keys of ``[experiments.classic]`` and ``[experiments.model]`` that every run sets itself, and
#: what it sets them from: a value other than the default would be ignored, so it is refused.
SET_PER_RUN: dict[str, str] = {
    "classic.algorithms": "experiments.algorithms",
    "classic.affordances": "experiments.base_affordances and experiments.new_affordance.affordances",
    "classic.test_fraction": "experiments.test_fraction",
    "classic.split_seed": "experiments.seeds",
    "model.learner": "experiments.learned",
    "model.dp_mode": "experiments.learned (dp_separate, dp_shared)",
    "model.affordances": "experiments.base_affordances and experiments.new_affordance.affordances",
    "model.image_size": "the dataset's frames",
}
_DEFAULTS = {"classic": ClassicConfig(), "model": ModelConfig()}


def _need(ok: bool, msg: str) -> None:
    if not ok:
        raise ConfigError(msg)


def _check_names(key: str, names, allowed) -> None:
    bad = [n for n in names if n not in allowed]
    _need(not bad and len(names) > 0 and len(set(names)) == len(names),
          f"experiments.{key}={list(names)} must be distinct names from {list(allowed)}")


def _check_draw(table: str, per_category: int, label_fraction: float) -> None:
    """The training-set draw shared by the large, small and unbalanced protocols."""
    check_count(f"experiments.{table}", "per_category", per_category, low=2)
    check_range(f"experiments.{table}", "label_fraction", label_fraction, 0, 1)


@dataclass
class LargeConfig:
    """Section 6.3: a large training set with every base affordance measured."""

    per_category: int = 200
    """Training frames drawn per true category (balanced, from the training objects)."""
    label_fraction: float = 0.5
    """Fraction of the training frames, per category, that keep their category label."""

    def __post_init__(self) -> None:
        _check_draw("large", self.per_category, self.label_fraction)


@dataclass
class SmallConfig:
    """Section 6.4: a small training set, one affordance outcome per frame."""

    per_category: int = 60
    """Training frames drawn per true category."""
    label_fraction: float = 0.5
    """Fraction of the training frames, per category, that keep their category label."""

    def __post_init__(self) -> None:
        _check_draw("small", self.per_category, self.label_fraction)


@dataclass
class NewAffordanceConfig:
    """Section 6.6: new affordances learned on a categorization frozen after the large protocol."""

    affordances: tuple[str, ...] = schema.NEW_AFFORDANCES
    """The affordances learned as new ones (never seen while the categorization is learned)."""
    sizes: tuple[int, ...] = (10, 20, 30, 50, 100, 200, 400)
    """Training-set sizes (frames with that affordance measured)."""
    draws: int = 10
    """Training sets drawn per size; the report gives mean and standard deviation over them."""
    learned_dp_draws: int = 3
    """Draws for the learned DP trained from scratch (a CNN per draw; the other learners use
    ``draws``). The report states the number used."""
    learned_dp_steps: int = 100
    """Optimizer steps of each learned DP trained from scratch on a new affordance (0: ``fit.steps``)."""
    eps: float = 0.05
    """Clamp of the chain probabilities P(A|C) into [eps, 1 - eps] (eq. 68); also the libraries'
    threshold for fitting a per-category classifier (section 6.6.4)."""
    l2: float = 1.0
    """L2 penalty of the linear probe. CA-full uses the libraries' own penalties (the classic
    config's ``l2`` for a classic base, the learned library's default for a learned one)."""
    learners: tuple[str, ...] = NEW_AFFORDANCE_LEARNERS
    """Which new-affordance learners run: ca_chain (eq. 67), ca_full (the libraries' two-step
    method, section 6.6.4), dp (trained from scratch), probe (logistic regression on the
    frozen DP encoder; learned pipeline only)."""

    def __post_init__(self) -> None:
        _check_names("new_affordance.affordances", self.affordances, schema.AFFORDANCES)
        _need(len(self.sizes) > 0 and all(s >= 2 for s in self.sizes) and list(self.sizes) == sorted(set(self.sizes)),
              f"experiments.new_affordance.sizes={list(self.sizes)} must be increasing sizes >= 2")
        section = "experiments.new_affordance"
        check_count(section, "draws", self.draws)
        check_count(section, "learned_dp_draws", self.learned_dp_draws, low=0)
        check_count(section, "learned_dp_steps", self.learned_dp_steps, low=0)
        check_range(section, "eps", self.eps, 0, 0.5, open_low=True, open_high=True)
        check_positive(section, "l2", self.l2, allow_zero=True)
        _check_names("new_affordance.learners", self.learners, NEW_AFFORDANCE_LEARNERS)


@dataclass
class UnbalancedConfig:
    """Section 6.7: one affordance is rarely measured."""

    rare: str = "supportive"
    """The rare affordance (one of the base affordances)."""
    rare_labels: int = 20
    """Training frames that keep an outcome of the rare affordance (the others keep all)."""
    per_category: int = 200
    """Training frames drawn per true category."""
    label_fraction: float = 0.5
    """Fraction of the training frames, per category, that keep their category label."""

    def __post_init__(self) -> None:
        _need(self.rare in schema.BASE_AFFORDANCES,
              f"experiments.unbalanced.rare={self.rare!r} must be one of {list(schema.BASE_AFFORDANCES)}")
        check_count("experiments.unbalanced", "rare_labels", self.rare_labels)
        _check_draw("unbalanced", self.per_category, self.label_fraction)


@dataclass
class UtilityConfig:
    """Section 7.1.4: category utility of every learned categorization."""

    source: str = "small"
    """Protocol whose learned categorizations are measured (section 7.1.4 measures those of section 6.4)."""
    new_per_category: int = 200
    """Frames per category of the large set on which P(A|C) of the new affordances is estimated
    and the new-set utility measured."""

    def __post_init__(self) -> None:
        _need(self.source in ("large", "small"),
              f"experiments.utility.source={self.source!r} must be 'large' or 'small'")
        check_count("experiments.utility", "new_per_category", self.new_per_category)


@dataclass
class ExperimentsConfig:
    """``python -m cap_torch.experiments run``: the chapter VI-VII protocols and the report."""

    dataset: Path = Path("datasets/default")
    """Recorded LeRobot dataset the protocols draw from."""
    record_episodes: int = 0
    """If the dataset is missing, record it with this many episodes first (0: refuse)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """One repetition per seed: object split, protocol draws and learner initialisation."""
    test_fraction: float = 0.3
    """Fraction of object instances held out for testing (split by object, per category)."""
    max_test_frames: int = 0
    """Evaluate on at most this many test frames, balanced over categories (0: all)."""
    pipelines: tuple[str, ...] = ("classic", "learned")
    """Which pipelines run: the classic algorithms of table 4 and/or the learned models (or one
    added to ``cap_torch.experiments.registry.PIPELINES``)."""
    algorithms: tuple[str, ...] = ALGORITHMS
    """Classic algorithms run in every protocol."""
    learned: tuple[str, ...] = LEARNED
    """Learned models run in every protocol."""
    base_affordances: tuple[str, ...] = schema.BASE_AFFORDANCES
    """Affordances of the large, small and unbalanced protocols."""
    new_affordance_base: str = "F3"
    """Classic categorization frozen for new affordances (section 6.6.2 freezes F3's); the learned
    pipeline freezes its CA-full model."""
    large: LargeConfig = field(default_factory=LargeConfig)
    """Section 6.3."""
    small: SmallConfig = field(default_factory=SmallConfig)
    """Section 6.4."""
    new_affordance: NewAffordanceConfig = field(default_factory=NewAffordanceConfig)
    """Section 6.6."""
    unbalanced: UnbalancedConfig = field(default_factory=UnbalancedConfig)
    """Section 6.7."""
    utility: UtilityConfig = field(default_factory=UtilityConfig)
    """Section 7.1.4."""
    classic: ClassicConfig = field(default_factory=ClassicConfig)
    """The classic pipeline's settings (not ``algorithms``, ``affordances``, ``test_fraction`` or
    ``split_seed``: each run sets those, :data:`SET_PER_RUN`)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """The learned models' architecture (not ``learner``, ``dp_mode``, ``affordances`` or
    ``image_size``: each run sets those from the learner and the dataset, :data:`SET_PER_RUN`;
    nor ``second_view``, which every fit derives from the frames)."""
    fit: TrainConfig = field(default_factory=TrainConfig)
    """The learned models' training loop."""
    progress: bool = True
    """Show tqdm progress bars."""
    jobs: int = 1
    """Worker processes that compute the units, one seed and one pipeline per job
    (:mod:`cap_torch.experiments.parallel`); 1 computes them in this process. The report is the same."""
    executor: str = "local"
    """Where the jobs run (:mod:`cap_torch.executors`): ``local`` spawned processes, or ``dask``: the
    cluster of ``DASK_SCHEDULER_ADDRESS`` (``jobs`` is then ignored), else a local Dask cluster of
    ``jobs`` workers. The cache and the report are the same."""

    def __post_init__(self) -> None:
        _need(len(self.seeds) >= 1 and len(set(self.seeds)) == len(self.seeds),
              f"experiments.seeds={list(self.seeds)} must be distinct integers, at least one")
        check_range("experiments", "test_fraction", self.test_fraction, 0, 1, open_low=True, open_high=True)
        check_count("experiments", "max_test_frames", self.max_test_frames, low=0)
        check_count("experiments", "record_episodes", self.record_episodes, low=0)
        check_count("experiments", "jobs", self.jobs, 1, 64, "(worker processes)")
        check_executor("experiments", self.executor)
        _check_names("pipelines", self.pipelines, registry.known())
        if "classic" in self.pipelines:
            _check_names("algorithms", self.algorithms, ALGORITHMS)
        if "learned" in self.pipelines:
            _check_names("learned", self.learned, LEARNED)
        _check_names("base_affordances", self.base_affordances, schema.AFFORDANCES)
        _need(self.new_affordance_base in ALGORITHMS and self.new_affordance_base != "DP",
              f"experiments.new_affordance_base={self.new_affordance_base!r} must be a CA algorithm "
              f"({', '.join(a for a in ALGORITHMS if a != 'DP')})")
        for key, source in SET_PER_RUN.items():
            table, name = key.split(".")
            value = getattr(getattr(self, table), name)
            _need(value == getattr(_DEFAULTS[table], name),
                  f"experiments.{key}={value!r} is not read: every run sets it from {source}; remove the key")
        overlap = set(self.base_affordances) & set(self.new_affordance.affordances)
        _need(not overlap, f"affordances {sorted(overlap)} are both base and new; a new affordance "
              "must be unseen while the categorization is learned")

    def quickened(self) -> ExperimentsConfig:
        """Every protocol at CI scale: one seed, tiny sets, few iterations, two draws."""
        return replace(
            self,
            seeds=self.seeds[:1],
            max_test_frames=min(self.max_test_frames or 140, 140),
            large=replace(self.large, per_category=min(self.large.per_category, 12)),
            small=replace(self.small, per_category=min(self.small.per_category, 6)),
            new_affordance=replace(
                self.new_affordance,
                sizes=tuple(s for s in self.new_affordance.sizes if s <= 20) or self.new_affordance.sizes[:1],
                draws=min(self.new_affordance.draws, 2),
                learned_dp_draws=min(self.new_affordance.learned_dp_draws, 1),
                learned_dp_steps=min(self.new_affordance.learned_dp_steps or 10, 10),
            ),
            unbalanced=replace(self.unbalanced, per_category=min(self.unbalanced.per_category, 12),
                               rare_labels=min(self.unbalanced.rare_labels, 6)),
            utility=replace(self.utility, new_per_category=min(self.utility.new_per_category, 12)),
            classic=replace(self.classic, max_iter=min(self.classic.max_iter, 4), n_restarts=1,
                            init_iter=min(self.classic.init_iter, 10), dp_iter=min(self.classic.dp_iter, 10)),
            fit=replace(self.fit, steps=min(self.fit.steps, 10), eval_every=min(self.fit.eval_every, 5),
                        warmup_steps=min(self.fit.warmup_steps, 2)),
        )
