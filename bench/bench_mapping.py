"""Mapping without ground truth on 7-Scenes: runtime, keyframe ATE, localization against the
map, a second session; and the short measurement that chose the pose-graph solver.

Map: frames 0:500 with ``--poses slam`` (the mapper never reads ground truth; the benchmark
reads it afterwards to score). Keyframe ATE after one rigid alignment (Umeyama, no scale)
fitted between the optimized keyframes and ground truth, beside the odometry-only ATE.
Localization of 500:1000 against that map (inline backend), scored after the same alignment,
beside the map built from ground truth. Second session: ``db add --poses slam`` of 500:1000,
the added keyframes scored after the same alignment, and the same run added to the map built
from ground truth (no alignment needed). Every score is given after two
alignments: the standard one on positions only, and one fitted on the keyframes' whole poses
(``geometry.align_poses``), since the keyframes of 0:500 lie close to a line and positions
alone leave the rotation about it to the noise. Last, the synthetic corridor: loop drift
before and after optimization, and a false loop added to its graph.

    python -m bench.bench_mapping --out bench/results/mapping.json
    python -m bench.bench_mapping --solvers-only       # gtsam vs pyceres vs symforce
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from bench.common import provenance, versions, write_json
from cloudvslam.building import add_to_database, build_database
from cloudvslam.config import LocalizationConfig
from cloudvslam.datasets import FrameSelection, Intrinsics, open_dataset
from cloudvslam.evaluation import evaluate
from cloudvslam.geometry import (
    align_poses,
    align_rigid,
    invert_pose,
    pose_errors,
    rotation_angle_deg,
    transform_points,
)
from cloudvslam.mapping.depth_alignment import alignment_residuals
from cloudvslam.mapping.graph import EdgeKind
from cloudvslam.mapping.settings import DepthAlignmentSettings, MappingSettings
from cloudvslam.pipeline import ground_truth_of, localize_dataset
from cloudvslam.results import localized_trajectory

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"


def keyframe_truth(dataset, result) -> np.ndarray:
    """Ground truth of the keyframes as colour-camera poses (mapping estimates those)."""
    return np.array(
        [
            dataset.rig.color_pose(dataset.ground_truth(k.observation.frame_index))
            for k in result.keyframes
        ]
    )


def rmse(residual: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


def aligned(poses: np.ndarray, truth_from_map: np.ndarray) -> np.ndarray:
    return np.einsum("ij,njk->nik", truth_from_map, poses)


def map_run(
    dataset_path: Path,
    database: Path,
    frames: str,
    intrinsics: Intrinsics | None,
    mapping: MappingSettings | None = None,
):
    """Map the frames; score the keyframes after each alignment; return the alignments too."""
    dataset = open_dataset(dataset_path, intrinsics)
    started = time.perf_counter()
    summary = build_database(
        dataset, database, selection=FrameSelection.parse(frames), poses="slam", mapping=mapping
    )
    wall = time.perf_counter() - started
    result = summary.mapping
    truth = keyframe_truth(dataset, result)
    alignments = {name: fit(result.world_from_cam, truth) for name, fit in ALIGNMENTS.items()}
    odometry_alignment = align_rigid(result.odometry_world_from_cam[:, :3, 3], truth[:, :3, 3])
    centred = truth[:, :3, 3] - truth[:, :3, 3].mean(axis=0)
    return {
        "odometry_steps": odometry_steps(result, truth),
        "frames": frames,
        "intrinsics": None if intrinsics is None else vars(intrinsics),
        "wall_s": wall,
        "mapping_s": result.summary.seconds,
        "keyframes": result.summary.keyframes,
        "edges": result.summary.edges,
        "edges_refined_by_depth": result.summary.edges_refined_by_depth,
        "loops_accepted": result.summary.loops_accepted,
        "loops_down_weighted": result.summary.loops_down_weighted,
        "tracking_failures": result.summary.tracking.failures,
        "lost": result.summary.tracking.lost,
        "repeated_images": result.summary.tracking.repeated_images,
        # RMS extent of the keyframes along their principal axes: a thin third axis leaves
        # the position-only alignment's rotation about the path ill-conditioned.
        "keyframe_spread_m": np.linalg.svd(centred, compute_uv=False) / np.sqrt(len(centred)),
        "ate_odometry_m": rmse(
            transform_points(odometry_alignment, result.odometry_world_from_cam[:, :3, 3])
            - truth[:, :3, 3]
        ),
        "ate_m": keyframe_errors(result.world_from_cam, truth, alignments["positions"])[0],
        "by_alignment": {
            name: dict(
                zip(
                    ("ate_m", "rotation_error_deg_median"),
                    keyframe_errors(result.world_from_cam, truth, alignment),
                    strict=True,
                )
            )
            for name, alignment in alignments.items()
        },
    }, alignments


def odometry_steps(result, truth: np.ndarray) -> dict:
    """Each depth-refined odometry edge beside the published poses' step between the same two
    keyframes: how far apart the two are, and the median point-to-plane distance each leaves
    between the keyframes' depth images (the test of a step that needs no ground truth)."""
    settings = DepthAlignmentSettings()
    differences, published, mapped = [], [], []
    for edge in result.edges:
        if edge.kind is not EdgeKind.ODOMETRY or not edge.depth_pairs:
            continue
        source, target = result.keyframes[edge.source], result.keyframes[edge.target]
        step = invert_pose(truth[edge.source]) @ truth[edge.target]
        differences.append(pose_errors(edge.source_from_target, step))
        for pose, out in ((step, published), (edge.source_from_target, mapped)):
            residuals = alignment_residuals(
                source.observation.depth, target.observation.depth, pose, settings
            )
            out.append(float(np.median(np.abs(residuals))))
    differences_array = np.array(differences).reshape(-1, 2)
    return {
        "steps": len(differences),
        "difference_m_median": float(np.median(differences_array[:, 0])),
        "difference_deg_median": float(np.median(differences_array[:, 1])),
        "residual_m_median_published": float(np.median(published)),
        "residual_m_median_mapped": float(np.median(mapped)),
        "steps_published_fits_better": int(np.sum(np.array(published) < np.array(mapped))),
    }


