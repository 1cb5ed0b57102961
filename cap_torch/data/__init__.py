"""cap_torch datasets on disk: LeRobot datasets written and read offline.

- :mod:`~cap_torch.data.frames`: :class:`Frames`, a recording's frames as NumPy arrays, and
  :func:`split_by_object`;
- :mod:`~cap_torch.data.writer`: :class:`DatasetWriter`, the feature specs it writes
  (:func:`lerobot_features`), the default dataset card;
- :mod:`~cap_torch.data.swap`: the final rename (:func:`move_into_place`, :func:`recover_swap`),
  which a leftover ``.OUT.old`` never blocks;
- :mod:`~cap_torch.data.root`: the cheap first check of a folder (:func:`check_dataset_root`),
  :func:`read_json`, :func:`record_command`;
- :mod:`~cap_torch.data.reader`: :func:`load_frames` and the checks it makes first (every file,
  column and label: :func:`check_dataset`), PNG decoding;
- :mod:`~cap_torch.data.labels`: what a label column may hold (:func:`label_problem`);
- :mod:`~cap_torch.data.mapped`: images larger than memory, decoded once into a file and read
  on indexing (:class:`MappedImages`, ``load_frames(mapped=True)``);
- :mod:`~cap_torch.data.stats`: the image statistics and :func:`exact_stats`;
- :mod:`~cap_torch.data.identity`: :func:`dataset_identity`;
- :mod:`~cap_torch.data.offline`: lerobot kept off the Hub, :func:`datasets_cache`.
"""

from cap_torch.data.frames import Frames, object_split_rows, split_by_object
from cap_torch.data.identity import dataset_identity
from cap_torch.data.labels import label_problem
from cap_torch.data.mapped import MappedImages
from cap_torch.data.offline import datasets_cache
from cap_torch.data.reader import check_dataset, load_frames
from cap_torch.data.root import check_dataset_root, read_json, record_command
from cap_torch.data.stats import exact_stats, image_stats  # noqa: F401  (image_stats: tests/test_sim_record.py)
from cap_torch.data.swap import move_into_place, recover_swap
from cap_torch.data.writer import DatasetWriter, lerobot_features

__all__ = [
    "DatasetWriter",
    "Frames",
    "MappedImages",
    "check_dataset",
    "check_dataset_root",
    "dataset_identity",
    "datasets_cache",
    "exact_stats",
    "label_problem",
    "lerobot_features",
    "load_frames",
    "move_into_place",
    "read_json",
    "record_command",
    "recover_swap",
    "object_split_rows",
    "split_by_object",
]
