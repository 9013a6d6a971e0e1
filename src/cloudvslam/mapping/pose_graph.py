"""Pose-graph optimization of the keyframe poses with gtsam (Levenberg-Marquardt).

gtsam was chosen by a short measurement against pyceres and symforce on the same graphs
(``python -m bench.bench_mapping --solvers``; numbers in docs/mapping.md): it has SE(3)
between-factors and robust M-estimators built in, so nothing runs in Python per residual.

Information matrices come from the fits (depth ICP, else PnP). Their shape is right but
their scale is not: the errors of one fit are correlated (depth bias, blur), so N inliers do
not give N independent looks. A depth fit's is capped where it is made; a PnP fit's is capped
to ``effective_points`` when that is set, else scaled from the graph itself: the median
chi-square of the redundant non-loop edges after a first optimization is made to match that
of a 6-dof Gaussian (a robust variance-of-unit-weight estimate, as in geodetic network
adjustment). Loop, local and relocalization edges then get a robust loss (graduated
non-convexity with a truncated least-squares loss by default, H. Yang et al., RA-L 2020;
M-estimators as in G. Agamennoni et al., ICRA 2015; N. Sünderhauf and P. Protzel, IROS 2012,
on why one false loop must not bend a map), so an edge whose residual is many standard
deviations off has almost no weight.

An existing map's keyframes are held fixed, but their poses are not exact: an edge to one of
them is weighted as if it also carried that keyframe's uncertainty (``fixed_sigma_m``,
``fixed_sigma_deg``), carried into the edge's frame by the adjoint. Without it, a second run's
depth-refined odometry (millimetre information) and a loop to a map keyframe a centimetre off
cannot both hold, and the robust loss rejects most loops to the old map.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Protocol, cast

import numpy as np

from cloudvslam.errors import CloudVslamError
from cloudvslam.geometry import invert_pose, se3_adjoint
from cloudvslam.mapping.graph import Edge, EdgeKind, Keyframe
from cloudvslam.mapping.settings import PoseGraphSettings

if TYPE_CHECKING:
    import gtsam  # imported where used: loading it takes a while

logger = logging.getLogger(__name__)

# Median of a chi-square distribution with 6 degrees of freedom.
CHI2_MEDIAN_6DOF = 5.348
_FIXED_SIGMA = 1e-6
_ROBUST_KINDS = (EdgeKind.LOOP, EdgeKind.LOCAL, EdgeKind.RELOCALIZATION)

OptimizationProgress = Callable[[int, int], None]

# Robust losses: graduated non-convexity (Geman-McClure or truncated least squares) or an
# M-estimator inside Levenberg-Marquardt (gtsam's class names).
GNC_LOSSES = {
    "gnc_gm": lambda: __import__("gtsam").GncLossType.GM,
    "gnc_tls": lambda: __import__("gtsam").GncLossType.TLS,
}
M_ESTIMATORS = {"cauchy": "Cauchy", "huber": "Huber", "geman_mcclure": "GemanMcClure"}
ROBUST_LOSSES = (*GNC_LOSSES, *M_ESTIMATORS, "none")


class PoseGraphError(CloudVslamError):
    """The pose graph cannot be optimized (no keyframes, an unknown keyframe id)."""


@dataclass
class PoseGraphResult:
    """Optimized poses and what the optimization did.

    Attributes:
        world_from_cam: Keyframe id -> optimized (4, 4) pose.
        information_scale: Factor applied to every edge's PnP information.
        initial_error, final_error: gtsam's graph error (half the robust chi-square sum).
        iterations: Levenberg-Marquardt iterations run.
        edge_weights: Per edge (in the order given) the robust weight at the solution, in
            [0, 1] (1 for Gaussian edges): a rejected loop has a weight near 0.
        edge_chi2: Per edge, the squared whitened residual at the solution.
    """

    world_from_cam: dict[int, np.ndarray]
    information_scale: float
    initial_error: float
    final_error: float
    iterations: int
    edge_weights: list[float] = field(default_factory=list)
    edge_chi2: list[float] = field(default_factory=list)


def _load_gtsam() -> None:
    """Import gtsam (its first import takes a while, so Ctrl-C may land in it).

    gtsam's extension module turns an exception raised while it initializes, the
    ``KeyboardInterrupt`` of a Ctrl-C included, into ``ImportError("initialization failed")``
    raised from it. That is an interrupt, not a missing or broken gtsam: it is raised as the
    interrupt it was (``KeyboardInterrupt``, or its SIGTERM subclass), so that the run stops
    as every interrupted run does.
    """
    try:
        import gtsam  # noqa: F401
    except ImportError as error:
        for cause in (error.__cause__, error.__context__):
            if isinstance(cause, KeyboardInterrupt):
                raise cause from None
        raise


def optimize_pose_graph(
    keyframes: Sequence[Keyframe],
    edges: Sequence[Edge],
    settings: PoseGraphSettings,
    progress: OptimizationProgress | None = None,
) -> PoseGraphResult:
    """Optimize keyframe poses given relative-pose edges.

    Keyframes marked ``fixed`` keep their pose (an existing map); without any, the first
    keyframe is held, which fixes the gauge.

    Args:
        keyframes: Nodes with their initial poses.
        edges: Measurements between them.
        settings: Loss, scale, iterations.
        progress: Called as (iterations done, at most) during the final optimization.

    Raises:
        PoseGraphError: If there are no keyframes or an edge names an unknown keyframe.
    """
    _load_gtsam()
    import gtsam  # loaded: a lookup

    if settings.robust_loss not in ROBUST_LOSSES:
        raise PoseGraphError(
            f"unknown robust loss {settings.robust_loss!r}; known: {', '.join(ROBUST_LOSSES)}"
        )
    if not keyframes:
        raise PoseGraphError("a pose graph needs at least one keyframe")
    known = {keyframe.id for keyframe in keyframes}
    for edge in edges:
        if edge.source not in known or edge.target not in known:
            raise PoseGraphError(f"edge {edge.kind} {edge.source}->{edge.target}: unknown keyframe")
    initial = gtsam.Values()
    for keyframe in keyframes:
        initial.insert(keyframe.id, gtsam.Pose3(keyframe.world_from_cam))
    fixed = [keyframe for keyframe in keyframes if keyframe.fixed] or [keyframes[0]]
    scale = _information_scale(keyframes, edges, fixed, settings, initial)
    edges = _weighted_edges(edges, {k.id for k in keyframes if k.fixed}, scale, settings)
    weights = [1.0] * len(edges)
    if settings.robust_loss in GNC_LOSSES:
        weights = _gnc_weights(edges, fixed, settings, initial)
        graph = _graph(edges, fixed, settings, robust=False, weights=weights)
    else:
        graph = _graph(edges, fixed, settings, robust=True)
    values, initial_error, iterations = _run(graph, initial, settings, progress)
    poses = {keyframe.id: values.atPose3(keyframe.id).matrix() for keyframe in keyframes}
    chi2 = []
    for index, edge in enumerate(edges):
        factor = _factor(graph, len(fixed) + index)
        whitened = _whitened(factor, values, edge.information)
        squared = float(whitened @ whitened)
        chi2.append(squared)
        robust = edge.kind in _ROBUST_KINDS and settings.robust_loss in M_ESTIMATORS
        if robust:
            weights[index] = _robust_weight(factor, float(np.sqrt(squared)))
    final_error = float(graph.error(values))
    logger.info(
        "pose graph: %d keyframes, %d edges, information x%.3g, error %.4g -> %.4g in %d its",
        len(keyframes),
        len(edges),
        scale,
        initial_error,
        final_error,
        iterations,
    )
    return PoseGraphResult(poses, scale, initial_error, final_error, iterations, weights, chi2)


def _factor(graph: gtsam.NonlinearFactorGraph, index: int) -> gtsam.NoiseModelFactor:
    """Factor ``index`` of a graph ``_graph`` built (gtsam's stubs say a NonlinearFactor; every
    factor of these graphs is a prior or between factor, a NoiseModelFactor)."""
    return cast("gtsam.NoiseModelFactor", graph.at(index))


class _MEstimator(Protocol):
    """A gtsam M-estimator (Cauchy, Huber, GemanMcClure): each subclass binds ``weight``."""

    def weight(self, error: float) -> float: ...


def _robust_weight(factor: gtsam.NoiseModelFactor, residual: float) -> float:
    """The M-estimator weight of a robust edge at its whitened residual norm.

    gtsam's stubs give the noise model as noiseModel.Base and its M-estimator as
    mEstimator.Base (which has no ``weight``); ``_graph`` made them Robust and one of
    ``M_ESTIMATORS``.
    """
    noise = cast("gtsam.noiseModel.Robust", factor.noiseModel())
    return float(cast(_MEstimator, noise.robust()).weight(residual))


def _whitened(
    factor: gtsam.NoiseModelFactor, values: gtsam.Values, information: np.ndarray
) -> np.ndarray:
    """The residual whitened by the edge's own (scaled, unweighted) information."""
    error = factor.unwhitenedError(values)
    return np.linalg.cholesky(information).T @ error


