"""Synthesize a TUM RGB-D sequence with ground truth: scene, walk, render, write.

The folder gets the TUM layout (``rgb/``, ``depth/``, ``rgb.txt``, ``depth.txt``,
``groundtruth.txt``), ``camera.json`` and ``synth.json`` (the settings and where each lap
starts: the first lap builds a database, the later ones are queries). The output is a pure
function of the settings: the same settings give byte-identical files, however many workers
render them.
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cloudvslam.datasets.intrinsics import CAMERA_FILE
from cloudvslam.datasets.tum import COLOR_FORMATS, write_tum_sequence
from cloudvslam.errors import ConfigError, DatasetError
from cloudvslam.synth.render import render
from cloudvslam.synth.scene import SCENE_BUILDERS, Scene
from cloudvslam.synth.trajectory import LAP_OFFSET, Trajectory, walk
from cloudvslam.types import Camera, Frame

logger = logging.getLogger(__name__)

INFO_FILE = "synth.json"
INFO_VERSION = 1
# A depth camera's range: further surfaces are drawn in colour but have no depth (as with a
# Kinect), which also keeps depth within the 13.1 m that TUM's 16-bit PNGs can hold.
DEPTH_RANGE_M = 10.0
# Below this many frames, starting worker processes costs more than it saves.
MIN_FRAMES_FOR_WORKERS = 240
CHUNK_FRAMES = 12
PARTS_FOLDER = ".synth-parts"
SOURCE = "cloudvslam synth"
_LIST_FILES = ("rgb.txt", "depth.txt", "groundtruth.txt")
# Everything synthesize writes into its folder: such a folder may be replaced.
_OUTPUTS = {"rgb", "depth", *_LIST_FILES, CAMERA_FILE, INFO_FILE, PARTS_FOLDER}
# Largest query-lap offsets accepted, either sign: sane ranges for scenes a few metres across
# (the room is 4 m deep) and for views that still overlap the mapping lap's.
MAX_QUERY_LATERAL_M = 1.5
MAX_QUERY_YAW_DEG = 60.0


@dataclass(frozen=True)
class SynthSettings:
    """What to synthesize. Every field is saved in ``synth.json``.

    Attributes:
        scene: "room" (6 x 4 m, 6.7 m and 12 s per lap), "corridor" (10 x 6 m loop, 22.8 m
            and 46 s per lap) or "building" (about 93.6 m and 187 s per lap per unit of
            ``size``; ``size=54`` walks 10,100 s per lap: 20,200 keyframes at 2 Hz).
        seed: Seed of every random choice (textures, furniture, wobble).
        width, height: Image size in pixels.
        fx, fy, cx, cy: Pinhole intrinsics in pixels.
        fps: Frame rate.
        laps: Laps walked; lap 1 for the database, the others offset (queries).
        lap_seconds: Duration of one lap; None = the scene's default (room 12 s, others
            walk at 0.5 m/s).
        size: Scale of the "building" scene: its number of corridor-row pairs.
        pixels_per_metre: Texture resolution on the surfaces.
        start_timestamp_ns: Timestamp of the first frame.
        color_format: The colour images' files: "jpg" (JPEG at quality 95, as 7-Scenes'
            colour: several times faster to decode than a PNG of these textures, which a
            real-time replay feels) or "png" (lossless, as TUM's).
        query_lateral_m: How far the second lap (the queries) runs beside the first, metres,
            positive to the left of the walking direction (at most 1.5 either way); the third
            lap as far the other way, and so on. The walls stay where they are: the room's
            loop is 1.4 m across (beyond 0.7 m to the left a lap crosses its middle; 0.5 m to
            the right passes 0.3 m from its furniture), the corridors' walls are 1 m from
            the route.
        query_yaw_deg: How far the second lap is turned from the first, degrees, positive to
            the left (at most 60 either way); later laps alternate as for
            ``query_lateral_m``.
    """

    scene: str = "room"
    seed: int = 0
    width: int = 640
    height: int = 480
    fx: float = 525.0
    fy: float = 525.0
    cx: float = 319.5
    cy: float = 239.5
    fps: float = 30.0
    laps: int = 2
    lap_seconds: float | None = None
    size: int = 1
    pixels_per_metre: float = 200.0
    start_timestamp_ns: int = 0
    color_format: str = "jpg"
    query_lateral_m: float = LAP_OFFSET[0]
    query_yaw_deg: float = LAP_OFFSET[2]

    def __post_init__(self) -> None:
        if self.scene not in SCENE_BUILDERS:
            known = ", ".join(SCENE_BUILDERS)
            raise ConfigError(f"synth setting scene={self.scene!r} is unknown; known: {known}")
        if self.color_format not in COLOR_FORMATS:
            known = ", ".join(COLOR_FORMATS)
            raise ConfigError(
                f"synth setting color_format={self.color_format!r} is unknown; known: {known}"
            )
        _require_int(self, "seed", minimum=0)
        _require_int(self, "start_timestamp_ns", minimum=0)
        for name in ("width", "height", "laps", "size"):
            _require_int(self, name, minimum=1)
        for name in ("fx", "fy", "fps", "pixels_per_metre", "lap_seconds"):
            value = getattr(self, name)
            if name == "lap_seconds" and value is None:
                continue
            if not _is_number(value) or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"synth setting {name}={value!r} must be a positive number")
        for name in ("cx", "cy"):
            value = getattr(self, name)
            if not _is_number(value) or not math.isfinite(value):
                raise ConfigError(f"synth setting {name}={value!r} must be a finite number")
        _require_within(self, "query_lateral_m", MAX_QUERY_LATERAL_M, "m")
        _require_within(self, "query_yaw_deg", MAX_QUERY_YAW_DEG, "degrees")

    @property
    def camera(self) -> Camera:
        return Camera(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    @classmethod
    def at_size(cls, width: int, height: int, **settings: Any) -> SynthSettings:
        """Settings of ``width`` x ``height`` images with the default camera's field of view
        (fx 525 at 640 columns, a Kinect's), the principal point at the image centre."""
        focal = 525.0 * width / 640.0
        centre_x, centre_y = (width - 1) / 2.0, (height - 1) / 2.0
        return cls(
            width=width, height=height, fx=focal, fy=focal, cx=centre_x, cy=centre_y, **settings
        )


@dataclass(frozen=True)
class SynthSummary:
    """What ``synthesize`` wrote.

    Attributes:
        folder: The sequence folder.
        frames: Number of frames.
        lap_start_indices: Index of the first frame of each lap.
        duration_s: Time covered by the frames (frames / fps).
        path_length_m: Length of the camera path over all laps.
        scene: Scene name.
        seed: The seed used.
    """

    folder: Path
    frames: int
    lap_start_indices: tuple[int, ...]
    duration_s: float
    path_length_m: float
    scene: str
    seed: int


def make_scene(settings: SynthSettings) -> Scene:
    """The scene the settings describe (textures are drawn later, on first use)."""
    builder = SCENE_BUILDERS[settings.scene]
    return builder(settings.seed, settings.size, settings.pixels_per_metre)


def make_trajectory(settings: SynthSettings, scene: Scene) -> Trajectory:
    """The camera walk through ``scene`` that the settings describe."""
    lap_seconds = settings.lap_seconds or scene.default_lap_seconds
    return walk(
        scene.route_xy,
        scene.corner_radius_m,
        seed=settings.seed,
        laps=settings.laps,
        fps=settings.fps,
        lap_seconds=lap_seconds,
        start_ns=settings.start_timestamp_ns,
        lateral_m=settings.query_lateral_m,
        yaw_deg=settings.query_yaw_deg,
    )


def render_frame(scene: Scene, camera: Camera, world_from_cam: np.ndarray) -> tuple:
    """Colour and depth as the synthetic RGB-D camera sees them (depth NaN beyond its range)."""
    color, depth = render(scene, camera, world_from_cam)
    depth[depth > DEPTH_RANGE_M] = np.nan
    return color, depth


def generate_frames(
    settings: SynthSettings, indices: Iterable[int] | None = None
) -> Iterator[Frame]:
    """Render frames in this process, without writing anything.

    Args:
        settings: What to synthesize.
        indices: Frame indices to render, in the order wanted; None = all.
    """
    scene = make_scene(settings)
    trajectory = make_trajectory(settings, scene)
    camera = settings.camera
    for index in range(len(trajectory)) if indices is None else indices:
        pose = trajectory.world_from_cam[index]
        color, depth = render_frame(scene, camera, pose)
        yield _frame(index, trajectory, camera, color, depth)


def synthesize(
    folder: Path,
    settings: SynthSettings,
    progress: Callable[[int, int], None] | None = None,
    *,
    workers: int | None = None,
) -> SynthSummary:
    """Render a whole sequence and write it to ``folder``.

    Args:
        folder: Output folder; created if missing. A folder holding an earlier synthetic
            sequence is replaced; any other non-empty folder is refused.
        settings: What to synthesize.
        progress: Called as ``progress(done, total)`` after each frame is written.
        workers: Render processes (spawned); None = one per CPU, up to 4, for long
            sequences. The files do not depend on it.

    Raises:
        ConfigError: If ``folder`` holds other files, or ``workers`` is not positive.
    """
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"workers={workers!r} must be an integer >= 1")
    folder = Path(folder)
    _prepare_folder(folder)
    scene = make_scene(settings)
    trajectory = make_trajectory(settings, scene)
    total = len(trajectory)
    if workers is None:
        workers = min(4, _cpu_count()) if total >= MIN_FRAMES_FOR_WORKERS else 1
    logger.info(
        "synthesizing %d frames of scene %r (seed %d) into %s with %d worker(s)",
        total,
        settings.scene,
        settings.seed,
        folder,
        workers,
    )
    started = time.perf_counter()
    if workers == 1:
        camera = settings.camera
        images = (render_frame(scene, camera, pose) for pose in trajectory.world_from_cam)
        _write(folder, trajectory, settings, images, progress)
    else:
        _write_in_workers(folder, settings, total, workers, progress)
    summary = SynthSummary(
        folder=folder,
        frames=total,
        lap_start_indices=trajectory.lap_start_indices,
        duration_s=total / settings.fps,
        path_length_m=trajectory.path_length_m,
        scene=settings.scene,
        seed=settings.seed,
    )
    _write_info(folder, settings, summary)
    logger.info("wrote %d frames in %.1f s", total, time.perf_counter() - started)
    return summary


def read_synth_info(folder: Path) -> SynthSummary | None:
    """The summary saved by ``synthesize`` in ``folder``, or None if it has no ``synth.json``.

    Raises:
        DatasetError: If ``synth.json`` exists but is not a summary written by this version.
    """
    path = Path(folder) / INFO_FILE
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text())
        if info.get("version") != INFO_VERSION:
            raise ValueError(f"version {info.get('version')!r}, expected {INFO_VERSION}")
        return SynthSummary(
            folder=Path(folder),
            frames=int(info["frames"]),
            lap_start_indices=tuple(int(index) for index in info["lap_start_indices"]),
            duration_s=float(info["duration_s"]),
            path_length_m=float(info["path_length_m"]),
            scene=str(info["settings"]["scene"]),
            seed=int(info["settings"]["seed"]),
        )
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        raise DatasetError(f"{path}: not a synth.json of cloudvslam ({error})") from None


