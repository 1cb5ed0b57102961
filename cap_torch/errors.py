"""One exception type for user mistakes, and the wrapper that turns it into one line.

Every check on a user-supplied value (a config key, a dataset folder, a checkpoint, an image)
raises :class:`CapError` with the offending value and the fix. Entry points run their ``main``
through :func:`run_cli`, so a user sees ``error: ...`` and exit status 2 instead of a traceback
(argparse's own usage errors too). :func:`not_regular` words what a path is when a regular file
was expected, without opening it.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import stat
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path


class CapError(Exception):
    """A mistake in what the user asked for; the message names the value and the fix."""


class ConfigError(CapError, ValueError):
    """A bad preset name, an unknown config key or a value of the wrong type or range."""


#: The kinds of file that are not regular files, as a message names them.
_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def not_regular(path: str | Path) -> str | None:
    """What ``path`` is when something is there that is not a regular file: ``a FIFO``, ``a
    folder``, ``a character device``, ``a link to nothing``, ...; None for a regular file (or a
    link to one) and for nothing at all. Told by ``os.stat`` alone: opening a FIFO to look
    would block until someone writes to it."""
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return "a link to nothing" if os.path.islink(path) else None
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if stat.S_ISREG(mode):
        return None
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


#: What each of argparse's conversion errors needs, appended to its message.
_TAKES = {"invalid int value": "; it takes a whole number", "invalid float value": "; it takes a finite number"}


@contextlib.contextmanager
def _usage_errors_as_cap_errors() -> Iterator[None]:
    """argparse's usage errors (``--limit=nan`` for an integer option, a missing argument)
    raised as a :class:`CapError` while the block runs: argparse itself prints its usage, several
    lines, before the error. Every entry point's parser is argparse's own class, so the class is
    patched rather than each parser."""
    original = argparse.ArgumentParser.error

    def error(parser: argparse.ArgumentParser, message: str):
        takes = next((v for k, v in _TAKES.items() if k in message), "")
        raise CapError(f"{message}{takes} (`{parser.prog} --help` lists the options)")

    argparse.ArgumentParser.error = error
    try:
        yield
    finally:
        argparse.ArgumentParser.error = original


def run_cli(main: Callable[[Sequence[str] | None], object], argv: Sequence[str] | None = None) -> int:
    """Call ``main(argv)``; print a :class:`CapError` (and an argparse usage error) as one line
    on stderr and return 2."""
    try:
        with _usage_errors_as_cap_errors():
            main(argv)
    except CapError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0
