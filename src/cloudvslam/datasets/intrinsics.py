"""Where a sequence's camera intrinsics come from: a flag, ``camera.json``, or published values.

Distortion coefficients follow OpenCV's order ``k1, k2, p1, p2, k3`` (``types.Camera``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from cloudvslam.datasets.base import read_json_file
from cloudvslam.errors import DatasetError
from cloudvslam.types import Camera

CAMERA_FILE = "camera.json"
MAX_SIDE = 100_000  # pixels
MAX_INTRINSIC = 1e7  # pixels: a focal length or principal point beyond this is a typo
MAX_DISTORTION = 1e3  # a distortion coefficient beyond this is a typo
DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3")
_FLAG_FORM = "fx,fy,cx,cy[,k1,k2[,p1,p2[,k3]]]"


@dataclass(frozen=True)
class Intrinsics:
    """Focal lengths and principal point in pixels, and lens distortion, without an image size.

    Distortion (``k1, k2, p1, p2, k3``, OpenCV's model) defaults to none.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Intrinsics:
        """Parse ``"fx,fy,cx,cy[,k1,k2[,p1,p2[,k3]]]"`` (the ``--intrinsics`` flag).

        Raises:
            ValueError: If there are not 4, 6, 8 or 9 finite numbers with positive focal
                lengths.
        """
        try:
            values = [float(part) for part in text.replace(" ", "").split(",")]
        except ValueError:
            raise ValueError(f"intrinsics {text[:80]!r} are not numbers {_FLAG_FORM}") from None
        if len(values) not in (4, 6, 8, 9):
            raise ValueError(f"intrinsics {text[:80]!r} are not numbers {_FLAG_FORM}")
        problem = intrinsics_problem(*values[:4]) or distortion_problem(values[4:])
        if problem:
            raise ValueError(f"intrinsics {text[:80]!r}: {problem}")
        return cls(*values)

    @classmethod
    def of(cls, camera: Camera) -> Intrinsics:
        """The intrinsics of a camera (its size dropped)."""
        return cls(
            camera.fx, camera.fy, camera.cx, camera.cy, *(float(v) for v in camera.distortion)
        )

    def camera(self, width: int, height: int) -> Camera:
        """The camera with these intrinsics for images of ``width`` x ``height`` pixels."""
        return Camera(
            width,
            height,
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.k1,
            self.k2,
            self.p1,
            self.p2,
            self.k3,
        )


def camera_fields(camera: Camera) -> dict:
    """A camera as the JSON fields of ``camera.json`` (distortion only when it has some)."""
    fields: dict = {
        "width": camera.width,
        "height": camera.height,
        "fx": camera.fx,
        "fy": camera.fy,
        "cx": camera.cx,
        "cy": camera.cy,
    }
    if camera.has_distortion:
        fields.update(zip(DISTORTION_NAMES, camera.distortion.tolist(), strict=True))
    return fields


def write_camera_file(folder: Path, camera: Camera) -> None:
    """Write ``camera.json`` (our addition to the TUM layout, used by ``cloudvslam synth``)."""
    (folder / CAMERA_FILE).write_text(json.dumps(camera_fields(camera), indent=2) + "\n")


def intrinsics_problem(fx: float, fy: float, cx: float, cy: float) -> str | None:
    """What is wrong with these intrinsics (in pixels), or None when they are usable."""
    if not all(math.isfinite(value) for value in (fx, fy, cx, cy)):
        return "every value must be finite"
    if fx <= 0 or fy <= 0:
        return "focal lengths must be positive"
    if max(fx, fy, abs(cx), abs(cy)) > MAX_INTRINSIC:
        return f"values beyond {MAX_INTRINSIC:.0e} pixels are not a camera"
    return None


def distortion_problem(values: list[float]) -> str | None:
    """What is wrong with distortion coefficients, or None when they are usable."""
    if not all(math.isfinite(value) and abs(value) <= MAX_DISTORTION for value in values):
        return f"distortion coefficients must be finite numbers within +-{MAX_DISTORTION:g}"
    return None


def read_camera_file(path: Path) -> Camera:
    """Read a ``camera.json`` written by ``write_camera_file``.

    Raises:
        DatasetError: If the file is not UTF-8 JSON with integer ``width`` and ``height`` in
            1..100000, positive finite ``fx``, ``fy``, finite ``cx``, ``cy`` and optional
            finite ``k1``, ``k2``, ``p1``, ``p2``, ``k3``.
    """
    expected = "expected JSON with width, height, fx, fy, cx, cy"
    return camera_from_fields(read_json_file(path, "camera file", expected), str(path))


def camera_from_fields(fields: object, where: str) -> Camera:
    """A camera from the JSON object of ``camera.json`` (also a camera of a rig file).

    Raises:
        DatasetError: Naming ``where`` and the field, as for ``read_camera_file``.
    """
    expected = "expected JSON with width, height, fx, fy, cx, cy"
    if not isinstance(fields, dict):
        raise DatasetError(f"{where}: {expected}, got a JSON {type(fields).__name__}")
    missing = [name for name in ("width", "height", "fx", "fy", "cx", "cy") if name not in fields]
    if missing:
        raise DatasetError(f"{where}: {expected}; missing {', '.join(missing)}")
    unknown = set(fields) - {"width", "height", "fx", "fy", "cx", "cy", *DISTORTION_NAMES}
    if unknown:
        raise DatasetError(f"{where}: unknown camera fields {', '.join(sorted(unknown))}")
    size = []
    for name in ("width", "height"):
        value = fields[name]
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= MAX_SIDE:
            raise DatasetError(f"{where}: {name} {value!r} is not an integer in 1..{MAX_SIDE}")
        size.append(value)
    values = []
    for name in ("fx", "fy", "cx", "cy", *DISTORTION_NAMES):
        value = fields.get(name, 0.0)
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise DatasetError(f"{where}: {name} {value!r} is not a number")
        values.append(float(value))
    problem = intrinsics_problem(*values[:4]) or distortion_problem(values[4:])
    if problem:
        raise DatasetError(f"{where}: {problem} (fx, fy, cx, cy, k1, k2, p1, p2, k3 = {values})")
    return Camera(size[0], size[1], *values)