def read_synth_settings(folder: Path) -> SynthSettings | None:
    """The settings saved in ``folder``'s ``synth.json``, or None if it has none.

    Raises:
        DatasetError: If the file is malformed.
        ConfigError: If the saved settings are invalid.
    """
    path = Path(folder) / INFO_FILE
    if not path.is_file():
        return None
    read_synth_info(folder)
    saved = json.loads(path.read_text())["settings"]
    saved.setdefault("color_format", "png")  # written before the setting: PNG colour
    names = {field.name for field in fields(SynthSettings)}
    return SynthSettings(**{name: value for name, value in saved.items() if name in names})


def _write(
    folder: Path,
    trajectory: Trajectory,
    settings: SynthSettings,
    images: Iterable[tuple],
    progress: Callable[[int, int], None] | None,
) -> None:
    camera, color_format = settings.camera, settings.color_format
    total = len(trajectory)

    def frames() -> Iterator[Frame]:
        for index, (color, depth) in enumerate(images):
            yield _frame(index, trajectory, camera, color, depth)
            # The writer asks for the next frame only once this one is on disk.
            if progress is not None:
                progress(index + 1, total)

    write_tum_sequence(folder, frames(), source=SOURCE, color_format=color_format)


def _write_in_workers(
    folder: Path,
    settings: SynthSettings,
    total: int,
    workers: int,
    progress: Callable[[int, int], None] | None,
) -> None:
    """Render and write chunks of frames in worker processes, then join them in ``folder``.

    Encoding the PNGs costs more than rendering, so each worker writes its chunk with
    ``write_tum_sequence`` into a part folder; the parts' images are moved into place and
    their lists joined in time order, which gives the same bytes as one writer would.
    """
    parts = folder / PARTS_FOLDER
    chunks = [
        (str(parts / f"{start:09d}"), start, min(start + CHUNK_FRAMES, total))
        for start in range(0, total, CHUNK_FRAMES)
    ]
    lists: dict[str, list[str]] = {name: [] for name in _LIST_FILES}
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, initializer=_start_worker, initargs=(settings,)) as pool:
        for done, part in zip(
            (stop for _, _, stop in chunks), pool.imap(_write_chunk, chunks), strict=True
        ):
            _take_part(Path(part), folder, lists)
            if progress is not None:
                progress(done, total)
    for name, texts in lists.items():
        if texts:
            (folder / name).write_text("".join(texts))
    shutil.rmtree(parts)


