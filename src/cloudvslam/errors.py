"""Errors raised by the library; the CLI turns them into one line and an exit code."""


class CloudVslamError(Exception):
    """Root of every error cloudvslam raises on purpose."""


class DatasetError(CloudVslamError):
    """A dataset path, file or line is missing, unreadable or malformed."""


class DatabaseError(CloudVslamError):
    """A landmark database is missing, corrupt, of another version, or would be overwritten."""


class ConfigError(CloudVslamError):
    """A setting or a command-line value is invalid."""


class LevellingError(ConfigError):
    """A map's levelling method cannot find up in it (a degenerate trajectory, no floor)."""


class FrameError(CloudVslamError):
    """One frame cannot be processed (unreadable image, no features); the run goes on."""


class BackendError(CloudVslamError):
    """A search backend cannot start or lost all of its workers."""
