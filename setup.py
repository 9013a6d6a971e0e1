"""Build the native Hamming kernel; all package metadata lives in pyproject.toml.

The extension is compiled without -march: its AVX-512 code is enabled per function and chosen
at run time, so one binary runs on any x86-64 (or other) CPU. By default it is optional: where
it cannot be compiled, installation still succeeds and the "native" kernel is reported
unavailable. With CLOUDVSLAM_REQUIRE_NATIVE=1 (CI sets it) a failed compile fails the install,
so that the kernel's tests can never pass by skipping.
"""

import os

from setuptools import Extension, setup

REQUIRE_NATIVE_VARIABLE = "CLOUDVSLAM_REQUIRE_NATIVE"


def native_extension(environment=os.environ) -> Extension:
    """The Hamming kernel extension; optional unless ``CLOUDVSLAM_REQUIRE_NATIVE=1``."""
    posix = os.name == "posix"
    return Extension(
        "cloudvslam.kernels._hamming",
        sources=["src/cloudvslam/kernels/_hamming.c"],
        extra_compile_args=["-O3", "-pthread", "-std=gnu11"] if posix else [],
        extra_link_args=["-pthread"] if posix else [],
        optional=environment.get(REQUIRE_NATIVE_VARIABLE, "") != "1",
    )


if __name__ == "__main__":
    setup(ext_modules=[native_extension()])
