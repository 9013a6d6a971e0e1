"""A search worker node of ``--backend ros2``: ``cloudvslam.ros.common.worker.SearchWorker``
(shared with ROS 1) over rclpy."""

from __future__ import annotations

import array

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.ros import SEARCH_NAMESPACE
from cloudvslam.ros.common.worker import SearchWorker, topic_names
from cloudvslam.ros2.node import LATCHED_QOS, RELIABLE_QOS, runtime
from cloudvslam.ros2.rclpy_imports import Node, String, UInt8MultiArray


class _Ros2WorkerLinks:
    def __init__(self, node: Node, namespace: str) -> None:
        self.node = node
        self.topics = topic_names(namespace)
        self.name = node.get_fully_qualified_name()
        self.results = node.create_publisher(UInt8MultiArray, self.topics["results"], RELIABLE_QOS)
        self.heartbeats = node.create_publisher(String, self.topics["workers"], RELIABLE_QOS)
        self.subscriptions: list = []

    def subscribe(self, worker: SearchWorker) -> None:
        node = self.node
        self.subscriptions = [
            node.create_subscription(
                UInt8MultiArray,
                self.topics["features"],
                lambda message: worker.on_features(bytes(message.data)),
                RELIABLE_QOS,
            ),
            node.create_subscription(
                UInt8MultiArray,
                self.topics["assignments"],
                lambda message: worker.on_assignment(bytes(message.data)),
                RELIABLE_QOS,
            ),
            node.create_subscription(
                String,
                self.topics["settings"],
                lambda message: worker.on_settings(message.data),
                LATCHED_QOS,
            ),
        ]

    def publish_result(self, data: bytes) -> None:
        self.results.publish(UInt8MultiArray(data=array.array("B", data)))

    def publish_heartbeat(self, text: str) -> None:
        self.heartbeats.publish(String(data=text))

    def connected(self) -> bool:
        return (
            all(subscription.get_publisher_count() > 0 for subscription in self.subscriptions[:2])
            and self.results.get_subscription_count() > 0
        )

    def running(self) -> bool:
        return runtime().running()

    def close(self) -> None:
        for subscription in self.subscriptions:
            self.node.destroy_subscription(subscription)
        self.subscriptions = []


def start_worker(
    node: Node,
    worker_id: int,
    landmark_map: LandmarkMap,
    namespace: str = SEARCH_NAMESPACE,
    heartbeat_period_s: float = 0.1,
) -> tuple[SearchWorker, _Ros2WorkerLinks]:
    """A worker on ``node``; ``run()`` it, then ``close()`` the links."""
    links = _Ros2WorkerLinks(node, namespace)
    worker = SearchWorker(worker_id, landmark_map, links, heartbeat_period_s, label="ros2")
    links.subscribe(worker)
    return worker, links
