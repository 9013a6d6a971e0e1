"""Descriptor pairs per second of every Hamming matching option on this machine, in one run.

Workload: 1000 query descriptors against segments of 1000 train descriptors each (up to
1000 segments, 1e9 pairs); slow options run on the first few segments only, since pairs per
second do not depend on the segment count. Each option gets one warm-up call, then
``--repeats`` timed calls; the median counts.

The hardware bound assumes what Sapphire Rapids documents for VPOPCNTQ on zmm registers: one
per cycle per core (port 5), i.e. 8 popcounts of 64 bits, i.e. 2 pairs of 256-bit descriptors
per cycle per core. The clock comes from a chain of dependent register adds (1 cycle each;
adds of an immediate are avoided, as Golden Cove cores fold those at rename and would report
a clock far too high); the VPOPCNTQ ceiling is also measured directly, with 1 and 2 threads,
before and after the timings, since on a shared virtual machine the two vCPUs do not always
get two whole cores.

    python -m bench.bench_kernels --out bench/results/kernels.json
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import platform
import statistics
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from bench.common import machine, versions
from cloudvslam.kernels import (
    FaissKernel,
    NativeKernel,
    NumpyKernel,
    OpencvKernel,
    supported_paths,
)

QUERY_COUNT = 1000
SEGMENT_ROWS = 1000
SEGMENT_COUNT = 1000
PAIRS_PER_VPOPCNTQ = 2  # 8 lanes of 64 bits; a 256-bit descriptor pair needs 4 of them

CALIBRATION_C = r"""
#include <stdint.h>
/* 8 dependent adds of a register per iteration: 1 cycle each, whatever the loop costs. */
void add_chain(int64_t n) {
    int64_t x = 0, y = 1;
    for (int64_t i = 0; i < n; i++) {
        __asm__ volatile("add %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\t"
                         "add %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\tadd %1, %0"
                         : "+r"(x) : "r"(y));
    }
}
/* 8 independent VPOPCNTQ zmm per iteration: measures their throughput. */
void popcnt_throughput(int64_t n) {
    for (int64_t i = 0; i < n; i++) {
        __asm__ volatile("vpopcntq %%zmm0, %%zmm1\n\tvpopcntq %%zmm0, %%zmm2\n\t"
                         "vpopcntq %%zmm0, %%zmm3\n\tvpopcntq %%zmm0, %%zmm4\n\t"
                         "vpopcntq %%zmm0, %%zmm5\n\tvpopcntq %%zmm0, %%zmm6\n\t"
                         "vpopcntq %%zmm0, %%zmm7\n\tvpopcntq %%zmm0, %%zmm8"
                         ::: "xmm1", "xmm2", "xmm3", "xmm4", "xmm5", "xmm6", "xmm7", "xmm8");
    }
}
"""


@dataclass
class Option:
    name: str
    description: str
    computes: str  # "top-2 per segment" or "distance matrix"
    threads: int
    segments: int  # segments of the workload it runs on
    run: Callable[[int], object] | None = None
    status: str = "ok"
    is_kernel: bool = False  # a cloudvslam kernel: its Knn2Result is checked against native


@dataclass
class Measurement:
    name: str
    description: str
    computes: str
    threads: int
    status: str
    pairs: int = 0
    times_s: list[float] = field(default_factory=list)
    median_s: float | None = None
    pairs_per_s: float | None = None
    fraction_of_bound: float | None = None
    fraction_of_measured_ceiling: float | None = None
    matches_native: bool | None = None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/kernels.json"))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    console = Console(width=150)  # the table is wide; keep it readable when piped to a file
    rng = np.random.default_rng(args.seed)
    query = rng.integers(0, 256, size=(QUERY_COUNT, 32), dtype=np.uint8)
    train = rng.integers(0, 256, size=(SEGMENT_COUNT * SEGMENT_ROWS, 32), dtype=np.uint8)
    offsets = np.arange(0, SEGMENT_COUNT * SEGMENT_ROWS + 1, SEGMENT_ROWS, dtype=np.int64)

    calibration = Calibration.build()
    bound_before = calibration.measure() if calibration else {}
    options = make_options(query, train, offsets)
    measurements = [time_option(option, args.repeats) for option in options]
    bound_after = calibration.measure() if calibration else {}
    hardware = summarize_bound(bound_before, bound_after)

    check_agreement(options, measurements, query, train, offsets)
    for measurement in measurements:
        if measurement.pairs_per_s is None:
            continue
        if hardware.get("bound_pairs_per_s"):
            measurement.fraction_of_bound = measurement.pairs_per_s / hardware["bound_pairs_per_s"]
        ceiling = hardware.get(f"measured_ceiling_pairs_per_s_{min(measurement.threads, 2)}t")
        if ceiling:
            measurement.fraction_of_measured_ceiling = measurement.pairs_per_s / ceiling

    print_table(console, measurements, hardware)
    report = {
        "benchmark": "hamming_knn2",
        "workload": {
            "queries": QUERY_COUNT,
            "segment_rows": SEGMENT_ROWS,
            "segments_max": SEGMENT_COUNT,
            "seed": args.seed,
            "note": "slow options run on the first `segments` segments of the same data",
        },
        "warmup_calls": 1,
        "repeats": args.repeats,
        "statistic": "median",
        "machine": machine_info(),
        "versions": compiler_and_versions(),
        "hardware_bound": hardware,
        "results": [asdict(measurement) for measurement in measurements],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    console.print(f"wrote {args.out}")


# ---- the options ---------------------------------------------------------------------------


def make_options(query: np.ndarray, train: np.ndarray, offsets: np.ndarray) -> list[Option]:
    def rows_of(segment: int) -> np.ndarray:
        return train[offsets[segment] : offsets[segment + 1]]

    def kernel_run(kernel) -> Callable[[int], object]:
        def run(segments: int):
            return kernel.knn2(query, train[: offsets[segments]], offsets[: segments + 1])

        return run

    options = [
        Option(
            "numpy-kernel-1t",
            "cloudvslam numpy kernel (np.bitwise_count)",
            "top-2",
            1,
            10,
            kernel_run(NumpyKernel()),
            is_kernel=True,
        )
    ]

    try:
        import faiss

        def faiss_raw(threads: int) -> Callable[[int], object]:
            def run(segments: int):
                faiss.omp_set_num_threads(threads)
                for segment in range(segments):
                    index = faiss.IndexBinaryFlat(256)
                    index.add(rows_of(segment))
                    index.search(query, 2)

            return run

        for threads in (1, 2):
            options.append(
                Option(
                    f"faiss-{threads}t",
                    "faiss-cpu IndexBinaryFlat per segment, search k=2",
                    "top-2",
                    threads,
                    100,
                    faiss_raw(threads),
                )
            )
        options.append(
            Option(
                "faiss-kernel-1t",
                "cloudvslam faiss kernel (IndexBinaryFlat + tie order fix-up)",
                "top-2",
                1,
                100,
                kernel_run(FaissKernel(threads=1)),
                is_kernel=True,
            )
        )
    except ImportError:
        options.append(Option("faiss", "faiss-cpu", "top-2", 1, 0, status="not installed"))

    try:
        import cv2

        def opencv_raw(segments: int):
            cv2.setNumThreads(1)
            matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
            for segment in range(segments):
                matcher.knnMatch(query, rows_of(segment), k=2)

        options.append(
            Option(
                "opencv-1t",
                "OpenCV BFMatcher(NORM_HAMMING).knnMatch k=2 per segment",
                "top-2",
                1,
                30,
                opencv_raw,
            )
        )
        options.append(
            Option(
                "opencv-kernel-1t",
                "cloudvslam opencv kernel (knnMatch + DMatch unpacking + tie fix-up)",
                "top-2",
                1,
                30,
                kernel_run(OpencvKernel(threads=1)),
                is_kernel=True,
            )
        )
    except ImportError:
        options.append(Option("opencv", "opencv-python", "top-2", 1, 0, status="not installed"))

    try:
        import simsimd

        def simsimd_run(threads: int) -> Callable[[int], object]:
            def run(segments: int):
                for segment in range(segments):
                    simsimd.cdist(
                        query, rows_of(segment), metric="hamming", dtype="bin8", threads=threads
                    )

            return run

        for threads in (1, 2):
            options.append(
                Option(
                    f"simsimd-{threads}t",
                    'simsimd.cdist(metric="hamming", dtype="bin8") per segment',
                    "distance matrix",
                    threads,
                    50,
                    simsimd_run(threads),
                )
            )
    except ImportError:
        options.append(
            Option("simsimd", "simsimd", "distance matrix", 1, 0, status="not installed")
        )

    try:
        import numkong

        def numkong_cdist(segments: int):
            for segment in range(segments):
                numkong.cdist(query, rows_of(segment), metric="hamming", dtype="uint1")

        def numkong_packed(segments: int):
            for segment in range(segments):
                numkong.hammings_packed(query, numkong.hammings_pack(rows_of(segment)))

        options.append(
            Option(
                "numkong-cdist-1t",
                'numkong.cdist(metric="hamming", dtype="uint1") per segment',
                "distance matrix",
                1,
                50,
                numkong_cdist,
            )
        )
        options.append(
            Option(
                "numkong-packed-1t",
                "numkong.hammings_pack + hammings_packed per segment (uint32 matrix)",
                "distance matrix",
                1,
                50,
                numkong_packed,
            )
        )
    except ImportError:
        options.append(
            Option("numkong", "numkong", "distance matrix", 1, 0, status="not installed")
        )

    try:
        from usearch.index import MetricKind
        from usearch.index import search as usearch_search

        def usearch_run(threads: int) -> Callable[[int], object]:
            def run(segments: int):
                for segment in range(segments):
                    usearch_search(
                        rows_of(segment), query, 2, MetricKind.Hamming, exact=True, threads=threads
                    )

            return run

        for threads in (1, 2):
            options.append(
                Option(
                    f"usearch-{threads}t",
                    "usearch.index.search(exact=True, MetricKind.Hamming, b1x8) k=2 per segment",
                    "top-2",
                    threads,
                    30,
                    usearch_run(threads),
                )
            )
    except ImportError:
        options.append(Option("usearch", "usearch", "top-2", 1, 0, status="not installed"))

    if NativeKernel.is_available():
        for threads in (1, 2):
            kernel = NativeKernel(threads=threads)
            options.append(
                Option(
                    f"native-{threads}t",
                    f"cloudvslam native kernel, {kernel.path} path",
                    "top-2",
                    threads,
                    SEGMENT_COUNT,
                    kernel_run(kernel),
                    is_kernel=threads > 1,  # 2 threads checked against 1 thread
                )
            )
    else:
        options.append(
            Option("native", "cloudvslam native kernel", "top-2", 1, 0, status="not built")
        )
    return options


def time_option(option: Option, repeats: int) -> Measurement:
    measurement = Measurement(
        option.name, option.description, option.computes, option.threads, option.status
    )
    if option.run is None:
        return measurement
    option.run(option.segments)  # warm-up
    for _ in range(repeats):
        start = time.perf_counter()
        option.run(option.segments)
        measurement.times_s.append(time.perf_counter() - start)
    measurement.pairs = QUERY_COUNT * SEGMENT_ROWS * option.segments
    measurement.median_s = statistics.median(measurement.times_s)
    measurement.pairs_per_s = measurement.pairs / measurement.median_s
    return measurement


def check_agreement(options, measurements, query, train, offsets) -> None:
    """Whether each cloudvslam kernel returns the native kernel's arrays on its subset."""
    if not NativeKernel.is_available():
        return
    native = NativeKernel()
    for option, measurement in zip(options, measurements, strict=True):
        if not option.is_kernel or option.run is None:
            continue
        segments = option.segments
        expected = native.knn2(query, train[: offsets[segments]], offsets[: segments + 1])
        actual = option.run(segments)
        measurement.matches_native = all(
            np.array_equal(getattr(actual, name), getattr(expected, name))
            for name in ("best_index", "best_distance", "second_distance")
        )


