"""lerobot and ``datasets`` kept offline and out of the home folder.

Importing this module sets ``HF_HUB_OFFLINE`` and ``HF_DATASETS_OFFLINE`` unless they are set
already; :func:`datasets_cache` sends the copy ``datasets`` makes of a dataset to a folder that is
removed afterwards, and :func:`quiet_datasets` turns its progress bars off.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

# lerobot reaches for the Hub when a local dataset looks incomplete; cap_torch never downloads.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def quiet_datasets() -> None:
    import datasets

    datasets.disable_progress_bars()


@contextlib.contextmanager
def datasets_cache(folder: Path):
    """Point the ``datasets`` library's cache at ``folder`` (removed afterwards) instead of the
    home folder, where every new dataset path would add a copy of the dataset."""
    import datasets

    before = datasets.config.HF_DATASETS_CACHE
    datasets.config.HF_DATASETS_CACHE = Path(folder)
    try:
        yield
    finally:
        datasets.config.HF_DATASETS_CACHE = before
        shutil.rmtree(folder, ignore_errors=True)
