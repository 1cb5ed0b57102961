"""``python -m cap_torch.extend``: see :mod:`cap_torch.extend`."""

from cap_torch.errors import run_cli
from cap_torch.extend import main

if __name__ == "__main__":
    raise SystemExit(run_cli(main))
