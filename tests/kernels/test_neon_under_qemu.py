"""The C core without Python: cross-compiled for aarch64 and run under qemu, its NEON and
portable paths against the reference; and built for this machine, as a check of the harness.

The core (src/cloudvslam/kernels/hamming_core.c) and a small C harness (hamming_harness.c
here) are compiled into tmp_path; problems go in and results come out as files. Needs
Debian's gcc-aarch64-linux-gnu, libc6-dev-arm64-cross and qemu-user (scripts/setup.sh
--test installs them): skipped without them, failed under CI=true.
"""

from __future__ import annotations

import platform
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hamming_cases import CASES
from testing.requirements import skip_or_fail

KERNELS = Path(__file__).resolve().parents[2] / "src" / "cloudvslam" / "kernels"
HARNESS = Path(__file__).with_name("hamming_harness.c")
CROSS_COMPILER = "aarch64-linux-gnu-gcc"
EMULATORS = ("qemu-aarch64", "qemu-aarch64-static")
PACKAGES = "gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user"
MAX_WINDOW_ROWS = 1 << 23

# Partial and full groups of 4 NEON lanes, passes of 8 queries, scalar blocks of 4.
QUERY_COUNTS = [1, 2, 3, 4, 5, 7, 8, 9, 12, 15, 16, 17, 31, 33, 40]
EDGE_SIZES = [0, 1, 7, 8, 9, 33, 0, 0, 9, 1, 33, 8, 7, 16, 17, 0]
TILE_SIZES = [2047, 1, 2048, 2049, 0, 3] + [1, 0, 7] * 90


def build(compiler: str, output: Path, *flags: str) -> Path:
    sources = [str(HARNESS), str(KERNELS / "hamming_core.c")]
    command = [compiler, "-O2", "-std=gnu11", "-pthread", "-Wall", "-Wextra", "-Werror"]
    command += [*flags, f"-I{KERNELS}", *sources, "-o", str(output)]
    subprocess.run(command, check=True, capture_output=True, text=True)
    return output


@pytest.fixture(scope="module")
def aarch64_harness(tmp_path_factory) -> list[str]:
    """The command that runs the harness built for aarch64, under qemu."""
    compiler = shutil.which(CROSS_COMPILER)
    emulator = next((found for found in map(shutil.which, EMULATORS) if found), None)
    if compiler is None or emulator is None:
        missing = CROSS_COMPILER if compiler is None else " or ".join(EMULATORS)
        skip_or_fail(f"{missing} is not installed (apt-get install {PACKAGES})")
    # Static, so that qemu needs no aarch64 libraries at run time.
    binary = build(compiler, tmp_path_factory.mktemp("aarch64") / "hamming_harness", "-static")
    return [emulator, str(binary)]


@pytest.fixture(scope="module")
def host_harness(tmp_path_factory) -> list[str]:
    """The command that runs the harness built for this machine."""
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        skip_or_fail("no C compiler (cc) to build the harness with")
    return [str(build(compiler, tmp_path_factory.mktemp("host") / "hamming_harness"))]


def run_harness(command, directory: Path, path: str, problem, threads=1, window_rows=None):
    """(best_index, best_distance, second_distance) as the harness computes them."""
    query, train, offsets = problem
    problem_file, result_file = directory / "problem.bin", directory / "result.bin"
    header = np.array([len(query), len(train), len(offsets) - 1], dtype="<i8")
    problem_file.write_bytes(
        header.tobytes() + query.tobytes() + train.tobytes() + offsets.astype("<i8").tobytes()
    )
    window = str(window_rows or MAX_WINDOW_ROWS)
    arguments = [path, str(threads), window, str(problem_file), str(result_file)]
    subprocess.run([*command, *arguments], check=True, capture_output=True, timeout=300)
    outputs = np.fromfile(result_file, dtype="<i4").reshape(3, len(offsets) - 1, len(query))
    return tuple(outputs)


def assert_equal(actual, expected) -> None:
    for field, got, wanted in zip(
        ("best_index", "best_distance", "second_distance"), actual, expected, strict=True
    ):
        np.testing.assert_array_equal(got, wanted, err_msg=field)


def test_harness_runs_neon_under_qemu(aarch64_harness):
    listed = subprocess.run(
        [*aarch64_harness, "--paths"], check=True, capture_output=True, text=True
    ).stdout.split()
    assert listed == ["neon", "scalar"]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("path", ["neon", "scalar"])
def test_aarch64_paths_equal_reference(
    path, case, aarch64_harness, tmp_path, make_problem, reference
):
    problem = make_problem(case)
    actual = run_harness(aarch64_harness, tmp_path, path, problem)
    assert_equal(actual, reference(*problem))


@pytest.mark.parametrize("query_count", QUERY_COUNTS)
@pytest.mark.parametrize("path", ["neon", "scalar"])
def test_aarch64_query_counts_across_blocks(
    path, query_count, aarch64_harness, tmp_path, make_stress_problem, reference
):
    problem = make_stress_problem(query_count, EDGE_SIZES, query_count, pool=3)
    actual = run_harness(aarch64_harness, tmp_path, path, problem)
    assert_equal(actual, reference(*problem))


@pytest.mark.parametrize(("threads", "window_rows"), [(1, 1), (2, 5), (3, 64), (3, None)])
@pytest.mark.parametrize("path", ["neon", "scalar"])
def test_aarch64_tiles_windows_and_threads(
    path, threads, window_rows, aarch64_harness, tmp_path, make_stress_problem, reference
):
    problem = make_stress_problem(37, TILE_SIZES, 60 + threads, pool=2)
    actual = run_harness(aarch64_harness, tmp_path, path, problem, threads, window_rows)
    assert_equal(actual, reference(*problem))


@pytest.mark.parametrize("case", ["many_ties", "long_segments"])
def test_host_harness_runs_every_host_path(case, host_harness, tmp_path, make_problem, reference):
    listed = subprocess.run(
        [*host_harness, "--paths"], check=True, capture_output=True, text=True
    ).stdout.split()
    assert listed[-1] == "scalar"
    problem = make_problem(case)
    expected = reference(*problem)
    for path in listed:
        assert_equal(run_harness(host_harness, tmp_path, path, problem, threads=2), expected)


def test_portable_only_build_runs_the_scalar_path(tmp_path, make_problem, reference):
    # CLOUDVSLAM_PORTABLE_ONLY compiles no vector path in, as for a CPU the core has none for.
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        skip_or_fail("no C compiler (cc) to build the harness with")
    command = [str(build(compiler, tmp_path / "portable", "-DCLOUDVSLAM_PORTABLE_ONLY"))]
    listed = subprocess.run([*command, "--paths"], check=True, capture_output=True, text=True)
    assert listed.stdout.split() == ["scalar"]
    problem = make_problem("duplicates")
    assert_equal(run_harness(command, tmp_path, "auto", problem, threads=3), reference(*problem))


def test_harness_rejects_a_path_the_cpu_lacks(host_harness, tmp_path, make_problem):
    lacking = "avx2" if platform.machine() in ("aarch64", "arm64") else "neon"
    with pytest.raises(subprocess.CalledProcessError) as failure:
        run_harness(host_harness, tmp_path, lacking, make_problem("one_query"))
    assert failure.value.returncode == 2
