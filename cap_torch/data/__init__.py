"""cap_torch datasets on disk: LeRobot datasets written and read offline (:mod:`cap_torch.data.reader`)."""

from cap_torch.data.reader import (
    DatasetWriter,
    Frames,
    _image_stats,  # noqa: F401  (tests/test_sim_record.py checks it)
    check_dataset_root,
    dataset_identity,
    datasets_cache,
    exact_stats,
    label_problem,
    lerobot_features,
    load_frames,
    move_into_place,
    read_json,
    record_command,
    recover_swap,
    split_by_object,
)

__all__ = [
    "DatasetWriter",
    "Frames",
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
    "split_by_object",
]
