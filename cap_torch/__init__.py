"""cap_torch: affordance prediction through a learned object categorization.

The public top level::

    from cap_torch import load_frames, load_pretrained, predict

    frames = load_frames("datasets/default")            # a recorded LeRobot dataset
    model = load_pretrained("runs/default/model")       # train.py's model: one fit or a pool of fits
    pred = predict(model, frames.images[:8])            # marginals, joint MAP, categories

also ``CAPModel`` / ``CAPEnsemble`` (one fit, a pool of fits), ``ClassicCA`` (the classic estimator), ``Frames``, and the fitted-model interface
``Factors`` / ``FittedModel`` (:mod:`cap_torch.interface`). They are imported on first use,
so ``import cap_torch`` (and the simulator) does not load PyTorch.

Subpackages and modules:

- ``cap_torch.sim``: MuJoCo office world, the robot's affordance probes, LeRobot dataset recording.
- ``cap_torch.models``: CNN encoder, mixture category head, affordance heads, CA likelihoods.
- ``cap_torch.classic``: the reference pipeline (histogram features, Gaussian mixtures, IRLS).
- ``cap_torch.interface``: the typed interface every fitted model offers.
- ``cap_torch.inference``: eqs. 60-62 shared by the learned and the classic models.
- ``cap_torch.metrics`` / ``cap_torch.utility``: evaluation and category utility.
- ``cap_torch.experiments``: the protocols that regenerate the report.
"""

import importlib
import sys
import types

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
}

__all__ = ["CAPEnsemble", "CAPModel", "ClassicCA", "Factors", "FittedModel", "Frames", "load_frames", "load_pretrained", "predict"]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'cap_torch' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def predict(model, inputs, **kwargs):
    """Affordances of ``inputs`` (images, paths or a folder) under ``model``: see
    :func:`cap_torch.predict.predict`, which this calls."""
    from cap_torch.predict import predict as run

    return run(model, inputs, **kwargs)


class _Package(types.ModuleType):
    # importing the submodule cap_torch.predict would rebind the package's ``predict`` to the
    # module; the function stays, and the module is still sys.modules["cap_torch.predict"]
    def __setattr__(self, name, value):
        if name == "predict" and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
