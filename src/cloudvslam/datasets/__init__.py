"""Dataset readers behind one interface, and the registry that detects the layout of a path."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

from cloudvslam.datasets.bag import BagDataset
from cloudvslam.datasets.base import Dataset, FrameSelection, iter_frames
from cloudvslam.datasets.intrinsics import Intrinsics
from cloudvslam.datasets.rig import RIG_FILE, read_rig_file, write_rig_file
from cloudvslam.datasets.rosbag import RosbagDataset
from cloudvslam.datasets.rosbag2 import Rosbag2Dataset
from cloudvslam.datasets.seven_scenes import SevenScenesDataset
from cloudvslam.datasets.tum import TumDataset
from cloudvslam.errors import DatasetError
from cloudvslam.types import CameraRig


class DatasetReader(Protocol):
    """A registered reader class: its layout's hint, its detection and its constructor."""

    layout_hint: str

    def detect(self, path: Path) -> bool: ...

    def __call__(
        self, path: Path, intrinsics: Intrinsics | None = None, *, rig: CameraRig | None = None
    ) -> Dataset: ...


# Explicit registry: format name -> reader class.
DATASET_FORMATS: dict[str, DatasetReader] = {
    TumDataset.format_name: TumDataset,
    SevenScenesDataset.format_name: SevenScenesDataset,
    RosbagDataset.format_name: RosbagDataset,
    Rosbag2Dataset.format_name: Rosbag2Dataset,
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
    path: Path,
    intrinsics: Intrinsics | None = None,
    format_name: str | None = None,
    rig: CameraRig | Path | None = None,
    bag: dict[str, str] | None = None,
) -> Dataset:
    """Open a dataset, detecting its layout unless ``format_name`` is given.

    Args:
        path: The dataset folder (or bag).
        intrinsics: Replaces the colour camera of the reader's rig.
        format_name: The layout, when it is not to be detected.
        rig: Replaces the reader's rig: a ``CameraRig``, or a rig file (``datasets.rig``).
        bag: Options of a bag reader (``BagDataset``: topic names, ``pose_source``, the TF
            chain's frames); an error for any other layout.

    Raises:
        DatasetError: On an unknown layout, a missing file or a malformed line.
    """
    name = format_name or detect_format(path)
    if name not in DATASET_FORMATS:
        raise DatasetError(f"unknown dataset format {name!r}; known: {', '.join(DATASET_FORMATS)}")
    options: dict = {"intrinsics": intrinsics}
    if bag:
        reader = DATASET_FORMATS[name]
        if not (isinstance(reader, type) and issubclass(reader, BagDataset)):
            given = ", ".join(sorted(bag))
            raise DatasetError(f"{path} is a {name} dataset; bag options ({given}) apply to bags")
        options.update(bag)
    if rig is not None:
        options["rig"] = rig if isinstance(rig, CameraRig) else read_rig_file(Path(rig))
    return DATASET_FORMATS[name](Path(path), **options)


__all__ = [
    "DATASET_FORMATS",
    "RIG_FILE",
    "Dataset",
    "FrameSelection",
    "Intrinsics",
    "RosbagDataset",
    "SevenScenesDataset",
    "TumDataset",
    "detect_format",
    "iter_frames",
    "open_dataset",
    "read_rig_file",
    "write_rig_file",
]
