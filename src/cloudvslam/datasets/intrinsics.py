"""Where a sequence's camera intrinsics come from: a flag, ``camera.json``, or published values."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from cloudvslam.errors import DatasetError
from cloudvslam.types import Camera

CAMERA_FILE = "camera.json"


@dataclass(frozen=True)
class Intrinsics:
    """Focal lengths and principal point in pixels, without an image size."""

    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def parse(cls, text: str) -> Intrinsics:
        """Parse ``"fx,fy,cx,cy"`` (the ``--intrinsics`` flag).

        Raises:
            ValueError: If there are not four positive focal lengths / finite numbers.
        """
        try:
            values = [float(part) for part in text.replace(" ", "").split(",")]
        except ValueError:
            raise ValueError(f"intrinsics {text!r} are not four numbers fx,fy,cx,cy") from None
        if len(values) != 4:
            raise ValueError(f"intrinsics {text!r} are not four numbers fx,fy,cx,cy")
        if values[0] <= 0 or values[1] <= 0:
            raise ValueError(f"intrinsics {text!r}: focal lengths must be positive")
        return cls(*values)

    def camera(self, width: int, height: int) -> Camera:
        return Camera(width, height, self.fx, self.fy, self.cx, self.cy)


def write_camera_file(folder: Path, camera: Camera) -> None:
    """Write ``camera.json`` (our addition to the TUM layout, used by ``cloudvslam synth``)."""
    fields = {
        "width": camera.width,
        "height": camera.height,
        "fx": camera.fx,
        "fy": camera.fy,
        "cx": camera.cx,
        "cy": camera.cy,
    }
    (folder / CAMERA_FILE).write_text(json.dumps(fields, indent=2) + "\n")


def read_camera_file(path: Path) -> Camera:
    """Read a ``camera.json`` written by ``write_camera_file``.

    Raises:
        DatasetError: If the file is not JSON with the six numeric fields.
    """
    try:
        fields = json.loads(path.read_text())
        return Camera(
            width=int(fields["width"]),
            height=int(fields["height"]),
            fx=float(fields["fx"]),
            fy=float(fields["fy"]),
            cx=float(fields["cx"]),
            cy=float(fields["cy"]),
        )
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise DatasetError(
            f"{path}: expected JSON with width, height, fx, fy, cx, cy ({error})"
        ) from None
