"""``--backend ros2``: the paper's master/worker search over ROS 2 topics.

The master logic is ``cloudvslam.ros.common.master.SearchMaster``, shared with ROS 1; this
module gives it rclpy publishers and subscriptions (reliable; the settings transient local, as
ROS 1's latched topic). A worker that dies is noticed when its heartbeats stop
(``heartbeat_timeout``): DDS has no connection that closes. The master checks its own links
to a worker in the ROS graph: the worker's node subscribes to features and assignments and
publishes results.
"""

from __future__ import annotations

import array
import time
from pathlib import Path

from cloudvslam.backends.base import SearchBackend
from cloudvslam.config import BackendSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.ros import SEARCH_NAMESPACE
from cloudvslam.ros.common.master import HEARTBEAT_TIMEOUT_S, STARTUP_TIMEOUT_S, SearchMaster
from cloudvslam.ros.common.worker import topic_names
from cloudvslam.ros.wire import map_fingerprint
from cloudvslam.ros2.node import LATCHED_QOS, RELIABLE_QOS, runtime
from cloudvslam.ros2.rclpy_imports import Node, String, UInt8MultiArray
from cloudvslam.search.task import TaskSettings

__all__ = ["HEARTBEAT_TIMEOUT_S", "STARTUP_TIMEOUT_S", "Ros2Transport"]

_GRAPH_CACHE_S = 0.25


class _Ros2MasterLinks:
    def __init__(self, node: Node, namespace: str) -> None:
        self.node = node
        self.topics = topic_names(namespace)
        self.settings = node.create_publisher(String, self.topics["settings"], LATCHED_QOS)
        self.features = node.create_publisher(
            UInt8MultiArray, self.topics["features"], RELIABLE_QOS
        )
        self.assignments = node.create_publisher(
            UInt8MultiArray, self.topics["assignments"], RELIABLE_QOS
        )
        self.subscriptions: list = []
        self._graph: tuple[float, set[str]] = (0.0, set())

    def subscribe(self, master: SearchMaster) -> None:
        self.subscriptions = [
            self.node.create_subscription(
                UInt8MultiArray,
                self.topics["results"],
                lambda message: master.on_result(bytes(message.data)),
                RELIABLE_QOS,
            ),
            self.node.create_subscription(
                String,
                self.topics["workers"],
                lambda message: master.on_heartbeat(message.data),
                RELIABLE_QOS,
            ),
        ]

    def publish_settings(self, text: str) -> None:
        self.settings.publish(String(data=text))

    def publish_features(self, data: bytes) -> None:
        self.features.publish(UInt8MultiArray(data=array.array("B", data)))

    def publish_assignment(self, data: bytes) -> None:
        self.assignments.publish(UInt8MultiArray(data=array.array("B", data)))

    def connected_to(self, node_name: str) -> bool:
        """The worker's node is in the graph as a subscriber of features and assignments and
        a publisher of results (looked up at most four times a second)."""
        checked, linked = self._graph
        if time.monotonic() - checked > _GRAPH_CACHE_S:
            try:
                linked = self._linked_nodes()
            except Exception:  # the node is shutting down
                linked = set()
            self._graph = (time.monotonic(), linked)
        return node_name in linked

    def _linked_nodes(self) -> set[str]:
        def names(endpoints) -> set[str]:
            return {
                f"{endpoint.node_namespace.rstrip('/')}/{endpoint.node_name}"
                for endpoint in endpoints
            }

        node = self.node
        features = names(node.get_subscriptions_info_by_topic(self.topics["features"]))
        assignments = names(node.get_subscriptions_info_by_topic(self.topics["assignments"]))
        results = names(node.get_publishers_info_by_topic(self.topics["results"]))
        return features & assignments & results

    def running(self) -> bool:
        return runtime().running()

    def close(self) -> None:
        for subscription in self.subscriptions:
            self.node.destroy_subscription(subscription)
        self.subscriptions = []
        for publisher in (self.features, self.assignments, self.settings):
            self.node.destroy_publisher(publisher)


class Ros2Transport(SearchMaster):
    """The master side of the ROS 2 search (its own node, ``cloudvslam_master_<pid>``).

    Args:
        task_settings: Matching and verification settings, sent to the workers.
        fingerprint: ``map_fingerprint`` of the database; workers holding another are ignored.
        expected_workers: How many workers to wait for at start.
        namespace: Where the search topics are.
        heartbeat_timeout_s: A worker silent this long is no longer live.
        startup_timeout_s: How long to wait for ``expected_workers`` at start.

    Raises:
        BackendError: If no worker shows up within ``startup_timeout_s``.
    """

    def __init__(
        self,
        task_settings: TaskSettings,
        fingerprint: str,
        expected_workers: int = 9,
        namespace: str = SEARCH_NAMESPACE,
        heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S,
        startup_timeout_s: float = STARTUP_TIMEOUT_S,
    ) -> None:
        import os

        node = runtime().node(f"cloudvslam_master_{os.getpid()}")
        links = _Ros2MasterLinks(node, namespace)
        super().__init__(links, task_settings, fingerprint, "ros2", namespace, heartbeat_timeout_s)
        links.subscribe(self)
        self.start(expected_workers, startup_timeout_s)

    @classmethod
    def from_settings(
        cls, settings: BackendSettings, task_settings: TaskSettings, landmark_map: LandmarkMap
    ) -> Ros2Transport:
        """For the backend registry: ``settings.workers`` workers are waited for."""
        fingerprint = map_fingerprint(
            landmark_map.ids, landmark_map.world_from_cam, landmark_map.descriptors
        )
        return cls(task_settings, fingerprint, expected_workers=settings.workers)


def search_backend(
    settings: BackendSettings, database: Path, task_settings: TaskSettings, landmarks: LandmarkMap
) -> SearchBackend:
    """``--backend ros2`` for ``backends.registry`` (registered by ``cloudvslam.cli``)."""
    return SearchBackend(
        Ros2Transport.from_settings(settings, task_settings, landmarks), networked=True
    )
