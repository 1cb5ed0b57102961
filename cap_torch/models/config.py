"""Settings of the learned CA models (:class:`ModelConfig`), of their training loop
(:class:`TrainConfig`) and of the ``train.py`` job that trains and compares them (:class:`JobConfig`).

The ``[train]`` table of a preset is a :class:`JobConfig`; its sub-tables ``[train.model]`` and
``[train.fit]`` are the other two, so ``--model.embed_dim=32`` and ``--fit.steps=100`` work on the
command line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from cap_torch import schema
from cap_torch.config import check_count, check_positive, check_range
from cap_torch.errors import ConfigError
from cap_torch.executors import check_executor

LEARNERS = ("ca_full", "ca_chain", "dp")


@dataclass
class AugmentConfig:
    """Random image changes applied to training frames only (never at evaluation)."""

    flip: bool = True
    """Mirror a frame left-right with probability 1/2 (affordances do not depend on handedness)."""
    shift: int = 4
    """Largest translation in pixels, both axes (edges are padded by replication); 0 disables it."""
    brightness: float = 0.15
    """Largest relative change of brightness (a frame's pixels are scaled by 1 +- this)."""
    contrast: float = 0.15
    """Largest relative change of contrast around the frame's mean."""
    saturation: float = 0.0
    """Largest relative change of colour saturation (blend towards or away from grey)."""
    hue: float = 0.0
    """Largest hue rotation as a fraction of a full turn (0.5 = any hue): instances of a category
    come in many colours, so colour alone should not name the category."""

    def __post_init__(self) -> None:
        check_count("model.augment", "shift", self.shift, low=0)
        for name in ("brightness", "contrast", "saturation"):
            check_range("model.augment", name, getattr(self, name), 0, 1, open_high=True)
        check_range("model.augment", "hue", self.hue, 0, 0.5, "(a fraction of a full turn)")


@dataclass
class ModelConfig:
    """Architecture of one CA (or DP) model; stored in the checkpoint's ``config.json``."""

    learner: Literal["ca_full", "ca_chain", "dp"] = "ca_full"
    """``ca_full`` (eq. 22), ``ca_chain`` (eq. 18) or ``dp`` (eq. 9, no category)."""
    affordances: tuple[str, ...] = schema.BASE_AFFORDANCES
    """Affordances the model predicts (K = their number); dataset columns are picked by name."""
    categories: tuple[str, ...] = schema.CATEGORIES
    """Category slots (N = their number): slot i is the dataset category of that name. Frames with
    a given category are trained with eq. 57 (posterior fixed to the label, eq. 58), the others
    with eq. 28."""
    dp_mode: Literal["shared", "separate"] = "shared"
    """DP only: ``shared`` = one encoder, a head per affordance; ``separate`` = one encoder
    network per affordance (affordances learned independently, as in eq. 9)."""
    image_size: int = 64
    """Height and width of the square RGB frames the model takes; other sizes are refused.
    0 = the training dataset's size (resolved by ``fit``; a saved model always has a number)."""
    second_view: bool = False
    """The frames hold the rig's second camera's image beside the front one's (``sim.bumper``, or
    the oracle ``sim.fovea``), ``(H, 2H, 3)``: each view has a trunk of its own in the encoder.
    Derived from the training frames by ``fit``, never chosen."""
    channels: tuple[int, ...] = (16, 32, 64, 64)
    """Output channels of the encoder's stride-2 conv blocks (depth = their number)."""
    blocks_per_stage: int = 1
    """Extra stride-1 conv blocks after each stride-2 block (0 = one conv per stage)."""
    embed_dim: int = 16
    """Dimension D of the embedding z on which the mixtures and heads work."""
    direct_weight: float = 0.0
    """CA-full and CA-chain: weight of an auxiliary direct-perception term added to the training
    objective, the log-likelihood of the affordances under one category-independent logistic
    classifier per affordance on z (eq. 9's DP on the same embedding; not used to predict).
    The per-category biases explain each category's rule, so the CLL alone sends the encoder
    little of the affordance signal; this term makes z carry what looks fixed, heavy or
    supportive across categories, where a category's exceptions can be told apart. 0 = off."""
    n_components: int = 2
    """Gaussian components M per category (section 6.1.2 uses 2)."""
    reg_covar: float = 1e-3
    """Added to every mixture variance, so no component collapses onto a point."""
    ood_quantile: float = 0.01
    """Frames whose log p(z) is below this quantile of the training frames' are flagged as
    out of distribution."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Training-time image augmentation."""
    grown_affordances: int = 0
    """How many of the last ``affordances`` were added to the trained model on its frozen
    categorisation (``python -m cap_torch.extend``). Each has a head of its own, so the others'
    logits come from the same operations on the same shapes as before and stay bit-identical."""

    conditions: int = 1
    """Appearance conditions the category mixtures model: 1 for a trained model, one more per
    adaptation to a new condition (``python -m cap_torch.extend --adapt``). With more than one,
    the stage features tell a frame's condition and each condition's components categorise it
    (:mod:`cap_torch.models.conditions`)."""
    condition_gaussians: int = 0
    """Gaussians of the out-of-distribution feature density beyond one per category: those the
    adaptations added, one per category that had frames of the new condition. 0 for a trained model."""

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise ConfigError(f"model.learner={self.learner!r} is not one of {list(LEARNERS)}")
        if not self.affordances:
            raise ConfigError("model.affordances=[] : a model needs at least one affordance")
        if len(set(self.affordances)) != len(self.affordances):
            raise ConfigError(f"model.affordances={list(self.affordances)} has a duplicate name")
        if not self.categories or len(set(self.categories)) != len(self.categories):
            raise ConfigError(f"model.categories={list(self.categories)} must be non-empty and distinct")
        if not isinstance(self.second_view, bool):
            raise ConfigError(f"model.second_view={self.second_view!r} must be true or false")
        if self.image_size != 0:  # 0 is resolved from the data by fit()
            check_count("model", "image_size", self.image_size, 8, 512, "(or 0: match the dataset)")
        if not self.channels or any(isinstance(c, bool) or not isinstance(c, int) or c <= 0 for c in self.channels):
            raise ConfigError(f"model.channels={list(self.channels)} must be a non-empty list of positive widths")
        if self.image_size and self.image_size < 2 ** len(self.channels):
            raise ConfigError(
                f"model.image_size={self.image_size} is too small for {len(self.channels)} stride-2 stages; "
                f"use at most {max(1, self.image_size.bit_length() - 1)} channels entries"
            )
        check_count("model", "blocks_per_stage", self.blocks_per_stage, low=0)
        check_count("model", "embed_dim", self.embed_dim)
        check_range("model", "direct_weight", self.direct_weight, 0, 10, "(0 = no auxiliary direct term)")
        check_count("model", "n_components", self.n_components)
        check_count("model", "conditions", self.conditions)
        check_count("model", "condition_gaussians", self.condition_gaussians, low=0)
        if (self.conditions > 1) != (self.condition_gaussians > 0) or (self.conditions > 1 and self.learner == "dp"):
            raise ConfigError(f"model.conditions={self.conditions} with model.condition_gaussians={self.condition_gaussians}: "
                              "an adapted ca_full or ca_chain model has both above their defaults (1 and 0), any other model neither")
        check_positive("model", "reg_covar", self.reg_covar)
        check_range("model", "ood_quantile", self.ood_quantile, 0, 1, open_high=True)
        separate = self.learner == "dp" and self.dp_mode == "separate"
        if not 0 <= self.grown_affordances < len(self.affordances) or (self.grown_affordances and separate):
            raise ConfigError(f"model.grown_affordances={self.grown_affordances!r} must be 0, or fewer than the "
                              f"{len(self.affordances)} affordances on a model with one shared encoder")

    @property
    def n_views(self) -> int:
        """Square views side by side in the frames the model takes: the front camera's, and the
        second camera's beside it (``second_view``)."""
        return 2 if self.second_view else 1

    @property
    def input_size(self) -> tuple[int, int]:
        """``(H, W)`` of the frames the model takes: the second camera's image beside the front one's."""
        return self.image_size, self.image_size * self.n_views

    @property
    def n_affordances(self) -> int:
        return len(self.affordances)

    @property
    def n_categories(self) -> int:
        """N; 1 for DP, which has no category."""
        return 1 if self.learner == "dp" else len(self.categories)


@dataclass
class TrainConfig:
    """The training loop of :func:`cap_torch.models.fit`.

    Under a distributed launch of N processes (``torchrun``, ``accelerate launch``) one fit is
    trained data-parallel by all of them (:mod:`cap_torch.models.distributed`). Every setting
    keeps its meaning: ``batch_size`` is the effective batch of the whole launch, so ``lr`` and
    its schedule, which go with the effective batch, need no change for another N.
    """

    steps: int = 600
    """Optimizer updates in total."""
    batch_size: int = 64
    """Frames per update: under a distributed launch of N processes, of all of them together
    (each process takes a share of ``batch_size / N``; a multiple of N)."""
    lr: float = 3e-3
    """AdamW learning rate (cosine-decayed to ``lr * min_lr_ratio``)."""
    min_lr_ratio: float = 0.05
    """Final learning rate as a fraction of ``lr``."""
    warmup_steps: int = 50
    """Linear learning-rate warm-up."""
    weight_decay: float = 1e-4
    """AdamW decoupled weight decay."""
    grad_clip: float = 5.0
    """Clip the gradient norm to this (0 disables)."""
    balance: float = 0.0
    """Weigh each affordance's rare value within a category by its rate to the power -balance
    (:func:`cap_torch.models.likelihood.balance_weights`; 0 = the plain CLL, 1 = both values
    equal in total), on logits shifted so the fitted probabilities keep their meaning: a bolted
    box's frames pull on the encoder as much as all free boxes' together. DP, without
    categories, is trained unweighted."""
    ema_decay: float = 0.0
    """Evaluate, select and save an exponential moving average of the weights with this decay
    per step (e.g. 0.99; 0 = the raw weights)."""
    calibrate: bool = False
    """After training, fit temperatures of the category scores and affordance logits on the
    validation frames' observed outcomes (:mod:`cap_torch.models.calibration`)."""
    eval_every: int = 100
    """Steps between evaluations on the validation (and training) frames."""
    checkpoint_every: int = 100
    """Steps between writes of ``checkpoints/last`` (when a checkpoint folder is given)."""
    select_by: Literal["val", "train", "last"] = "val"
    """Which evaluated model to keep: least validation average error, least training average
    error (section 6.2's post-training selection; ties go to fewer steps), or the last one."""
    seed: int = 0
    """Seeds initialisation, batch order and augmentation."""
    device: str = "auto"
    """``auto`` (a GPU when one exists, else CPU), ``cpu``, ``cuda`` or ``cuda:N``. Under a
    distributed launch with several processes per machine, ``cuda`` (and ``auto`` with a GPU)
    is ``cuda:LOCAL_RANK``."""
    num_threads: int = 0
    """CPU threads for torch (0 keeps torch's default), per process under a distributed launch."""
    eval_batch_size: int = 512
    """Frames per forward pass at evaluation."""
    train_eval_frames: int = 0
    """Training error is measured on this many training frames (a fixed random subset; 0 = all):
    on a large recording, scoring every training frame at every evaluation costs more than it tells."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "eval_every", "checkpoint_every", "eval_batch_size"):
            check_count("fit", name, getattr(self, name))
        for name in ("warmup_steps", "num_threads", "train_eval_frames"):
            check_count("fit", name, getattr(self, name), low=0)
        for name in ("weight_decay", "grad_clip"):
            check_positive("fit", name, getattr(self, name), allow_zero=True)
        check_positive("fit", "lr", self.lr)
        check_range("fit", "balance", self.balance, 0, 1, "(0 = unweighted, 1 = rare values weighed up fully)")
        check_range("fit", "ema_decay", self.ema_decay, 0, 1, open_high=True)
        check_range("fit", "min_lr_ratio", self.min_lr_ratio, 0, 1)
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ConfigError(f"fit.device={self.device!r} must be auto, cpu or cuda[:N]")


@dataclass
class JobConfig:
    """``python train.py``: train the learners on one dataset split, evaluate, compare."""

    dataset: Path = Path("datasets/default")
    """LeRobot dataset folder written by ``python -m cap_torch.sim record``."""
    out_dir: Path = Path("runs")
    """Runs go to ``out_dir/name``."""
    name: str = "default"
    """Run name (folder under ``out_dir``)."""
    learners: tuple[str, ...] = LEARNERS
    """Learners trained in order on the same split; the first is the main model."""
    split: tuple[float, float, float] = (0.6, 0.2, 0.2)
    """Train / validation / test fractions, split by object instance."""
    split_seed: int = 0
    """Seed of the object split."""
    max_train_frames: int = 0
    """Keep at most this many training frames, balanced over categories (0 keeps all)."""
    resume: bool = True
    """Continue from ``checkpoints/last`` when it exists and was written by the same config."""
    jobs: int = 1
    """Fits (learners, and the members of an ensemble) trained at once, each in a worker process
    with ``fit.num_threads`` threads (:mod:`cap_torch.models.learners`); 1 trains them one after
    another in this process."""
    executor: str = "local"
    """Where the fits run when ``jobs`` > 1 (:mod:`cap_torch.executors`): ``local`` spawned worker
    processes, or ``dask``: the workers of a Dask cluster (``DASK_SCHEDULER_ADDRESS``, else a local
    cluster of ``jobs`` workers), which must see ``out_dir``."""
    members: dict[str, int] = field(default_factory=dict)
    """Fits pooled into one model per learner (``{ca_full = 2}``; a learner not named gets 1):
    member m is seeded ``fit.seed + 1000 m`` and the pool is a
    :class:`~cap_torch.models.ensemble.CAPEnsemble` (:mod:`cap_torch.models.learners`)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """The main model; other learners change only ``learner``."""
    fit: TrainConfig = field(default_factory=TrainConfig)
    """The training loop, shared by all learners."""

    def n_members(self, learner: str) -> int:
        """How many fits ``learner`` pools (``members``; 1 when not named)."""
        return self.members.get(learner, 1)

    def __post_init__(self) -> None:
        if not self.learners:
            raise ConfigError("learners=[] : name at least one of " + ", ".join(LEARNERS))
        bad = [x for x in self.learners if x not in LEARNERS]
        if bad or len(set(self.learners)) != len(self.learners):
            raise ConfigError(f"learners={list(self.learners)} must be distinct names from {list(LEARNERS)}")
        for f in self.split:
            check_range("", "split", f, 0, 1, "(each of the 3 fractions)")
        if abs(sum(self.split) - 1.0) > 1e-6 or self.split[0] == 0:
            raise ConfigError(f"split={list(self.split)} must be 3 non-negative fractions summing to 1")
        if not self.name or "/" in self.name or self.name.startswith("."):
            raise ConfigError(f"name={self.name!r} must be a plain folder name")
        check_count("", "max_train_frames", self.max_train_frames, low=0)
        members = {}
        for learner, n in dict(self.members).items():
            if learner not in LEARNERS:
                raise ConfigError(f"members.{learner}: {learner!r} is not a learner; name one of {list(LEARNERS)}")
            whole = (isinstance(n, int) and not isinstance(n, bool)) or (isinstance(n, str) and n.strip().isdigit())
            if not whole or not 1 <= int(n) <= 16:  # a command-line value arrives as a string
                raise ConfigError(f"members.{learner}={n!r} must be a whole number of fits in 1..16 (1 = no ensemble)")
            members[learner] = int(n)
        self.members = members
        check_count("", "jobs", self.jobs, 1, 64, "(fits trained at once, one worker process each)")
        check_executor("", self.executor)
