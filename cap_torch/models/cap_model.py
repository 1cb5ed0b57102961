"""CAPModel: encoder, category head and affordance heads behind one ``nn.Module``.

At test time a model reduces to ``factors(images) -> (log_post (B, N), logits (B, N, K))``;
marginals, conditioning on measured affordances and the joint prediction are computed from
those by :mod:`cap_torch.inference`, apart from the module.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cap_torch.atomic import brief
from cap_torch.data.mapped import MappedImages
from cap_torch.errors import CapError
from cap_torch.models import checkpoint, conditions, likelihood, ood, weights
from cap_torch.models.affordance_heads import ChainHeads, FullHeads, SeparateDPHeads, grown_head
from cap_torch.models.category_head import MixtureCategoryHead
from cap_torch.models.config import ModelConfig
from cap_torch.models.encoder import Encoder
from cap_torch.models.frames import to_pixels
from cap_torch.models.new_affordance import clipped_rate, fit_logistic


def loss_frames(config: ModelConfig, affordance_mask: torch.Tensor, category: torch.Tensor) -> torch.Tensor:
    """``(2,)`` float: how many frames of a batch with these labels (``affordance_mask (B, K)``,
    ``category (B,)``) :meth:`CAPModel.forward` averages the objective and the direct term over,
    at least 1 each: the frames with an observed affordance and, for CA-full and CA-chain, those
    with a category (eq. 57)."""
    observed = affordance_mask.bool().any(1)  # (B,)
    used = observed | (category >= 0) if config.learner != "dp" else observed  # (B,)
    return torch.stack([used.sum(), observed.sum()]).clamp_min(1).float()


def _fusion_defaults(module, state_dict, prefix, *args) -> None:
    """Checkpoints written before the affordance evidence fusion load with averaged logits."""
    for name in ("affordance_prior", "affordance_correlation"):
        state_dict.setdefault(prefix + name, getattr(module, name).clone().fill_(1.0 if name == "affordance_correlation" else 0.0))


class CAPModel(nn.Module):
    """A CA-full, CA-chain or DP model (``config.learner``) on a shared CNN encoder."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if config.image_size == 0:
            raise CapError("ModelConfig.image_size=0 (match the dataset) is resolved by fit(); set the size to build a model directly")
        self.config = config
        c = config
        k, d = c.n_affordances, c.embed_dim
        self.separate = c.learner == "dp" and c.dp_mode == "separate"
        if self.separate:
            self.encoders = nn.ModuleList(Encoder(c.channels, d, c.blocks_per_stage, second_view=c.second_view) for _ in range(k))
            self.heads: nn.Module = SeparateDPHeads(k, d)
        else:
            self.encoder = Encoder(c.channels, d, c.blocks_per_stage, second_view=c.second_view)
            n, g = c.n_categories, c.grown_affordances
            self.heads = ChainHeads(n, k - g) if c.learner == "ca_chain" else FullHeads(n, k - g, d)
        # affordances added after training (add_affordance): a head each, so that the trained
        # ones' logits come from the same operations on the same shapes as before
        self.grown_heads = nn.ModuleList(ChainHeads(c.n_categories, 1) if c.learner == "ca_chain" else FullHeads(c.n_categories, 1, d)
                                         for _ in range(c.grown_affordances))
        # the auxiliary direct-perception classifiers of config.direct_weight (training only)
        self.direct_heads = FullHeads(1, k, d) if c.direct_weight > 0 and c.learner != "dp" and not self.separate else None
        if c.learner != "dp":
            self.category_head = MixtureCategoryHead(c.n_categories, c.n_components, d, reg_covar=c.reg_covar)
        # frames with log p(z) below this are flagged out of distribution (set by fit)
        self.register_buffer("ood_threshold", torch.tensor(float("-inf")))
        # temperature scaling (cap_torch.models.calibration): 1 until fitted on held-out frames
        self.register_buffer("category_temperature", torch.tensor(1.0))
        self.register_buffer("affordance_temperature", torch.ones(k))
        # frame correlation within an object's track (cap_torch.inference.fuse_tracks)
        self.register_buffer("track_correlation", torch.tensor(0.5))
        # how a track's frames add up their affordance evidence (fuse_tracks; fitted by fit): the
        # logit of p(a | c) and the correlation of that evidence, 1 = the frames' logits averaged
        self.register_buffer("affordance_prior", torch.zeros(c.n_categories if c.learner != "dp" else 1, k))
        self.register_buffer("affordance_correlation", torch.tensor(1.0))
        self._register_load_state_dict_pre_hook(_fusion_defaults, with_module=True)
        # the feature-density flag (cap_torch.models.ood), fitted by fit() on the training frames
        f = ood.feature_count(c)  # cap_torch.models.ood.stage_features
        self.register_buffer("ood_feature_mean", torch.zeros(c.n_categories + c.condition_gaussians, f))
        self.register_buffer("ood_feature_chol", torch.eye(f))
        self.register_buffer("ood_feature_threshold", torch.tensor(float("-inf")))
        conditions.register_buffers(self, c, f)  # an adapted model's (cap_torch.models.conditions); none before

    # -- tensors in, tensors out (used by training and export) --------------------------------

    @property
    def has_categories(self) -> bool:
        return self.config.learner != "dp"

    def embed_pixels(self, pixels: torch.Tensor) -> torch.Tensor:
        """z: ``(B, D)``, or ``(B, K, D)`` for DP with separate encoders."""
        if self.separate:
            return torch.stack([enc(pixels) for enc in self.encoders], dim=1)  # (B, K, D)
        return self.encoder(pixels)  # (B, D)

    def factors_from_z(self, z: torch.Tensor, *, log_condition: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Factors from z; ``log_condition (B, K')`` weighs an adapted model's components (:mod:`~.conditions`)."""
        logits = self.heads(z)
        if len(self.grown_heads):
            logits = torch.cat([logits, *(h(z) for h in self.grown_heads)], dim=-1)  # (B, N, K)
        logits = logits / self.affordance_temperature  # (B, N, K)
        if self.has_categories:
            if log_condition is not None:  # an adapted model: eq. 49 per condition, mixed by the frames' conditions
                return conditions.log_posterior(self, z, log_condition, self.category_temperature), logits
            return torch.log_softmax(self.category_head.log_joint(z) / self.category_temperature, dim=1), logits  # (B, N) eq. 49
        return torch.zeros(z.shape[0], 1, dtype=logits.dtype, device=logits.device), logits  # (B, 1) DP

    def factors_from_pixels(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log_post (B, N), logits (B, N, K))`` from float frames ``(B, 3, H, W)``."""
        if self.config.conditions > 1:
            feats, z = ood.stage_features(self.encoder, pixels, with_z=True)
            return self.factors_from_z(z, log_condition=self.log_condition(feats))
        return self.factors_from_z(self.embed_pixels(pixels))

    def log_condition(self, features: torch.Tensor) -> torch.Tensor:
        """log g_k(x) ``(B, K)`` from stage features ``(B, F)``: :func:`~.conditions.condition_log_weights`."""
        return conditions.condition_log_weights(features, means=self.ood_feature_mean, whiten=self.condition_whiten, member=self.gaussian_condition)

    def forward(self, batch: Mapping[str, torch.Tensor], *, value_weight: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
        """Loss and its terms for a batch with ``pixels (B, 3, H, W)``, ``affordance (B, K)``,
        ``affordance_mask (B, K)`` and optionally ``category (B,)``.

        Frames with a category are trained with eq. 57, the others with eq. 28; DP has no category.
        ``value_weight (N, K, 2)`` weighs the affordance terms (``fit.balance``). A rank's share of
        a data-parallel batch also holds ``loss_frames (2,)``, the whole batch's
        :func:`loss_frames` over the number of ranks, which the objective's and the direct term's
        frame sums are divided by in place of the share's own counts.
        """
        pixels = batch["pixels"]
        targets, mask = batch["affordance"], batch["affordance_mask"].bool()
        if not all_finite(pixels) or not all_finite(torch.where(mask, targets, 0)):
            raise CapError("the batch contains NaN or infinite values (pixels or observed affordances)")
        z = self.embed_pixels(pixels)
        log_post, logits = self.factors_from_z(z)
        log_p_x = self.category_head.log_p_z(z) if self.has_categories else None
        counts = batch.get("loss_frames")  # (2,) or None
        loss, terms = likelihood.ca_objective(
            log_post=log_post,
            logits=logits,
            targets=targets,
            mask=mask,
            category=batch.get("category"),
            fixed_labels=self.has_categories,
            log_p_x=log_p_x,
            value_weight=value_weight,
            n_frames=None if counts is None else counts[0],
        )
        if self.direct_heads is not None:
            # the objective the dp learner trains on (eq. 9: one category, log p(c | x) = 0), on the same z
            direct_logits = self.direct_heads(z)  # (B, 1, K)
            direct, _ = likelihood.ca_objective(log_post=direct_logits.new_zeros(z.shape[0], 1), logits=direct_logits,
                                                targets=targets, mask=mask, n_frames=None if counts is None else counts[1])
            loss = loss + self.config.direct_weight * direct
            terms["direct_nll"] = direct.detach()
        info = {"loss": loss.detach(), **terms}
        return loss, info

    # -- arrays in, CPU tensors out (inference API) ----------------------------------------------

    def batched(self, images, fn, batch_size: int):
        """``fn`` of the float pixels of uint8 frames ``images`` (``(B, H, W, 3)``, one ``(H, W, 3)``
        frame, a mapped recording) or float ``(B, 3, H, W)`` ones, ``batch_size`` frames at a time, in
        eval mode without gradients; its outputs (a tensor or a tuple of them) joined on CPU."""
        size = self.config.input_size
        if not isinstance(images, (np.ndarray, torch.Tensor, MappedImages)):
            images = np.asarray(images)
        if images.ndim == 3 and images.dtype in (np.uint8, torch.uint8):
            images = images[None]  # one frame (H, W, 3)
        was_training = self.training
        self.eval()
        dev = next(self.parameters()).device
        try:
            with torch.no_grad():
                # converted chunk by chunk: a float copy of every frame at once can be large
                outs = [fn(to_pixels(images[i : i + batch_size], size).to(dev)) for i in range(0, len(images), batch_size)]
                if not outs:
                    outs = [fn(to_pixels(images, size).to(dev))]
        finally:
            self.train(was_training)
        if isinstance(outs[0], tuple):
            return tuple(torch.cat([o[j] for o in outs]).detach().cpu() for j in range(len(outs[0])))
        return torch.cat(outs).detach().cpu()

    def factors(self, images, *, batch_size: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log_post (B, N), logits (B, N, K))`` for uint8 ``(B, H, W, 3)`` or float
        ``(B, 3, H, W)`` frames, in eval mode without gradients. DP gives ``log_post = 0 (B, 1)``."""
        return self.batched(images, self.factors_from_pixels, batch_size)

    def embed(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """z ``(B, D)`` (``(B, K * D)`` for DP with separate encoders)."""
        return self.batched(images, lambda p: self.embed_pixels(p).flatten(1), batch_size)

    def log_p_z(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """log p(z) under the category mixtures, ``(B,)``; low values flag unfamiliar frames."""
        if not self.has_categories:
            raise CapError("a DP model has no category mixtures, so no log p(z); use a ca_full or ca_chain model")
        return self.batched(images, lambda p: self.category_head.log_p_z(self.embed_pixels(p)), batch_size)

    def feature_log_density(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """Log density ``(B,)``, up to its constant, of the frames' pooled multi-scale encoder
        features under the closest of the Gaussians fitted to the training frames
        (:func:`cap_torch.models.ood.gaussian_score`); low = unfamiliar. :meth:`ood_margin` is it
        minus its threshold."""
        enc = self.encoders[0] if self.separate else self.encoder
        return self.batched(images, lambda p: ood.gaussian_score(ood.stage_features(enc, p), self.ood_feature_mean, self.ood_feature_chol), batch_size)

    def ood_margin(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """``(B,)``: the out-of-distribution score minus its threshold calibrated on the training
        frames; the feature density once fitted, else log p(z). Below 0 = unfamiliar."""
        if torch.isfinite(self.ood_feature_threshold):
            return self.feature_log_density(images, batch_size=batch_size) - self.ood_feature_threshold.cpu()
        return self.log_p_z(images, batch_size=batch_size) - self.ood_threshold.cpu()

    def out_of_distribution(self, images, *, batch_size: int = 512) -> torch.Tensor:
        """``(B,)`` bool: frames unlike the training frames (:meth:`ood_margin` below 0)."""
        return self.ood_margin(images, batch_size=batch_size) < 0

    # -- growing the model -------------------------------------------------------------------------

    @torch.no_grad()
    def add_category(self, images, *, name: str, affordance=None, affordance_mask=None, prior: float | None = None, eps: float = 0.05,
                     classifiers: bool = False, l2: float = 1e-2, min_weight: float = 3.0) -> int:
        """Append category ``name`` learned from frames of it, leaving the others unchanged
        (section 8.2.3). Its mixture is fitted to the frames' embeddings; its affordance heads
        start from the label frequencies clipped as in eqs. 67-68 (0.5 where no label is given),
        with zero appearance weights. With ``classifiers`` (CA-full), an affordance whose
        frequency is strictly between eps and 1 - eps on at least ``min_weight`` frames gets a
        logistic classifier on z instead (step 2 of section 6.6.4, eq. 43). The out-of-distribution
        flag gets the frames' mean stage features as the category's Gaussian. Returns the new
        category index."""
        if not self.has_categories:
            raise CapError("a DP model has no categories to add to; use a ca_full or ca_chain model")
        if name in self.config.categories:
            raise CapError(f"category {name!r} already exists ({list(self.config.categories)})")
        z = self.embed(images)  # (S, D)
        k = self.config.n_affordances
        if affordance is None:
            p = torch.full((k,), 0.5)
        else:
            y = torch.as_tensor(np.asarray(affordance), dtype=torch.float32)  # (S, K)
            m = torch.as_tensor(np.asarray(affordance_mask), dtype=torch.bool) if affordance_mask is not None else torch.ones_like(y, dtype=torch.bool)
            q = torch.ones(len(y), 1)  # every frame is of the new category
            rates = [clipped_rate(y[:, j], m[:, j], q, eps=eps) if m[:, j].any() else None for j in range(k)]
            p = torch.stack([r[0][0] if r is not None else torch.tensor(0.5) for r in rates])
        weight, bias = torch.zeros(k, self.config.embed_dim), torch.logit(p)
        if classifiers and affordance is not None and self.config.learner == "ca_full":
            for j in range(k):
                mj = m[:, j]
                if rates[j] is not None and eps < float(rates[j][1][0]) < 1 - eps and float(mj.sum()) >= min_weight:  # step 2 of 6.6.4
                    weight[j], bias[j] = fit_logistic(z[mj], y[mj, j], torch.ones(int(mj.sum())), l2=l2)
        enc = self.encoders[0] if self.separate else self.encoder
        feats = self.batched(images, lambda px: ood.stage_features(enc, px), 512)  # (S, F)
        idx = self.category_head.add_category(z.to(self.category_head.mean.device), prior=prior)
        g = len(self.grown_heads)
        self.heads.add_category(weight[: k - g], bias[: k - g])
        for j, head in enumerate(self.grown_heads, k - g):
            head.add_category(weight[j : j + 1], bias[j : j + 1])
        self.ood_feature_mean = torch.cat([self.ood_feature_mean, feats.mean(0, keepdim=True).to(self.ood_feature_mean)])
        conditions.added_category(self)
        # its affordance evidence is weighed against its own rates (cap_torch.inference.fuse_tracks)
        self.affordance_prior = torch.cat([self.affordance_prior, torch.logit(p.clamp(1e-3, 1 - 1e-3))[None].to(self.affordance_prior)])
        self.config = dataclasses.replace(self.config, categories=(*self.config.categories, name))
        return idx

    @torch.no_grad()
    def add_affordance(self, name: str, *, bias: torch.Tensor, weight: torch.Tensor | None = None) -> int:
        """Append affordance ``name`` learned on the frozen categorisation (section 6.6): ``bias
        (N,)`` holds logit p(a = 1 | c) (eq. 68) and, for CA-full, ``weight (N, D)`` the appearance
        weights of the categories that got a classifier (zero rows elsewhere). The new affordance
        has a head of its own (``config.grown_affordances``), so every other output is computed
        exactly as before. A DP model (N = 1, one shared encoder) takes one classifier. Returns the
        new affordance index."""
        if self.separate:
            raise CapError("a DP model with one encoder per affordance has no shared embedding to add an affordance on")
        if name in self.config.affordances:
            raise CapError(f"affordance {name!r} already exists ({list(self.config.affordances)})")
        n, d = self.config.n_categories, self.config.embed_dim
        bias = torch.as_tensor(bias, dtype=torch.float32).flatten()
        weight = torch.zeros(n, d) if weight is None else torch.as_tensor(weight, dtype=torch.float32)
        if bias.shape != (n,) or weight.shape != (n, d) or not bool(torch.isfinite(bias).all() & torch.isfinite(weight).all()):
            raise CapError(f"add_affordance needs finite bias ({n},) and weight ({n}, {d}), got {tuple(bias.shape)} and {tuple(weight.shape)}")
        if self.config.learner == "ca_chain" and bool(weight.any()):
            raise CapError("a ca_chain model's affordance heads do not look at the frame; pass bias (eq. 68) alone")
        dev = self.affordance_temperature.device
        self.grown_heads.append(grown_head(self.config.learner, weight, bias).to(dev))
        if self.direct_heads is not None:  # the training-only direct term gets a zero classifier
            self.direct_heads.add_affordance(torch.zeros(1, d), torch.zeros(1))
        self.affordance_temperature = torch.cat([self.affordance_temperature, torch.ones(1, device=dev)])
        self.affordance_prior = torch.cat([self.affordance_prior, bias[:, None].to(self.affordance_prior)], dim=1)  # logit p(a | c)
        self.config = dataclasses.replace(self.config, affordances=(*self.config.affordances, name),
                                          grown_affordances=self.config.grown_affordances + 1)
        return self.config.n_affordances - 1

    # -- checkpoints -------------------------------------------------------------------------------

    def save_pretrained(self, path: str | Path, *, extra: Mapping | None = None) -> Path:
        """Write ``config.json`` and ``model.safetensors`` into folder ``path``, atomically."""
        return checkpoint.save_model(self, path, extra=extra)

    @classmethod
    def from_pretrained(cls, path: str | Path, *, map_location: str = "cpu") -> CAPModel:
        """Load a folder written by :meth:`save_pretrained` (no pickles are read), in eval mode.

        The weights file's header is checked against the shapes ``config.json`` implies before the
        model is allocated, so a config claiming a huge model fails at once with one line.
        """
        path = Path(path)
        cfg, _ = checkpoint.read_config(path)
        file, source = path / checkpoint.WEIGHTS_FILE, path / checkpoint.CONFIG_FILE
        weights.check_shapes(file, expected_shapes(cfg, source))
        weights.check_names(file, cfg, source)
        model = cls(cfg)
        tensors = weights.load_tensors(file, map_location)
        weights.check_values(file, tensors, model)
        model.load_state_dict(tensors)
        return model.to(map_location).eval()

    # -- the fitted-model interface (cap_torch.interface.FittedModel) ------------------------------

    @property
    def affordances(self) -> tuple[str, ...]:
        """The K affordances, in the order of the last axis of ``logits``."""
        return tuple(self.config.affordances)

    @property
    def n_categories(self) -> int:
        """N, the width of ``log_post`` (1 for DP)."""
        return self.category_head.n_categories if self.has_categories else 1

    @property
    def prior(self) -> np.ndarray | None:
        """P(C) ``(N,)`` as float64; None for DP."""
        if not self.has_categories:
            return None
        return torch.exp(self.category_head.log_prior()).detach().cpu().numpy().astype(np.float64)

    @property
    def chain_probability(self) -> np.ndarray | None:
        """P(a^k = 1 | c) ``(N, K)`` as float64 for CA-chain (eq. 18); None otherwise."""
        if self.config.learner != "ca_chain":
            return None
        with torch.no_grad():
            z0 = torch.zeros(1, self.config.embed_dim)  # the chain's logits do not depend on z
            return torch.sigmoid(self.factors_from_z(z0)[1])[0].cpu().numpy().astype(np.float64)  # (N, K), calibrated logits


#: Settings that make the model build one module per unit, with the most a checkpoint may
#: claim: past these a damaged or hostile config.json would take minutes just to be built.
MAX_MODULE_COUNTS = {"blocks_per_stage": 64, "affordances": 64, "categories": 1024, "n_components": 1024,
                     "condition_gaussians": 1024}


def expected_shapes(cfg: ModelConfig, source: str | Path = "the config") -> dict[str, tuple[int, ...]]:
    """The state-dict shapes of a model built from ``cfg``, without allocating its tensors."""
    for name, most in MAX_MODULE_COUNTS.items():
        value = getattr(cfg, name)
        count = value if isinstance(value, int) else len(value)
        if count > most:
            raise CapError(f"{source} claims model.{name} of {count}; at most {most} is plausible, so the file is damaged")
    try:
        with torch.device("meta"):
            model = CAPModel(cfg)
    except CapError:
        raise
    except (TypeError, ValueError, RuntimeError, OverflowError, MemoryError) as exc:
        raise CapError(f"{source} describes a model that cannot be built ({brief(exc, 120)}); it is damaged or "
                       "from another version") from None
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def all_finite(x: torch.Tensor) -> bool:
    """Whether every element of ``x`` is finite: a finite sum has no NaN and no infinity in it, so
    one summing pass decides it for almost every batch (a twentieth of ``isfinite(x).all()``'s time
    on a training batch); a sum that is not finite (NaN, an infinity, or finite values that
    overflow it) is checked element by element."""
    return bool(torch.isfinite(x.sum())) or bool(torch.isfinite(x).all())
