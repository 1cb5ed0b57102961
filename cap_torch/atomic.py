"""Atomic writes of the small text files a user keeps (cards, manifests, evaluations, reports),
and the one wording of a failed write (a full disk, a read-only folder) for every writer."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

from cap_torch.errors import CapError


def brief(exc: BaseException | str, limit: int = 160) -> str:
    """An exception's text on one line, cut to ``limit`` characters, for an ``error:`` line."""
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _human(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1024 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def free_space(path: str | Path) -> str:
    """Free space on the disk that holds ``path`` (or its nearest existing parent), as text."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return f"{_human(shutil.disk_usage(p).free)} free"
    except OSError:
        return "free space unknown"


class WriteFailed(CapError):
    """A write that failed (a full disk, a read-only folder); keeps the path and the cause so a
    caller higher up can say how to continue in its own terms."""

    def __init__(self, message: str, path: Path, cause: BaseException) -> None:
        super().__init__(message)
        self.path, self.cause = path, cause


def write_error(path: str | Path, exc: BaseException, then: str) -> WriteFailed:
    """The error for a write to ``path`` that failed with ``exc``: what failed, the free space
    there, and ``then`` (how to continue)."""
    if isinstance(exc, WriteFailed):
        path, exc = exc.path, exc.cause
    reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else brief(exc)
    if (isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)) or "No space left" in str(exc) or "StorageFull" in str(exc):
        return WriteFailed(f"could not write {path}: the disk is full ({free_space(path)}); {then}", Path(path), exc)
    # anything else (a folder that is not writable, a name too long, ...): the space is not the fix
    then = then.replace("free some space and ", "fix that and ")
    return WriteFailed(f"could not write {path}: {reason}; {then}", Path(path), exc)


def os_error_in(exc: BaseException) -> OSError | None:
    """The ``OSError`` behind ``exc`` (itself, or one it was raised from or during), if any:
    libraries such as ``datasets`` wrap a full disk in their own exception types."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, OSError):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


@contextlib.contextmanager
def os_errors(path: str | Path, then: str) -> Iterator[None]:
    """Turn an ``OSError`` raised in the body (or one wrapped by a library) into
    :func:`write_error`'s one line."""
    try:
        yield
    except Exception as exc:
        cause = os_error_in(exc)
        if cause is None or isinstance(exc, CapError):
            raise
        raise write_error(path, cause, then) from None


def _create_new(path: Path) -> int:
    """A descriptor on a file this call creates at ``path``: never an existing file, never
    through a link (a link planted at the name makes ``O_EXCL`` fail rather than be followed)."""
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)  # a leftover of a writer that was killed, or a link planted at the name
    return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a hidden temporary file and ``os.replace``, so a
    reader never sees a half-written file; creates the parent folder if needed. A failed write
    (a full disk) leaves the old file as it was and raises a :class:`CapError`.

    The temporary file is created anew (``O_EXCL | O_NOFOLLOW``) and renamed over ``path``,
    which replaces a link at ``path`` rather than writing into what it points to."""
    return write_bytes_atomic(path, text.encode())


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """:func:`write_text_atomic` for bytes (a picture)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with os_errors(path, "free some space and run the command again"):
            path.parent.mkdir(parents=True, exist_ok=True)
            if path.is_dir() and not path.is_symlink():
                raise CapError(f"cannot write {path}: a folder of that name is in the way; move it or choose another output folder")
            fd = _create_new(tmp)
            try:
                _write_all(fd, data)
            finally:
                os.close(fd)
            os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
    return path


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists (on this machine)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stale_work_folders(path: str | Path, kinds: tuple[str, ...]) -> list[Path]:
    """Hidden siblings ``.<name>.<kind>-<pid>`` of ``path`` left by processes that have died."""
    path = Path(path)
    out = []
    if not path.parent.is_dir():
        return out
    for kind in kinds:
        for p in path.parent.glob(f".{path.name}.{kind}-*"):
            pid = p.name.rsplit("-", 1)[-1]
            if pid.isdigit() and not pid_alive(int(pid)):
                out.append(p)
    return sorted(out)


def remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
    with contextlib.suppress(OSError):
        path.unlink()
