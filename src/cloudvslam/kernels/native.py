"""The compiled kernel (``hamming_core.c``): AVX-512, AVX2, NEON and scalar code paths."""

from __future__ import annotations

import os
from typing import ClassVar

import numpy as np

from cloudvslam.errors import ConfigError
from cloudvslam.kernels.base import Knn2Result, check_knn2_inputs

try:
    from cloudvslam.kernels import _hamming  # type: ignore[attr-defined]  # C extension, no stub
except ImportError:  # built with optional=True: absent where it could not be compiled
    _hamming = None

PATH_ENVIRONMENT_VARIABLE = "CLOUDVSLAM_NATIVE_PATH"
"""Forces a code path of the native kernel (one of ``known_paths()``, or "auto"), e.g. for tests
or to compare paths on one machine."""

VECTOR_PATHS = ("avx512", "avx2", "neon")
"""The paths that use the CPU's vector unit; the others are scalar loops."""

MAX_THREADS = 256


def supported_paths() -> tuple[str, ...]:
    """Code paths of the native kernel that this CPU runs, fastest first; () if not built."""
    return () if _hamming is None else tuple(_hamming.supported_paths())


def known_paths() -> tuple[str, ...]:
    """Every code path of the native kernel, fastest first, whether this CPU runs it or not;
    () if not built."""
    return () if _hamming is None else tuple(_hamming.known_paths())


def resolve_path(path: str | None = None) -> str:
    """The code path a ``NativeKernel(path=path)`` runs.

    Args:
        path: A name of ``known_paths()``, "auto" (the fastest this CPU runs), or None for the
            environment variable CLOUDVSLAM_NATIVE_PATH, defaulting to "auto".

    Raises:
        ConfigError: If the extension is not built, or the path is unknown or this CPU lacks
            it; the message names the path and the available ones.
    """
    if _hamming is None:
        raise ConfigError(
            "the native Hamming kernel is not built (cloudvslam.kernels._hamming is missing; "
            "reinstall with a C compiler and the Python headers present)"
        )
    from_environment = path is None
    if path is None:
        path = os.environ.get(PATH_ENVIRONMENT_VARIABLE, "auto")
    paths = supported_paths()
    if path == "auto":
        return paths[0]
    if path not in paths:
        problem = "is not available on this CPU" if path in known_paths() else "does not exist"
        source = f" (from {PATH_ENVIRONMENT_VARIABLE})" if from_environment else ""
        raise ConfigError(
            f"native kernel path {path!r}{source} {problem}; "
            f"available here: auto, {', '.join(paths)} (known: {', '.join(known_paths())})"
        )
    return path


class NativeKernel:
    """Exact matching in C, threads splitting segments (or queries) with the GIL released.

    Args:
        threads: Worker threads (the calling thread is one of them).
        path: "auto" (the fastest the CPU supports), "avx512", "avx2", "neon", "popcnt" or
            "scalar"; None reads the environment variable CLOUDVSLAM_NATIVE_PATH, defaulting
            to "auto".

    Raises:
        ConfigError: If the extension is not built, or the path is unknown or unsupported.
    """

    name: ClassVar[str] = "native"
    exact: ClassVar[bool] = True

    def __init__(self, threads: int = 1, path: str | None = None) -> None:
        self.path = resolve_path(path)
        if not 1 <= threads <= MAX_THREADS:
            raise ConfigError(f"threads must be in 1..{MAX_THREADS}, got {threads}")
        self.threads = threads

    @classmethod
    def is_available(cls) -> bool:
        return _hamming is not None

    def knn2(self, query: np.ndarray, train: np.ndarray, offsets: np.ndarray) -> Knn2Result:
        query, train, offsets = check_knn2_inputs(query, train, offsets)
        shape = (offsets.shape[0] - 1, query.shape[0])
        result = Knn2Result(
            best_index=np.empty(shape, dtype=np.int32),
            best_distance=np.empty(shape, dtype=np.int32),
            second_distance=np.empty(shape, dtype=np.int32),
        )
        _hamming.knn2(
            query,
            train,
            offsets,
            result.best_index,
            result.best_distance,
            result.second_distance,
            self.threads,
            self.path,
        )
        return result
