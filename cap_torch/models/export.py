"""ONNX export of a model's two factors, checked against PyTorch with onnxruntime.

The exported graph takes what a camera gives, uint8 frames ``images (B, H, W, 3)``, and returns
``log_post (B, N)`` and ``logits (B, N, K)``; eqs. 60-62 are then a few array operations
(:mod:`cap_torch.inference` accepts NumPy arrays).
"""

from __future__ import annotations

import copy
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cap_torch.errors import CapError


class _Factors(nn.Module):
    def __init__(self, model) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pixels = images.permute(0, 3, 1, 2).float() / 255.0  # (B, 3, H, W)
        return self.model.factors_from_pixels(pixels)


def export_onnx(model, path: str | Path, *, opset: int = 17, check: bool = True, atol: float = 1e-5) -> Path:
    """Write ``model`` as ONNX to ``path`` (atomically); with ``check``, compare onnxruntime's
    outputs with PyTorch's on random frames and refuse to keep a file that disagrees."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    h, w = model.config.input_size
    model = copy.deepcopy(model).cpu().eval()  # the caller's model keeps its device and mode
    example = torch.zeros(2, h, w, 3, dtype=torch.uint8)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the TorchScript exporter announces its deprecation
            torch.onnx.export(
                _Factors(model),
                (example,),
                str(tmp),
                input_names=["images"],
                output_names=["log_post", "logits"],
                dynamic_axes={"images": {0: "batch"}, "log_post": {0: "batch"}, "logits": {0: "batch"}},
                opset_version=opset,
                dynamo=False,
            )
        if check:
            rng = np.random.default_rng(0)
            check_onnx(model, tmp, rng.integers(0, 256, (5, h, w, 3), dtype=np.uint8), atol=atol)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def onnx_session(path: str | Path, *, threads: int = 0):
    """An onnxruntime CPU session for an exported model (``threads=0``: onnxruntime's default)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own types for unreadable files
        raise CapError(f"onnxruntime cannot load {path} ({exc}); export it again") from None


def check_onnx(model, path: str | Path, images, *, atol: float = 1e-5) -> float:
    """Largest difference between onnxruntime and PyTorch factors on ``images`` (uint8
    ``(B, H, W, 3)``); raises :class:`CapError` above ``atol``.

    Logits are compared as |onnx - torch| / (1 + |torch|): absolute near zero, relative when
    large. The log posterior of eq. 49 is log p(z, c) - log p(z), a difference of two
    log-densities that reach -1000 on unfamiliar frames such as the random ones checked here;
    float32 loses about 1e-7 of their size to cancellation, so its difference is taken relative
    to 1 + |log p(z)| of the frame.
    """
    sess = onnx_session(path)
    images = np.ascontiguousarray(images, dtype=np.uint8)
    lp_o, lg_o = sess.run(None, {"images": images})
    lp_t, lg_t = (t.numpy() for t in model.factors(images))
    scale = np.ones((len(images), 1))
    if model.has_categories:
        scale = scale + np.abs(model.log_p_z(images).numpy().astype(np.float64))[:, None]  # (B, 1)
    diff = max(
        float((np.abs(lp_o - lp_t) / scale).max()),
        float((np.abs(lg_o - lg_t) / (1.0 + np.abs(lg_t))).max()),
    )
    if not diff <= atol:
        raise CapError(f"the ONNX export of {path} differs from PyTorch by {diff:.3g} (> {atol}); not kept")
    return diff
