"""Typed settings for every stage, with named presets; the effective config is saved per run.

Each stage's settings are a small pydantic model so that a config file or a flag with a bad
value fails with a message naming the field. Classes in the core take plain values; the
``from_config`` / ``make_*`` functions unpack these models.
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from cloudvslam.errors import ConfigError

SettingsT = TypeVar("SettingsT", bound=BaseModel)


class Settings(BaseModel):
    """The base of every settings model: unknown keys are errors; values are of their exact
    type (no ``true`` or ``"3"`` taken as a number); floats are finite; every number has a
    declared range (``tests/test_config.py`` checks that each one does)."""

    model_config = ConfigDict(
        extra="forbid", validate_assignment=True, frozen=False, strict=True, allow_inf_nan=False
    )


class FeatureSettings(Settings):
    """ORB extraction (OpenCV's ORB; E. Rublee et al., ICCV 2011)."""

    n_features: int = Field(2000, gt=0, le=100_000, description="keypoints kept per image")
    scale_factor: float = Field(1.2, gt=1.0, le=4.0, description="pyramid scale between levels")
    n_levels: int = Field(8, gt=0, le=16, description="pyramid levels")
    fast_threshold: int = Field(20, gt=0, lt=255, description="FAST corner threshold")
    edge_threshold: int = Field(31, gt=0, le=1000, description="border without features, pixels")
    downscale: float = Field(
        1.0, gt=0.0, le=1.0, description="resize images by this factor before extraction"
    )


class KeyframeSettings(Settings):
    """Which frames of the first pass become landmarks, and their 3D points."""

    rate_hz: float = Field(
        2.0, gt=0.0, le=1000.0, description="keyframes per second (the paper's 2 Hz)"
    )
    min_depth_m: float = Field(
        0.1, ge=0.0, le=100.0, description="nearer depth is treated as invalid"
    )
    max_depth_m: float = Field(
        10.0, gt=0.0, le=1000.0, description="farther depth is treated as invalid"
    )
    # Keyframes by motion instead of time (a robot standing still adds none): with either
    # threshold set, a frame is a keyframe when it moved or turned that much since the last
    # keyframe (by its pose), and rate_hz is not used.
    min_distance_m: float | None = Field(
        None,
        gt=0.0,
        le=1000.0,
        description="by motion: a keyframe after moving this far (None: unused)",
    )
    min_angle_deg: float | None = Field(
        None,
        gt=0.0,
        le=180.0,
        description="by motion: a keyframe after turning this much (None: unused)",
    )

    @property
    def by_motion(self) -> bool:
        """Whether keyframes are chosen by motion (a threshold is set) rather than by time."""
        return self.min_distance_m is not None or self.min_angle_deg is not None


class VocabularySettings(Settings):
    """The bag-of-words vocabulary trained on the map's own descriptors at build time."""

    enabled: bool = Field(True, description="train a vocabulary and index every landmark")
    branching: int = Field(10, ge=2, le=64, description="children per vocabulary node (k)")
    depth: int = Field(0, ge=0, le=8, description="levels (L); 0 picks one from the map size")
    max_training_descriptors: int = Field(
        300_000, gt=0, le=100_000_000, description="training sample size (drawn with the seed)"
    )
    iterations: int = Field(8, gt=0, le=1000, description="k-majority iterations per node")
    seed: int = Field(
        0, ge=0, le=2**32 - 1, description="seed of the training sample and the seeding"
    )


class MatchSettings(Settings):
    """Brute-force Hamming matching of the query against one landmark."""

    ratio: float = Field(0.8, gt=0.0, le=1.0, description="Lowe's ratio test threshold")
    max_distance: int = Field(64, gt=0, le=256, description="largest Hamming distance accepted")
    mutual: bool = Field(False, description="also require the landmark's best match back")
    kernel: str = Field("auto", description="Hamming kernel: auto, native, faiss, opencv, numpy")
    # Probes chosen on the tuning split (7-Scenes map 0:250 at 2 Hz, queries 250:500; never
    # the reported 500:1000): 2, 3, 5, 6 and 8 probes compared 2.2, 3.3, 5.4, 6.5 and 8.6 %
    # of brute force's pairs; 8 scored closest to it (-0.4 and 0.0 points within 5 cm and
    # 10 cm), under a tenth of its pairs (docs/results.md).
    strategy: Literal["vocabulary", "brute_force"] = Field(
        "vocabulary",
        description="vocabulary: compare each query descriptor only with the landmark's "
        "descriptors in the vocabulary nodes nearest to it (ORB-SLAM's search by bag of words; "
        "brute force where the map has no vocabulary); brute_force: with all of them (the paper)",
    )
    vocabulary_probes: int = Field(
        8, ge=1, le=64, description="vocabulary: nodes each query descriptor is compared in"
    )


class VerifySettings(Settings):
    """Geometric verification of a landmark's matches."""

    method: Literal["auto", "pnp", "fundamental"] = Field(
        "auto", description="auto: PnP where the landmark has 3D points, else fundamental matrix"
    )
    min_matches: int = Field(
        12, ge=6, le=10_000, description="fewer matches: the landmark scores 0"
    )
    # With depth registered to the (calibrated, undistorted) colour image, map points are good
    # to a pixel or two; the threshold still has to take the slowly varying disagreement of
    # 7-Scenes' colour images with its depth-based poses (a few px). Measured on the 7-Scenes
    # split with the default pose, `python -m bench.bench_accuracy --sweep verification`
    # (docs/results.md): 8 px keeps >= 92 % within 10 cm, 10 deg and no error above 0.5 m.
    reprojection_px: float = Field(
        8.0, gt=0.0, le=100.0, description="RANSAC inlier threshold, pixels"
    )
    iterations: int = Field(100, gt=0, le=100_000, description="RANSAC iterations (at most)")
    pnp_solver: Literal[
        "ap3p", "p3p", "epnp", "sqpnp", "usac_fast", "usac_default", "usac_magsac"
    ] = Field("ap3p", description="minimal solver inside RANSAC PnP")
    confidence: float = Field(0.99, gt=0.0, lt=1.0, description="RANSAC confidence")
    min_inlier_cells: int = Field(
        6,
        ge=0,
        le=64,
        description="inliers must cover this many cells of an 8 x 8 grid over the query image; "
        "a pose supported by one small patch (a repeated poster) is not trusted",
    )
    verify_top: int = Field(
        2, gt=0, le=1000, description="per task, only the landmarks with most matches are verified"
    )


class SearchSettings(Settings):
    """The paper's 9-part neighbourhood search with expansion and full-database fallback."""

    radius_m: float = Field(
        0.5, ge=0.001, le=1000.0, description="half-size r of the first neighbourhood"
    )
    growth: float = Field(
        2.0, gt=1.0, le=100.0, description="r is multiplied by this on each failure"
    )
    max_failures: int = Field(
        2, ge=1, le=100, description="neighbourhood rounds before the whole database is searched"
    )
    min_inliers: int = Field(
        20, ge=6, le=10_000, description="the best candidate needs this many inliers"
    )
    # A ratio test between places (Lowe's idea applied to landmarks): when a candidate whose
    # pose disagrees with the best one scores nearly as well, the frame is ambiguous (repeated
    # posters, screens) and reported lost rather than guessed.
    ambiguity_ratio: float = Field(
        0.8, ge=0.0, le=1.0, description="0 disables; see ambiguity_distance_m / _angle_deg"
    )
    ambiguity_distance_m: float = Field(
        0.3, gt=0.0, le=1000.0, description="poses further apart disagree"
    )
    ambiguity_angle_deg: float = Field(
        15.0, gt=0.0, le=180.0, description="poses turned more disagree"
    )
    candidates: int = Field(3, gt=0, le=100, description="ranked candidates each task returns")
    grid: int = Field(
        3, ge=1, le=16, description="the neighbourhood is split into grid x grid parts"
    )
    full_parts: int = Field(
        9,
        ge=1,
        le=1024,
        description="parts of the whole-database search; fixed, not the worker count, so that "
        "every backend verifies the same candidates and gives the same answer",
    )
    plane: Literal["pca", "xy", "xz", "yz"] = Field(
        "pca", description="ground plane: principal axes of landmark positions, or two world axes"
    )


class TrackingSettings(Settings):
    """Tracking against the local map when the search finds no candidate
    (``cloudvslam.tracking``): the keyframes around the frame's last pose, pooled."""

    enabled: bool = Field(True, description="track a frame the search could not place")
    # Chosen on the tuning split (7-Scenes map 0:250, queries 250:500; never the reported
    # 500:1000). Map at 0.5 Hz: 104 frames lost without tracking; with 8 keyframes and 20 px
    # (40 and 80 px placed no more) and 20 inliers, 28 placed, 26 within 10 cm, 10 deg, one
    # 2.7 m off with 25 inliers; with 30 inliers 26 placed, 25 within 10 cm, none beyond
    # 50 cm. Map at 2 Hz: 107 lost; 35 placed, 29 within 10 cm, none beyond 50 cm.
    keyframes: int = Field(
        8, ge=1, le=1000, description="landmarks nearest the last pose whose points are pooled"
    )
    radius_px: float = Field(
        20.0, gt=0.0, le=500.0, description="search radius around each projected map point"
    )
    min_inliers: int = Field(
        30,
        ge=6,
        le=10_000,
        description="pooled RANSAC PnP inliers needed (matches by projection have no ratio test)",
    )
    max_gap_s: float = Field(
        1.0, gt=0.0, le=3600.0, description="the last pose must be at most this old"
    )


class RetrievalSettings(Settings):
    """Bag-of-words retrieval in front of brute-force matching, for large searches."""

    mode: Literal["auto", "always", "never"] = Field(
        "auto", description="auto: when a round would match more than brute_force_limit landmarks"
    )
    # Measured on 7-Scenes (with prior): keeping the 5 best of ~12 neighbourhood landmarks
    # gives 88.6 % within 10 cm against 87.6 % for all of them, at 60 % of the matching time.
    top_k: int = Field(6, gt=0, le=10_000, description="landmarks a neighbourhood round keeps")
    full_top_k: int = Field(
        20, gt=0, le=100_000, description="landmarks a whole-database round keeps"
    )
    brute_force_limit: int = Field(
        6,
        gt=0,
        le=100_000,
        description="rounds with at most this many landmarks are matched exhaustively",
    )


class PoseSettings(Settings):
    """How the pose is produced from the best candidate."""

    mode: Literal["auto", "pnp", "rgbd", "landmark"] = Field(
        "auto",
        description="pnp: 6-DoF PnP pose; rgbd: PnP refined with the query's own depth; "
        "landmark: the best landmark's pose (the paper); auto: rgbd where the query has depth, "
        "else pnp where the map has 3D points, else landmark",
    )
    refine_landmarks: int = Field(
        3,
        ge=1,
        le=100,
        description="landmarks whose 3D points refine the PnP pose (guided matching)",
    )
    guided_radius_px: float = Field(
        8.0, gt=0.0, le=200.0, description="search radius of guided matching"
    )
    guided_max_distance: int = Field(50, gt=0, le=256, description="Hamming limit, guided matching")
    refine_iterations: int = Field(
        1, ge=0, le=20, description="rounds of guided matching + refinement"
    )
    # rgbd: reprojection and depth residuals refined jointly (rgbd_pose.refine_rgbd), each
    # over its noise; the depth weight, the previous frame's weight and the motion prior are
    # swept by `python -m bench.bench_accuracy --sweep pose` (docs/results.md).
    depth_weight: float = Field(
        3.0,
        ge=0.0,
        le=100.0,
        description="rgbd: weight of the depth residuals (0: reprojection only)",
    )
    pixel_sigma: float = Field(1.0, ge=0.01, le=100.0, description="rgbd: keypoint noise, pixels")
    huber: float = Field(
        2.0, ge=0.01, le=100.0, description="rgbd: Huber threshold, standard deviations"
    )
    rgbd_rounds: int = Field(
        2, ge=1, le=10, description="rgbd: rounds of guided matching + joint refinement"
    )
    motion_sigma_m: float | None = Field(
        None,
        ge=1e-4,
        le=10.0,
        description="rgbd: the constant-velocity prediction from the last two frames as a "
        "prior, this standard deviation of position (None: no motion prior)",
    )
    motion_sigma_deg: float = Field(
        0.06,
        ge=1e-3,
        le=180.0,
        description="rgbd: standard deviation of the prediction's orientation",
    )
    motion_gate_m: float = Field(
        0.03, gt=0.0, le=100.0, description="rgbd: a prediction further off than this is not used"
    )
    motion_gate_deg: float = Field(
        2.0, gt=0.0, le=180.0, description="rgbd: a prediction turned more than this is not used"
    )
    temporal_max_gap_s: float = Field(
        0.1,
        gt=0.0,
        le=3600.0,
        description="rgbd: a previous frame further back than this informs neither the "
        "motion prior nor the refinement",
    )
    # The previous frame's correspondences tie consecutive poses together (the per-frame
    # RPE on 7-Scenes falls from 6.6 to 4.5 mm at 0.05) without moving the absolute pose
    # much: they all carry the previous pose's error, so together they count as little.
    previous_frame_weight: float = Field(
        0.05,
        ge=0.0,
        le=100.0,
        description="rgbd: the previous frame's keypoints with depth (placed with its pose) "
        "join the refinement with this weight (0: not used)",
    )
    # The pose's covariance (pose.EstimatedPose) holds what one frame's solve knows: the
    # query's noise. The map's own error (its keyframes' poses, the ground truth's) is
    # invisible to it: a floor of these standard deviations is added, per pose source. Chosen
    # by `python -m bench.bench_covariance` on 7-Scenes map 0:250 / queries 250:500 (never on
    # the reported 500:1000); maps from other poses may need their own.
    rgbd_floor_m: float = Field(
        0.0187, ge=0.0, le=10.0, description="rgbd: position floor of the covariance, m"
    )
    rgbd_floor_deg: float = Field(
        0.405, ge=0.0, le=180.0, description="rgbd: orientation floor of the covariance, deg"
    )
    pnp_floor_m: float = Field(
        0.0474, ge=0.0, le=10.0, description="pnp: position floor of the covariance, m"
    )
    pnp_floor_deg: float = Field(
        0.959, ge=0.0, le=180.0, description="pnp: orientation floor of the covariance, deg"
    )


class BackendSettings(Settings):
    """Where the search tasks run."""

    name: Literal["inline", "process", "ray", "ros", "ros2", "remote"] = Field(
        "inline",
        description="inline, process, ray, ros (ROS 1 topics), ros2 (ROS 2 topics); remote: a "
        "master in the cloud (`cloudvslam serve` at address) localizes, this process only sends "
        "frames",
    )
    workers: int = Field(9, gt=0, le=1024, description="worker processes / actors / nodes")
    address: str | None = Field(
        None, description="ray: cluster address; ros: master URI; remote: HOST:PORT of the master"
    )
    deadline_ms: float | None = Field(
        None,
        gt=0.0,
        le=3_600_000.0,
        description="per-frame search deadline; None: none offline, derived from the frame rate "
        "for realtime frames on networked workers",
    )
    map_mode: Literal["object_store", "path"] = Field(
        "object_store",
        description="ray: workers get the map through the object store (shipped once by the "
        "master) or read the database path on every node",
    )
    node_resource: str | None = Field(
        None, description="ray: place workers only on nodes offering this custom resource"
    )
    extract_on: Literal["robot", "cloud"] = Field(
        "robot",
        description="where ORB runs: robot (features are sent) or cloud (the image is sent; "
        "ray and remote backends)",
    )
    image_codec: Literal["jpeg", "png", "raw"] = Field(
        "jpeg", description="how images are sent when extract_on is cloud"
    )
    in_flight: int = Field(
        2,
        ge=1,
        le=16,
        description="remote: frames sent before their results are back, so that the link's "
        "latency overlaps the master's work",
    )
    answer_timeout_s: float = Field(
        30.0,
        gt=0.0,
        le=86_400.0,
        description="remote: a master that sends nothing for this long while frames are in "
        "flight is lost: those frames and every later one are errors (never a hung robot); "
        "it bounds the connection and the master's welcome too",
    )
    connect_timeout_s: float = Field(
        10.0,
        gt=0.0,
        le=3600.0,
        description="remote: the connection to the master, its TLS handshake and its welcome "
        "must all be done within this time (and within answer_timeout_s), or the run fails",
    )
    token_file: str | None = Field(
        None,
        min_length=1,
        description="remote: file holding the shared secret `cloudvslam serve --token-file` "
        "checks (not readable by other users; without it, the CLOUDVSLAM_TOKEN variable)",
    )
    tls_ca: str | None = Field(
        None,
        min_length=1,
        description="remote: TLS to the master, checked against this CA file (PEM)",
    )
    tls_pin_sha256: str | None = Field(
        None,
        pattern=r"^([0-9a-fA-F]{2}:?){31}[0-9a-fA-F]{2}$",
        description="remote: TLS to the master, whose certificate must have this SHA-256 "
        "fingerprint (hex; with or without tls_ca)",
    )
    tls_cert: str | None = Field(
        None,
        min_length=1,
        description="remote: this robot's certificate (PEM) for a master that checks robots "
        "(`serve --tls-client-ca`); needs tls_key and tls_ca or tls_pin_sha256",
    )
    tls_key: str | None = Field(
        None, min_length=1, description="remote: the private key (PEM) of tls_cert"
    )
    idle_timeout_s: float = Field(
        60.0,
        gt=0.0,
        le=86_400.0,
        description="serve: a robot that sends nothing for this long is told and disconnected",
    )
    message_timeout_s: float = Field(
        30.0,
        gt=0.0,
        le=3600.0,
        description="serve: a message that has begun must arrive whole within this time",
    )
    hung_after_s: float = Field(
        3.0,
        gt=0.0,
        le=3600.0,
        description="process: a worker whose heartbeat has not moved this long is killed "
        "(SIGKILL) and replaced; its parts are sent again",
    )

    @model_validator(mode="after")
    def _cloud_extraction_needs_a_cloud(self) -> BackendSettings:
        if self.extract_on == "cloud" and self.name not in ("ray", "remote"):
            raise ValueError("extract_on=cloud needs the ray or remote backend")
        if self.name == "remote" and not self.address:
            raise ValueError("the remote backend needs the master's address (HOST:PORT)")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together")
        if self.tls_cert is not None and self.tls_ca is None and self.tls_pin_sha256 is None:
            raise ValueError("tls_cert needs tls_ca or tls_pin_sha256 (to check the master)")
        return self

    @property
    def uses_tls(self) -> bool:
        """Whether the remote backend talks TLS to its master."""
        return self.tls_ca is not None or self.tls_pin_sha256 is not None


class PlaybackSettings(Settings):
    """Real-time playback of a recorded sequence (the paper's ROS playback node)."""

    realtime: bool = Field(False, description="frames arrive at their recorded times")
    rate: float = Field(1.0, gt=0.0, le=1000.0, description="playback speed factor")
    pipeline: bool = Field(
        True,
        description="extract the next frame's features while this one is searched and posed "
        "(two threads; the same poses as one frame at a time)",
    )


class LocalizationConfig(Settings):
    """Everything ``localize`` uses besides the database (whose feature settings are fixed)."""

    match: MatchSettings = Field(default_factory=MatchSettings)
    verify: VerifySettings = Field(default_factory=VerifySettings)
    search: SearchSettings = Field(default_factory=SearchSettings)
    retrieval: RetrievalSettings = Field(default_factory=RetrievalSettings)
    tracking: TrackingSettings = Field(default_factory=TrackingSettings)
    pose: PoseSettings = Field(default_factory=PoseSettings)
    backend: BackendSettings = Field(default_factory=BackendSettings)
    playback: PlaybackSettings = Field(default_factory=PlaybackSettings)


class BuildConfig(Settings):
    """Everything ``build-db`` uses."""

    features: FeatureSettings = Field(default_factory=FeatureSettings)
    keyframes: KeyframeSettings = Field(default_factory=KeyframeSettings)
    vocabulary: VocabularySettings = Field(default_factory=VocabularySettings)


# Named presets: partial overrides applied on top of the defaults.
PRESETS: dict[str, dict] = {
    "default": {},
    # The knob the paper's authors used to stay real-time on the robot: fewer, coarser features.
    "fast": {"features": {"n_features": 1000, "downscale": 0.75}},
    "accurate": {"features": {"n_features": 3000}},
}

# Sections a config file may hold: those of every command's settings, and ``run``, the
# metadata a run writes beside its settings in config.json (read back and ignored).
METADATA_SECTIONS = ("run",)


def config_sections() -> dict[str, type[BaseModel]]:
    """Every settings section a config file may hold, by name."""
    sections: dict[str, type[BaseModel]] = {}
    for model in (BuildConfig, LocalizationConfig):
        for name, field in model.model_fields.items():
            sections[name] = field.annotation  # type: ignore[assignment]
    return sections


def load_config_file(path: Path) -> dict:
    """Read a TOML or JSON settings file into a plain dict, checking every section and key.

    Raises:
        ConfigError: If the file cannot be read or parsed, or names a section or key that no
            command knows (with the line, for TOML).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ConfigError(f"{path}: cannot read config ({error.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    is_json = path.suffix == ".json"
    try:
        data = json.loads(text) if is_json else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(f"{path}: not valid {'JSON' if is_json else 'TOML'}: {error}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected sections of settings, got {type(data).__name__}")
    sections = config_sections()
    for name, values in data.items():
        if name in METADATA_SECTIONS:
            continue
        where = f"{path}{_line_of(text, name, None, is_json)}"
        if name not in sections:
            raise ConfigError(
                f"{where}: unknown section [{name}]; known: {', '.join(sorted(sections))}"
            )
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: [{name}] must be a table of settings")
        fields = sections[name].model_fields
        for key in values:
            if key not in fields:
                raise ConfigError(
                    f"{path}{_line_of(text, name, key, is_json)}: unknown setting {name}.{key}; "
                    f"[{name}] has {', '.join(fields)}"
                )
    return {name: values for name, values in data.items() if name not in METADATA_SECTIONS}


def _line_of(text: str, section: str, key: str | None, is_json: bool) -> str:
    """``:LINE`` of a section header (or of a key inside it) in a TOML file, else ''."""
    if is_json:
        return ""
    lines = text.splitlines()
    header = re.compile(rf"^\s*\[\s*{re.escape(section)}\s*\]")
    start = next((number for number, line in enumerate(lines) if header.match(line)), None)
    if start is None:
        return ""
    if key is None:
        return f":{start + 1}"
    assignment = re.compile(rf"^\s*{re.escape(key)}\s*=")
    for number in range(start + 1, len(lines)):
        if lines[number].lstrip().startswith("["):
            break
        if assignment.match(lines[number]):
            return f":{number + 1}"
    return f":{start + 1}"


def merge(base: dict, override: dict) -> dict:
    """Recursive dict update (override wins), without changing either input."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def make_settings(model: type[SettingsT], *layers: dict) -> SettingsT:
    """Build a settings model from layered dicts (defaults < preset < file < flags).

    Sections of other commands are left out, so that one file can configure several
    commands (``load_config_file`` has checked them); within this command's sections every key
    is checked.

    Raises:
        ConfigError: Naming the field, if a value is invalid.
    """
    merged: dict = {}
    for layer in layers:
        merged = merge(merged, layer)
    known = {key: value for key, value in merged.items() if key in model.model_fields}
    try:
        return model.model_validate(known)
    except ValidationError as error:
        problems = "; ".join(
            f"{'.'.join(str(part) for part in item['loc'])}: {item['msg']}"
            for item in error.errors()
        )
        raise ConfigError(f"invalid settings: {problems}") from None


def preset(name: str) -> dict:
    """The overrides of a named preset.

    Raises:
        ConfigError: If no preset has that name.
    """
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]
