"""``python -m cap_torch.predict MODEL INPUT ...``: the command line of :mod:`cap_torch.prediction`.

The function of the same name is ``cap_torch.predict`` (``from cap_torch import predict``); this
module only runs :func:`cap_torch.prediction.main`, so no library code imports it.
"""

from cap_torch.errors import run_cli
from cap_torch.prediction import main

if __name__ == "__main__":
    raise SystemExit(run_cli(main))
