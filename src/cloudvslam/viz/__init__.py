"""Watching the localizer with Rerun: a recording of a run (live, or rebuilt afterwards).

Rerun is an optional extra (``pip install 'cloudvslam[viz]'``); ``require_rerun`` says how
to get it. The modules below import it at the top, so import them after that check.
"""

from __future__ import annotations

from cloudvslam.errors import ConfigError

INSTALL_HINT = "pip install 'cloudvslam[viz]'"


def require_rerun() -> None:
    """Raises ConfigError (one line, how to install it) when the Rerun SDK is missing."""
    try:
        import rerun  # noqa: F401
    except ImportError:
        raise ConfigError(
            f"the viewer needs the Rerun SDK, which is not installed: {INSTALL_HINT}"
        ) from None


VIZ_MODES = ("rrd", "live")


def check_mode(mode: str, results_folder: bool = True) -> None:
    """Raises ConfigError unless ``mode`` is one of ``VIZ_MODES`` (``rrd`` only with a
    results folder to hold the recording)."""
    if mode not in VIZ_MODES:
        raise ConfigError(f"--viz {mode!r}: expected one of {', '.join(VIZ_MODES)}")
    if mode == "rrd" and not results_folder:
        raise ConfigError("--viz rrd writes recording.rrd into the results folder: give --out")
