"""What this machine offers the Hamming kernels: CPU, SIMD features, native paths, the choice."""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path

from cloudvslam.errors import ConfigError
from cloudvslam.kernels import auto_kernel_name, available_kernels
from cloudvslam.kernels.native import (
    PATH_ENVIRONMENT_VARIABLE,
    NativeKernel,
    resolve_path,
    supported_paths,
)

SIMD_FLAGS = ("popcnt", "avx2", "avx512f", "avx512_vpopcntdq", "avx512_vbmi2", "asimd")
"""The CPU flags (as /proc/cpuinfo names them) that decide the native paths: POPCNT, AVX2 and
the AVX-512 path's three on x86; Advanced SIMD (NEON) on aarch64."""

CPUINFO = Path("/proc/cpuinfo")


@dataclass(frozen=True)
class KernelReport:
    """The Hamming-kernel view of this machine.

    Attributes:
        cpu_model: The CPU's name ("AMD EPYC 7B13", ...), as /proc/cpuinfo or the platform
            module give it.
        architecture: ``platform.machine()`` ("x86_64", "aarch64", ...).
        simd_flags: The flags of ``SIMD_FLAGS`` this CPU lists, in that order.
        native_built: Whether the compiled extension could be imported.
        native_paths: Native code paths this CPU runs, fastest first (empty if not built).
        available_kernels: Kernels that can run here, in registry order.
        auto_kernel: The kernel ``make_kernel("auto")`` creates.
        native_path: The path a native kernel runs now (the forced one, else the fastest);
            None if the extension is not built or the forced path is not usable.
        forced_path: The value of CLOUDVSLAM_NATIVE_PATH, None if it is not set.
        forced_path_error: Why the forced path cannot be used, None if it can (or is unset).
    """

    cpu_model: str
    architecture: str
    simd_flags: tuple[str, ...]
    native_built: bool
    native_paths: tuple[str, ...]
    available_kernels: tuple[str, ...]
    auto_kernel: str
    native_path: str | None
    forced_path: str | None
    forced_path_error: str | None


def describe_kernels() -> KernelReport:
    """Describe the CPU and which Hamming kernel (and native path) runs on it."""
    forced = os.environ.get(PATH_ENVIRONMENT_VARIABLE)
    native_path, error = None, None
    if NativeKernel.is_available():
        try:
            native_path = resolve_path(forced)
        except ConfigError as problem:
            error = str(problem)
    flags = cpu_flags()
    return KernelReport(
        cpu_model=cpu_model(),
        architecture=platform.machine(),
        simd_flags=tuple(flag for flag in SIMD_FLAGS if flag in flags),
        native_built=NativeKernel.is_available(),
        native_paths=supported_paths(),
        available_kernels=tuple(available_kernels()),
        auto_kernel=auto_kernel_name(),
        native_path=native_path,
        forced_path=forced,
        forced_path_error=error,
    )


def cpu_model() -> str:
    """The CPU's name: /proc/cpuinfo's "model name" (x86), else the platform module's."""
    for key, value in _cpuinfo_fields():
        if key == "model name":
            return value
    return platform.processor() or platform.machine() or "unknown"


def cpu_flags() -> frozenset[str]:
    """The feature flags of the first CPU in /proc/cpuinfo ("flags" on x86, "Features" on
    ARM); empty where there is no such file."""
    for key, value in _cpuinfo_fields():
        if key in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


def _cpuinfo_fields() -> list[tuple[str, str]]:
    try:
        text = CPUINFO.read_text()
    except OSError:
        return []
    fields = []
    for line in text.splitlines():
        key, colon, value = line.partition(":")
        if colon:
            fields.append((key.strip(), value.strip()))
    return fields
