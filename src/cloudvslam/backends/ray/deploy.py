"""Getting cloudvslam onto the nodes: Ray's runtime environment ships the package.

The driver connects with ``job_runtime_env()``: unless disabled, the ``cloudvslam`` package
itself as a ``py_modules`` entry (Ray accepts local folders only for the whole job). Ray zips
the package folder once, stores it in the cluster (cached by its content hash) and unpacks it
on each node before the first worker starts there, so a plain ``ray start`` node with the same
Ray version (and numpy, OpenCV, SciPy, pydantic) needs no cloudvslam installed. Every actor and
task adds ``runtime_env()``: the worker environment variables. See docs/cluster.md.
"""

from __future__ import annotations

import os
from pathlib import Path

import cloudvslam
from cloudvslam.backends.ray.worker import WORKER_ENV

SHIP_CODE_VARIABLE = "CLOUDVSLAM_RAY_SHIP_CODE"
"""Set to 0 to rely on cloudvslam being installed on every node instead of shipping it."""

# Not needed on the nodes: compiled caches and the C source of the native kernel (its built
# extension, which the nodes do need, ships).
EXCLUDES = ["**/__pycache__/**", "*.pyc", "*.c"]


def package_folder() -> Path:
    """The folder of the cloudvslam package this process runs."""
    return Path(cloudvslam.__file__).resolve().parent


def ships_code() -> bool:
    return os.environ.get(SHIP_CODE_VARIABLE, "1").strip().lower() not in ("0", "false", "no")


def job_runtime_env() -> dict | None:
    """The runtime environment of a driver's job: the package shipped to the nodes, or None."""
    if not ships_code():
        return None
    return {"py_modules": [str(package_folder())], "excludes": list(EXCLUDES)}


def runtime_env() -> dict:
    """The runtime environment of cloudvslam's actors and tasks."""
    return {"env_vars": dict(WORKER_ENV)}
