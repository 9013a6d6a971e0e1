"""Command-line values shared by the CLI front-ends (``cloudvslam``, ``cloudvslam ros`` and
``cloudvslam ros2``): their typer options and their parsing into library values, with errors
naming the flag. Help texts hold no square brackets (rich would read them as markup)."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from cloudvslam.datasets.bag import (
    CAMERA_INFO_TOPIC,
    COLOR_TOPIC,
    DEPTH_CAMERA_INFO_TOPIC,
    DEPTH_TOPIC,
    POSE_TOPIC,
    TF_CHILD,
    TF_PARENT,
)
from cloudvslam.datasets.base import FrameSelection
from cloudvslam.datasets.intrinsics import Intrinsics
from cloudvslam.errors import ConfigError

FramesOption = Annotated[
    str | None,
    typer.Option("--frames", help="Frame range START:STOP[:STEP] (indices, STOP exclusive)."),
]
IntrinsicsOption = Annotated[
    str | None, typer.Option("--intrinsics", help="Camera fx,fy,cx,cy (overrides the dataset's).")
]
ConfigOption = Annotated[
    Path | None,
    typer.Option("--config", help="TOML or JSON settings file (sections as in config.json)."),
]


def parse_selection(text: str | None) -> FrameSelection:
    """``--frames`` as a selection.

    Raises:
        ConfigError: Naming the flag, if the text is not START:STOP[:STEP].
    """
    try:
        return FrameSelection.parse(text)
    except ValueError as error:
        raise ConfigError(f"--frames: {error}") from None


def parse_intrinsics(text: str | None) -> Intrinsics | None:
    """``--intrinsics`` as intrinsics, or None when not given.

    Raises:
        ConfigError: Naming the flag, if the text is not four numbers fx,fy,cx,cy.
    """
    if not text:
        return None
    try:
        return Intrinsics.parse(text)
    except ValueError as error:
        raise ConfigError(f"--intrinsics: {error}") from None


# The localization options: one definition of every option that sets a ``LocalizationConfig``
# field, for every command that localizes (``cloudvslam localize``, ``ros localize``,
# ``ros2 localize``). A command takes them all with ``@localization_options``.


@dataclass(frozen=True)
class SettingOption:
    """One option of the group: its parameter name, the setting it sets, its typer option."""

    name: str  # the command's parameter (and a node's ROS parameter) name
    setting: str  # dotted name of the ``LocalizationConfig`` field
    option: Any  # the Annotated typer option


def _option(name: str, setting: str, kind: type, help_text: str) -> SettingOption:
    return SettingOption(name, setting, Annotated[kind | None, typer.Option(help=help_text)])


LOCALIZATION_OPTIONS: tuple[SettingOption, ...] = (
    _option(
        "backend",
        "backend.name",
        str,
        "Where the search runs: inline, process, ray, ros, ros2; remote: send frames to "
        "`cloudvslam serve` at --address.",
    ),
    _option("workers", "backend.workers", int, "Parallel workers of the backend (default 9)."),
    _option(
        "deadline_ms",
        "backend.deadline_ms",
        float,
        "Per-frame search deadline (default: none offline; from the frame rate for networked "
        "backends in real time).",
    ),
    _option(
        "address",
        "backend.address",
        str,
        "ray: cluster address; ros: ROS master URI; remote: HOST:PORT of `cloudvslam serve`.",
    ),
    _option(
        "pose",
        "pose.mode",
        str,
        "auto (rgbd where the query has depth, else pnp), pnp, rgbd or landmark (the paper's).",
    ),
    _option("radius", "search.radius_m", float, "Half-size of the first neighbourhood, metres."),
    _option(
        "max_failures", "search.max_failures", int, "Neighbourhood rounds before the full search."
    ),
    _option("min_inliers", "search.min_inliers", int, "Inliers the best candidate needs."),
    _option(
        "retrieval",
        "retrieval.mode",
        str,
        "Bag-of-words retrieval before matching: auto, always or never.",
    ),
    _option(
        "retrieval_top_k",
        "retrieval.top_k",
        int,
        "Landmarks retrieval keeps in a neighbourhood round.",
    ),
    _option(
        "relocalization_top_k",
        "retrieval.full_top_k",
        int,
        "Landmarks retrieval keeps in a whole-database round.",
    ),
    _option(
        "extract_on",
        "backend.extract_on",
        str,
        "ray, remote: ORB here (send features) or in the cloud (send images).",
    ),
    _option(
        "image_codec", "backend.image_codec", str, "--extract-on cloud: jpeg, png or raw images."
    ),
    _option(
        "map_mode",
        "backend.map_mode",
        str,
        "ray: ship the map through the object store, or read --db per node (path).",
    ),
    _option(
        "node_resource",
        "backend.node_resource",
        str,
        "ray: only nodes with this custom resource get workers.",
    ),
    _option(
        "in_flight", "backend.in_flight", int, "remote: frames sent before their results are back."
    ),
)


@dataclass(frozen=True)
class LocalizationFlags:
    """What the user gave of the localization options: the ``--config`` file and each option
    (None where not given), by parameter name."""

    config: Path | None
    values: dict[str, Any]

    def overrides(self) -> dict[str, Any]:
        """The given options by dotted setting name (``{"backend.name": "ray"}``)."""
        return {
            option.setting: self.values[option.name]
            for option in LOCALIZATION_OPTIONS
            if self.values.get(option.name) is not None
        }


def localization_options(command: Callable) -> Callable:
    """Give a typer command every localization option (and ``--config``).

    The command declares one parameter ``localization: LocalizationFlags`` instead; the
    options appear in its ``--help`` after its own, with the same names and help everywhere.
    """
    return _with_options(
        command,
        "localization",
        LOCALIZATION_OPTIONS,
        lambda values, extra: LocalizationFlags(extra.get("config"), values),
        {"config": ConfigOption},
    )


# The bag reader's options (``datasets.bag.BagDataset``), for the commands that read datasets.

BAG_OPTIONS: tuple[SettingOption, ...] = (
    _option("color_topic", "color_topic", str, f"Bags: colour Image topic ({COLOR_TOPIC})."),
    _option("depth_topic", "depth_topic", str, f"Bags: depth Image topic ({DEPTH_TOPIC})."),
    _option(
        "camera_info_topic",
        "camera_info_topic",
        str,
        f"Bags: colour CameraInfo topic ({CAMERA_INFO_TOPIC}).",
    ),
    _option(
        "depth_camera_info_topic",
        "depth_camera_info_topic",
        str,
        f"Bags: depth CameraInfo topic, for unregistered depth ({DEPTH_CAMERA_INFO_TOPIC}).",
    ),
    _option(
        "pose_topic", "pose_topic", str, f"Bags: ground-truth PoseStamped topic ({POSE_TOPIC})."
    ),
    _option(
        "bag_poses",
        "pose_source",
        str,
        "Bags: ground truth from auto (the pose topic if present, else /tf), topic or tf.",
    ),
    _option("tf_parent", "tf_parent", str, f"Bags: the /tf chain's fixed frame ({TF_PARENT})."),
    _option("tf_child", "tf_child", str, f"Bags: the /tf chain's camera frame ({TF_CHILD})."),
)


RigOption = Annotated[
    Path | None,
    typer.Option(
        "--rig", help="Camera rig file (rig.json: colour, depth, extrinsic); replaces the reader's."
    ),
]


@dataclass(frozen=True)
class DatasetFlags:
    """What the user gave of the reader options: ``--rig`` and the bag options (None where
    not given), by parameter name."""

    rig: Path | None
    values: dict[str, Any]

    def open_options(self) -> dict[str, Any]:
        """The given options as ``datasets.open_dataset`` arguments (``rig``, ``bag``)."""
        bag = {
            option.setting: self.values[option.name]
            for option in BAG_OPTIONS
            if self.values.get(option.name) is not None
        }
        return {"rig": self.rig, "bag": bag or None}


def dataset_options(command: Callable) -> Callable:
    """Give a typer command ``--rig`` and the bag reader's options; it declares one parameter
    ``reading: DatasetFlags`` and opens its dataset with ``reading.open_options()``."""
    return _with_options(
        command,
        "reading",
        BAG_OPTIONS,
        lambda values, extra: DatasetFlags(extra.get("rig"), values),
        {"rig": RigOption},
    )


def _with_options(
    command: Callable,
    parameter: str,
    options: tuple[SettingOption, ...],
    make: Callable[[dict[str, Any], dict[str, Any]], Any],
    extra: dict[str, Any] | None = None,
) -> Callable:
    """``command`` with ``options`` (and ``extra`` name -> option) as keyword options, which
    reach it as one value ``make(option values, extra values)`` in its ``parameter``."""
    extra = extra or {}
    signature = inspect.signature(command, eval_str=True)
    own = [p for name, p in signature.parameters.items() if name != parameter]
    added = [
        inspect.Parameter(o.name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=o.option)
        for o in options
    ]
    added += [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=option)
        for name, option in extra.items()
    ]
    names = {option.name for option in options}

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        values = {name: kwargs.pop(name) for name in list(kwargs) if name in names}
        extras = {name: kwargs.pop(name) for name in list(kwargs) if name in extra}
        return command(*args, **{parameter: make(values, extras)}, **kwargs)

    parameters = [*own, *added]
    wrapper.__signature__ = signature.replace(parameters=parameters)  # type: ignore[attr-defined]
    wrapper.__annotations__ = {p.name: p.annotation for p in parameters}
    del wrapper.__wrapped__  # typer reads the new signature, not the command's
    return wrapper