def _take_part(part: Path, folder: Path, lists: dict[str, list[str]]) -> None:
    """Move a part's images and camera.json into ``folder``; keep its list lines."""
    for kind in ("rgb", "depth"):
        if (part / kind).is_dir():
            (folder / kind).mkdir(exist_ok=True)
            for image in sorted((part / kind).iterdir()):
                image.replace(folder / kind / image.name)
    for name, texts in lists.items():
        if not (part / name).is_file():
            continue
        lines = (part / name).read_text().splitlines(keepends=True)
        # The first part keeps its header; later parts add their data lines only.
        texts.extend(lines if not texts else [line for line in lines if not line.startswith("#")])
    (part / CAMERA_FILE).replace(folder / CAMERA_FILE)
    shutil.rmtree(part)


def _frame(
    index: int, trajectory: Trajectory, camera: Camera, color: np.ndarray, depth: np.ndarray
) -> Frame:
    return Frame(
        index=index,
        timestamp_ns=int(trajectory.timestamps_ns[index]),
        color_bgr=color,
        camera=camera,
        depth_m=depth,
        world_from_cam=trajectory.world_from_cam[index],
        source=f"synthetic frame {index}",
    )


def _write_info(folder: Path, settings: SynthSettings, summary: SynthSummary) -> None:
    info = {
        "version": INFO_VERSION,
        "generator": "cloudvslam.synth",
        "world_axes": "metres; x, y horizontal, z up (gravity -z); floor at z = 0",
        "settings": asdict(settings),
        "frames": summary.frames,
        "lap_start_indices": list(summary.lap_start_indices),
        "duration_s": summary.duration_s,
        "path_length_m": summary.path_length_m,
        "depth_range_m": DEPTH_RANGE_M,
    }
    (folder / INFO_FILE).write_text(json.dumps(info, indent=2) + "\n")


