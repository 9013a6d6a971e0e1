"""A TF buffer of our own (``tf2_ros`` has no wheel): the transforms heard on ``/tf`` and
``/tf_static``, looked up between any two frames at a stamp, ROS-version free.

TF is a tree: every child frame has one parent, and the transform ``parent_from_child`` maps the
child's coordinates into the parent's (REP 103, ``geometry_msgs/TransformStamped``). A lookup
walks from both frames up to their common ancestor. A dynamic edge is interpolated between the
two samples around the stamp (translation linearly, rotation by slerp) and never extrapolated:
a stamp newer than the newest sample, or older than the oldest one kept, is unavailable, as in
tf2. A static edge holds at every stamp.
"""

from __future__ import annotations

import bisect
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from cloudvslam.errors import FrameError
from cloudvslam.geometry import invert_pose, pose_from_rt

CACHE_S = 10.0  # dynamic samples older than this behind the newest are forgotten (tf2's 10 s)


class TransformUnavailableError(FrameError):
    """No transform between two frames at a stamp (not connected, or outside the samples)."""


@dataclass
class _Edge:
    parent: str
    static: bool = False
    stamps_ns: list[int] = field(default_factory=list)  # sorted
    poses: list[np.ndarray] = field(default_factory=list)  # parent_from_child, by stamp

    def add(self, stamp_ns: int, parent_from_child: np.ndarray, cache_ns: int) -> None:
        if self.static:
            self.stamps_ns, self.poses = [stamp_ns], [parent_from_child]
            return
        at = bisect.bisect_left(self.stamps_ns, stamp_ns)
        if at < len(self.stamps_ns) and self.stamps_ns[at] == stamp_ns:
            self.poses[at] = parent_from_child
        else:
            self.stamps_ns.insert(at, stamp_ns)
            self.poses.insert(at, parent_from_child)
        forget = bisect.bisect_left(self.stamps_ns, self.stamps_ns[-1] - cache_ns)
        del self.stamps_ns[:forget], self.poses[:forget]

    def at(self, stamp_ns: int, child: str) -> np.ndarray:
        if self.static:
            return self.poses[0]
        stamps = self.stamps_ns
        after = bisect.bisect_left(stamps, stamp_ns)
        if after < len(stamps) and stamps[after] == stamp_ns:
            return self.poses[after]
        if after == 0 or after == len(stamps):
            raise TransformUnavailableError(
                f"no {self.parent} -> {child} at stamp {stamp_ns}: its samples span "
                f"{stamps[0]}..{stamps[-1]} ns (no extrapolation)"
            )
        return _interpolate(
            self.poses[after - 1], self.poses[after], stamps[after - 1], stamps[after], stamp_ns
        )


def _interpolate(
    before: np.ndarray, after: np.ndarray, before_ns: int, after_ns: int, stamp_ns: int
) -> np.ndarray:
    fraction = (stamp_ns - before_ns) / (after_ns - before_ns)
    rotations = Rotation.from_matrix(np.stack([before[:3, :3], after[:3, :3]]))
    rotation = Slerp([0.0, 1.0], rotations)([fraction]).as_matrix()[0]
    translation = (1.0 - fraction) * before[:3, 3] + fraction * after[:3, 3]
    return pose_from_rt(rotation, translation)


class TransformBuffer:
    """The TF tree heard so far; thread-safe (the node layer adds, the loop looks up).

    Args:
        cache_s: Dynamic samples kept, seconds behind each edge's newest.
    """

    def __init__(self, cache_s: float = CACHE_S) -> None:
        self._cache_ns = int(cache_s * 1e9)
        self._edges: dict[str, _Edge] = {}  # by child frame
        self._changed = threading.Condition()

    def add(
        self, parent: str, child: str, stamp_ns: int, parent_from_child: np.ndarray, static: bool
    ) -> None:
        """One ``TransformStamped``; a child that changes parent takes the new one (tf2 does)."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        if not parent or not child or parent == child:
            raise FrameError(
                f"a TF transform needs two different frames, got {parent!r} -> {child!r}"
            )
        pose = np.asarray(parent_from_child, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise FrameError(f"TF {parent} -> {child}: not a finite (4, 4) transform")
        with self._changed:
            edge = self._edges.get(child)
            if edge is None or edge.parent != parent or edge.static != static:
                edge = self._edges[child] = _Edge(parent, static)
            edge.add(int(stamp_ns), pose, self._cache_ns)
            self._changed.notify_all()

    def has(self, parent: str, child: str) -> bool:
        """Whether the edge ``parent -> child`` has been heard."""
        with self._changed:
            edge = self._edges.get(child)
            return edge is not None and edge.parent == parent

    def newest_ns(self, child: str) -> int | None:
        with self._changed:
            edge = self._edges.get(child)
            return None if edge is None or edge.static else edge.stamps_ns[-1]

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        """``target_from_source`` at ``stamp_ns``: (4, 4), maps ``source`` coordinates into
        ``target``'s; only the edges below the two frames' common ancestor are evaluated.
        Raises TransformUnavailableError."""
        target, source = target.lstrip("/"), source.lstrip("/")
        with self._changed:
            target_chain, source_chain = self._chain(target), self._chain(source)
            ancestor = next((frame for frame in target_chain if frame in source_chain), None)
            if ancestor is None:
                raise TransformUnavailableError(
                    f"no TF between {target!r} and {source!r}: they are in two trees (rooted "
                    f"at {target_chain[-1]!r} and {source_chain[-1]!r})"
                )
            ancestor_from_target = self._down_to(target_chain, ancestor, stamp_ns)
            ancestor_from_source = self._down_to(source_chain, ancestor, stamp_ns)
        return invert_pose(ancestor_from_target) @ ancestor_from_source

    def wait_lookup(self, target: str, source: str, stamp_ns: int, timeout_s: float) -> np.ndarray:
        """``lookup``, waiting up to ``timeout_s`` for transforms that are not there yet."""
        deadline = time.monotonic() + timeout_s
        with self._changed:  # a re-entrant lock: ``lookup`` takes it again
            while True:
                try:
                    return self.lookup(target, source, stamp_ns)
                except TransformUnavailableError:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise
                    self._changed.wait(left)

    def _chain(self, frame: str) -> list[str]:
        """The frame, its parent, ... up to its tree's root."""
        chain = [frame]
        while (edge := self._edges.get(chain[-1])) is not None:
            if edge.parent in chain:
                raise TransformUnavailableError(f"TF has a loop through {frame!r}: {chain}")
            chain.append(edge.parent)
        return chain

    def _down_to(self, chain: list[str], ancestor: str, stamp_ns: int) -> np.ndarray:
        """``ancestor_from_frame`` of ``chain[0]``, at the stamp."""
        ancestor_from_frame = np.eye(4)
        for child in chain[: chain.index(ancestor)]:
            ancestor_from_frame = self._edges[child].at(stamp_ns, child) @ ancestor_from_frame
        return ancestor_from_frame
