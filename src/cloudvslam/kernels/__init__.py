"""Exact Hamming 2-NN matching of ORB descriptors against segmented train sets.

Several implementations sit behind one interface (``HammingKernel``) and return identical
arrays, ties included: ``numpy`` (the reference), ``faiss``, ``opencv`` and ``native`` (a C
extension with an AVX-512 path). ``make_kernel("auto")`` picks the fastest one available.
"""

from __future__ import annotations

from typing import Protocol

from cloudvslam.errors import ConfigError
from cloudvslam.kernels.base import (
    DESCRIPTOR_BYTES,
    NO_DISTANCE,
    NO_INDEX,
    HammingKernel,
    Knn2Result,
    check_knn2_inputs,
)
from cloudvslam.kernels.faiss_kernel import FaissKernel
from cloudvslam.kernels.native import NativeKernel, supported_paths
from cloudvslam.kernels.numpy_kernel import NumpyKernel
from cloudvslam.kernels.opencv_kernel import OpencvKernel


class KernelClass(Protocol):
    """A registered kernel class: whether it can run here, and its constructor."""

    def is_available(self) -> bool: ...

    def __call__(self, threads: int = 1) -> HammingKernel: ...


# Explicit registry: kernel name -> class.
KERNELS: dict[str, KernelClass] = {
    NumpyKernel.name: NumpyKernel,
    FaissKernel.name: FaissKernel,
    OpencvKernel.name: OpencvKernel,
    NativeKernel.name: NativeKernel,
}


def available_kernels() -> list[str]:
    """Names of the registered kernels that can run here, in registry order."""
    return [name for name, kernel in KERNELS.items() if kernel.is_available()]


def _auto_kernel_name() -> str:
    # The native scalar fallback is slower than faiss's SIMD code, so native is chosen only
    # where its vector path runs.
    if NativeKernel.is_available() and "avx512" in supported_paths():
        return NativeKernel.name
    if FaissKernel.is_available():
        return FaissKernel.name
    return NumpyKernel.name


def make_kernel(name: str = "auto", threads: int = 1) -> HammingKernel:
    """Create a kernel by registry name.

    Args:
        name: A key of ``KERNELS``, or "auto" for the fastest available exact kernel
            (native if built and the CPU has AVX-512 VPOPCNTDQ, else faiss, else numpy).
        threads: Threads the kernel may use (>= 1).

    Raises:
        ConfigError: If the name is unknown, the kernel is unavailable here, or threads < 1.
    """
    if not isinstance(threads, int) or threads < 1:
        raise ConfigError(f"kernel threads must be a positive integer, got {threads!r}")
    if name == "auto":
        name = _auto_kernel_name()
    if name not in KERNELS:
        raise ConfigError(f"unknown Hamming kernel {name!r}; known: auto, {', '.join(KERNELS)}")
    kernel = KERNELS[name]
    if not kernel.is_available():
        raise ConfigError(
            f"Hamming kernel {name!r} is not available here (its library or compiled extension "
            f"is missing); available: {', '.join(available_kernels())}"
        )
    return kernel(threads=threads)


__all__ = [
    "DESCRIPTOR_BYTES",
    "KERNELS",
    "NO_DISTANCE",
    "NO_INDEX",
    "FaissKernel",
    "HammingKernel",
    "Knn2Result",
    "NativeKernel",
    "NumpyKernel",
    "OpencvKernel",
    "available_kernels",
    "check_knn2_inputs",
    "make_kernel",
    "supported_paths",
]
