"""The RGB-D pose stage and the depth registration before and after they were made fast: time
per frame on the 7-Scenes split, old against new in one run, and how far their answers are apart.

"Old" is the pre-optimization code kept verbatim in tests/reference_pose.py (the tests'
expectation); "new" is cloudvslam as installed (its C kernels where they are built). Database:
frames 0:500 at 2 Hz (built into --work, or a temporary folder); queries 500:1000. Each query
is localized once
to capture the inputs of its pose stage (features, keypoint depths, ranked candidates); then an
old and a new PoseEstimator replay the sequence frame by frame side by side (each keeps its own
previous frame), after a warm-up pass over the first 20 frames. A second pass times guided
matching, the PnP refinement and the RGB-D refinement within the pose and checks that every
guided-matching call gives the same matches. Registration: each query's raw depth registered by
the old and the new DepthRegistration, alternately.

    python -m bench.bench_pose --out bench/results/pose.json
"""

from __future__ import annotations

import argparse
import functools
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table
from testing.pose_inputs import capture_pose_inputs, rotation_difference_rad
from tests import reference_pose as reference

from bench.common import provenance, write_json
from cloudvslam import matching, pose, registration
from cloudvslam.building import build_database
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.datasets.seven_scenes import DEPTH_UNITS_PER_METRE, INVALID_DEPTH, read_depth
from cloudvslam.types import PoseSource

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
WARM_UP_FRAMES = 20
# The stages within the pose, timed exclusively (a stage's time leaves out the stages it calls).
STAGES = ("guided matching", "PnP refinement", "RGB-D refinement")
SIMD_FLAGS = ("sse4_2", "popcnt", "avx", "avx2", "fma", "bmi2", "avx512f", "avx512vpopcntdq")


def simd() -> dict:
    """The SIMD extensions of this CPU (of those that matter here) and the search paths the
    pose kernels run on it."""
    flags: set[str] = set()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = set(line.split(":", 1)[1].split())
                break
    kernels = matching._pose_kernels
    present = [flag for flag in SIMD_FLAGS if flag in flags]
    if "asimd" in flags:  # aarch64's name for NEON
        present.append("neon")
    return {
        "flags": present,
        "pose_kernels": kernels is not None,
        "search_paths": list(kernels.search_paths()) if kernels is not None else [],
    }