# ---- hardware bound ------------------------------------------------------------------------


class Calibration:
    """A tiny C library (compiled here with the system compiler) for clock and VPOPCNTQ."""

    def __init__(self, library: ctypes.CDLL) -> None:
        self.library = library
        for function in (library.add_chain, library.popcnt_throughput):
            function.argtypes = [ctypes.c_int64]

    @classmethod
    def build(cls) -> Calibration | None:
        if platform.machine() not in ("x86_64", "AMD64"):
            return None
        directory = Path(tempfile.mkdtemp(prefix="bench_kernels_"))
        source, library = directory / "calibration.c", directory / "calibration.so"
        source.write_text(CALIBRATION_C)
        compiler = os.environ.get("CC", "cc")
        try:
            subprocess.run(
                [compiler, "-O2", "-shared", "-fPIC", str(source), "-o", str(library)],
                check=True,
                capture_output=True,
            )
        except (OSError, subprocess.CalledProcessError):
            return None
        return cls(ctypes.CDLL(str(library)))

    def measure(self) -> dict[str, float]:
        iterations = 20_000_000
        self.library.add_chain(iterations // 10)
        clock = max(
            8 * iterations / self._timed(self.library.add_chain, iterations, 1) for _ in "ab"
        )
        popcnt = {}
        if "avx512" in supported_paths() or _cpu_flag("avx512_vpopcntdq"):
            for threads in (1, 2):
                seconds = min(
                    self._timed(self.library.popcnt_throughput, iterations, threads) for _ in "ab"
                )
                popcnt[threads] = 8 * iterations * threads / seconds
        return {"clock_hz": clock, **{f"vpopcntq_per_s_{t}t": v for t, v in popcnt.items()}}

    @staticmethod
    def _timed(function, iterations: int, threads: int) -> float:
        # ctypes releases the GIL, so the threads run concurrently.
        workers = [threading.Thread(target=function, args=(iterations,)) for _ in range(threads)]
        start = time.perf_counter()
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
        return time.perf_counter() - start


def summarize_bound(before: dict[str, float], after: dict[str, float]) -> dict[str, object]:
    cores = os.cpu_count() or 1
    summary: dict[str, object] = {
        "assumption": (
            "VPOPCNTQ zmm: 1 per cycle per core (port 5) = 8 x 64-bit popcounts = "
            f"{PAIRS_PER_VPOPCNTQ} pairs of 256-bit descriptors per cycle per core"
        ),
        "cores": cores,
        "cpuinfo_mhz": _cpuinfo_mhz(),
        "before": before,
        "after": after,
    }
    if before and after:
        clock = (before["clock_hz"] + after["clock_hz"]) / 2
        source = "dependent register-add chain (mean of before and after)"
    elif _cpuinfo_mhz():
        clock = _cpuinfo_mhz() * 1e6
        source = "/proc/cpuinfo cpu MHz"
    else:
        return summary
    summary["clock_hz"] = clock
    summary["clock_source"] = source
    summary["bound_pairs_per_s"] = PAIRS_PER_VPOPCNTQ * clock * cores
    for threads in (1, 2):
        key = f"vpopcntq_per_s_{threads}t"
        if key in before and key in after:
            rate = (before[key] + after[key]) / 2
            summary[f"measured_ceiling_pairs_per_s_{threads}t"] = PAIRS_PER_VPOPCNTQ * rate
    return summary


def _cpuinfo_mhz() -> float | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz"):
                return float(line.split(":")[1])
    except OSError:
        pass
    return None


def _cpu_flag(flag: str) -> bool:
    try:
        return flag in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


# ---- report --------------------------------------------------------------------------------


def machine_info() -> dict[str, object]:
    """The common machine record, plus the CPU flags and native paths that matter here."""
    flags: list[str] = []
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("flags"):
                flags = line.split(":", 1)[1].split()
                break
    wanted = ("popcnt", "avx2", "avx512f", "avx512_vpopcntdq", "avx512_bitalg", "avx512_vbmi2")
    return {
        **machine(),
        "cpu_flags": [flag for flag in wanted if flag in flags],
        "native_paths": list(supported_paths()),
    }


def compiler_and_versions() -> dict[str, str | None]:
    found: dict[str, str | None] = versions("faiss-cpu", "simsimd", "numkong", "usearch")
    try:
        found["cc"] = subprocess.run(
            [os.environ.get("CC", "cc"), "--version"], capture_output=True, text=True, check=True
        ).stdout.splitlines()[0]
    except (OSError, subprocess.CalledProcessError, IndexError):
        found["cc"] = None
    return found


def print_table(console: Console, measurements: list[Measurement], hardware: dict) -> None:
    bound = hardware.get("bound_pairs_per_s")
    title = "Hamming 2-NN, 1000 queries x segments of 1000 rows"
    if bound:
        title += (
            f"\nbound {bound:.3g} pairs/s = {PAIRS_PER_VPOPCNTQ} pairs/cycle x "
            f"{hardware['clock_hz'] / 1e9:.2f} GHz x {hardware['cores']} cores"
        )
    table = Table(title=title)
    for column in ("option", "thr", "computes", "pairs", "median ms", "pairs/s", "% bound"):
        table.add_column(column, justify="left" if column in ("option", "computes") else "right")
    table.add_column("% measured ceiling", justify="right")
    table.add_column("= native", justify="center")
    for m in sorted(measurements, key=lambda m: m.pairs_per_s or 0.0):
        if m.pairs_per_s is None:
            table.add_row(m.name, str(m.threads), m.computes, "-", "-", m.status, "-", "-", "-")
            continue
        table.add_row(
            m.name,
            str(m.threads),
            m.computes,
            f"{m.pairs:.0e}",
            f"{m.median_s * 1e3:.1f}",
            f"{m.pairs_per_s:.3g}",
            f"{100 * m.fraction_of_bound:.1f}" if m.fraction_of_bound else "-",
            f"{100 * m.fraction_of_measured_ceiling:.1f}"
            if m.fraction_of_measured_ceiling
            else "-",
            {None: "", True: "yes", False: "NO"}[m.matches_native],
        )
    console.print(table)
    for threads in (1, 2):
        ceiling = hardware.get(f"measured_ceiling_pairs_per_s_{threads}t")
        if ceiling:
            console.print(f"measured VPOPCNTQ ceiling, {threads} thread(s): {ceiling:.3g} pairs/s")


if __name__ == "__main__":
    main()
