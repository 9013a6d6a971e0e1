"""The results folder of a run: trajectory, per-frame log, metrics, effective config, plot.

Files:
    trajectory.txt  TUM trajectory of the localized frames (``timestamp tx ty tz qx qy qz qw``).
    frames.csv      One row per query frame (dropped and lost frames included); the last 27
                    columns hold the pose's covariance (empty without one): six standard
                    deviations ``sigma_x_m`` ... ``sigma_rz_rad`` and the 21 entries of its
                    upper triangle, ``cov_x_x``, ``cov_x_y``, ... ``cov_rz_rz`` (ROS's
                    PoseWithCovariance order and convention, metres and radians).
    metrics.json    The evaluation (when ground truth exists), run statistics, and which
                    camera the poses describe (``trajectory``: ``pose_convention``).
    config.json     The effective settings, database and dataset of the run.
    trajectory.png  Top-down plot of ground truth and estimate.

Poses in files are in the dataset's convention (the camera its ground truth describes: for
7-Scenes the depth camera), converted from the colour camera's through the dataset's
``CameraRig``, so that any evaluator compares them with that ground truth directly. A
front-end that knows no rig (a ROS camera) writes the colour camera's, and says so;
``evaluate`` converts them into the ground truth's convention.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cloudvslam.datasets.base import (
    format_timestamp,
    parse_timestamp_ns,
    read_json_file,
    read_text_file,
)
from cloudvslam.datasets.tum import read_trajectory, write_trajectory
from cloudvslam.errors import DatasetError
from cloudvslam.geometry import is_rigid, pose_from_tum, tum_from_pose
from cloudvslam.types import (
    COVARIANCE_AXES,
    TIMING_STAGES,
    CameraRig,
    LocalizationResult,
    PoseSource,
    Stage,
    Status,
)

TRAJECTORY_FILE = "trajectory.txt"
FRAME_LOG_FILE = "frames.csv"
METRICS_FILE = "metrics.json"
CONFIG_FILE = "config.json"
PLOT_FILE = "trajectory.png"
TRAJECTORY_SECTION = "trajectory"  # metrics.json: the camera its poses describe
_MAX_VALUE = 1e12  # pose values and timings beyond this are corruption

TIMING_COLUMNS = (*TIMING_STAGES, "end_to_end")
POSE_COLUMNS = ("tx", "ty", "tz", "qx", "qy", "qz", "qw")
SIGMA_COLUMNS = tuple(
    f"sigma_{axis}_{'m' if index < 3 else 'rad'}" for index, axis in enumerate(COVARIANCE_AXES)
)
_UPPER_TRIANGLE = tuple((row, column) for row in range(6) for column in range(row, 6))
COVARIANCE_COLUMNS = tuple(
    f"cov_{COVARIANCE_AXES[row]}_{COVARIANCE_AXES[column]}" for row, column in _UPPER_TRIANGLE
)
FRAME_LOG_COLUMNS = (
    "frame_index",
    "timestamp",
    "status",
    "stage",
    "rounds",
    "landmarks_searched",
    "pairs",
    "best_landmark",
    "inliers",
    "matches",
    "features",
    "pose_source",
    *(f"{name}_ms" for name in TIMING_COLUMNS),
    "dropped",
    "partial",
    "retries",
    *POSE_COLUMNS,
    "workers",
    "message",
    *SIGMA_COLUMNS,
    *COVARIANCE_COLUMNS,
)
# Absent from logs written before they existed.
OPTIONAL_COLUMNS = ("pairs", *SIGMA_COLUMNS, *COVARIANCE_COLUMNS)


def write_frame_log(
    path: Path, results: Sequence[LocalizationResult], rig: CameraRig | None = None
) -> None:
    """Write the per-frame log as CSV with a header row.

    Args:
        rig: The dataset's rig: poses are written in its convention (None: as they are).
    """
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(FRAME_LOG_COLUMNS)
        for result in results:
            pose = (
                tum_from_pose(_in_dataset_convention(result.world_from_cam, rig))
                if result.world_from_cam is not None
                else [""] * 7
            )
            writer.writerow(
                [
                    result.frame_index,
                    format_timestamp(result.timestamp_ns),
                    result.status.value,
                    result.stage.value,
                    result.rounds,
                    result.landmarks_searched,
                    result.descriptor_pairs,
                    "" if result.best_landmark_id is None else result.best_landmark_id,
                    result.inliers,
                    result.matches,
                    result.num_features,
                    result.pose_source.value,
                    *(_format_ms(result.timings_ms.get(name)) for name in TIMING_COLUMNS),
                    int(result.status is Status.DROPPED),
                    int(result.partial),
                    result.retries,
                    *(value if value == "" else f"{value:.9f}" for value in pose),
                    result.workers,
                    result.message,
                    *_covariance_cells(result, rig),
                ]
            )


def _covariance_cells(result: LocalizationResult, rig: CameraRig | None) -> list[str]:
    """The 27 covariance cells of a row: standard deviations, then the upper triangle."""
    if result.world_covariance is None or result.world_from_cam is None:
        return [""] * (len(SIGMA_COLUMNS) + len(COVARIANCE_COLUMNS))
    covariance = _covariance_in_dataset_convention(
        result.world_from_cam, result.world_covariance, rig
    )
    sigmas = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    upper = [covariance[row, column] for row, column in _UPPER_TRIANGLE]
    return [f"{value:.9e}" for value in (*sigmas, *upper)]


def _covariance_in_dataset_convention(
    world_from_color: np.ndarray, covariance: np.ndarray, rig: CameraRig | None
) -> np.ndarray:
    """The colour camera's pose covariance (ROS convention) as that of the dataset's camera.

    The dataset's camera is fixed to the colour camera (``world_from_color @
    color_from_depth``): a rotation ``d_theta`` of the colour camera about its world-frame
    axes turns the lever arm ``p = R color_from_depth.t`` with it, so the dataset camera's
    centre moves by ``d_c + d_theta x p``; its rotation error is the same.
    """
    if rig is None or rig.identity_convention or rig.color_from_depth is None:
        return covariance
    lever = world_from_color[:3, :3] @ rig.color_from_depth[:3, 3]
    jacobian = np.eye(6)
    jacobian[:3, 3:] = -np.array(
        [[0.0, -lever[2], lever[1]], [lever[2], 0.0, -lever[0]], [-lever[1], lever[0], 0.0]]
    )
    moved = jacobian @ covariance @ jacobian.T
    return 0.5 * (moved + moved.T)


def read_frame_log(path: Path) -> list[LocalizationResult]:
    """Read a per-frame log written by ``write_frame_log``.

    Raises:
        DatasetError: If the file is missing, not UTF-8, lacks columns, or a row is malformed
            (naming the line).
    """
    text = read_text_file(Path(path), "frame log")
    results = []
    reader = csv.DictReader(io.StringIO(text, newline=""))
    try:
        fieldnames = reader.fieldnames or ()
    except csv.Error as error:
        raise DatasetError(f"{path}:1: not a CSV header ({error})") from None
    missing = set(FRAME_LOG_COLUMNS) - set(fieldnames) - set(OPTIONAL_COLUMNS)
    if missing:
        raise DatasetError(
            f"{path}: not a cloudvslam frame log (missing {', '.join(sorted(missing))})"
        )
    number = 1
    try:
        for row in reader:
            number = reader.line_num
            results.append(_parse_row(row))
    except csv.Error as error:
        # The line being read when csv gave up is the one after those it counted.
        raise DatasetError(f"{path}:{reader.line_num + 1}: not CSV ({error})") from None
    except (ValueError, KeyError, TypeError) as error:
        raise DatasetError(f"{path}:{number}: malformed row ({str(error)[:200]})") from None
    return results


def _parse_row(raw: dict[str, str | None]) -> LocalizationResult:
    if None in raw or any(value is None for value in raw.values()):
        raise ValueError(f"expected {len(FRAME_LOG_COLUMNS)} columns")
    row = {name: value for name, value in raw.items() if value is not None}  # all of them
    pose = None
    if row["tx"]:
        values = np.array([_finite(row[name], name) for name in POSE_COLUMNS])
        pose = pose_from_tum(values)
    return LocalizationResult(
        world_covariance=_parse_covariance(row),
        frame_index=_integer(row["frame_index"], "frame_index"),
        timestamp_ns=parse_timestamp_ns(row["timestamp"]),
        status=Status(row["status"]),
        stage=Stage(row["stage"]),
        rounds=_integer(row["rounds"], "rounds"),
        landmarks_searched=_integer(row["landmarks_searched"], "landmarks_searched"),
        descriptor_pairs=_integer(row.get("pairs") or "0", "pairs"),
        best_landmark_id=_integer(row["best_landmark"], "best_landmark")
        if row["best_landmark"]
        else None,
        inliers=_integer(row["inliers"], "inliers"),
        matches=_integer(row["matches"], "matches"),
        num_features=_integer(row["features"], "features"),
        world_from_cam=pose,
        pose_source=PoseSource(row["pose_source"]),
        timings_ms={
            name: _finite(row[f"{name}_ms"], f"{name}_ms")
            for name in TIMING_COLUMNS
            if row[f"{name}_ms"]
        },
        partial=row["partial"] == "1",
        retries=_integer(row["retries"], "retries"),
        workers=row["workers"],
        message=row["message"],
    )


def _parse_covariance(row: dict[str, str]) -> np.ndarray | None:
    """The (6, 6) covariance of a row (its upper triangle mirrored), None where the row has
    none (or the log predates the columns)."""
    cells = [row.get(name, "") for name in COVARIANCE_COLUMNS]
    if not any(cells):
        return None
    covariance = np.empty((6, 6))
    for (line, column), name, text in zip(_UPPER_TRIANGLE, COVARIANCE_COLUMNS, cells, strict=True):
        covariance[line, column] = covariance[column, line] = _finite(text, name)
    return covariance


def _integer(text: str, name: str) -> int:
    if len(text) > 24:
        raise ValueError(f"{name} {text[:24]!r}... is not an integer of int64")
    value = int(text)
    if not abs(value) < 2**63:
        raise ValueError(f"{name} {text!r} is not an integer of int64")
    return value


def _finite(text: str, name: str) -> float:
    value = float(text)
    if not abs(value) <= _MAX_VALUE:
        raise ValueError(f"{name} {text[:40]!r} is not a finite number within +-{_MAX_VALUE:.0e}")
    return value


def _format_ms(value: float | None) -> str:
    return "" if value is None else f"{value:.3f}"


def _in_dataset_convention(world_from_color: np.ndarray, rig: CameraRig | None) -> np.ndarray:
    return world_from_color if rig is None else rig.dataset_pose(world_from_color)


def localized_trajectory(
    results: Sequence[LocalizationResult], rig: CameraRig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) and poses (N, 4, 4) of the localized frames.

    Args:
        rig: The dataset's rig: poses in its convention, comparable with its ground truth
            (None: the colour camera's, as localized).
    """
    localized = [
        result
        for result in results
        if result.status is Status.OK and result.world_from_cam is not None
    ]
    stamps = np.array([result.timestamp_ns for result in localized], dtype=np.int64)
    poses = np.array([result.world_from_cam for result in localized]).reshape(-1, 4, 4)
    return stamps, _in_dataset_convention(poses, rig)


