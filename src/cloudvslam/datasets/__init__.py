"""Dataset readers behind one interface, and the registry that detects the layout of a path."""

from __future__ import annotations

from pathlib import Path

from cloudvslam.datasets.base import Dataset, FrameSelection, iter_frames
from cloudvslam.datasets.intrinsics import Intrinsics
from cloudvslam.datasets.rosbag import RosbagDataset
from cloudvslam.datasets.seven_scenes import SevenScenesDataset
from cloudvslam.datasets.tum import TumDataset
from cloudvslam.errors import DatasetError

# Explicit registry: format name -> reader class. Later readers (ROS bags) register here.
DATASET_FORMATS: dict[str, type] = {
    TumDataset.format_name: TumDataset,
    SevenScenesDataset.format_name: SevenScenesDataset,
    RosbagDataset.format_name: RosbagDataset,
}


def detect_format(path: Path) -> str:
    """The registered format name whose reader recognises ``path``.

    Raises:
        DatasetError: If the path is missing, or no format (or more than one) matches.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file or folder")
    matches = [name for name, reader in DATASET_FORMATS.items() if reader.detect(path)]
    if not matches:
        expected = "; ".join(
            f"{name} ({reader.layout_hint})" for name, reader in DATASET_FORMATS.items()
        )
        raise DatasetError(f"{path}: not a known dataset layout. Expected one of: {expected}")
    if len(matches) > 1:
        raise DatasetError(f"{path}: ambiguous layout, looks like {', '.join(matches)}")
    return matches[0]


def open_dataset(
    path: Path, intrinsics: Intrinsics | None = None, format_name: str | None = None
) -> Dataset:
    """Open a dataset, detecting its layout unless ``format_name`` is given.

    Raises:
        DatasetError: On an unknown layout, a missing file or a malformed line.
    """
    name = format_name or detect_format(path)
    if name not in DATASET_FORMATS:
        raise DatasetError(f"unknown dataset format {name!r}; known: {', '.join(DATASET_FORMATS)}")
    return DATASET_FORMATS[name](Path(path), intrinsics=intrinsics)


__all__ = [
    "DATASET_FORMATS",
    "Dataset",
    "FrameSelection",
    "Intrinsics",
    "RosbagDataset",
    "SevenScenesDataset",
    "TumDataset",
    "detect_format",
    "iter_frames",
    "open_dataset",
]