def _gnc_weights(
    edges: Sequence[Edge],
    fixed: Sequence[Keyframe],
    settings: PoseGraphSettings,
    initial: gtsam.Values,
) -> list[float]:
    """Per-edge weights in [0, 1] from graduated non-convexity (H. Yang et al., RA-L 2020).

    GNC starts from a convex surrogate of the robust loss and makes it non-convex step by
    step, so that it does not depend on the odometry being close to the answer, as a plain
    robust loss does. Anchors and odometry edges are known inliers.
    """
    import gtsam

    graph = _graph(edges, fixed, settings, robust=False)
    known = list(range(len(fixed)))
    known += [
        len(fixed) + index for index, edge in enumerate(edges) if edge.kind not in _ROBUST_KINDS
    ]
    base = gtsam.LevenbergMarquardtParams()
    base.setMaxIterations(settings.max_iterations)
    base.setRelativeErrorTol(settings.relative_tolerance)
    parameters = gtsam.GncLMParams(base)
    parameters.setLossType(GNC_LOSSES[settings.robust_loss]())
    parameters.setKnownInliers(known)
    optimizer = gtsam.GncLMOptimizer(graph, initial, parameters)
    # gtsam compares a factor's error (half its squared whitened residual) with this: an
    # inlier is within robust_scale standard deviations on each axis of the 6-dof residual.
    optimizer.setInlierCostThresholds(0.5 * 6.0 * settings.robust_scale**2)
    optimizer.optimize()
    weights = np.asarray(optimizer.getWeights())
    return [float(weights[len(fixed) + index]) for index in range(len(edges))]


