"""Exclusive locks that hold a folder for one writer's lifetime.

:func:`exclusive` takes an ``fcntl.flock`` on a hidden file next to the folder
(``.<name>.lock``) and writes this process's PID into it. The kernel drops the lock when the
process ends however it ends (kill -9 included), so a dead writer never leaves a lock behind; a
second writer fails at once with one line that names the holder's PID.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from cap_torch.errors import CapError


def lock_path(folder: str | Path) -> Path:
    """The lock file of ``folder``: ``.<name>.lock`` beside it."""
    folder = Path(folder)
    return folder.with_name(f".{folder.name}.lock")


def _holder(path: Path) -> str:
    try:
        pid = path.read_text().strip()
    except OSError:
        pid = ""
    return f"process {pid}" if pid.isdigit() else "another process"


@contextlib.contextmanager
def exclusive(folder: str | Path, what: str, hint: str = "wait for it to finish or choose another folder") -> Iterator[Path]:
    """Hold ``folder`` for the body of the ``with``; raise a :class:`CapError` if another
    process holds it. ``what`` names the kind of writer in the message (``"recording"``)."""
    path = lock_path(folder)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise CapError(f"{folder} is in use by {_holder(path)} (another {what}); {hint}") from None
        # the holder before us may have removed the file between our open and our flock:
        # then we hold a lock on a file nobody else can see, so take the one on the path
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield path
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)
        os.close(fd)
