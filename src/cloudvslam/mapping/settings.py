"""Typed settings of mapping without ground truth; every default of the package lives here.

The models follow ``cloudvslam.config``: unknown keys are errors and every field says what it
does, so a bad value in a file or flag fails with a message naming it.
"""

from __future__ import annotations

from pydantic import Field

from cloudvslam.config import Settings


class RelativePoseSettings(Settings):
    """Matching and PnP between a keyframe's 3D points and another image's keypoints."""

    ratio: float = Field(0.8, gt=0.0, le=1.0, description="Lowe's ratio test threshold")
    max_distance: int = Field(64, gt=0, le=256, description="largest Hamming distance accepted")
    kernel: str = Field("auto", description="Hamming kernel: auto, native, faiss, opencv, numpy")
    # Measured on 7-Scenes 0:500 (odometry-only keyframe ATE): 3 px 4.6 cm, 4 px 3.8 cm,
    # 5 px 3.2 cm, 6 px 3.1 cm, 8 px 3.4 cm; its depth is not registered to colour, so
    # correct matches reproject a few pixels off.
    reprojection_px: float = Field(
        5.0, gt=0.0, le=100.0, description="RANSAC PnP inlier threshold, pixels"
    )
    iterations: int = Field(300, gt=0, le=100_000, description="RANSAC iterations (at most)")
    confidence: float = Field(0.999, gt=0.0, lt=1.0, description="RANSAC confidence")
    pnp_solver: str = Field("ap3p", description="minimal solver inside RANSAC PnP")
    min_matches: int = Field(12, ge=6, le=10_000, description="fewer ratio-test matches: no pose")
    max_depth_m: float = Field(
        6.0,
        gt=0.0,
        le=1000.0,
        description="farther 3D points are not used for poses (the map keeps them)",
    )


class TrackingSettings(Settings):
    """Frame-to-keyframe visual odometry and when a frame becomes a keyframe."""

    min_inliers: int = Field(
        40, ge=6, le=10_000, description="a frame is tracked with at least this many"
    )
    min_inlier_cells: int = Field(
        8, ge=0, le=64, description="inliers must cover this many cells of an 8 x 8 grid"
    )
    keyframe_rate_hz: float | None = Field(
        None,
        gt=0.0,
        le=1000.0,
        description="keyframes per second; None: the database's rate (2 Hz)",
    )
    keyframe_distance_m: float = Field(
        0.25,
        gt=0.0,
        le=1000.0,
        description="a keyframe also when the camera moved this far since the last",
    )
    keyframe_angle_deg: float = Field(
        15.0,
        gt=0.0,
        le=180.0,
        description="a keyframe also when the camera turned this much since the last",
    )
    weak_inliers: int = Field(
        80,
        ge=0,
        le=10_000,
        description="a tracked frame with fewer inliers becomes a keyframe, so that the next "
        "frames have a closer reference before tracking breaks",
    )
    # On the synthetic corridor 4 local edges per keyframe lower the ATE (1.0 -> 0.6 cm); on
    # 7-Scenes 0:500 they raise it against the published poses (3.0 -> 4.6 cm), as loops
    # weighted by the calibrated information do (see docs/mapping.md), so they are off.
    local_window: int = Field(
        0,
        ge=0,
        le=1000,
        description="a new keyframe is also matched to this many earlier keyframes",
    )
    relocalization_candidates: int = Field(
        5, ge=1, le=1000, description="keyframes verified when relocalizing a lost frame"
    )
    # 7-Scenes redkitchen repeats the previous frame's colour image 90 times in 1000 frames
    # and its depth image 91 times (dropped frames filled with copies, at slightly different
    # frames for the two streams: bench/bench_reference.py); the poses move on regardless.
    # Such a keyframe's points mix two instants.
    keyframes_from_repeated_images: bool = Field(
        False,
        description="let a frame whose colour or depth image repeats the previous frame's "
        "(a dropped frame filled with a copy) become a keyframe",
    )
    max_lost_frames: int = Field(
        30,
        ge=1,
        le=1_000_000,
        description="after this many frames neither tracked nor relocalized, a new keyframe "
        "starts at the last pose with a weak edge, for loop closure to correct",
    )


