"""Descriptor pairs per second of every Hamming matching option on this machine, in one run.

Workload: 1000 query descriptors against segments of 1000 train descriptors each (up to
1000 segments, 1e9 pairs); slow options run on the first few segments only, since pairs per
second do not depend on the segment count. Each option gets one warm-up call, then
``--repeats`` timed calls, in passes that run every option once in turn (so that a slow spell
of a shared VM falls on all of them alike); the median counts.

Every native code path this CPU runs gets two rows (1 and 2 threads; ``--path`` keeps one
path) and its own bound: the instructions per descriptor pair of its inner loop (PATH_COSTS,
counted in what GCC 12 -O3 makes of hamming_core.c), each against the measured throughput of
the execution resource that runs it, per cycle and core (small calibration loops of
independent instructions: integer ALU ops, POPCNT, loads, vector ALU ops, VPSHUFB, ...). The
resource that allows the fewest pairs per cycle binds; times the clock and the thread count,
that is the path's bound, and the table gives the fraction of it each row reached. The clock
comes from a chain of dependent register adds (1 cycle each; adds of an immediate are
avoided, as Golden Cove cores fold those at rename and would report a clock far too high),
measured on as many threads as the row uses. The calibration (each run of a resource loop
against an add chain timed right before it, the median of 21) runs before and after the
timings (the better of the two counts), on 1 thread for the bound and also on 2 at once, for
the record: on a shared virtual machine the two vCPUs do not always get two whole cores.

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

from bench.common import cell, commit, machine, markdown, versions
from cloudvslam.kernels import (
    FaissKernel,
    NativeKernel,
    NumpyKernel,
    OpencvKernel,
    supported_paths,
)
from cloudvslam.kernels.native import known_paths
from cloudvslam.kernels.report import describe_kernels

QUERY_COUNT = 1000
SEGMENT_ROWS = 1000
SEGMENT_COUNT = 1000
THREAD_COUNTS = (1, 2)
# Segments each native path runs on: about a second per call.
PATH_SEGMENTS = {"avx512": 1000, "avx2": 1000, "neon": 1000, "popcnt": 500, "scalar": 100}

CALIBRATION_C = r"""
#include <stdint.h>
/* Each loop: n iterations of 24 independent instructions, then a decrement and a branch.
 * Registers: 8 destinations (GPR) and 12 (vector), so that no latency limits them. Vector
 * adds on Zen 5 need 12: 8 chains of VPADDB or VPADDD ran 2.9 a cycle there, 12 ran 4.0 (the
 * same 4.0 as 8 on Zen 3). */
#define LOOP(body, ...) \
    __asm__ volatile("1:\n\t" body "\n\t" DECREMENT : "+r"(n) : "r"(buffer) : "cc", "memory", \
                     __VA_ARGS__)
#define X3(block) block block block
#define X2(block) block block

#if defined(__x86_64__)
#define DECREMENT "dec %0\n\tjnz 1b"
/* 8 dependent adds of a register per iteration: 1 cycle each, whatever the loop costs. */
void add_chain(int64_t n) {
    int64_t x = 0, y = 1;
    for (int64_t i = 0; i < n; i++) {
        __asm__ volatile("add %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\t"
                         "add %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\tadd %1, %0"
                         : "+r"(x) : "r"(y));
    }
}
#define GPR8(op) op(8) op(9) op(10) op(11) op(12) op(13) op(14) op(15)
#define GPRS "rax", "r8", "r9", "r10", "r11", "r12", "r13", "r14", "r15"
#define VEC12(op) op(0) op(1) op(2) op(3) op(4) op(5) op(6) op(7) op(8) op(9) op(10) op(11)
#define VECS "xmm0", "xmm1", "xmm2", "xmm3", "xmm4", "xmm5", "xmm6", "xmm7", "xmm8", "xmm9", \
             "xmm10", "xmm11"
