"""Build the optional native Hamming kernel; all package metadata lives in pyproject.toml.

The extension is compiled without -march: its AVX-512 code is enabled per function and chosen
at run time, so one binary runs on any x86-64 (or other) CPU. It is optional: where it cannot
be compiled, installation still succeeds and the "native" kernel is reported unavailable.
"""

import os

from setuptools import Extension, setup

posix = os.name == "posix"

hamming = Extension(
    "cloudvslam.kernels._hamming",
    sources=["src/cloudvslam/kernels/_hamming.c"],
    extra_compile_args=["-O3", "-pthread", "-std=gnu11"] if posix else [],
    extra_link_args=["-pthread"] if posix else [],
    optional=True,
)

setup(ext_modules=[hamming])