def _information_scale(
    keyframes: Sequence[Keyframe],
    edges: Sequence[Edge],
    fixed: Sequence[Keyframe],
    settings: PoseGraphSettings,
    initial: gtsam.Values,
) -> float:
    """The factor that makes the PnP information matrices match the graph's residuals."""
    if settings.effective_points:
        return 1.0  # each edge was capped when the graph was built (see ``graph.edge_from_pose``)
    redundant = [edge for edge in edges if edge.kind in (EdgeKind.ODOMETRY, EdgeKind.LOCAL)]
    local = [edge for edge in redundant if edge.kind is EdgeKind.LOCAL]
    if not local:
        return 1.0
    graph = _graph(redundant, fixed, settings, robust=False)
    values, _, _ = _run(graph, initial, settings, None)
    chi2 = []
    for index in range(len(redundant)):
        factor = _factor(graph, len(fixed) + index)
        if redundant[index].kind is EdgeKind.LOCAL:
            whitened = factor.noiseModel().whiten(factor.unwhitenedError(values))
            chi2.append(float(whitened @ whitened))
    # Each residual is shared with the chain it closes, so the raw chi-square is smaller than
    # the edge's own; the median of the local edges is robust to the few bad ones.
    scale = CHI2_MEDIAN_6DOF / max(float(np.median(chi2)), 1e-12)
    return float(min(scale, 1.0))


