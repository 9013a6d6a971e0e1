"""Exact Hamming 2-NN matching of ORB descriptors against segmented train sets.

Several implementations sit behind one interface (``HammingKernel``) and return identical
arrays, ties included: ``numpy`` (the reference), ``faiss``, ``opencv`` and ``native`` (a C
extension with AVX-512, AVX2 and NEON paths). ``make_kernel("auto")`` picks the fastest one
available.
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
from cloudvslam.kernels.native import VECTOR_PATHS, NativeKernel, supported_paths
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


def auto_kernel_name() -> str:
    """The kernel ``make_kernel("auto")`` creates here.

    Native wherever its fastest path is a vector path (AVX-512, AVX2, NEON): there
    bench/bench_kernels.py measured it well ahead of faiss, the next fastest exact option
    (AVX-512 on Sapphire Rapids: 4.8x faiss's IndexBinaryFlat on one thread; AVX2 on Zen 3:
    3.3x, and 4.7x the faiss kernel, which also pays for its tie fix-up). Native's POPCNT loop
    beat faiss on Zen 3 too (1.7x), but the CPUs where it is the fastest path (POPCNT without
    AVX2) were not measured, and its portable loop is slower than faiss, so those keep faiss.
    Without faiss, numpy.
    """
    paths = supported_paths()
    if NativeKernel.is_available() and paths and paths[0] in VECTOR_PATHS:
        return NativeKernel.name
    if FaissKernel.is_available():
        return FaissKernel.name
    return NumpyKernel.name


def make_kernel(name: str = "auto", threads: int = 1) -> HammingKernel:
    """Create a kernel by registry name.

    Args:
        name: A key of ``KERNELS``, or "auto" for the fastest available exact kernel
            (``auto_kernel_name()``: native if built with a vector path for this CPU, else
            faiss, else numpy).
        threads: Threads the kernel may use (>= 1).

    Raises:
        ConfigError: If the name is unknown, the kernel is unavailable here, or threads < 1.
    """
    if not isinstance(threads, int) or threads < 1:
        raise ConfigError(f"kernel threads must be a positive integer, got {threads!r}")
    if name == "auto":
        name = auto_kernel_name()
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
    "auto_kernel_name",
    "available_kernels",
    "check_knn2_inputs",
    "make_kernel",
    "supported_paths",
]
