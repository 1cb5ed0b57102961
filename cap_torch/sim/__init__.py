"""The office simulator: object instances with physical properties, affordance probes in MuJoCo,
episodes recorded as LeRobot datasets.

``python -m cap_torch.sim record --out DIR --episodes N --seed S`` records a dataset,
``python -m cap_torch.sim show DIR`` writes a contact sheet of it. Importing this package
chooses MuJoCo's headless GL backend (``MUJOCO_GL``), so import it before ``mujoco``.
The simulator knows nothing about the models; data reaches them only as datasets.
"""

from cap_torch.errors import CapError
from cap_torch.sim.gl import select_backend

try:
    select_backend()
except CapError:
    pass  # raised again, with the fix, by the first call that needs MuJoCo

from cap_torch.sim.config import SimConfig  # noqa: E402
from cap_torch.sim.objects import ROBOT, Instance, Robot, affordances, sample_instance  # noqa: E402

__all__ = ["ROBOT", "Instance", "Robot", "SimConfig", "affordances", "sample_instance", "select_backend"]
