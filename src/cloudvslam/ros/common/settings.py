"""A node's effective settings and where each came from: a flag, a ROS parameter, the
``--config`` file, or the default.

Parameters left on a ROS 1 parameter server by an earlier roslaunch (or a ROS 2 parameters
file) silently change a later run; so every node logs at start, for each setting, its value and
its source, and warns about the values that came from parameters. A flag wins over a
parameter, a parameter over the file, the file over the default. A parameter of a type the
setting does not take (a string for a number, a number for a switch), or of a name no setting
has (``refuse_unknown``), is an error naming it.
"""

from __future__ import annotations

import difflib
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from cloudvslam import config as settings_module
from cloudvslam.config import LocalizationConfig
from cloudvslam.errors import ConfigError
from cloudvslam.flags import LOCALIZATION_OPTIONS, LocalizationFlags

logger = logging.getLogger(__name__)

FLAG, FILE, DEFAULT = "flag", "file", "default"


class Parameters(Protocol):
    """A node's parameters, as its ROS version keeps them."""

    label: str  # how the source is named in the log: "parameter server", "ROS parameter"

    def lookup(self, name: str) -> tuple[bool, Any]:
        """(whether the parameter is set, its value)."""
        ...

    def where(self, name: str) -> str:
        """The parameter's full name, for the log."""
        ...

    def names(self) -> list[str]:
        """The names of the parameters this node was given."""
        ...

    def declare(self, name: str, value: Any, description: str) -> None:
        """Make the setting visible as a parameter with its effective value, type and
        description (ROS 2: ``ros2 param describe``); a no-op where parameters are not
        declared (ROS 1)."""
        ...


# What a parameter of each converted type may be (bool is an int in Python: never a number),
# and how the error says it.
_ACCEPTED: dict[Callable[[Any], Any], tuple[tuple[type, ...], str]] = {
    bool: ((bool,), "true or false"),
    int: ((int,), "an integer"),
    float: ((int, float), "a number"),
}


@dataclass(frozen=True)
class Effective:
    name: str
    value: Any
    source: str


class EffectiveSettings:
    """Resolves a node's settings and remembers where each came from.

    Args:
        parameters: The node's parameters.
    """

    def __init__(self, parameters: Parameters, descriptions: dict[str, str] | None = None) -> None:
        self.parameters = parameters
        self.descriptions = dict(descriptions or {})  # the command's option helps, by name
        self.entries: list[Effective] = []

    def _record(self, entry: Effective) -> None:
        self.entries.append(entry)
        self.parameters.declare(entry.name, entry.value, self.descriptions.get(entry.name, ""))

    def value(
        self,
        name: str,
        flag_value: Any,
        default: Any,
        convert: Callable[[Any], Any] | None = None,
    ) -> Any:
        """The setting ``name``: the flag if given, else the parameter, else ``default``."""
        if flag_value is not None:
            value, source = flag_value, FLAG
        else:
            found, value = self.parameters.lookup(name)
            source = self.parameters.label if found else DEFAULT
            if not found:
                value = default
        if convert is not None and value is not None:
            value = self._converted(name, value, source, convert)
        self._record(Effective(name, value, source))
        return value

    def _converted(self, name: str, value: Any, source: str, convert: Callable[[Any], Any]) -> Any:
        accepted, kind = _ACCEPTED.get(convert, ((object,), ""))
        wrong = (isinstance(value, bool) and bool not in accepted) or not isinstance(
            value, accepted
        )
        if source == self.parameters.label and wrong:
            raise ConfigError(
                f"parameter {self.parameters.where(name)} must be {kind}, got {value!r}"
            )
        try:
            return convert(value)
        except (TypeError, ValueError) as error:
            raise ConfigError(f"{name} = {value!r} ({source}): {error}") from None

    def refuse_unknown(self) -> None:
        """Raise for a parameter of the node that no setting of the command read.

        Raises:
            ConfigError: Naming the parameter, and the nearest known name.
        """
        known = {entry.name for entry in self.entries}
        for name in self.parameters.names():
            if name not in known:
                close = difflib.get_close_matches(name, sorted(known), n=1)
                hint = f" (did you mean {close[0]}?)" if close else ""
                raise ConfigError(
                    f"unknown parameter {self.parameters.where(name)}{hint}; the settings "
                    f"are {', '.join(sorted(known))}"
                )

    def localization(self, flags: LocalizationFlags) -> tuple[LocalizationConfig, str]:
        """The localization settings of the group's options (``flags.LOCALIZATION_OPTIONS``).

        Returns:
            The settings, and the backend's name. ``ros2`` is validated as ``ros`` (a networked
            backend with the same fields) until the settings know it.

        Raises:
            ConfigError: Naming the field, for an invalid value.
        """
        config_path = self.value("config", flags.config, None)
        file_layer = settings_module.load_config_file(Path(config_path)) if config_path else {}
        overrides: dict[str, dict] = {}
        sources: dict[str, str] = {}
        for option in LOCALIZATION_OPTIONS:
            section, key = option.setting.split(".")
            given = flags.values.get(option.name)
            if given is not None:
                value, source = given, FLAG
            else:
                found, value = self.parameters.lookup(option.name)
                source = self.parameters.label if found else ""
            if source:
                overrides.setdefault(section, {})[key] = value
            elif key in file_layer.get(section, {}):
                source = FILE
            else:
                source = DEFAULT
            sources[option.name] = source
        backend = overrides.get("backend", {}).get("name") or file_layer.get("backend", {}).get(
            "name", "inline"
        )
        if backend == "ros2":
            overrides.setdefault("backend", {})["name"] = "ros"
            file_layer = {**file_layer, "backend": {**file_layer.get("backend", {}), "name": "ros"}}
        settings = settings_module.make_settings(LocalizationConfig, file_layer, overrides)
        for option in LOCALIZATION_OPTIONS:
            section, key = option.setting.split(".")
            value = getattr(getattr(settings, section), key)
            if option.name == "backend":
                value = backend
            self._record(Effective(option.name, value, sources[option.name]))
        return settings, str(backend)

    def lines(self) -> list[str]:
        """One line per setting: ``name = value (source)``."""
        return [f"{entry.name} = {entry.value!r} ({entry.source})" for entry in self.entries]

    def summary(self) -> str:
        """The settings that are not defaults, on one line."""
        given = [
            f"{entry.name}={entry.value!r} ({entry.source})"
            for entry in self.entries
            if entry.source != DEFAULT
        ]
        return "settings: " + (", ".join(given) if given else "all defaults")

    def from_parameters(self) -> list[Effective]:
        return [entry for entry in self.entries if entry.source == self.parameters.label]

    def log(self, node: str) -> None:
        """Log every setting (INFO) and warn about those that came from parameters."""
        logger.info("%s settings:\n  %s", node, "\n  ".join(self.lines()))
        for entry in self.from_parameters():
            logger.warning(
                "%s = %r comes from the %s (%s), not from this command line",
                entry.name,
                entry.value,
                self.parameters.label,
                self.parameters.where(entry.name),
            )

    def to_dict(self) -> dict:
        return {
            entry.name: {"value": entry.value, "source": entry.source} for entry in self.entries
        }