#define ADD(r) "add %%rax, %%r" #r "\n\t"
#define POPCNT(r) "popcnt %%rax, %%r" #r "\n\t"
#define LOAD(r) "mov (%1), %%r" #r "\n\t"
#define VPADDB(r) "vpaddb %%ymm15, %%ymm" #r ", %%ymm" #r "\n\t"
#define VPSHUFB(r) "vpshufb %%ymm15, %%ymm14, %%ymm" #r "\n\t"
#define VLOAD(r) "vmovdqu (%1), %%ymm" #r "\n\t"
#define VPADDD(r) "vpaddd %%zmm15, %%zmm" #r ", %%zmm" #r "\n\t"
#define VPOPCNTD(r) "vpopcntd %%zmm15, %%zmm" #r "\n\t"
void integer_ops(int64_t n, const void *buffer) { LOOP(X3(GPR8(ADD)), GPRS); }
__attribute__((target("popcnt"))) void popcounts(int64_t n, const void *buffer) {
    LOOP(X3(GPR8(POPCNT)), GPRS);
}
void loads(int64_t n, const void *buffer) { LOOP(X3(GPR8(LOAD)), GPRS); }
__attribute__((target("avx2"))) void vector_ops(int64_t n, const void *buffer) {
    LOOP(X2(VEC12(VPADDB)), VECS);
}
__attribute__((target("avx2"))) void shuffles(int64_t n, const void *buffer) {
    LOOP(X2(VEC12(VPSHUFB)), VECS);
}
__attribute__((target("avx2"))) void vector_loads(int64_t n, const void *buffer) {
    LOOP(X2(VEC12(VLOAD)), VECS);
}
__attribute__((target("avx512f"))) void zmm_ops(int64_t n, const void *buffer) {
    LOOP(X2(VEC12(VPADDD)), VECS);
}
__attribute__((target("avx512f,avx512vpopcntdq"))) void zmm_popcounts(int64_t n,
                                                                      const void *buffer) {
    LOOP(X2(VEC12(VPOPCNTD)), VECS);
}
#elif defined(__aarch64__)
#define DECREMENT "subs %0, %0, #1\n\tb.ne 1b"
void add_chain(int64_t n) {
    int64_t x = 0, y = 1;
    for (int64_t i = 0; i < n; i++) {
        __asm__ volatile("add %0, %0, %1\n\tadd %0, %0, %1\n\tadd %0, %0, %1\n\t"
                         "add %0, %0, %1\n\tadd %0, %0, %1\n\tadd %0, %0, %1\n\t"
                         "add %0, %0, %1\n\tadd %0, %0, %1"
                         : "+r"(x) : "r"(y));
    }
}
#define GPR8(op) op(8) op(9) op(10) op(11) op(12) op(13) op(14) op(15)
#define GPRS "x8", "x9", "x10", "x11", "x12", "x13", "x14", "x15"
#define VEC12(op) op(0) op(1) op(2) op(3) op(4) op(5) op(6) op(7) op(8) op(9) op(10) op(11)
#define VECS "v0", "v1", "v2", "v3", "v4", "v5", "v6", "v7", "v8", "v9", "v10", "v11"
#define ADD(r) "add x" #r ", x" #r ", %0\n\t"
#define LOAD(r) "ldr x" #r ", [%1]\n\t"
#define VADD(r) "add v" #r ".16b, v" #r ".16b, v31.16b\n\t"
#define CNT(r) "cnt v" #r ".16b, v31.16b\n\t"
#define VLOAD(r) "ldr q" #r ", [%1]\n\t"
void integer_ops(int64_t n, const void *buffer) { LOOP(X3(GPR8(ADD)), GPRS); }
void loads(int64_t n, const void *buffer) { LOOP(X3(GPR8(LOAD)), GPRS); }
void vector_ops(int64_t n, const void *buffer) { LOOP(X2(VEC12(VADD)), VECS); }
void counts(int64_t n, const void *buffer) { LOOP(X2(VEC12(CNT)), VECS); }
void vector_loads(int64_t n, const void *buffer) { LOOP(X2(VEC12(VLOAD)), VECS); }
#endif
"""
CALIBRATION_OPS_PER_ITERATION = 24


@dataclass(frozen=True)
class Resource:
    """An execution resource and the calibration loop that measures its throughput."""

    function: str  # in CALIBRATION_C
    measures: str
    needs_path: str | None = None  # a native path the CPU must run for the loop to be legal


RESOURCES: dict[str, dict[str, Resource]] = {
    "x86_64": {
        "integer ops": Resource("integer_ops", "ADD r64, r64: any integer ALU"),
        "POPCNT": Resource("popcounts", "POPCNT r64, r64", "popcnt"),
        "loads": Resource("loads", "MOV r64, [L1]: any load"),
        "vector ops": Resource("vector_ops", "VPADDB ymm: any vector ALU", "avx2"),
        "VPSHUFB": Resource("shuffles", "VPSHUFB ymm", "avx2"),
        "ymm loads": Resource("vector_loads", "VMOVDQU ymm, [L1]", "avx2"),
        "zmm ops": Resource("zmm_ops", "VPADDD zmm: any vector ALU", "avx512"),
        "VPOPCNTD": Resource("zmm_popcounts", "VPOPCNTD zmm", "avx512"),
    },
    "aarch64": {
        "integer ops": Resource("integer_ops", "ADD x, x, x: any integer ALU"),
        "loads": Resource("loads", "LDR x, [L1]: any load"),
        "vector ops": Resource("vector_ops", "ADD v.16b: any vector ALU"),
        "CNT": Resource("counts", "CNT v.16b"),
        "vector loads": Resource("vector_loads", "LDR q, [L1]"),
    },
}


@dataclass(frozen=True)
class PathCost:
    """Instructions per descriptor pair of a path's inner loop, by the resource running them."""

    ops_per_pair: dict[str, float]
    counted: str