class StageClock:
    """Exclusive time per stage: wraps functions so that each call adds its time, less the
    time of the wrapped calls within it, to its stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._inner: list[float] = []

    def wrap(self, function: Callable, stage: str) -> Callable:
        @functools.wraps(function)
        def timed(*arguments, **keywords):
            self._inner.append(0.0)
            started = time.perf_counter()
            try:
                return function(*arguments, **keywords)
            finally:
                elapsed = time.perf_counter() - started
                inner = self._inner.pop()
                self.seconds[stage] += elapsed - inner
                if self._inner:
                    self._inner[-1] += elapsed

        return timed

    def take(self) -> dict[str, float]:
        taken, self.seconds = dict(self.seconds), defaultdict(float)
        return taken


def estimators(landmark_map, settings, reprojection_px) -> dict:
    return {
        "old": reference.PoseEstimator(landmark_map, PoseSource.RGBD, settings, reprojection_px),
        "new": pose.PoseEstimator(landmark_map, PoseSource.RGBD, settings, reprojection_px),
    }


def time_poses(inputs: tuple, captured: list) -> tuple[dict, dict]:
    """Pose time per frame (ms) of old and new, alternately, and how far their poses are."""
    for query, ranked, use_motion in captured[:WARM_UP_FRAMES]:  # imports, caches
        for estimator in estimators(*inputs).values():
            estimator.estimate(query, ranked, use_motion)
    replay = estimators(*inputs)
    times: dict[str, list[float]] = {"old": [], "new": []}
    translation, rotation = [], []
    for query, ranked, use_motion in captured:
        poses = {}
        for name, estimator in replay.items():
            started = time.perf_counter()
            poses[name], _ = estimator.estimate(query, ranked, use_motion)
            times[name].append((time.perf_counter() - started) * 1e3)
        translation.append(float(np.linalg.norm(poses["old"][:3, 3] - poses["new"][:3, 3])))
        rotation.append(rotation_difference_rad(poses["old"], poses["new"]))
    difference = {
        "translation_m_max": max(translation),
        "rotation_rad_max": max(rotation),
        "frames": len(captured),
    }
    return times, difference


def time_stages(inputs: tuple, captured: list) -> tuple[dict, dict]:
    """Time per frame (ms) of each stage within the pose, old and new, and whether every
    guided-matching call of the two gave the same matches."""
    clocks = {"old": StageClock(), "new": StageClock()}
    matches: dict[str, list] = {"old": [], "new": []}
    modules = {"old": (reference, reference.GuidedMatcher), "new": (pose, matching.GuidedMatcher)}
    originals = {}
    for name, (module, matcher) in modules.items():
        clock = clocks[name]
        originals[name] = (module.refine_pose, module.refine_rgbd, matcher.match)
        module.refine_pose = clock.wrap(module.refine_pose, "PnP refinement")
        module.refine_rgbd = clock.wrap(module.refine_rgbd, "RGB-D refinement")

        def recorded(self, *arguments, _match=matcher.match, _name=name, **keywords):
            found = _match(self, *arguments, **keywords)
            matches[_name].append(found)
            return found

        matcher.match = clock.wrap(recorded, "guided matching")
    try:
        stages: dict[str, dict[str, list[float]]] = {name: defaultdict(list) for name in clocks}
        replay = estimators(*inputs)
        for query, ranked, use_motion in captured:
            for name, estimator in replay.items():
                estimator.estimate(query, ranked, use_motion)
                taken = clocks[name].take()
                for stage in STAGES:
                    stages[name][stage].append(taken.get(stage, 0.0) * 1e3)
    finally:
        for name, (module, matcher) in modules.items():
            module.refine_pose, module.refine_rgbd, matcher.match = originals[name]
    same = sum(
        np.array_equal(old[0], new[0]) and np.array_equal(old[1], new[1])
        for old, new in zip(matches["old"], matches["new"], strict=True)
    )
    return stages, {"calls": len(matches["new"]), "identical": int(same)}


def time_registration(dataset_path: Path, selection: FrameSelection) -> tuple[dict, dict]:
    """Registration time per frame (ms), old and new alternately, and whether the registered
    depth maps are bit for bit the same."""
    dataset = open_dataset(dataset_path)
    rig = dataset.rig
    assert rig.depth is not None and rig.color_from_depth is not None
    registrations = {
        "old": reference.DepthRegistration(rig.depth, rig.color.pinhole(), rig.color_from_depth),
        "new": registration.DepthRegistration(rig.depth, rig.color.pinhole(), rig.color_from_depth),
    }
    times: dict[str, list[float]] = {"old": [], "new": []}
    identical = 0
    indices = list(selection.indices(len(dataset)))
    for number, index in enumerate(indices):
        path = Path(dataset_path) / f"frame-{index:06d}.depth.png"
        raw = read_depth(path, DEPTH_UNITS_PER_METRE, INVALID_DEPTH)
        registered = {}
        for name, registration_of in registrations.items():
            started = time.perf_counter()
            registered[name] = registration_of.register(raw)
            if number >= WARM_UP_FRAMES:
                times[name].append((time.perf_counter() - started) * 1e3)
        identical += np.array_equal(
            registered["old"].view(np.uint32), registered["new"].view(np.uint32)
        )
    return times, {"frames": len(indices), "bit_identical": identical}


def summary(values: list[float]) -> dict:
    array = np.asarray(values)
    return {
        "p50": float(np.percentile(array, 50)),
        "p95": float(np.percentile(array, 95)),
        "mean": float(array.mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--out", type=Path, default=Path("bench/results/pose.json"))
    parser.add_argument("--queries", default="500:1000", help="query frames START:STOP[:STEP]")
    parser.add_argument("--work", type=Path, default=None, help="keep the map here (map.db)")
    args = parser.parse_args()
    console = Console(width=140)
    work = args.work or Path(tempfile.mkdtemp(prefix="cloudvslam-bench-pose-"))
    work.mkdir(parents=True, exist_ok=True)
    database = work / "map.db"
    if not database.is_file():
        built = build_database(
            open_dataset(args.dataset), database, selection=FrameSelection(0, 500)
        )
        console.print(f"database: {built.landmarks} landmarks in {built.seconds:.1f} s")
    selection = FrameSelection.parse(args.queries)
    console.print(f"capturing the pose inputs of queries {args.queries} ...")
    landmark_map, settings, reprojection_px, captured = capture_pose_inputs(
        args.dataset, database, selection.indices(len(open_dataset(args.dataset)))
    )
    if len(captured) <= WARM_UP_FRAMES:
        parser.error(
            f"--queries {args.queries} gives {len(captured)} poses; more than the "
            f"{WARM_UP_FRAMES} warm-up frames are needed"
        )
    inputs = (landmark_map, settings, reprojection_px)
    console.print(f"timing {len(captured)} poses, old and new ...")
    pose_ms, difference = time_poses(inputs, captured)
    stage_ms, matches = time_stages(inputs, captured)
    console.print("timing the registration, old and new ...")
    registration_ms, registered = time_registration(args.dataset, selection)

    rows = {"pose": {name: summary(pose_ms[name]) for name in pose_ms}}
    for stage in STAGES:
        rows[stage] = {name: summary(stage_ms[name][stage]) for name in stage_ms}
    rows["registration"] = {name: summary(registration_ms[name]) for name in registration_ms}
    machine = provenance()["machine"]
    instruction_sets = simd()
    table = Table(
        title=f"7-Scenes redkitchen, queries {args.queries}: ms per frame, old against new "
        f"(one run)\n{machine['cpu']}, {machine['cores']} cores; SIMD "
        f"{' '.join(instruction_sets['flags'])}; pose kernels: "
        f"{', '.join(instruction_sets['search_paths']) or 'not built (numpy)'}"
    )
    for column in ("stage", "old p50", "old p95", "new p50", "new p95", "p50 speed-up"):
        table.add_column(column, justify="left" if column == "stage" else "right")
    for stage, row in rows.items():
        old, new = row["old"], row["new"]
        label = stage if stage in ("pose", "registration") else f"  {stage}"
        table.add_row(
            label,
            f"{old['p50']:.2f}",
            f"{old['p95']:.2f}",
            f"{new['p50']:.2f}",
            f"{new['p95']:.2f}",
            f"{old['p50'] / new['p50']:.1f}x",
        )
    console.print(table)
    console.print(
        f"largest pose difference old vs new over {difference['frames']} frames: "
        f"{difference['translation_m_max']:.1e} m, {difference['rotation_rad_max']:.1e} rad; "
        f"guided matches identical in {matches['identical']} of {matches['calls']} calls; "
        f"registered depth bit-identical in {registered['bit_identical']} of "
        f"{registered['frames']} frames"
    )
    write_json(
        args.out,
        {
            "benchmark": "pose",
            **provenance(),
            "simd": instruction_sets,
            "queries": args.queries,
            "frames": len(captured),
            "warm_up_frames": WARM_UP_FRAMES,
            "repeats": 1,
            "ms_per_frame": rows,
            "max_pose_difference": difference,
            "guided_matches": matches,
            "registration": registered,
        },
    )
    console.print(f"JSON written to {args.out}")


if __name__ == "__main__":
    main()