def keyframe_errors(poses: np.ndarray, truth: np.ndarray, truth_from_map: np.ndarray):
    """Keyframe ATE (m) and median rotation error (deg) after one alignment."""
    moved = aligned(poses, truth_from_map)
    rotations = [
        pose_errors(estimate, true)[1] for estimate, true in zip(moved, truth, strict=True)
    ]
    return rmse(moved[:, :3, 3] - truth[:, :3, 3]), float(np.median(rotations))


def localize_queries(dataset_path, database, out, queries):
    config = LocalizationConfig()
    return localize_dataset(dataset_path, database, out, config, FrameSelection.parse(queries))


def localization_share(dataset_path, run, queries, truth_from_map=None) -> dict:
    """A localization run scored against ground truth, after the map's alignment if given."""
    dataset = open_dataset(dataset_path)
    # Colour-camera estimates, aligned in the map's frame, then in the dataset's convention.
    stamps, poses = localized_trajectory(run.record.results)
    if truth_from_map is not None:
        poses = aligned(poses, truth_from_map)
    poses = dataset.rig.dataset_pose(poses)
    truth_ns, truth_poses = ground_truth_of(dataset, FrameSelection.parse(queries))
    evaluation = evaluate(stamps, poses, truth_ns, truth_poses, run.record.results)
    return {
        "within_10cm_10deg": evaluation.success_of_queries["10cm_10deg"],
        "within_5cm_5deg": evaluation.success_of_queries["5cm_5deg"],
        "median_error_m": evaluation.translation_m.median,
        "median_rotation_deg": evaluation.rotation_deg.median,
        "localized_share": evaluation.localized_share,
        "pose_sources": evaluation.pose_sources,
    }


def alignment_noise_effect(
    old_truth: np.ndarray, new_truth: np.ndarray, rms_m: float, draws: int = 2000
) -> dict:
    """How far independent noise of ``rms_m`` on the first map's keyframe positions would move
    the second session's keyframes through the alignment fitted on the first map alone."""
    rng = np.random.default_rng(0)
    moved = []
    for _ in range(draws):
        noisy = old_truth + rng.normal(0.0, rms_m / np.sqrt(3), old_truth.shape)
        alignment = align_rigid(old_truth, noisy)
        moved.append(rmse(transform_points(alignment, new_truth) - new_truth))
    return {
        "draws": draws,
        "rms_m": rms_m,
        "median_m": float(np.median(moved)),
        "p90_m": float(np.percentile(moved, 90)),
    }


