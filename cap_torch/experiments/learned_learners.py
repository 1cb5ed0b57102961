"""The learned pipeline in the experiments: :class:`~cap_torch.models.CAPModel` on the frames.

New affordances on a frozen CA categorization go through the library's
``cap_torch.models.learn_new_affordance`` (section 6.6.4; step 1 alone for CA-chain).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cap_torch.config import to_dict
from cap_torch.data import Frames
from cap_torch.experiments.config import ExperimentsConfig
from cap_torch.experiments.fitted import Fitted, Spec, history_records
from cap_torch.models import fit as fit_model
from cap_torch.models import learn_new_affordance

#: learner -> model family.
FAMILY = {"dp_separate": "dp", "dp_shared": "dp", "ca_chain": "chain", "ca_full": "full"}


def model_config(cfg: ExperimentsConfig, name: str, affordances, image_size: int):
    """The architecture of learner ``name`` on ``image_size`` frames, learning ``affordances``."""
    learner = "dp" if name.startswith("dp_") else name
    return dataclasses.replace(
        cfg.model,
        learner=learner,
        dp_mode="separate" if name == "dp_separate" else "shared",
        affordances=tuple(affordances),
        image_size=int(image_size),
    )


def learned_history(history: list[dict]) -> list[dict]:
    """The training loop's evaluations as ``iter`` (step), per-frame ``cll``, ``ll`` and ``train_error``."""
    out = []
    for rec in history_records(history):
        r = {"iter": rec.get("step", rec["iter"])}
        n = rec.get("train/n_weak", 0.0) + rec.get("train/n_strong", 0.0)
        if n > 0:
            r["cll"] = (rec.get("train/cll_weak", 0.0) + rec.get("train/cll_strong", 0.0)) / n
            if "train/log_p_x" in rec:
                r["ll"] = r["cll"] + rec["train/log_p_x"]  # eq. 29
        if "train/error/average" in rec:
            r["train_error"] = rec["train/error/average"]
        out.append(r)
    return out


def _images(frames: Frames) -> np.ndarray:
    return frames.images


class LearnedPipeline:
    """The CNN models: DP (one encoder per affordance or shared), CA-chain, CA-full."""

    scratch = "dp_shared"
    probe_base = "dp_shared"

    def names(self, cfg: ExperimentsConfig) -> tuple[str, ...]:
        return tuple(cfg.learned)

    def label(self, name: str) -> str:
        return f"CNN-{name}"

    def family(self, name: str) -> str:
        return FAMILY[name]

    def settings(self, cfg: ExperimentsConfig) -> dict:
        c = to_dict(cfg)
        return {"model": c["model"], "fit": c["fit"]}

    def starts_from(self, name: str) -> str | None:
        return None

    def new_affordance_base(self, cfg: ExperimentsConfig) -> str:
        return "ca_full"

    def scratch_draws(self, cfg: ExperimentsConfig) -> int | None:
        return cfg.new_affordance.learned_dp_draws  # a CNN per draw: the other draws are skipped

    def fit(self, spec: Spec, train: Frames, affordances, cfg: ExperimentsConfig, *, seed: int,
            feature_cache=None, init: Fitted | None = None, features=None, steps: int = 0) -> Fitted:
        """``steps`` overrides ``fit.steps``; ``feature_cache``, ``init`` and ``features`` do not apply."""
        mcfg = model_config(cfg, spec.name, affordances, train.images.shape[1])
        tcfg = dataclasses.replace(cfg.fit, seed=int(cfg.fit.seed + seed))
        if steps:
            tcfg = dataclasses.replace(tcfg, steps=steps, warmup_steps=min(tcfg.warmup_steps, steps // 5),
                                       eval_every=min(tcfg.eval_every, steps))
        model, history = fit_model(train, None, mcfg, tcfg, progress=False)

        def new_affordance(kind: str, sub: Frames, y: np.ndarray, name: str, eps: float):
            if kind not in ("ca_chain", "ca_full") or not model.has_categories:
                return None
            head = learn_new_affordance(model, sub, name, eps=eps, classifiers=kind == "ca_full")
            return head, head.p.double().cpu().numpy(), None

        return Fitted(spec=spec, model=model, inputs=_images, appearance_fn=lambda fr: model.embed(fr.images),
                      objective="CLL",
                      fixed=None if mcfg.learner == "dp" else True,
                      history=learned_history(history), new_affordance=new_affordance)
