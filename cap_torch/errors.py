"""One exception type for user mistakes, and the wrapper that turns it into one line.

Every check on a user-supplied value (a config key, a dataset folder, a checkpoint, an image)
raises :class:`CapError` with the offending value and the fix. Entry points run their ``main``
through :func:`run_cli`, so a user sees ``error: ...`` and exit status 2 instead of a traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence


class CapError(Exception):
    """A mistake in what the user asked for; the message names the value and the fix."""


class ConfigError(CapError, ValueError):
    """A bad preset name, an unknown config key or a value of the wrong type or range."""


def run_cli(main: Callable[[Sequence[str] | None], object], argv: Sequence[str] | None = None) -> int:
    """Call ``main(argv)``; print a :class:`CapError` as one line on stderr and return 2."""
    try:
        main(argv)
    except CapError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0