class DepthAlignmentSettings(Settings):
    """ICP (small_gicp) refining every edge's PnP pose on the two keyframes' depth."""

    # Measured on 7-Scenes 0:500 (keyframe ATE after the pose graph, docs/mapping.md), with the
    # numpy ICP small_gicp replaced: PnP edges 3.46 cm; ICP at every 4th pixel 3.14 cm, at
    # every 2nd 2.79 cm.
    enabled: bool = Field(True, description="refine edges on depth at all")
    # A 7-Scenes keyframe's surface is 1.7 MB: 64 hold about 110 MB (33 keyframes map 500
    # frames; a longer build keeps the most recently aligned ones).
    cached_surfaces: int = Field(
        64,
        ge=0,
        le=100_000,
        description="keyframe depth surfaces kept prepared for their next edges (0: none)",
    )
    step: int = Field(2, ge=1, le=16, description="use every step-th pixel of the depth image")
    iterations: int = Field(30, gt=0, le=1000, description="ICP iterations per pass (at most)")
    min_depth_m: float = Field(0.2, ge=0.0, le=100.0, description="nearer depth is not aligned")
    max_depth_m: float = Field(4.0, gt=0.0, le=1000.0, description="farther depth is not aligned")
    voxel_m: float = Field(
        0.03,
        gt=0.0,
        le=10.0,
        description="both clouds keep one point per voxel of this size (the reference's "
        "normals come from its neighbours there)",
    )
    max_distance_m: float = Field(
        0.05,
        gt=0.0,
        le=10.0,
        description="farther point pairs are not pairs in the first pass and in the "
        "information (the alignment's robustness)",
    )
    # On 7-Scenes 0:500: one pass at 5 cm 3.21 cm keyframe ATE, then 1.5 cm 2.02 cm.
    fine_distance_m: float = Field(
        0.015,
        gt=0.0,
        le=10.0,
        description="farther point pairs are not pairs in the second pass, from the first's pose",
    )
    min_correspondences: int = Field(
        1000, ge=6, le=10_000_000, description="fewer pairs: the PnP pose stands"
    )
    # On 7-Scenes 0:500 three loops' PnP poses were 10-17 cm off; ICP corrected them.
    max_correction_m: float = Field(
        0.25, gt=0.0, le=100.0, description="a fit moving the PnP pose farther is refused"
    )
    max_correction_deg: float = Field(
        10.0, gt=0.0, le=180.0, description="a fit turning the PnP pose more is refused"
    )
    # On 7-Scenes 0:500: 100 to 1000 give 2.76-2.79 cm; uncapped (10,000 pixels and more)
    # the robust loss rejects every loop (5.1 cm).
    effective_points: int = Field(
        300,
        gt=0,
        le=10_000_000,
        description="cap on the pairs a fit's information counts (they are correlated)",
    )
    min_residual_m: float = Field(
        0.003,
        gt=0.0,
        le=1.0,
        description="floor of the residuals' standard deviation in the information (depth is "
        "never exact: a synthetic scene's would otherwise make one edge outweigh the graph)",
    )
    # Weakest over strongest on 7-Scenes 0:500: 0.0065 to 0.027; a plane in the tests 0.0006.
    min_constraint: float = Field(
        2e-3,
        ge=0.0,
        lt=1.0,
        description="a fit whose weakest direction of motion is constrained less than this "
        "share of its strongest (rotations in metres at the scene's depth) is refused",
    )


class LoopSettings(Settings):
    """Loop candidates from bag-of-words retrieval, verified geometrically."""

    enabled: bool = Field(True, description="detect loops at all")
    min_age_s: float = Field(
        3.0, ge=0.0, le=1e6, description="candidates are keyframes at least this much older"
    )
    candidates: int = Field(
        5, ge=1, le=1000, description="best-scoring candidates verified per keyframe"
    )
    min_inliers: int = Field(
        40, ge=6, le=10_000, description="an accepted loop has at least this many"
    )
    min_inlier_cells: int = Field(
        10, ge=0, le=64, description="its inliers cover this many cells of an 8 x 8 grid"
    )
    min_inlier_ratio: float = Field(
        0.3, ge=0.0, le=1.0, description="and this share of its ratio-test matches"
    )


class PoseGraphSettings(Settings):
    """Pose-graph optimization (gtsam's Levenberg-Marquardt) with a robust loss."""

    robust_loss: str = Field(
        "gnc_tls",
        description="loss on loop, local and relocalization edges: gnc_tls, gnc_gm (graduated "
        "non-convexity), cauchy, huber, geman_mcclure (M-estimators) or none",
    )
    robust_scale: float = Field(
        3.0,
        gt=0.0,
        le=1000.0,
        description="whitened error (standard deviations) where the loss bends",
    )
    effective_points: int = Field(
        0,
        ge=0,
        le=10_000_000,
        description="cap on the points a PnP fit's information counts (its errors are "
        "correlated); 0 scales the information from the graph's own residuals instead",
    )
    # db add of 7-Scenes 500:1000 into a map of 0:500 built from ground truth: 0 (exact)
    # leaves 87 of 96 loops down-weighted and the added keyframes 4.30 cm off; 1 cm and
    # 0.5 deg, 5 and 2.81 cm (bench_mapping at 5541922).
    fixed_sigma_m: float = Field(
        0.01,
        ge=0.0,
        le=100.0,
        description="position uncertainty of an existing map's (fixed) keyframe, metres, "
        "added to every edge that touches one",
    )
    fixed_sigma_deg: float = Field(
        0.5,
        ge=0.0,
        le=180.0,
        description="orientation uncertainty of an existing map's keyframe, degrees",
    )
    max_iterations: int = Field(
        100, gt=0, le=100_000, description="Levenberg-Marquardt iterations (at most)"
    )
    relative_tolerance: float = Field(
        1e-6, gt=0.0, le=1.0, description="stop when the error changes less"
    )


class MappingSettings(Settings):
    """Everything ``build-db --poses slam`` and ``db add --poses slam`` use besides ORB."""

    relative: RelativePoseSettings = Field(default_factory=RelativePoseSettings)
    tracking: TrackingSettings = Field(default_factory=TrackingSettings)
    depth: DepthAlignmentSettings = Field(default_factory=DepthAlignmentSettings)
    loops: LoopSettings = Field(default_factory=LoopSettings)
    pose_graph: PoseGraphSettings = Field(default_factory=PoseGraphSettings)


class MappingConfig(Settings):
    """The ``[mapping]`` section of a settings file (other sections belong to other commands)."""

    mapping: MappingSettings = Field(default_factory=MappingSettings)