COUNTING = (
    "instructions per pair of the inner loop GCC 12 -O3 emits (objdump): register moves not "
    "counted; a load that is a memory operand of an ALU instruction counts as a load and as "
    "an ALU op; a broadcast from memory (VPBROADCASTD, LD1R) as a load only"
)
PATH_COSTS: dict[str, dict[str, PathCost]] = {
    "x86_64": {
        "avx512": PathCost(
            {"zmm ops": 55 / 32, "VPOPCNTD": 16 / 32, "loads": 8 / 32},
            "per train row and 2 groups of 16 queries (32 pairs): per group 8 VPXORD, 8 "
            "VPOPCNTD, 7 VPADDD, VPSHLDD, VPMAXUD, 2 VPMINUD; per row a VPADDD (row key) "
            "and 8 VPBROADCASTD loads; queries stay in registers",
        ),
        "avx2": PathCost(
            {"vector ops": 107 / 16, "VPSHUFB": 32 / 16, "ymm loads": 32 / 16, "loads": 48 / 16},
            "per train row and 2 groups of 8 queries (16 pairs): per group 16 VPXOR with a "
            "ymm memory operand (the query halves), 16 VPSHUFB, 15 VPADDB, VPMADDUBSW, "
            "VPMADDWD, VPOR, VPMAXUD, 2 VPMINUD; per row a VPADDD (row key) and 16 "
            "VPBROADCASTD loads",
        ),
        "popcnt": PathCost(
            {"integer ops": 98 / 8, "POPCNT": 32 / 8, "loads": 39 / 8},
            "per train row and block of 8 queries (8 pairs): 32 XOR, 32 POPCNT, 24 ADD, 8 "
            "CMP+JL (fused), pointer ADD + CMP+JB (fused) = 98 integer ops; 4 row loads, 32 "
            "query-word loads, 3 thresholds reloaded",
        ),
        "scalar": PathCost(
            {"integer ops": 226 / 4, "loads": 26 / 4},
            "per train row and block of 4 queries (4 pairs): 16 XOR and 16 SWAR popcounts "
            "(64 SHR, 64 AND, 16 SUB, 31 ADD, 16 IMUL), 12 ADD, 4 CMP+JL, 2 LEA, CMP+JB = "
            "226 integer ops (16 IMUL among them, 4 per pair, not the limit at 1 per cycle)",
        ),
    },
    "aarch64": {
        "neon": PathCost(
            {"vector ops": 68 / 8, "CNT": 16 / 8, "loads": 5 / 8},
            "per train row and 2 groups of 4 queries (8 pairs): per group 8 EOR, 8 CNT, 7 "
            "ADD.16b, 2 UADDLP, MOV + SLI, UMAX, 2 UMIN; per row 7 DUP, an ADD.4s (row key) "
            "and 5 loads; queries stay in registers",
        ),
        "scalar": PathCost(
            {"vector ops": 60 / 4, "CNT": 16 / 4, "integer ops": 34 / 4, "loads": 2 / 4},
            "per train row and block of 4 queries (4 pairs): 16 EOR, 12 ADD, 4 CMP+B.LT, "
            "CMP+B.HI, 2 LDP; each popcount is FMOV + CNT + ADDV (+ FMOV back) on the "
            "vector unit: 28 FMOV, 16 CNT, 16 ADDV",
        ),
    },
}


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
    native_path: str | None = None


