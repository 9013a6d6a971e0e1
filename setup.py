"""Build the native Hamming kernel; all package metadata lives in pyproject.toml.

The extension is compiled without -march: its AVX2 and AVX-512 code is enabled per function
and chosen at run time, so one binary runs on any x86-64 (or other) CPU. The kernel itself is
hamming_core.c (no Python in it, so that tests can also build it into a plain C program, for
example for aarch64); _hamming.c is its Python binding. By default it is optional: where
it cannot be compiled, installation still succeeds and the "native" kernel is reported
unavailable. With CLOUDVSLAM_REQUIRE_NATIVE=1 (CI sets it) a failed compile fails the install,
so that the kernel's tests can never pass by skipping.
"""

import os

from setuptools import Extension, setup

REQUIRE_NATIVE_VARIABLE = "CLOUDVSLAM_REQUIRE_NATIVE"


def native_extension(
    name: str,
    sources: list[str],
    headers: list[str],
    flags: list[str] | None = None,
    environment=os.environ,
) -> Extension:
    """A compiled kernel of the package (``name`` dotted under ``cloudvslam``, files under
    src/cloudvslam); optional unless ``CLOUDVSLAM_REQUIRE_NATIVE=1``."""
    posix = os.name == "posix"
    folder = "src/cloudvslam/" + "/".join(name.split(".")[:-1])
    return Extension(
        f"cloudvslam.{name}",
        sources=[f"{folder}/{source}".replace("//", "/") for source in sources],
        depends=[f"{folder}/{header}".replace("//", "/") for header in headers],
        extra_compile_args=["-O3", "-pthread", "-std=gnu11", *(flags or [])] if posix else [],
        extra_link_args=["-pthread"] if posix else [],
        optional=environment.get(REQUIRE_NATIVE_VARIABLE, "") != "1",
    )


# The exact Hamming 2-NN (every code path), vocabulary-guided matching, and the pose's guided
# matching, Gauss-Newton and depth registration. The pose kernels must not fuse multiply-adds
# (the registered depth is bit for bit numpy's); -fno-trapping-math lets GCC vectorise them.
EXTENSIONS = [
    ("kernels._hamming", ["_hamming.c", "hamming_core.c"], ["hamming_core.h"]),
    ("kernels._probed", ["_probed.c", "probed_core.c"], ["probed_core.h"]),
    ("_pose_kernels", ["pose_kernels.c"], [], ["-ffp-contract=off", "-fno-trapping-math"]),
]

if __name__ == "__main__":
    setup(ext_modules=[native_extension(*extension) for extension in EXTENSIONS])