def write_run(
    folder: Path,
    results: Sequence[LocalizationResult],
    config: dict,
    metrics: dict,
    rig: CameraRig | None,
) -> None:
    """Write trajectory, frame log, metrics and config into ``folder`` (created if needed).

    Every front-end writes its results here, so that every results folder says which camera
    its poses describe (``metrics.json``'s ``trajectory`` section, read by ``evaluate``).

    Args:
        rig: The dataset's rig: trajectory and frame-log poses are written in its convention;
            None where the sensor's rig is unknown (a ROS camera): the colour camera's poses.
    """
    folder.mkdir(parents=True, exist_ok=True)
    stamps, poses = localized_trajectory(results, rig)
    write_trajectory(folder / TRAJECTORY_FILE, stamps, poses)
    write_frame_log(folder / FRAME_LOG_FILE, results, rig)
    write_json(folder / METRICS_FILE, {**metrics, TRAJECTORY_SECTION: pose_convention(rig)})
    write_json(folder / CONFIG_FILE, config)


def pose_convention(rig: CameraRig | None) -> dict:
    """Which camera a run's written poses describe, and the transform back to the colour
    camera's: ``{"camera": "color" | "depth", "color_from_depth": (4, 4) list or None}``."""
    if rig is None or rig.identity_convention:
        return {"camera": "color", "color_from_depth": None}
    assert rig.color_from_depth is not None  # not the identity convention
    return {"camera": rig.poses_of, "color_from_depth": rig.color_from_depth.tolist()}