@dataclass
class Measurement:
    name: str
    description: str
    computes: str
    threads: int
    status: str
    native_path: str | None = None
    pairs: int = 0
    times_s: list[float] = field(default_factory=list)
    median_s: float | None = None
    pairs_per_s: float | None = None
    pairs_per_cycle_per_core: float | None = None
    bound_pairs_per_s: float | None = None
    bound_resource: str | None = None
    fraction_of_bound: float | None = None
    matches_native: bool | None = None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/kernels.json"))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--path",
        choices=["all", *known_paths()],
        default="all",
        help="Native code path to time and bound (default: every one this CPU runs).",
    )
    args = parser.parse_args()

    console = Console(width=160)  # the table is wide; keep it readable when piped to a file
    rng = np.random.default_rng(args.seed)
    query = rng.integers(0, 256, size=(QUERY_COUNT, 32), dtype=np.uint8)
    train = rng.integers(0, 256, size=(SEGMENT_COUNT * SEGMENT_ROWS, 32), dtype=np.uint8)
    offsets = np.arange(0, SEGMENT_COUNT * SEGMENT_ROWS + 1, SEGMENT_ROWS, dtype=np.int64)
    paths = [p for p in supported_paths() if args.path in ("all", p)]
    if args.path not in ("all", *paths):
        parser.error(f"this CPU does not run the {args.path} path; it runs {supported_paths()}")

    calibration = Calibration.build()
    before = calibration.measure() if calibration else {}
    options = make_options(query, train, offsets, paths)
    measurements = time_options(options, args.repeats)
    after = calibration.measure() if calibration else {}
    hardware = summarize_hardware(before, after, paths)

    check_agreement(options, measurements, query, train, offsets)
    for measurement in measurements:
        apply_bound(measurement, hardware)
    print_table(console, measurements, hardware)
    print_bounds(console, hardware)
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
        "cpu": {"model": machine()["cpu"], "simd_flags": describe_kernels().simd_flags},
        "git": commit(),
        "versions": compiler_and_versions(),
        "hardware": hardware,
        "results": [asdict(measurement) for measurement in measurements],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    console.print(f"wrote {args.out}")


# ---- the options ---------------------------------------------------------------------------


def make_options(
    query: np.ndarray, train: np.ndarray, offsets: np.ndarray, paths: list[str]
) -> list[Option]:
    """Every option that can run here, plus a row saying so for those that cannot."""

    def rows_of(segment: int) -> np.ndarray:
        return train[offsets[segment] : offsets[segment + 1]]

    def kernel_run(kernel) -> Callable[[int], object]:
        def run(segments: int):
            return kernel.knn2(query, train[: offsets[segments]], offsets[: segments + 1])

        return run

    numpy_option = Option(
        "numpy-kernel-1t",
        "cloudvslam numpy kernel (np.bitwise_count)",
        "top-2",
        1,
        10,
        kernel_run(NumpyKernel()),
        is_kernel=True,
    )
    return [
        numpy_option,
        *faiss_options(query, rows_of, kernel_run),
        *opencv_options(query, rows_of, kernel_run),
        *simsimd_options(query, rows_of),
        *numkong_options(query, rows_of),
        *usearch_options(query, rows_of),
        *native_options(paths, kernel_run, show_missing=paths == list(supported_paths())),
    ]


def faiss_options(query, rows_of, kernel_run) -> list[Option]:
    try:
        import faiss
    except ImportError:
        return [Option("faiss", "faiss-cpu", "top-2", 1, 0, status="not installed")]

    def faiss_raw(threads: int) -> Callable[[int], object]:
        def run(segments: int):
            faiss.omp_set_num_threads(threads)
            for segment in range(segments):
                index = faiss.IndexBinaryFlat(256)
                index.add(rows_of(segment))
                index.search(query, 2)

        return run

    description = "faiss-cpu IndexBinaryFlat per segment, search k=2"
    options = [
        Option(f"faiss-{t}t", description, "top-2", t, 100, faiss_raw(t)) for t in THREAD_COUNTS
    ]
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
    return options


