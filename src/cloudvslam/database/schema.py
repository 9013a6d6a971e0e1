"""The SQLite layout of a landmark database (version 3). See docs/formats.md.

Arrays are stored as little-endian BLOBs of known dtype and shape (never pickle), so that
another language can read them: keypoints ``<f4`` (N, 2), descriptors ``u1`` (N, 32),
points ``<f4`` (N, 3) with NaN rows where a keypoint had no depth.

Landmark poses are stored in the convention of the dataset the map was built from (the
camera its ground truth describes, ``rig.poses_of``: for 7-Scenes the depth camera), so that
they compare with that ground truth directly; the ``rig`` table says how to convert them to
the colour camera, which is what the store hands out.
"""

# 2: vocabulary and per-landmark word histograms for retrieval;
# 3: the camera rig, distortion of the cameras, landmark poses in the rig's convention.
SCHEMA_VERSION = 3
APPLICATION_ID = 0x43565331  # "CVS1": lets `file` and our reader tell our databases apart

KEYPOINT_DTYPE = "<f4"
DESCRIPTOR_DTYPE = "u1"
POINT_DTYPE = "<f4"
WORD_DTYPE = "<i4"

CREATE_STATEMENTS = (
    """CREATE TABLE metadata (
        key   TEXT PRIMARY KEY,
        value TEXT NOT NULL
    )""",
    # Pinhole intrinsics and OpenCV distortion (k1, k2, p1, p2, k3) of the raw images;
    # stored keypoints are undistorted.
    """CREATE TABLE cameras (
        id     INTEGER PRIMARY KEY,
        width  INTEGER NOT NULL,
        height INTEGER NOT NULL,
        fx REAL NOT NULL, fy REAL NOT NULL, cx REAL NOT NULL, cy REAL NOT NULL,
        k1 REAL NOT NULL DEFAULT 0, k2 REAL NOT NULL DEFAULT 0, p1 REAL NOT NULL DEFAULT 0,
        p2 REAL NOT NULL DEFAULT 0, k3 REAL NOT NULL DEFAULT 0
    )""",
    # The sensor (at most one row): its colour camera, its depth camera (NULL: depth was
    # registered to colour), color_from_depth as tx..qw (NULL: identity) and the camera the
    # landmark poses describe ('color' or 'depth').
    """CREATE TABLE rig (
        id              INTEGER PRIMARY KEY CHECK (id = 1),
        color_camera_id INTEGER NOT NULL REFERENCES cameras(id),
        depth_camera_id INTEGER REFERENCES cameras(id),
        tx REAL, ty REAL, tz REAL, qx REAL, qy REAL, qz REAL, qw REAL,
        poses_of        TEXT NOT NULL
    )""",
    """CREATE TABLE landmarks (
        id            INTEGER PRIMARY KEY,
        timestamp_ns  INTEGER NOT NULL,
        camera_id     INTEGER NOT NULL REFERENCES cameras(id),
        -- world_from_cam of the camera rig.poses_of names
        tx REAL NOT NULL, ty REAL NOT NULL, tz REAL NOT NULL,
        qx REAL NOT NULL, qy REAL NOT NULL, qz REAL NOT NULL, qw REAL NOT NULL,
        num_keypoints INTEGER NOT NULL,
        keypoints     BLOB NOT NULL,
        descriptors   BLOB NOT NULL,
        points        BLOB,
        source        TEXT NOT NULL DEFAULT ''
    )""",
    # At most one vocabulary tree: node arrays as BLOBs (centroids u1 (N, 32), children <i4
    # (N, branching), word of each node <i4 (N,), -1 for inner nodes).
    """CREATE TABLE vocabulary (
        id          INTEGER PRIMARY KEY CHECK (id = 1),
        branching   INTEGER NOT NULL,
        depth       INTEGER NOT NULL,
        node_count  INTEGER NOT NULL,
        centroids   BLOB NOT NULL,
        children    BLOB NOT NULL,
        words       BLOB NOT NULL,
        trained_on  INTEGER NOT NULL
    )""",
    # The bag-of-words index: each landmark's distinct words (ascending) and their counts.
    """CREATE TABLE landmark_words (
        landmark_id INTEGER PRIMARY KEY REFERENCES landmarks(id),
        word_count  INTEGER NOT NULL,
        words       BLOB NOT NULL,
        counts      BLOB NOT NULL
    )""",
)

# Bounds checked when a database is read (anything beyond is corruption, not a map): they keep
# a corrupt row from allocating more than its blobs hold or from overflowing int64 later.
MAX_LANDMARK_ID = 2**62
MAX_KEYPOINTS = 1_000_000  # per landmark
MAX_IMAGE_SIDE = 100_000  # pixels; also bounds keypoint coordinates
MAX_COORDINATE = 1e9  # metres (poses, points) and pixels (principal point)
MAX_DISTORTION = 1e3  # a distortion coefficient beyond this is corruption
MAX_BRANCHING = 1024
MAX_DEPTH = 32
MAX_VALUE_BYTES = 256 * 2**20  # longest BLOB or text SQLite may return (corrupt lengths)