def second_session(
    dataset_path, database, frames, alignments, mapping: MappingSettings | None = None
) -> dict:
    dataset = open_dataset(dataset_path)
    started = time.perf_counter()
    summary = add_to_database(
        dataset, database, FrameSelection.parse(frames), poses="slam", mapping=mapping
    )
    result = summary.mapping
    truth = keyframe_truth(dataset, result)
    wall = time.perf_counter() - started
    ates = {
        name: keyframe_errors(result.world_from_cam, truth, alignment)[0]
        for name, alignment in alignments.items()
    }
    # The whole two-session map (the existing keyframes, found by their stamps, and the
    # added ones) after one alignment of all its keyframes, as a user scoring an exported map.
    index_of = {dataset.timestamp_ns(index): index for index in range(len(dataset))}
    assert result.prior is not None
    old_truth = np.array(
        [
            dataset.rig.color_pose(dataset.ground_truth(index_of[k.timestamp_ns]))
            for k in result.prior.keyframes
        ]
    )
    old = np.array([k.world_from_cam for k in result.prior.keyframes])
    every, every_truth = (
        np.concatenate([old, result.world_from_cam]),
        np.concatenate([old_truth, truth]),
    )
    whole = align_rigid(every[:, :3, 3], every_truth[:, :3, 3])
    residual = transform_points(whole, every[:, :3, 3]) - every_truth[:, :3, 3]
    # The added keyframes' own shape: aligned on themselves.
    alone = align_rigid(result.world_from_cam[:, :3, 3], truth[:, :3, 3])
    between = alignments["positions"][:3, :3] @ whole[:3, :3].T
    axes = np.linalg.svd(old_truth[:, :3, 3] - old_truth[:, :3, 3].mean(axis=0))[2]
    first_map_ate = rmse(
        transform_points(alignments["positions"], old[:, :3, 3]) - old_truth[:, :3, 3]
    )
    return {
        # The first map's alignment against the two-session one, and what noise alone on the
        # first map (of its own ATE) would make of the second session through that alignment.
        "alignment_rotation_deg": rotation_angle_deg(between),
        # ... as a rotation vector along the first map's principal axes, the longest first.
        "alignment_rotation_about_axes_deg": np.degrees(axes @ cv2.Rodrigues(between)[0].ravel()),
        "alignment_noise_effect": alignment_noise_effect(
            old_truth[:, :3, 3], truth[:, :3, 3], first_map_ate
        ),
        "frames": frames,
        "wall_s": wall,
        "keyframes": result.summary.keyframes,
        "edges": result.summary.edges,
        "edges_refined_by_depth": result.summary.edges_refined_by_depth,
        "loops_accepted": result.summary.loops_accepted,
        "loops_down_weighted": result.summary.loops_down_weighted,
        "not_relocalized_frames": result.summary.tracking.not_relocalized,
        "ate_odometry_m": keyframe_errors(
            result.odometry_world_from_cam, truth, alignments["positions"]
        )[0],
        "ate_m": ates["positions"],
        "ate_m_by_alignment": ates,
        "whole_map_aligned_once": {
            "ate_m": rmse(residual),
            "ate_m_existing": rmse(residual[: len(old)]),
            "ate_m_added": rmse(residual[len(old) :]),
        },
        "ate_m_aligned_on_itself": rmse(
            transform_points(alone, result.world_from_cam[:, :3, 3]) - truth[:, :3, 3]
        ),
    }