def opencv_options(query, rows_of, kernel_run) -> list[Option]:
    try:
        import cv2
    except ImportError:
        return [Option("opencv", "opencv-python", "top-2", 1, 0, status="not installed")]

    def opencv_raw(segments: int):
        cv2.setNumThreads(1)
        matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        for segment in range(segments):
            matcher.knnMatch(query, rows_of(segment), k=2)

    return [
        Option(
            "opencv-1t",
            "OpenCV BFMatcher(NORM_HAMMING).knnMatch k=2 per segment",
            "top-2",
            1,
            30,
            opencv_raw,
        ),
        Option(
            "opencv-kernel-1t",
            "cloudvslam opencv kernel (knnMatch + DMatch unpacking + tie fix-up)",
            "top-2",
            1,
            30,
            kernel_run(OpencvKernel(threads=1)),
            is_kernel=True,
        ),
    ]


def simsimd_options(query, rows_of) -> list[Option]:
    try:
        import simsimd
    except ImportError:
        return [Option("simsimd", "simsimd", "distance matrix", 1, 0, status="not installed")]

    def simsimd_run(threads: int) -> Callable[[int], object]:
        def run(segments: int):
            for segment in range(segments):
                simsimd.cdist(
                    query, rows_of(segment), metric="hamming", dtype="bin8", threads=threads
                )

        return run

    description = 'simsimd.cdist(metric="hamming", dtype="bin8") per segment'
    return [
        Option(f"simsimd-{t}t", description, "distance matrix", t, 50, simsimd_run(t))
        for t in THREAD_COUNTS
    ]


def numkong_options(query, rows_of) -> list[Option]:
    try:
        import numkong
    except ImportError:
        return [Option("numkong", "numkong", "distance matrix", 1, 0, status="not installed")]

    def numkong_cdist(segments: int):
        for segment in range(segments):
            numkong.cdist(query, rows_of(segment), metric="hamming", dtype="uint1")

    def numkong_packed(segments: int):
        for segment in range(segments):
            numkong.hammings_packed(query, numkong.hammings_pack(rows_of(segment)))

    return [
        Option(
            "numkong-cdist-1t",
            'numkong.cdist(metric="hamming", dtype="uint1") per segment',
            "distance matrix",
            1,
            50,
            numkong_cdist,
        ),
        Option(
            "numkong-packed-1t",
            "numkong.hammings_pack + hammings_packed per segment (uint32 matrix)",
            "distance matrix",
            1,
            50,
            numkong_packed,
        ),
    ]


def usearch_options(query, rows_of) -> list[Option]:
    try:
        from usearch.index import MetricKind
        from usearch.index import search as usearch_search
    except ImportError:
        return [Option("usearch", "usearch", "top-2", 1, 0, status="not installed")]

    def usearch_run(threads: int) -> Callable[[int], object]:
        def run(segments: int):
            for segment in range(segments):
                usearch_search(
                    rows_of(segment), query, 2, MetricKind.Hamming, exact=True, threads=threads
                )

        return run

    description = "usearch.index.search(exact=True, MetricKind.Hamming, b1x8) k=2 per segment"
    return [
        Option(f"usearch-{t}t", description, "top-2", t, 30, usearch_run(t)) for t in THREAD_COUNTS
    ]


def native_options(paths: list[str], kernel_run, show_missing: bool) -> list[Option]:
    """native-<path>-<threads>t for each path, each checked against the default kernel; with
    show_missing, a row for each path this CPU lacks."""
    if not NativeKernel.is_available():
        return [Option("native", "cloudvslam native kernel", "top-2", 1, 0, status="not built")]
    fastest = supported_paths()[0]
    options = [
        Option(f"native-{path}", "cloudvslam native kernel", "top-2", 1, 0, status="not on CPU")
        for path in known_paths()
        if path not in supported_paths() and show_missing
    ]
    for path in paths:
        for threads in THREAD_COUNTS:
            kernel = NativeKernel(threads=threads, path=path)
            label = f"{path} path" + (" (auto)" if path == fastest else "")
            options.append(
                Option(
                    f"native-{path}-{threads}t",
                    f"cloudvslam native kernel, {label}",
                    "top-2",
                    threads,
                    PATH_SEGMENTS[path],
                    kernel_run(kernel),
                    is_kernel=(path, threads) != (fastest, 1),  # that one is the reference
                    native_path=path,
                )
            )
    return options


