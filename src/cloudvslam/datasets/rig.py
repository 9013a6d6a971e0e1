"""The camera rig file (``rig.json``): a sensor's colour and depth cameras, their extrinsic and
which camera the dataset's poses describe. Our addition to a dataset folder (as
``camera.json`` is for the TUM layout), and the ``--rig`` option of the commands.

    {
      "color": {"width": 640, "height": 480, "fx": 532.4, "fy": 532.8, "cx": 319.8,
                "cy": 240.0, "k1": -0.133, "k2": 0.088},
      "depth": {"width": 640, "height": 480, "fx": 585.0, "fy": 585.0, "cx": 320.0,
                "cy": 240.0},
      "color_from_depth": [[1, 0, 0, -0.0256], [0, 1, 0, 0.0001], [0, 0, 1, 0.002],
                           [0, 0, 0, 1]],
      "poses_of": "depth"
    }

``depth`` null (or absent) means the depth images are registered to colour already;
``color_from_depth`` (row-major 4 x 4, metres) null means identity; ``poses_of`` is ``color``
(default) or ``depth``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cloudvslam.datasets.base import read_json_file
from cloudvslam.datasets.intrinsics import camera_fields, camera_from_fields
from cloudvslam.errors import DatasetError
from cloudvslam.types import POSES_OF, CameraRig

RIG_FILE = "rig.json"
_FIELDS = ("color", "depth", "color_from_depth", "poses_of")


def rig_fields(rig: CameraRig) -> dict:
    """A rig as the JSON object of ``rig.json``."""
    return {
        "color": camera_fields(rig.color),
        "depth": None if rig.depth is None else camera_fields(rig.depth),
        "color_from_depth": None
        if rig.color_from_depth is None
        else np.asarray(rig.color_from_depth).tolist(),
        "poses_of": rig.poses_of,
    }


def write_rig_file(path: Path, rig: CameraRig) -> None:
    """Write a rig file (``rig.json``)."""
    Path(path).write_text(json.dumps(rig_fields(rig), indent=2) + "\n")


def read_rig_file(path: Path) -> CameraRig:
    """Read a rig file.

    Raises:
        DatasetError: Naming the file and the field, if it is not UTF-8 JSON of a valid rig
            (cameras as in ``camera.json``, a finite rigid 4 x 4 ``color_from_depth``,
            ``poses_of`` color or depth).
    """
    return rig_from_fields(read_json_file(Path(path), "rig file"), str(path))


def rig_from_fields(fields: object, where: str) -> CameraRig:
    """A rig from the JSON object of ``rig.json``.

    Raises:
        DatasetError: As for ``read_rig_file``.
    """
    if not isinstance(fields, dict):
        raise DatasetError(f"{where}: expected a JSON object with {', '.join(_FIELDS)}")
    unknown = set(fields) - set(_FIELDS)
    if unknown:
        raise DatasetError(f"{where}: unknown rig fields {', '.join(sorted(unknown))}")
    if "color" not in fields:
        raise DatasetError(f"{where}: the rig needs a color camera")
    color = camera_from_fields(fields["color"], f"{where}: color")
    depth = None
    if fields.get("depth") is not None:
        depth = camera_from_fields(fields["depth"], f"{where}: depth")
    transform = None
    if fields.get("color_from_depth") is not None:
        values = fields["color_from_depth"]
        try:
            transform = np.array(values, dtype=np.float64)
        except (TypeError, ValueError):
            transform = None
        if transform is None or transform.shape != (4, 4):
            raise DatasetError(f"{where}: color_from_depth must be 4 rows of 4 numbers")
    poses_of = fields.get("poses_of", "color")
    if poses_of not in POSES_OF:
        raise DatasetError(f"{where}: poses_of {poses_of!r} is not one of {', '.join(POSES_OF)}")
    try:
        return CameraRig(color, depth, transform, poses_of)
    except ValueError as error:
        raise DatasetError(f"{where}: {error}") from None