def corridor_run(work: Path) -> dict:
    """One lap of the synthetic corridor at 5 Hz (its path ends where it started): the drift
    between the loop's two ends and the keyframe ATE, after odometry and after optimization;
    then a false loop (the keyframes a quarter and three quarters round claimed to coincide,
    with the information of the strongest true loop) added to the same graph."""
    from testing.loops import add_false_loop, loop_drift

    from cloudvslam.mapping import map_sequence
    from cloudvslam.synth import SynthSettings, synthesize

    folder = work / "corridor"
    synthesize(folder, SynthSettings(scene="corridor", laps=1, fps=5.0), workers=2)
    dataset = open_dataset(folder)
    started = time.perf_counter()
    result = map_sequence(dataset, None)  # the corridor's ground truth is read only below
    wall = time.perf_counter() - started
    truth = np.array([dataset.ground_truth(k.observation.frame_index) for k in result.keyframes])

    def ate(positions: np.ndarray) -> float:
        alignment = align_rigid(positions, truth[:, :3, 3])
        return rmse(transform_points(alignment, positions) - truth[:, :3, 3])

    false_loop = add_false_loop(result)
    return {
        "frames": len(dataset),
        "keyframes": result.summary.keyframes,
        "loops_accepted": result.summary.loops_accepted,
        "edges_refined_by_depth": result.summary.edges_refined_by_depth,
        "wall_s": wall,
        "loop_drift_odometry_m": loop_drift(result.odometry_world_from_cam, truth),
        "loop_drift_optimized_m": loop_drift(result.world_from_cam, truth),
        "ate_odometry_m": ate(result.odometry_world_from_cam[:, :3, 3]),
        "ate_m": ate(result.world_from_cam[:, :3, 3]),
        "false_loop_weight": false_loop.weight,
        "ate_clean_graph_m": ate(false_loop.clean_xyz),
        "ate_with_false_loop_m": ate(false_loop.bent_xyz),
    }


# The map's frame is arbitrary: one rigid transform onto ground truth before scoring. The
# standard fit (TUM's ATE, evo) uses the keyframe positions only; the second also fits the
# keyframes' orientations (1 m^2 per unit of squared chordal distance).
ALIGNMENTS = {
    "positions": lambda poses, truth: align_rigid(poses[:, :3, 3], truth[:, :3, 3]),
    "poses": lambda poses, truth: align_poses(poses, truth),
}


# The solver measurement: one synthetic loop (poses on a circle, noisy odometry, true loops
# between its ends, one false loop across it), solved by each candidate with a Cauchy loss.
SOLVER_POSES = 200
SIGMA_RAD, SIGMA_M = 0.003, 0.01


def solver_problem(seed: int = 0) -> dict:
    import gtsam

    rng = np.random.default_rng(seed)
    angles = np.linspace(0, 2 * np.pi, SOLVER_POSES, endpoint=False)
    truth = []
    for angle in angles:
        pose = np.eye(4)
        pose[:3, :3] = gtsam.Rot3.Rz(angle + np.pi / 2).matrix()
        pose[:3, 3] = [5 * np.cos(angle), 5 * np.sin(angle), 0.0]
        truth.append(pose)
    truth = np.array(truth)

    def measure(a: int, b: int) -> np.ndarray:
        noise = np.concatenate([rng.normal(0, SIGMA_RAD, 3), rng.normal(0, SIGMA_M, 3)])
        return np.linalg.inv(truth[a]) @ truth[b] @ gtsam.Pose3.Expmap(noise).matrix()

    edges = [("odometry", i, i + 1, measure(i, i + 1)) for i in range(SOLVER_POSES - 1)]
    edges += [("loop", i, SOLVER_POSES - 5 + i, measure(i, SOLVER_POSES - 5 + i)) for i in range(5)]
    edges.append(("loop", 40, 140, np.eye(4)))  # false: 10 m apart
    initial = [truth[0]]
    for _, _, _, measured in edges[: SOLVER_POSES - 1]:
        initial.append(initial[-1] @ measured)
    information = np.diag([1 / SIGMA_RAD**2] * 3 + [1 / SIGMA_M**2] * 3)
    return {
        "truth": truth,
        "initial": np.array(initial),
        "edges": edges,
        "information": information,
    }


def _ate(poses: np.ndarray, truth: np.ndarray) -> float:
    alignment = align_rigid(poses[:, :3, 3], truth[:, :3, 3])
    return rmse(transform_points(alignment, poses[:, :3, 3]) - truth[:, :3, 3])