def time_options(options: list[Option], repeats: int) -> list[Measurement]:
    """Each option's median time over ``repeats`` passes, each pass running every option once
    in turn (after one warm-up call each): a slow spell of a shared VM falls on all options
    alike rather than on whichever ran then."""
    measurements = [
        Measurement(
            option.name,
            option.description,
            option.computes,
            option.threads,
            option.status,
            option.native_path,
        )
        for option in options
    ]
    timed = [(option, m) for option, m in zip(options, measurements, strict=True) if option.run]
    for option, _ in timed:
        option.run(option.segments)  # warm-up
    for _ in range(repeats):
        for option, measurement in timed:
            start = time.perf_counter()
            option.run(option.segments)
            measurement.times_s.append(time.perf_counter() - start)
    for option, measurement in timed:
        measurement.pairs = QUERY_COUNT * SEGMENT_ROWS * option.segments
        measurement.median_s = statistics.median(measurement.times_s)
        measurement.pairs_per_s = measurement.pairs / measurement.median_s
    return measurements


def check_agreement(options, measurements, query, train, offsets) -> None:
    """Whether each cloudvslam kernel returns the native kernel's arrays on its subset."""
    if not NativeKernel.is_available():
        return
    native = NativeKernel(path="auto")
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
    """A tiny C library (compiled here with the system compiler) of calibration loops."""

    ITERATIONS = 1_000_000  # of a calibration loop: 2.4e7 instructions, 3 to 12 ms
    RUNS = 21  # the median counts: the machine may be busy with other work

    def __init__(self, library: ctypes.CDLL, resources: dict[str, Resource]) -> None:
        self.library = library
        self.library.add_chain.argtypes = [ctypes.c_int64]
        self.resources = resources
        for resource in resources.values():
            getattr(library, resource.function).argtypes = [ctypes.c_int64, ctypes.c_void_p]
        raw = np.zeros(256, dtype=np.uint8)  # the loads read one 64-byte aligned line
        self.buffer = raw[(-raw.ctypes.data) % 64 :][:64]

    @classmethod
    def build(cls) -> Calibration | None:
        architecture = _architecture()
        if architecture not in RESOURCES:
            return None
        runnable = set(supported_paths()) | {None}
        resources = {
            name: resource
            for name, resource in RESOURCES[architecture].items()
            if resource.needs_path in runnable
        }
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
        return cls(ctypes.CDLL(str(library)), resources)

    def measure(self) -> dict[str, dict[str, float]]:
        """Per thread count: the clock (Hz, the fastest add chain) and each resource's
        throughput in ops per cycle per core. Each run times the resource's loop right after
        an add chain, on the same threads, and divides the two rates: the clock may change
        between runs (boost) but hardly within one; the median run counts."""
        measured: dict[str, dict[str, float]] = {}
        address = self.buffer.ctypes.data
        chain = (self.library.add_chain, (self.ITERATIONS,))
        for threads in THREAD_COUNTS:
            self._timed(*chain, threads)  # warm-up: page in, clock up
            clock_hz = 0.0
            rates: dict[str, float] = {}
            for name, resource in self.resources.items():
                loop = (getattr(self.library, resource.function), (self.ITERATIONS, address))
                ratios = []
                for _ in range(self.RUNS):
                    chain_s, loop_s = self._timed(*chain, threads), self._timed(*loop, threads)
                    clock_hz = max(clock_hz, 8 * self.ITERATIONS / chain_s)
                    ratios.append(CALIBRATION_OPS_PER_ITERATION * chain_s / (8 * loop_s))
                rates[name] = statistics.median(ratios)
            measured[f"{threads}t"] = {"clock_hz": clock_hz, **rates}
        return measured

    @staticmethod
    def _timed(function, arguments: tuple, threads: int) -> float:
        if threads == 1:
            start = time.perf_counter()
            function(*arguments)
            return time.perf_counter() - start
        # ctypes releases the GIL, so the threads run concurrently.
        workers = [threading.Thread(target=function, args=arguments) for _ in range(threads)]
        start = time.perf_counter()
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
        return time.perf_counter() - start


def summarize_hardware(before: dict, after: dict, paths: list[str]) -> dict[str, object]:
    """The better of the two calibrations, and each path's bound computed from it."""
    best = {
        key: {name: max(value, after.get(key, {}).get(name, 0.0)) for name, value in row.items()}
        for key, row in before.items()
    }
    costs = PATH_COSTS.get(_architecture(), {})
    return {
        "cores": os.cpu_count(),
        "calibration": f"ops per cycle per core: median of {Calibration.RUNS} runs, each a "
        "resource loop timed against an add chain right before it; clock: the fastest add "
        "chain; the better of the calibrations before and after the timings",
        "counting": COUNTING,
        "resources": {
            name: resource.measures for name, resource in RESOURCES.get(_architecture(), {}).items()
        },
        "measured": best,
        "before": before,
        "after": after,
        "paths": {path: path_bound(costs[path], best) for path in paths if path in costs and best},
    }