def _prepare_folder(folder: Path) -> None:
    """Clear earlier synthetic output from ``folder``; refuse a folder holding anything else."""
    if not folder.exists():
        folder.mkdir(parents=True)
        return
    if not folder.is_dir():
        raise ConfigError(f"{folder}: output path exists and is not a folder")
    foreign = sorted(entry.name for entry in folder.iterdir() if entry.name not in _OUTPUTS)
    if foreign:
        raise ConfigError(
            f"{folder}: folder holds files other than a synthetic sequence ({foreign[0]}, ...); "
            "choose an empty or new folder"
        )
    for kind in ("rgb", "depth"):
        if (folder / kind).is_dir():
            for image in (folder / kind).iterdir():
                if image.suffix in (".png", ".jpg"):
                    image.unlink()
    for name in (*_LIST_FILES, CAMERA_FILE, INFO_FILE):
        (folder / name).unlink(missing_ok=True)
    shutil.rmtree(folder / PARTS_FOLDER, ignore_errors=True)


# Worker processes: each builds the scene itself from the settings (cheap, and textures are
# drawn again identically), so only frame indices and images cross the process boundary.
_worker_state: dict = {}


def _start_worker(settings: SynthSettings) -> None:
    cv2.setNumThreads(1)
    scene = make_scene(settings)
    _worker_state.update(
        scene=scene,
        camera=settings.camera,
        trajectory=make_trajectory(settings, scene),
        color_format=settings.color_format,
    )


def _write_chunk(chunk: tuple[str, int, int]) -> str:
    part, start, stop = chunk
    state = _worker_state
    trajectory, camera = state["trajectory"], state["camera"]
    frames = (
        _frame(index, trajectory, camera, *render_frame(state["scene"], camera, pose))
        for index, pose in zip(
            range(start, stop), trajectory.world_from_cam[start:stop], strict=True
        )
    )
    write_tum_sequence(Path(part), frames, source=SOURCE, color_format=state["color_format"])
    return part


def _cpu_count() -> int:
    """CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _require_int(settings: SynthSettings, name: str, minimum: int) -> None:
    value = getattr(settings, name)
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ConfigError(f"synth setting {name}={value!r} must be an integer >= {minimum}")


def _require_within(settings: SynthSettings, name: str, limit: float, unit: str) -> None:
    value = getattr(settings, name)
    if not _is_number(value) or not math.isfinite(value) or abs(value) > limit:
        raise ConfigError(
            f"synth setting {name}={value!r} must be a number from -{limit:g} to {limit:g} {unit}"
        )


def _is_number(value: object) -> bool:
    return isinstance(value, int | float | np.number) and not isinstance(value, bool)
