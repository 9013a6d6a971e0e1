"""Where the search tasks run: inline, worker processes, a Ray cluster, ROS nodes."""

from cloudvslam.backends.base import SearchBackend
from cloudvslam.backends.registry import BACKENDS, make_backend
from cloudvslam.search.rounds import SearchRound

__all__ = ["BACKENDS", "SearchBackend", "SearchRound", "make_backend"]