def path_bound(cost: PathCost, measured: dict[str, dict[str, float]]) -> dict[str, object]:
    """Pairs per cycle per core each resource allows (its ops per cycle over the path's ops per
    pair, from the 1-thread calibration); the fewest bind. On t threads the bound is that
    times t times the clock measured on t threads (so it assumes t whole cores; the 2-thread
    calibration in the JSON shows how far the vCPUs share one)."""
    per_cycle = measured["1t"]
    allowed = {
        name: per_cycle[name] / ops for name, ops in cost.ops_per_pair.items() if name in per_cycle
    }
    resource = min(allowed, key=allowed.__getitem__)
    return {
        "ops_per_pair": cost.ops_per_pair,
        "counted": cost.counted,
        "pairs_per_cycle_per_core_by_resource": allowed,
        "binding_resource": resource,
        "bound_pairs_per_cycle_per_core": allowed[resource],
        "bound_pairs_per_s": {
            key: allowed[resource] * row["clock_hz"] * _thread_count(key)
            for key, row in measured.items()
        },
    }


def apply_bound(measurement: Measurement, hardware: dict) -> None:
    if measurement.pairs_per_s is None:
        return
    key = f"{measurement.threads}t"
    clock = hardware["measured"].get(key, {}).get("clock_hz")
    if clock:
        measurement.pairs_per_cycle_per_core = measurement.pairs_per_s / clock / measurement.threads
    bound = hardware["paths"].get(measurement.native_path)
    if bound and key in bound["bound_pairs_per_s"]:
        measurement.bound_pairs_per_s = bound["bound_pairs_per_s"][key]
        measurement.bound_resource = bound["binding_resource"]
        measurement.fraction_of_bound = measurement.pairs_per_s / measurement.bound_pairs_per_s


def _architecture() -> str:
    machine_name = platform.machine()
    return {"AMD64": "x86_64", "arm64": "aarch64"}.get(machine_name, machine_name)


def _thread_count(key: str) -> int:
    return int(key.removesuffix("t"))


# ---- report --------------------------------------------------------------------------------


