"""Exclusive locks that hold a folder for one writer's lifetime.

:func:`exclusive` takes an ``fcntl.flock`` on a hidden file next to the folder
(``.<name>.lock``) and writes this process's PID into it. The kernel drops the lock when the
process ends however it ends (kill -9 included), so a dead writer never leaves a lock behind; a
second writer fails at once with one line that names the holder's PID.

The lock file is opened without following links (``O_NOFOLLOW``) and only written when it is a
regular file with one name and a PID's few bytes: a link, a FIFO or another file planted at
``.<name>.lock`` is refused by name, never opened for writing through.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
from collections.abc import Iterator
from pathlib import Path

from cap_torch.errors import CapError

#: A lock file holds a PID and a newline; anything longer was not written by :func:`exclusive`.
MAX_LOCK_BYTES = 32


def lock_path(folder: str | Path) -> Path:
    """The lock file of ``folder``: ``.<name>.lock`` beside it."""
    folder = Path(folder)
    return folder.with_name(f".{folder.name}.lock")


def _holder(path: Path) -> str:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
        try:
            pid = os.read(fd, MAX_LOCK_BYTES).decode(errors="replace").strip()
        finally:
            os.close(fd)
    except OSError:
        pid = ""
    return f"process {pid}" if pid.isdigit() else "another process"


def _planted(path: Path) -> CapError:
    return CapError(f"{path} is not a lock file this program made (a link or another file was put there); "
                    f"it is never written through: remove it (`rm {path}`) and run again")


def _open_lock(path: Path) -> int:
    """A descriptor on the regular lock file at ``path``, created when absent; never a link's target."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP or os.path.islink(path):
            raise _planted(path) from None
        if exc.errno == errno.ENAMETOOLONG:
            name = path.name[1:-len(".lock")]
            raise CapError(f"the name {name[:24] + '...' if len(name) > 24 else name!r} ({len(name.encode())} bytes) is too long "
                           f"for its lock file {path.name[:8]}...lock: the file system allows 255; choose a shorter name") from None
        raise CapError(f"cannot open the lock file {path}: {exc.strerror or exc}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1 or st.st_size > MAX_LOCK_BYTES:
        os.close(fd)
        raise _planted(path)
    return fd


@contextlib.contextmanager
def exclusive(folder: str | Path, what: str, hint: str = "wait for it to finish or choose another folder") -> Iterator[Path]:
    """Hold ``folder`` for the body of the ``with``; raise a :class:`CapError` if another
    process holds it. ``what`` names the kind of writer in the message (``"recording"``)."""
    path = lock_path(folder)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise CapError(f"{path.parent} is a file, not a folder; choose another output folder") from None
    except OSError as exc:
        raise CapError(f"cannot make the folder {path.parent}: {exc.strerror or exc}") from None
    while True:
        fd = _open_lock(path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise CapError(f"{folder} is in use by {_holder(path)} (another {what}); {hint}") from None
        # the holder before us may have removed the file between our open and our flock:
        # then we hold a lock on a file nobody else can see, so take the one on the path
        try:
            same = os.stat(path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino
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
        # only the file this descriptor holds: a link planted at the path since is left alone
        with contextlib.suppress(OSError):
            if os.stat(path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino:
                os.unlink(path)
        os.close(fd)
