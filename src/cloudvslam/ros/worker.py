"""A search worker node of ``--backend ros``: ``cloudvslam.ros.common.worker.SearchWorker``
(shared with ROS 2) over rospy publishers and subscribers."""

from __future__ import annotations

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.ros import SEARCH_NAMESPACE
from cloudvslam.ros.common.worker import BUFFER_BYTES, SearchWorker, topic_names
from cloudvslam.ros.ros1 import String, UInt8MultiArray, rospy


class _Ros1WorkerLinks:
    def __init__(self, namespace: str) -> None:
        self.topics = topic_names(namespace)
        self.name = rospy.get_name()
        self.results = rospy.Publisher(self.topics["results"], UInt8MultiArray, queue_size=100)
        self.heartbeats = rospy.Publisher(self.topics["workers"], String, queue_size=10)
        self.subscribers: list = []

    def subscribe(self, worker: SearchWorker) -> None:
        self.subscribers = [
            rospy.Subscriber(
                self.topics["features"],
                UInt8MultiArray,
                lambda message: worker.on_features(message.data),
                queue_size=100,
                buff_size=BUFFER_BYTES,
                tcp_nodelay=True,
            ),
            rospy.Subscriber(
                self.topics["assignments"],
                UInt8MultiArray,
                lambda message: worker.on_assignment(message.data),
                queue_size=100,
                tcp_nodelay=True,
            ),
        ]
        self.settings = rospy.Subscriber(
            self.topics["settings"], String, lambda message: worker.on_settings(message.data)
        )

    def publish_result(self, data: bytes) -> None:
        self.results.publish(UInt8MultiArray(data=data))

    def publish_heartbeat(self, text: str) -> None:
        self.heartbeats.publish(String(data=text))

    def connected(self) -> bool:
        return (
            all(subscriber.get_num_connections() > 0 for subscriber in self.subscribers)
            and self.results.get_num_connections() > 0
        )

    def running(self) -> bool:
        return not rospy.is_shutdown()

    def close(self) -> None:
        for subscriber in [*self.subscribers, self.settings]:
            subscriber.unregister()
        self.results.unregister()
        self.heartbeats.unregister()


def start_worker(
    worker_id: int,
    landmark_map: LandmarkMap,
    namespace: str = SEARCH_NAMESPACE,
    heartbeat_period_s: float = 0.1,
) -> tuple[SearchWorker, _Ros1WorkerLinks]:
    """A worker on this process's rospy node; ``run()`` it, then ``close()`` the links."""
    links = _Ros1WorkerLinks(namespace)
    worker = SearchWorker(worker_id, landmark_map, links, heartbeat_period_s, label="ros")
    links.subscribe(worker)
    return worker, links
