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
