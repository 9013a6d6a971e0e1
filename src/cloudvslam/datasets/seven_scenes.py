"""The Microsoft 7-Scenes per-frame layout, one folder per sequence:
``frame-XXXXXX.color.png|jpg``, ``frame-XXXXXX.depth.png`` and ``frame-XXXXXX.pose.txt``.

As published with the dataset (J. Shotton et al., "Scene Coordinate Regression Forests for
Camera Relocalization in RGB-D Images", CVPR 2013): depth is uint16 millimetres with 0 and
65535 invalid, each pose file is a 4x4 camera-to-world matrix, frames are 30 Hz without
timestamps, the camera has fx = fy = 585, cx = 320, cy = 240.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import ClassVar

import numpy as np

from cloudvslam.datasets.base import (
    check_frame_size,
    image_size,
    read_color,
    read_depth,
    read_text_file,
)
from cloudvslam.datasets.intrinsics import Intrinsics
from cloudvslam.errors import DatasetError
from cloudvslam.geometry import is_rigid
from cloudvslam.types import Frame

DEPTH_UNITS_PER_METRE = 1000.0
INVALID_DEPTH = (0, 65535)
FRAME_RATE_HZ = 30
DEFAULT_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0)
MAX_POSE_VALUE = 1e9  # metres; beyond is corruption
_COLOR_PATTERN = re.compile(r"^frame-(\d{6})\.color\.(png|jpg)$")


class SevenScenesDataset:
    """A folder of 7-Scenes frames (one ``seq-XX`` folder, or a flat copy of one).

    Args:
        path: The folder holding ``frame-000000.color.png`` (or ``.jpg``) and its siblings.
        intrinsics: Overrides the published camera.
    """

    format_name: ClassVar[str] = "7scenes"
    layout_hint: ClassVar[str] = (
        "frame-XXXXXX.color.png|jpg, frame-XXXXXX.depth.png, frame-XXXXXX.pose.txt"
    )

    def __init__(self, path: Path, intrinsics: Intrinsics | None = None) -> None:
        self.path = Path(path)
        colors: dict[int, Path] = {}
        for entry in self.path.iterdir():
            match = _COLOR_PATTERN.match(entry.name)
            if match:
                colors[int(match.group(1))] = entry
        if not colors:
            raise DatasetError(
                f"{self.path}: no frame-XXXXXX.color.png|jpg; expected the 7-Scenes layout"
            )
        self._numbers = sorted(colors)
        self._colors = [colors[number] for number in self._numbers]
        self.has_depth = self._depth_path(0).is_file()
        self._poses: dict[int, np.ndarray | None] = {}
        width, height = image_size(self._colors[0])
        self.camera = (intrinsics or DEFAULT_INTRINSICS).camera(width, height)

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and any(_COLOR_PATTERN.match(entry.name) for entry in path.iterdir())

    def __len__(self) -> int:
        return len(self._numbers)

    def timestamp_ns(self, index: int) -> int:
        return round(self._numbers[index] * 1_000_000_000 / FRAME_RATE_HZ)

    def ground_truth(self, index: int) -> np.ndarray | None:
        if index not in self._poses:
            self._poses[index] = self._read_pose(index)
        pose = self._poses[index]
        return None if pose is None else pose.copy()

    def load_frame(self, index: int, *, with_depth: bool = True) -> Frame:
        depth = None
        if with_depth and self._depth_path(index).is_file():
            depth = read_depth(self._depth_path(index), DEPTH_UNITS_PER_METRE, INVALID_DEPTH)
        color = read_color(self._colors[index])
        check_frame_size(color, self.camera, str(self._colors[index]))
        return Frame(
            index=index,
            timestamp_ns=self.timestamp_ns(index),
            color_bgr=color,
            camera=self.camera,
            depth_m=depth,
            world_from_cam=self.ground_truth(index),
            source=str(self._colors[index]),
        )

    def _stem(self, index: int) -> Path:
        return self.path / f"frame-{self._numbers[index]:06d}"

    def _depth_path(self, index: int) -> Path:
        return self._stem(index).with_name(self._stem(index).name + ".depth.png")

    def _read_pose(self, index: int) -> np.ndarray | None:
        path = self._stem(index).with_name(self._stem(index).name + ".pose.txt")
        return read_pose_file(path) if path.is_file() else None


def read_pose_file(path: Path) -> np.ndarray:
    """A 7-Scenes ``frame-XXXXXX.pose.txt``: a 4x4 camera-to-world matrix, one row per line.

    Raises:
        DatasetError: Naming the file and the line, if it is not UTF-8 text of four rows of
            four finite numbers (within +-1e9) forming a rigid transform.
    """
    rows = []
    for number, line in enumerate(read_text_file(path, "pose file").splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split()
        try:
            values = [float(value) for value in fields]
        except ValueError:
            raise DatasetError(
                f"{path}:{number}: expected 4 numbers, got {line.strip()[:80]!r}"
            ) from None
        if len(values) != 4:
            raise DatasetError(f"{path}:{number}: expected 4 numbers, got {len(values)}")
        if not all(abs(value) <= MAX_POSE_VALUE for value in values):
            raise DatasetError(
                f"{path}:{number}: values must be finite numbers within +-{MAX_POSE_VALUE:.0e}"
            )
        rows.append(values)
        if len(rows) > 4:
            break
    if len(rows) != 4:
        raise DatasetError(f"{path}: expected a 4x4 matrix, got {len(rows)} rows")
    pose = np.array(rows, dtype=np.float64)
    if not is_rigid(pose):
        raise DatasetError(f"{path}: not a rigid camera-to-world transform")
    return pose
