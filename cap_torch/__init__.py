"""cap_torch: affordance prediction through a learned object categorization.

The public top level::

    from cap_torch import load_frames, load_pretrained, predict

    frames = load_frames("datasets/default")            # a recorded LeRobot dataset
    model = load_pretrained("runs/default/model")       # train.py's model: one fit or a pool of fits
    pred = predict(model, frames.images[:8])            # marginals, joint MAP, categories

also ``CAPModel`` / ``CAPEnsemble`` (one fit, a pool of fits), ``ClassicCA`` (the classic estimator), ``Frames``, and the fitted-model interface
``Factors`` / ``FittedModel`` (:mod:`cap_torch.interface`). They are imported on first use,
so ``import cap_torch`` (and the simulator) does not load PyTorch.

Subpackages (all but ``models`` have a command line, ``python -m cap_torch.<name>``):

- ``cap_torch.sim``: MuJoCo office world, the robot's affordance probes, LeRobot dataset recording.
- ``cap_torch.nav``: chapter III's outdoor navigation (terrain worlds, online traversability, A*).
- ``cap_torch.models``: CNN encoder, mixture category head, affordance heads, CA likelihoods, training.
- ``cap_torch.classic``: the reference pipeline (histogram features, Gaussian mixtures, IRLS).
- ``cap_torch.experiments``: the protocols that regenerate the report.
- ``cap_torch.extend``: a new affordance or category for a trained model folder.

Shared modules: ``features`` and ``data`` (the dataset contract, its writer and reader),
``datasets`` (recording a missing dataset), ``interface`` (what every fitted model offers),
``inference`` (eqs. 60-62), ``metrics`` / ``utility`` / ``rules`` (evaluation, category utility,
rule-breaking objects), ``prediction`` (``predict``; ``python -m cap_torch.predict`` is its
command line), ``model_card``, ``config``, ``errors``, ``atomic``, ``locks``, ``process_pool`` and
``lerobot_shim``.
"""

import importlib

__version__ = "0.1.0"

#: public name -> the module that defines it
_EXPORTS = {
    "CAPEnsemble": "cap_torch.models.ensemble",
    "CAPModel": "cap_torch.models.cap_model",
    "ClassicCA": "cap_torch.classic.estimator",
    "Factors": "cap_torch.interface",
    "FittedModel": "cap_torch.interface",
    "Frames": "cap_torch.data.frames",
    "load_frames": "cap_torch.data.reader",
    "load_pretrained": "cap_torch.models.ensemble",
    "predict": "cap_torch.prediction",
}

__all__ = ["CAPEnsemble", "CAPModel", "ClassicCA", "Factors", "FittedModel", "Frames", "load_frames", "load_pretrained", "predict"]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'cap_torch' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value