def solve_gtsam(problem: dict) -> dict:
    import gtsam

    started = time.perf_counter()
    graph = gtsam.NonlinearFactorGraph()
    graph.add(
        gtsam.PriorFactorPose3(
            0, gtsam.Pose3(problem["initial"][0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
        )
    )
    gaussian = gtsam.noiseModel.Gaussian.Information(problem["information"])
    robust = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Cauchy.Create(3.0), gaussian
    )
    for kind, a, b, measured in problem["edges"]:
        noise = robust if kind == "loop" else gaussian
        graph.add(gtsam.BetweenFactorPose3(a, b, gtsam.Pose3(measured), noise))
    values = gtsam.Values()
    for i, pose in enumerate(problem["initial"]):
        values.insert(i, gtsam.Pose3(pose))
    setup = time.perf_counter() - started
    started = time.perf_counter()
    result = gtsam.LevenbergMarquardtOptimizer(
        graph, values, gtsam.LevenbergMarquardtParams()
    ).optimize()
    solve = time.perf_counter() - started
    poses = np.array([result.atPose3(i).matrix() for i in range(SOLVER_POSES)])
    factor = graph.at(graph.size() - 1)
    whitened = np.linalg.cholesky(problem["information"]).T @ factor.unwhitenedError(result)
    weight = float(robust.robust().weight(np.linalg.norm(whitened)))
    return {
        "solver": f"gtsam {versions('gtsam')['gtsam']} (LM, Cauchy)",
        "setup_s": setup,
        "solve_s": solve,
        "ate_m": _ate(poses, problem["truth"]),
        "false_loop_weight": weight,
    }


def _log_se3(pose: np.ndarray) -> np.ndarray:
    import gtsam

    return gtsam.Pose3.Logmap(gtsam.Pose3(pose))


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    import gtsam

    return gtsam.Pose3.Expmap(xi).matrix()


def solve_pyceres(problem: dict) -> dict:
    """Ceres through pyceres: SE(3) has no built-in between-cost there, so the cost is Python
    (a 6-vector per pose, numeric derivatives) and runs in the interpreter for every residual."""
    import pyceres

    sqrt_information = np.linalg.cholesky(problem["information"]).T

    class Between(pyceres.CostFunction):
        def __init__(self, measured: np.ndarray) -> None:
            super().__init__()
            self.inverse = np.linalg.inv(measured)
            self.set_num_residuals(6)
            self.set_parameter_block_sizes([6, 6])

        def residual(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
            relative = np.linalg.inv(_exp_se3(a)) @ _exp_se3(b)
            return sqrt_information @ _log_se3(self.inverse @ relative)

        def Evaluate(self, parameters, residuals, jacobians):  # noqa: N802 (ceres' name)
            a, b = np.array(parameters[0]), np.array(parameters[1])
            residuals[:] = self.residual(a, b)
            if jacobians is not None:
                for block, (x, other) in enumerate(((a, b), (b, a))):
                    if jacobians[block] is None:
                        continue
                    columns = []
                    for k in range(6):
                        step = np.zeros(6)
                        step[k] = 1e-6
                        if block == 0:
                            plus, minus = (
                                self.residual(x + step, other),
                                self.residual(x - step, other),
                            )
                        else:
                            plus, minus = (
                                self.residual(other, x + step),
                                self.residual(other, x - step),
                            )
                        columns.append((plus - minus) / 2e-6)
                    jacobians[block][:] = np.column_stack(columns).ravel()
            return True

    started = time.perf_counter()
    blocks = [_log_se3(pose).copy() for pose in problem["initial"]]
    ceres_problem = pyceres.Problem()
    costs = []
    for kind, a, b, measured in problem["edges"]:
        cost = Between(measured)
        costs.append(cost)
        loss = pyceres.CauchyLoss(3.0) if kind == "loop" else None
        ceres_problem.add_residual_block(cost, loss, [blocks[a], blocks[b]])
    ceres_problem.set_parameter_block_constant(blocks[0])
    options = pyceres.SolverOptions()
    options.linear_solver_type = pyceres.LinearSolverType.SPARSE_NORMAL_CHOLESKY
    options.max_num_iterations = 100
    setup = time.perf_counter() - started
    started = time.perf_counter()
    summary = pyceres.SolverSummary()
    pyceres.solve(options, ceres_problem, summary)
    solve = time.perf_counter() - started
    poses = np.array([_exp_se3(block) for block in blocks])
    whitened = costs[-1].residual(blocks[40], blocks[140])
    weight = 1.0 / (1.0 + float(whitened @ whitened) / 9.0)
    return {
        "solver": f"pyceres {versions('pyceres')['pyceres']} (LM, Cauchy, Python cost)",
        "setup_s": setup,
        "solve_s": solve,
        "ate_m": _ate(poses, problem["truth"]),
        "false_loop_weight": weight,
    }


def solve_symforce(problem: dict) -> dict:
    """symforce's Python optimizer: the residual is symbolic and generated once (counted in
    setup); it has no robust loss in the factor, so a Cauchy weight is written into it."""
    global sf  # symforce reads the residuals' type hints, which name sf, from this module
    import symforce

    symforce.set_epsilon_to_symbol()
    import symforce.symbolic as sf
    from symforce.opt.factor import Factor
    from symforce.opt.optimizer import Optimizer
    from symforce.values import Values

    sqrt_information = np.linalg.cholesky(problem["information"]).T

    def between(
        a: sf.Pose3, b: sf.Pose3, measured: sf.Pose3, sqrt_info: sf.M66, epsilon: sf.Scalar
    ) -> sf.V6:
        return sqrt_info * sf.V6(measured.local_coordinates(a.inverse() * b, epsilon=epsilon))

    def robust_between(
        a: sf.Pose3, b: sf.Pose3, measured: sf.Pose3, sqrt_info: sf.M66, epsilon: sf.Scalar
    ) -> sf.V6:
        r = between(a, b, measured, sqrt_info, epsilon)
        return r * sf.sqrt(sf.log(1 + r.squared_norm() / 9) * 9 / (r.squared_norm() + epsilon))

    def pose_of(matrix: np.ndarray):
        import sym

        return sym.Pose3(R=sym.Rot3.from_rotation_matrix(matrix[:3, :3]), t=matrix[:3, 3].tolist())

    started = time.perf_counter()
    values = Values(epsilon=sf.numeric_epsilon, sqrt_info=sqrt_information)
    factors = []
    for i, pose in enumerate(problem["initial"]):
        values[f"pose{i}"] = pose_of(pose)
    for index, (kind, a, b, measured) in enumerate(problem["edges"]):
        values[f"measured{index}"] = pose_of(measured)
        factors.append(
            Factor(
                residual=robust_between if kind == "loop" else between,
                keys=[f"pose{a}", f"pose{b}", f"measured{index}", "sqrt_info", "epsilon"],
            )
        )
    optimizer = Optimizer(
        factors=factors, optimized_keys=[f"pose{i}" for i in range(1, SOLVER_POSES)]
    )
    setup = time.perf_counter() - started
    started = time.perf_counter()
    result = optimizer.optimize(values)
    solve = time.perf_counter() - started
    poses = []
    for i in range(SOLVER_POSES):
        pose = result.optimized_values[f"pose{i}"]
        matrix = np.eye(4)
        matrix[:3, :3] = pose.rotation().to_rotation_matrix()
        matrix[:3, 3] = pose.position()
        poses.append(matrix)
    return {
        "solver": f"symforce {versions('symforce')['symforce']} (LM, Cauchy in residual)",
        "setup_s": setup,
        "solve_s": solve,
        "ate_m": _ate(np.array(poses), problem["truth"]),
        "false_loop_weight": float("nan"),
    }


def compare_solvers() -> list[dict]:
    problem = solver_problem()
    rows = [
        {
            "solver": "odometry only",
            "setup_s": 0.0,
            "solve_s": 0.0,
            "ate_m": _ate(problem["initial"], problem["truth"]),
            "false_loop_weight": float("nan"),
        }
    ]
    for solve in (solve_gtsam, solve_pyceres, solve_symforce):
        try:
            rows.append(solve(problem))
        except Exception as error:  # a solver that cannot run here is reported, not fatal
            rows.append({"solver": solve.__name__.removeprefix("solve_"), "error": repr(error)})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--out", type=Path, default=Path("bench/results/mapping.json"))
    parser.add_argument("--solvers-only", action="store_true", help="only the solver comparison")
    parser.add_argument("--no-solvers", action="store_true", help="skip the solver comparison")
    args = parser.parse_args()
    console = Console(width=160)
    report: dict = provenance("gtsam", "pyceres", "symforce")
    if not args.no_solvers:
        report["solvers"] = compare_solvers()
        table = Table(title="pose-graph solvers: the same graph (loop of 200 poses, 1 false loop)")
        for column in ("solver", "setup s", "solve s", "ATE m", "false loop weight"):
            table.add_column(column, justify="right")
        for row in report["solvers"]:
            table.add_row(
                row["solver"],
                f"{row.get('setup_s', float('nan')):.3f}",
                f"{row.get('solve_s', float('nan')):.3f}",
                f"{row.get('ate_m', float('nan')):.4f}",
                f"{row.get('false_loop_weight', float('nan')):.3f}"
                if "error" not in row
                else row["error"][:40],
            )
        console.print(table)
    if not args.solvers_only:
        work = Path(tempfile.mkdtemp(prefix="cloudvslam-bench-mapping-"))
        slam_db, gt_db = work / "slam.db", work / "gt.db"
        mapped, alignments = map_run(args.dataset, slam_db, "0:500", None)
        mapped_525, _ = map_run(
            args.dataset, work / "slam525.db", "0:500", Intrinsics(525, 525, 320, 240)
        )
        # Before 7-Scenes' repeated images were kept from becoming keyframes.
        mapped_repeats, _ = map_run(
            args.dataset,
            work / "slam-repeats.db",
            "0:500",
            None,
            MappingSettings.model_validate({"tracking": {"keyframes_from_repeated_images": True}}),
        )
        build_database(open_dataset(args.dataset), gt_db, selection=FrameSelection(0, 500))
        gt_run = localize_queries(args.dataset, gt_db, work / "run-gt", "500:1000")
        against_gt = localization_share(args.dataset, gt_run, "500:1000")
        slam_run = localize_queries(args.dataset, slam_db, work / "run-slam", "500:1000")
        against_slam = {
            name: localization_share(args.dataset, slam_run, "500:1000", alignment)
            for name, alignment in alignments.items()
        }
        shutil.copy(slam_db, work / "two.db")
        session = second_session(args.dataset, work / "two.db", "500:1000", alignments)
        # The same second run added to the map built from ground truth, which is already in
        # the dataset's frame: its score needs no alignment, so it shows the second session's
        # placement apart from how well the first map's alignment is determined.
        shutil.copy(gt_db, work / "gt-two.db")
        into_gt = second_session(
            args.dataset, work / "gt-two.db", "500:1000", {"positions": np.eye(4)}
        )
        # And with the old keyframes taken as exact (no widening of the edges to them).
        shutil.copy(gt_db, work / "gt-exact.db")
        exact = MappingSettings.model_validate(
            {"pose_graph": {"fixed_sigma_m": 0.0, "fixed_sigma_deg": 0.0}}
        )
        into_gt_exact = second_session(
            args.dataset, work / "gt-exact.db", "500:1000", {"positions": np.eye(4)}, exact
        )
        report.update(
            mapping=mapped,
            mapping_intrinsics_525=mapped_525,
            mapping_repeated_images_as_keyframes=mapped_repeats,
            localization_gt_map=against_gt,
            localization_slam_map=against_slam["positions"],
            localization_slam_map_pose_aligned=against_slam["poses"],
            second_session=session,
            second_session_into_gt_map=into_gt,
            second_session_into_gt_map_exact=into_gt_exact,
        )
        table = Table(title="7-Scenes redkitchen, --poses slam (ground truth only to score)")
        for column in (
            "run",
            "frames",
            "keyframes",
            "loops (down-weighted)",
            "ATE odometry",
            "ATE optimized",
            "wall s",
        ):
            table.add_column(column, justify="right")
        for name, row in (
            ("map (default rig)", mapped),
            ("map, colour 525 px", mapped_525),
            ("map, repeated images as keyframes", mapped_repeats),
            ("db add (same alignment)", session),
            ("db add into the GT map (no alignment)", into_gt),
            ("  the same, old keyframes taken as exact", into_gt_exact),
        ):
            table.add_row(
                name,
                row["frames"],
                str(row["keyframes"]),
                f"{row['loops_accepted']} ({row['loops_down_weighted']})",
                f"{row['ate_odometry_m'] * 100:.2f} cm",
                f"{row['ate_m'] * 100:.2f} cm",
                f"{row['wall_s']:.1f}",
            )
        whole = session["whole_map_aligned_once"]
        table.add_row(
            "both sessions, aligned once",
            "0:1000",
            str(session["keyframes"] + mapped["keyframes"]),
            "",
            "",
            f"{whole['ate_m'] * 100:.2f} cm (added {whole['ate_m_added'] * 100:.2f})",
            "",
        )
        table.add_row(
            "db add, aligned on itself",
            session["frames"],
            str(session["keyframes"]),
            "",
            "",
            f"{session['ate_m_aligned_on_itself'] * 100:.2f} cm",
            "",
        )
        console.print(table)
        table = Table(title="localization of 500:1000 (inline), after the map's alignment")
        for column in ("map", "within 10 cm, 10 deg", "within 5 cm, 5 deg", "median error"):
            table.add_column(column, justify="right")
        table.add_column("median rotation error", justify="right")
        for name, row in (
            ("ground truth", against_gt),
            ("slam, positions aligned", against_slam["positions"]),
            ("slam, poses aligned", against_slam["poses"]),
        ):
            table.add_row(
                name,
                f"{row['within_10cm_10deg']:.1%}",
                f"{row['within_5cm_5deg']:.1%}",
                f"{row['median_error_m'] * 100:.1f} cm",
                f"{row['median_rotation_deg']:.2f} deg",
            )
        console.print(table)
        table = Table(title="the map 0:500 (default rig) after each alignment")
        for column in (
            "alignment",
            "keyframe ATE",
            "keyframe rotation error (median)",
            "db add ATE",
        ):
            table.add_column(column, justify="right")
        for name, row in mapped["by_alignment"].items():
            table.add_row(
                name,
                f"{row['ate_m'] * 100:.2f} cm",
                f"{row['rotation_error_deg_median']:.2f} deg",
                f"{session['ate_m_by_alignment'][name] * 100:.2f} cm",
            )
        console.print(table)
        spread = ", ".join(f"{value:.3f}" for value in mapped["keyframe_spread_m"])
        console.print(f"keyframe positions, RMS extent along their principal axes (m): {spread}")
        noise = session["alignment_noise_effect"]
        console.print(
            f"the first map's alignment is {session['alignment_rotation_deg']:.2f} deg from the "
            "two-session one (about the first map's principal axes, longest first: "
            + ", ".join(f"{v:.2f}" for v in session["alignment_rotation_about_axes_deg"])
            + f" deg); {noise['rms_m'] * 100:.2f} cm of independent noise on the first "
            f"map would move the added keyframes by {noise['median_m'] * 100:.2f} cm (median, "
            f"90 %: {noise['p90_m'] * 100:.2f} cm, {noise['draws']} draws)"
        )
        console.print(f"mapping phases (s): {mapped['mapping_s']}")
        steps = mapped["odometry_steps"]
        console.print(
            f"{steps['steps']} depth-refined odometry steps of 0:500 beside the published poses' "
            f"steps: {steps['difference_m_median'] * 100:.2f} cm, "
            f"{steps['difference_deg_median']:.2f} deg apart (median); median point-to-plane "
            f"distance between the two depth images {steps['residual_m_median_mapped'] * 1000:.2f}"
            f" mm at the mapped step, {steps['residual_m_median_published'] * 1000:.2f} mm at the "
            f"published one (published fits better in {steps['steps_published_fits_better']})"
        )
        corridor = corridor_run(work)
        report["corridor"] = corridor
        table = Table(title="synthetic corridor, one lap at 5 Hz (the loop's ends coincide)")
        for column in (
            "keyframes (loops)",
            "loop drift odometry",
            "loop drift optimized",
            "ATE odometry",
            "ATE optimized",
            "false loop weight",
            "ATE clean / with false loop",
        ):
            table.add_column(column, justify="right")
        table.add_row(
            f"{corridor['keyframes']} ({corridor['loops_accepted']})",
            f"{corridor['loop_drift_odometry_m'] * 100:.2f} cm",
            f"{corridor['loop_drift_optimized_m'] * 100:.2f} cm",
            f"{corridor['ate_odometry_m'] * 100:.2f} cm",
            f"{corridor['ate_m'] * 100:.2f} cm",
            f"{corridor['false_loop_weight']:.3f}",
            f"{corridor['ate_clean_graph_m'] * 100:.2f} / "
            f"{corridor['ate_with_false_loop_m'] * 100:.2f} cm",
        )
        console.print(table)
    write_json(args.out, report)
    console.print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
