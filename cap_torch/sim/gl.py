"""Headless OpenGL for MuJoCo: pick a backend before the first ``import mujoco``, render offscreen.

MuJoCo reads ``MUJOCO_GL`` once, when it is imported, so :func:`select_backend` must run
first; every module of ``cap_torch.sim`` that touches MuJoCo imports it through
:func:`import_mujoco`. The choice is probed in a subprocess (a failed context creation can
abort the process) and passed on to worker processes through the environment.

:class:`OffscreenRenderer` keeps one GL context per process and swaps models cheaply: creating
a context costs about 100 ms under Mesa, a model's render context a few ms.

Under Mesa's software rasteriser (llvmpipe, what headless machines without a GPU render with) a
64-pixel frame is too small to share out: its helper threads, one per core in every recording
process, cost more than they save, so :func:`select_backend` has llvmpipe render in the calling
thread (``LP_NUM_THREADS=0``, unless the variable is set) and each simulation worker keeps to
its own core. The pixels are the same (``tests/test_sim_record.py``); a frame's three renders
take about a tenth less time on an idle 2-core machine, and more is saved when other work
shares the cores (``benchmarks/bench_sim.py --render-threads 2 0``, ``docs/results/recording.md``).
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from cap_torch.errors import CapError

BACKENDS = ("egl", "osmesa")
_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\".1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "r.update_scene(mujoco.MjData(m))\n"
    "r.render()\n"
)
#: llvmpipe's helper threads (``LP_NUM_THREADS``) unless the environment names them: none, it renders in the calling thread.
LP_THREADS = "0"
_INSTALL = {
    "egl": "apt-get install libegl1 libopengl0 libgl1-mesa-dri",
    "osmesa": "apt-get install libosmesa6",
}


def _probe(backend: str) -> str | None:
    """None if MuJoCo renders with ``backend`` in a fresh interpreter, else the error text."""
    env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    try:
        res = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60
        )
    except subprocess.TimeoutExpired:
        return "timed out"
    if res.returncode == 0:
        return None
    lines = (res.stderr or res.stdout).strip().splitlines()
    return lines[-1] if lines else f"exit status {res.returncode}"


def select_backend() -> str:
    """Set ``MUJOCO_GL`` to a working headless backend and return its name."""
    chosen = os.environ.get("CAP_TORCH_GL_OK")
    # trusted only while MUJOCO_GL still names it: a child started with another MUJOCO_GL
    # (or an inherited stale mark) probes again
    if chosen and os.environ.get("MUJOCO_GL") == chosen:
        return chosen
    if "mujoco" in sys.modules:
        # too late to choose; trust whatever the importer set
        return os.environ.get("MUJOCO_GL", "glfw")
    os.environ.setdefault("LP_NUM_THREADS", LP_THREADS)
    requested = os.environ.get("MUJOCO_GL")
    candidates = (requested,) if requested else BACKENDS
    errors = {}
    for backend in candidates:
        err = _probe(backend)
        if err is None:
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            os.environ["CAP_TORCH_GL_OK"] = backend
            return backend
        errors[backend] = err
    tried = "; ".join(f"{b}: {e}" for b, e in errors.items())
    fixes = " or ".join(_INSTALL[b] for b in BACKENDS)
    raise CapError(
        f"MuJoCo cannot render headless (MUJOCO_GL tried {list(candidates)}: {tried}). "
        f"Install a backend: {fixes}; then run again (with MUJOCO_GL unset, or set to egl or osmesa)"
    )


def import_mujoco():
    """``import mujoco`` after choosing the GL backend."""
    select_backend()
    import mujoco

    return mujoco


class OffscreenRenderer:
    """RGB renders of a fixed camera, for a sequence of models sharing one GL context."""

    def __init__(self, width: int, height: int, max_geom: int = 400) -> None:
        mujoco = import_mujoco()
        from mujoco import gl_context

        self._mj = mujoco
        self.width, self.height = width, height
        self._max_geom = max_geom
        self._gl = gl_context.GLContext(max(width, 8), max(height, 8))
        self._gl.make_current()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._model = None
        self._ctx = None
        self._scene = None

    def set_model(self, model, camera: str) -> None:
        """Use ``model`` (its offscreen buffer must be at least the image size) and its ``camera``."""
        mj = self._mj
        self._gl.make_current()
        if self._ctx is not None:
            self._ctx.free()
        self._model = model
        self._scene = mj.MjvScene(model, maxgeom=self._max_geom)
        self._ctx = mj.MjrContext(model, mj.mjtFontScale.mjFONTSCALE_50.value)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        cam = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA.value, camera)
        if cam < 0:
            raise ValueError(f"model has no camera {camera!r}")
        self._camera.fixedcamid = cam

    def camera_id(self, name: str) -> int:
        """The id of the current model's camera ``name``, -1 when it has none."""
        return int(self._mj.mj_name2id(self._model, self._mj.mjtObj.mjOBJ_CAMERA.value, name))

    def render(self, data, camera: int | None = None) -> np.ndarray:
        """(H, W, 3) uint8 image of ``data`` seen from the camera of :meth:`set_model`, or from
        the model's camera of id ``camera``; :meth:`visible_fraction` counts the last render."""
        mj = self._mj
        if camera is not None:
            fixed, self._camera.fixedcamid = self._camera.fixedcamid, camera
            try:
                return self.render(data)
            finally:
                self._camera.fixedcamid = fixed
        mj.mjv_updateScene(self._model, data, self._option, None, self._camera, mj.mjtCatBit.mjCAT_ALL.value, self._scene)
        mj.mjr_render(self._rect, self._scene, self._ctx)
        out = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mj.mjr_readPixels(out, None, self._rect, self._ctx)
        return out[::-1].copy()  # GL rows run bottom-up

    def visible_fraction(self, geoms: np.ndarray) -> float:
        """Fraction of the pixels of the last :meth:`render` that show one of ``geoms`` (geom ids).

        Renders the same scene once more with MuJoCo's segmentation colours (each drawn geom in
        a colour that encodes its index in the scene, background 0), so occlusion by other
        geoms counts.
        """
        mj, scene = self._mj, self._scene
        flags = (mj.mjtRndFlag.mjRND_SEGMENT, mj.mjtRndFlag.mjRND_IDCOLOR)
        for f in flags:
            scene.flags[f] = True
        try:
            mj.mjr_render(self._rect, scene, self._ctx)
            rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
            mj.mjr_readPixels(rgb, None, self._rect, self._ctx)
        finally:
            for f in flags:
                scene.flags[f] = False
        seg = rgb[..., 0].astype(np.int64) | (rgb[..., 1].astype(np.int64) << 8) | (rgb[..., 2].astype(np.int64) << 16)
        targets = {int(i) for i in geoms}
        wanted = np.zeros(scene.ngeom + 2, dtype=bool)  # by segid + 1; 0 is the background
        for g in scene.geoms[: scene.ngeom]:
            if g.objtype == mj.mjtObj.mjOBJ_GEOM and g.segid >= 0 and g.objid in targets:
                wanted[g.segid + 1] = True
        return float(wanted[np.clip(seg, 0, len(wanted) - 1)].mean())

    def close(self) -> None:
        free_contexts(self)


def free_contexts(renderer) -> None:
    """Free a renderer's MuJoCo render context (``_ctx``) and then its GL context (``_gl``),
    once: both become ``None``."""
    if renderer._ctx is not None:
        renderer._ctx.free()
        renderer._ctx = None
    if renderer._gl is not None:
        renderer._gl.free()
        renderer._gl = None