def machine_info() -> dict[str, object]:
    """The common machine record, plus the CPU flags and native paths that matter here."""
    report = describe_kernels()
    return {
        **machine(),
        "cpu_flags": list(report.simd_flags),
        "native_paths": list(report.native_paths),
        "auto_kernel": report.auto_kernel,
        "auto_native_path": report.native_path,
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
    info = machine_info()
    clocks = ", ".join(
        f"{rates['clock_hz'] / 1e9:.2f} GHz ({key})" for key, rates in hardware["measured"].items()
    )
    title = (
        f"Hamming 2-NN, 1000 queries x segments of 1000 rows\n{info['cpu']}, "
        f"{info['cores']} cores, SIMD: {' '.join(info['cpu_flags']) or '-'}; clock {clocks}"
    )
    table = Table(title=title)
    columns = ["option", "thr", "computes", "pairs", "median ms", "pairs/s", "pairs/cycle/core"]
    columns += ["own bound pairs/s", "binds", "% own bound", "= native"]
    for column in columns:
        justify = "left" if column in ("option", "computes", "binds") else "right"
        table.add_column(column, justify=justify)
    for m in sorted(measurements, key=lambda m: m.pairs_per_s or 0.0):
        if m.pairs_per_s is None:
            table.add_row(m.name, str(m.threads), m.computes, "-", "-", m.status, *"-----")
            continue
        table.add_row(
            m.name,
            str(m.threads),
            m.computes,
            f"{m.pairs:.0e}",
            f"{m.median_s * 1e3:.1f}",
            f"{m.pairs_per_s:.3g}",
            cell(m.pairs_per_cycle_per_core, ".3f"),
            cell(m.bound_pairs_per_s, ".3g"),
            m.bound_resource or "-",
            cell(m.fraction_of_bound and 100 * m.fraction_of_bound, ".1f"),
            {None: "", True: "yes", False: "NO"}[m.matches_native],
        )
    console.print(table)


def print_bounds(console: Console, hardware: dict) -> None:
    """How each bound was counted, and the measured throughputs it rests on."""
    keys = list(hardware["measured"])
    table = Table(title="Bounds: ops per pair of each inner loop against measured throughput")
    table.add_column("path")
    table.add_column("resource")
    table.add_column("ops/pair", justify="right")
    table.add_column(f"measured ops/cycle/core ({' / '.join(keys)})", justify="right")
    table.add_column("allows pairs/cycle/core", justify="right")
    per_cycle = hardware["measured"]
    for path, bound in hardware["paths"].items():
        for resource, ops in bound["ops_per_pair"].items():
            measured = " / ".join(cell(per_cycle[key].get(resource), ".2f") for key in keys)
            allows = cell(bound["pairs_per_cycle_per_core_by_resource"].get(resource), ".3f")
            if resource == bound["binding_resource"]:
                allows += " (binds)"
            table.add_row(path, resource, f"{ops:.3g}", measured, allows)
    console.print(table)
    console.print(
        "The bound on t threads: the binding resource's pairs/cycle/core (from the 1-thread "
        f"calibration) x t x the clock measured on t threads. Ops: {COUNTING}."
    )
    for path, bound in hardware["paths"].items():
        console.print(f"  {path}: {bound['counted']}")


# ---- the docs' table -----------------------------------------------------------------------

# Issue 19's targets on an AVX2-only CPU: (path, least pairs/cycle/core, least share of bound).
TARGETS = (("avx2", 0.4, 0.7), ("popcnt", 0.25, None))
DOC_COLUMNS = ("option", "threads", "pairs/s", "pairs/cycle/core", "% of its own bound", "binds")


def markdown_table(data: dict) -> list[str]:
    """The docs' table of a run's JSON (bench/doc_figures.py renders it): every option that
    ran, fastest first; then each native path's bound and the targets."""
    ran = [row for row in data["results"] if row["pairs_per_s"] is not None]
    rows = [
        [
            row["description"],
            str(row["threads"]),
            f"{row['pairs_per_s']:.3g}",
            cell(row["pairs_per_cycle_per_core"], ".3f"),
            cell(row["fraction_of_bound"] and 100 * row["fraction_of_bound"], ".1f"),
            row["bound_resource"] or "",
        ]
        for row in sorted(ran, key=lambda row: -row["pairs_per_s"])
    ]
    clocks = ", ".join(
        f"{rates['clock_hz'] / 1e9:.2f} GHz on {key}"
        for key, rates in data["hardware"]["measured"].items()
    )
    return [
        *markdown(DOC_COLUMNS, rows),
        "",
        f"Clock (an add chain): {clocks}. Each path's bound, from the 1-thread calibration:",
        "",
        *(f"- {line}" for line in bound_lines(data["hardware"])),
        *(f"- {line}" for line in target_lines(ran)),
    ]


def bound_lines(hardware: dict) -> list[str]:
    """Per native path: the binding resource, its ops per pair and measured ops per cycle."""
    lines = []
    for path, bound in hardware["paths"].items():
        resource = bound["binding_resource"]
        lines.append(
            f"{path}: {bound['ops_per_pair'][resource]:.3g} {resource} a pair at "
            f"{hardware['measured']['1t'][resource]:.2f} a cycle: "
            f"{bound['bound_pairs_per_cycle_per_core']:.3f} pairs a cycle a core"
        )
    return lines


def target_lines(ran: list[dict]) -> list[str]:
    """Issue 19's kernel targets against the native rows of this run, per thread count."""
    lines = []
    for path, least_rate, least_share in TARGETS:
        for row in (row for row in ran if row["native_path"] == path):
            rate, share = row["pairs_per_cycle_per_core"], row["fraction_of_bound"]
            met = rate >= least_rate and (least_share is None or share >= least_share)
            wanted = f">= {least_rate} pairs/cycle/core" + (
                f" and >= {least_share:.0%} of its bound" if least_share else ""
            )
            lines.append(
                f"target (set for an AVX2-only CPU) {path} {wanted}, {row['threads']} "
                f"thread(s): {rate:.3f}, {share:.1%} of its bound: {'met' if met else 'missed'}"
            )
    return lines


if __name__ == "__main__":
    main()
