"""Where the search tasks run: inline, worker processes, and (when installed) Ray or ROS."""

from cloudvslam.backends.base import BACKENDS, SearchBackend, SearchRound, make_backend

__all__ = ["BACKENDS", "SearchBackend", "SearchRound", "make_backend"]