def poses_in_convention(
    poses: np.ndarray, metrics: dict, rig: CameraRig, where: Path
) -> np.ndarray:
    """A run's poses (N, 4, 4), as read back, in ``rig``'s convention (its ground truth's).

    A run written without a ``trajectory`` section (before it existed) is taken as written.

    Raises:
        DatasetError: If the section is malformed (``where`` names the run).
    """
    section = metrics.get(TRAJECTORY_SECTION)
    if section is None:
        return poses
    camera = section.get("camera") if isinstance(section, dict) else None
    if camera == "color":
        return rig.dataset_pose(poses)
    transform = np.array(section.get("color_from_depth") or [], dtype=np.float64)
    if camera != "depth" or transform.shape != (4, 4) or not is_rigid(transform):
        raise DatasetError(
            f"{where}: metrics.json's {TRAJECTORY_SECTION} section is not a camera "
            f"(color, or depth with a rigid color_from_depth): {section!r:.120}"
        )
    return rig.dataset_pose(poses @ np.linalg.inv(transform))


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` as JSON; non-finite floats (NaN, infinities) become ``null``.

    Python's ``json`` would write bare ``NaN`` / ``Infinity``, which no other JSON reader
    accepts; a missing value is ``null`` in JSON.
    """
    text = json.dumps(_finite_json(data), indent=2, default=_json_default, allow_nan=False)
    path.write_text(text + "\n")


def _finite_json(value: object) -> object:
    """``value`` with numpy values, arrays and paths converted and non-finite floats None."""
    if isinstance(value, dict):
        return {key: _finite_json(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_json(item) for item in value]
    if isinstance(value, np.ndarray):
        return _finite_json(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def read_run(path: Path) -> tuple[np.ndarray, np.ndarray, list[LocalizationResult] | None, dict]:
    """Read a results folder, or a bare TUM trajectory file.

    Returns:
        Timestamps, poses, the frame log (None for a bare trajectory) and the saved metrics.

    Raises:
        DatasetError: If a file is missing, not UTF-8, or malformed (``metrics.json`` not a
            JSON object included).
    """
    path = Path(path)
    if path.is_dir():
        stamps, poses = read_trajectory(path / TRAJECTORY_FILE)
        log = read_frame_log(path / FRAME_LOG_FILE) if (path / FRAME_LOG_FILE).is_file() else None
        metrics = read_json(path / METRICS_FILE) if (path / METRICS_FILE).is_file() else {}
        return stamps, poses, log, metrics
    if not path.is_file():
        raise DatasetError(f"{path}: no such results folder or trajectory file")
    stamps, poses = read_trajectory(path)
    return stamps, poses, None, {}


def read_json(path: Path) -> dict:
    """A JSON object written by ``write_json`` (``metrics.json``, ``config.json``).

    Raises:
        DatasetError: If the file cannot be read, is not UTF-8, or is not a JSON object.
    """
    data = read_json_file(Path(path))
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object, got a {type(data).__name__}")
    return data