def _weighted_edges(
    edges: Sequence[Edge], fixed: set[int], scale: float, settings: PoseGraphSettings
) -> list[Edge]:
    """The edges with their information scaled, and widened where they touch a fixed keyframe.

    gtsam's between-factor error is Log(Z^-1 S^-1 T) for a measurement Z of source S and
    target T. A right perturbation T Exp(d) adds d to it; S Exp(d) adds -Ad(Z^-1) d. So a
    fixed keyframe's covariance C (isotropic rotation and translation blocks) adds C to the
    edge's covariance as its target, Ad(Z^-1) C Ad(Z^-1)^T as its source.
    """
    sigmas = [np.radians(settings.fixed_sigma_deg)] * 3 + [settings.fixed_sigma_m] * 3
    fixed_covariance = np.diag(np.square(sigmas))
    weighted = []
    for edge in edges:
        information = edge.information * scale
        added = np.zeros((6, 6))
        if edge.target in fixed:
            added += fixed_covariance
        if edge.source in fixed:
            adjoint = se3_adjoint(invert_pose(edge.source_from_target))
            added += adjoint @ fixed_covariance @ adjoint.T
        if added.any():
            covariance = np.linalg.inv(information) + added
            information = np.linalg.inv(0.5 * (covariance + covariance.T))
        weighted.append(replace(edge, information=0.5 * (information + information.T)))
    return weighted


def _graph(
    edges: Sequence[Edge],
    fixed: Sequence[Keyframe],
    settings: PoseGraphSettings,
    robust: bool,
    weights: Sequence[float] | None = None,
) -> gtsam.NonlinearFactorGraph:
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    anchor = gtsam.noiseModel.Isotropic.Sigma(6, _FIXED_SIGMA)
    for keyframe in fixed:
        graph.add(gtsam.PriorFactorPose3(keyframe.id, gtsam.Pose3(keyframe.world_from_cam), anchor))
    for index, edge in enumerate(edges):
        # A weight of exactly 0 would make the information singular; 1e-9 is as good as gone.
        weight = max(weights[index], 1e-9) if weights is not None else 1.0
        noise: gtsam.noiseModel.Base = gtsam.noiseModel.Gaussian.Information(
            edge.information * weight
        )
        if robust and edge.kind in _ROBUST_KINDS and settings.robust_loss in M_ESTIMATORS:
            noise = gtsam.noiseModel.Robust.Create(_m_estimator(settings), noise)
        graph.add(
            gtsam.BetweenFactorPose3(
                edge.source, edge.target, gtsam.Pose3(edge.source_from_target), noise
            )
        )
    return graph


def _m_estimator(settings: PoseGraphSettings) -> gtsam.noiseModel.mEstimator.Base:
    import gtsam

    return getattr(gtsam.noiseModel.mEstimator, M_ESTIMATORS[settings.robust_loss]).Create(
        settings.robust_scale
    )


def _run(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    settings: PoseGraphSettings,
    progress: OptimizationProgress | None,
) -> tuple[gtsam.Values, float, int]:
    """Levenberg-Marquardt, one iteration at a time so that progress can be reported."""
    import gtsam

    parameters = gtsam.LevenbergMarquardtParams()
    parameters.setMaxIterations(settings.max_iterations)
    parameters.setRelativeErrorTol(settings.relative_tolerance)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, parameters)
    initial_error = error = float(optimizer.error())
    iterations = 0
    for iterations in range(1, settings.max_iterations + 1):
        optimizer.iterate()
        new_error = float(optimizer.error())
        if progress:
            progress(iterations, settings.max_iterations)
        converged = abs(error - new_error) <= settings.relative_tolerance * max(error, 1e-12)
        error = new_error
        if converged or error < 1e-12:
            break
    if progress:
        progress(settings.max_iterations, settings.max_iterations)
    return optimizer.values(), initial_error, iterations
