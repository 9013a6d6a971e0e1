"""``--backend ros``: the paper's MPI-like master/worker search over ROS 1 topics.

The master logic (heartbeats, features once per round, assignments, results) is
``cloudvslam.ros.common.master.SearchMaster``, shared with ROS 2; this module gives it rospy
publishers and subscribers. A worker that dies closes its TCP connections, so the master stops
using it at once; one that hangs is dropped when its heartbeats stop.
"""

from __future__ import annotations

import os
from pathlib import Path

from cloudvslam.backends.base import SearchBackend
from cloudvslam.config import BackendSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.ros import SEARCH_NAMESPACE
from cloudvslam.ros.common.master import HEARTBEAT_TIMEOUT_S, STARTUP_TIMEOUT_S, SearchMaster
from cloudvslam.ros.common.worker import BUFFER_BYTES, topic_names
from cloudvslam.ros.node import init_node
from cloudvslam.ros.ros1 import String, UInt8MultiArray, rospy
from cloudvslam.ros.wire import map_fingerprint
from cloudvslam.search.task import TaskSettings

__all__ = ["HEARTBEAT_TIMEOUT_S", "STARTUP_TIMEOUT_S", "RosTransport"]


class _Ros1MasterLinks:
    def __init__(self, namespace: str) -> None:
        topics = topic_names(namespace)
        self.settings = rospy.Publisher(topics["settings"], String, queue_size=1, latch=True)
        self.features = rospy.Publisher(
            topics["features"], UInt8MultiArray, queue_size=10, tcp_nodelay=True
        )
        self.assignments = rospy.Publisher(
            topics["assignments"], UInt8MultiArray, queue_size=10, tcp_nodelay=True
        )
        self.subscribers: list = []

    def subscribe(self, namespace: str, master: SearchMaster) -> None:
        topics = topic_names(namespace)
        self.subscribers = [
            rospy.Subscriber(
                topics["results"],
                UInt8MultiArray,
                lambda message: master.on_result(message.data),
                queue_size=1000,
                buff_size=BUFFER_BYTES,
                tcp_nodelay=True,
            ),
            rospy.Subscriber(
                topics["workers"],
                String,
                lambda message: master.on_heartbeat(message.data),
                queue_size=100,
            ),
        ]

    def publish_settings(self, text: str) -> None:
        self.settings.publish(String(data=text))

    def publish_features(self, data: bytes) -> None:
        self.features.publish(UInt8MultiArray(data=data))

    def publish_assignment(self, data: bytes) -> None:
        self.assignments.publish(UInt8MultiArray(data=data))

    def connected_to(self, node_name: str) -> bool:
        """Both publishers have the node as a subscriber and the results subscriber has it as
        a publisher (rospy's topic internals; when they are not there, the worker's word is
        taken)."""
        try:
            publishers_ok = all(
                publisher.impl.has_connection(node_name)
                for publisher in (self.features, self.assignments)
            )
            results = self.subscribers[0].impl.connections
            return publishers_ok and any(c.callerid_pub == node_name for c in results)
        except (AttributeError, IndexError):
            return True

    def running(self) -> bool:
        return not rospy.is_shutdown()

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.unregister()
        self.subscribers = []
        for publisher in (self.features, self.assignments, self.settings):
            publisher.unregister()


class RosTransport(SearchMaster):
    """The master side of the ROS 1 search.

    Args:
        task_settings: Matching and verification settings, sent to the workers.
        fingerprint: ``map_fingerprint`` of the database; workers holding another are ignored.
        expected_workers: How many workers to wait for at start.
        namespace: Where the search topics are.
        heartbeat_timeout_s: A worker silent this long is no longer live.
        startup_timeout_s: How long to wait for ``expected_workers`` at start (then go on
            with those that came; raise if none did).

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
        init_node("cloudvslam_master", anonymous=True)
        links = _Ros1MasterLinks(namespace)
        super().__init__(links, task_settings, fingerprint, "ros", namespace, heartbeat_timeout_s)
        links.subscribe(namespace, self)
        self.start(expected_workers, startup_timeout_s)

    @classmethod
    def from_settings(
        cls, settings: BackendSettings, task_settings: TaskSettings, landmark_map: LandmarkMap
    ) -> RosTransport:
        """``settings.workers`` workers are waited for; ``settings.address`` a ROS master URI."""
        if settings.address:
            os.environ["ROS_MASTER_URI"] = settings.address
        fingerprint = map_fingerprint(
            landmark_map.ids, landmark_map.world_from_cam, landmark_map.descriptors
        )
        return cls(task_settings, fingerprint, expected_workers=settings.workers)


def search_backend(
    settings: BackendSettings, database: Path, task_settings: TaskSettings, landmarks: LandmarkMap
) -> SearchBackend:
    """``--backend ros`` for ``backends.registry`` (registered by ``cloudvslam.cli``)."""
    return SearchBackend(
        RosTransport.from_settings(settings, task_settings, landmarks), networked=True
    )
