"""The final rename of a finished dataset folder over ``--out`` (:func:`move_into_place`) and what
finishes one that a killed process left (:func:`recover_swap`).

With ``--overwrite`` the previous dataset is moved aside to ``.<out>.old`` for the instant between
the two renames, then removed. Whatever an earlier run left under that name never blocks the next
one: a link (the previous ``--out`` was a link to a dataset elsewhere, or one was planted there)
is removed and never followed, so what it points to is kept; a file is removed; a folder is
removed, read-only subfolders included, unless ``--out`` is missing, in which case it is the
previous dataset of a run killed between the renames and is put back (datasets/README.md).
"""

from __future__ import annotations

import os
import shutil
import stat
from pathlib import Path

from cap_torch.atomic import remove_tree
from cap_torch.errors import CapError


def _trash(root: Path) -> Path:
    return root.with_name(f".{root.name}.old")


def _writable_and_retry(func, path, exc_info) -> None:
    """``shutil.rmtree``'s error handler: a folder without write permission (a dataset copied from
    a read-only share) is made writable and the removal tried again."""
    parent = os.path.dirname(path)
    try:
        os.chmod(parent, os.stat(parent).st_mode | stat.S_IWUSR | stat.S_IXUSR)
        if os.path.isdir(path) and not os.path.islink(path):
            os.chmod(path, os.stat(path).st_mode | stat.S_IRWXU)
        func(path)
    except OSError:
        pass  # what is left is named below


def discard(path: Path, root: Path) -> None:
    """Remove ``path`` (left beside ``root`` by an earlier ``--overwrite``): a link or a file is
    unlinked, never followed; a folder goes with everything in it."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, onerror=_writable_and_retry)
    else:
        remove_tree(path)
    if os.path.lexists(path):
        raise CapError(f"cannot remove {path}, left beside {root} by an earlier --overwrite; remove it by hand "
                       f"(`rm -rf {path}`) and run the command again")


def recover_swap(root: str | Path) -> None:
    """Finish what a process killed inside :func:`move_into_place` left: ``.<root>.old`` is put back
    when ``root`` is missing and it is a folder (the previous dataset), else removed."""
    root = Path(root)
    trash = _trash(root)
    if not os.path.lexists(trash):
        return
    if os.path.lexists(root) or trash.is_symlink() or not trash.is_dir():
        discard(trash, root)
    else:
        os.replace(trash, root)


def move_into_place(work: Path, root: Path, *, overwrite: bool) -> None:
    """Rename the finished folder ``work`` to ``root`` (replacing it only with ``overwrite``).

    ``root`` is checked again here, at the very end: a folder that appeared there while this
    one was written is never replaced without ``overwrite``. A ``root`` that is a link is
    replaced by the folder; the dataset it pointed to is left as it is.
    """
    if os.path.lexists(root) and not overwrite:
        remove_tree(work)
        raise CapError(
            f"{root} appeared while this recording ran (another writer?) and was kept; this recording "
            "was discarded. Choose another --out, or pass --overwrite to replace it"
        )
    if not os.path.lexists(root):
        os.replace(work, root)
        return
    trash = _trash(root)
    if os.path.lexists(trash):
        discard(trash, root)  # an earlier run's leftover never blocks this one
    os.replace(root, trash)
    os.replace(work, root)
    try:
        discard(trash, root)
    except CapError:
        pass  # the new dataset is in place; the next run removes what is left, or says what blocks it
