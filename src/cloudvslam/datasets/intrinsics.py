"""Where a sequence's camera intrinsics come from: a flag, ``camera.json``, or published values."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from cloudvslam.datasets.base import read_text_file
from cloudvslam.errors import DatasetError
from cloudvslam.types import Camera

CAMERA_FILE = "camera.json"
MAX_SIDE = 100_000  # pixels
MAX_INTRINSIC = 1e7  # pixels: a focal length or principal point beyond this is a typo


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
            ValueError: If there are not four finite numbers with positive focal lengths.
        """
        try:
            values = [float(part) for part in text.replace(" ", "").split(",")]
        except ValueError:
            raise ValueError(f"intrinsics {text[:80]!r} are not four numbers fx,fy,cx,cy") from None
        if len(values) != 4:
            raise ValueError(f"intrinsics {text[:80]!r} are not four numbers fx,fy,cx,cy")
        problem = intrinsics_problem(*values)
        if problem:
            raise ValueError(f"intrinsics {text[:80]!r}: {problem}")
        return cls(*values)

    def camera(self, width: int, height: int) -> Camera:
        """The camera with these intrinsics for images of ``width`` x ``height`` pixels."""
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


def intrinsics_problem(fx: float, fy: float, cx: float, cy: float) -> str | None:
    """What is wrong with these intrinsics (in pixels), or None when they are usable."""
    if not all(math.isfinite(value) for value in (fx, fy, cx, cy)):
        return "every value must be finite"
    if fx <= 0 or fy <= 0:
        return "focal lengths must be positive"
    if max(fx, fy, abs(cx), abs(cy)) > MAX_INTRINSIC:
        return f"values beyond {MAX_INTRINSIC:.0e} pixels are not a camera"
    return None


def read_camera_file(path: Path) -> Camera:
    """Read a ``camera.json`` written by ``write_camera_file``.

    Raises:
        DatasetError: If the file is not UTF-8 JSON with integer ``width`` and ``height`` in
            1..100000, positive finite ``fx``, ``fy`` and finite ``cx``, ``cy``.
    """
    expected = "expected JSON with width, height, fx, fy, cx, cy"
    text = read_text_file(path, "camera file")
    try:
        fields = json.loads(text)
    except (ValueError, RecursionError) as error:
        raise DatasetError(f"{path}: {expected} ({str(error)[:200]})") from None
    if not isinstance(fields, dict):
        raise DatasetError(f"{path}: {expected}, got a JSON {type(fields).__name__}")
    missing = [name for name in ("width", "height", "fx", "fy", "cx", "cy") if name not in fields]
    if missing:
        raise DatasetError(f"{path}: {expected}; missing {', '.join(missing)}")
    size = []
    for name in ("width", "height"):
        value = fields[name]
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= MAX_SIDE:
            raise DatasetError(f"{path}: {name} {value!r} is not an integer in 1..{MAX_SIDE}")
        size.append(value)
    values = []
    for name in ("fx", "fy", "cx", "cy"):
        value = fields[name]
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise DatasetError(f"{path}: {name} {value!r} is not a number")
        values.append(float(value))
    problem = intrinsics_problem(*values)
    if problem:
        raise DatasetError(f"{path}: {problem} (fx, fy, cx, cy = {values})")
    return Camera(size[0], size[1], *values)
