"""An independent rclpy node for the ROS 2 tests, run as its own process (not cloudvslam's
node code: plain rclpy and the message packages).

    ros2_probe.py listen OUT.jsonl [--node /cloudvslam_localizer]
        subscribes to NODE/pose (reliable), NODE/status, NODE/path (reliable, transient
        local) and /diagnostics; writes one JSON line per message (a path: its length and
        last stamp; diagnostics: each status's level, message and values).
    ros2_probe.py malformed FRAME.npy STAMP_NS
        publishes on /camera/rgb/image_color: a truncated image, an unknown encoding, a 1x1
        image, a half-size image, then FRAME (rgb8, 640x480, stamped STAMP_NS), 0.7 s apart.
    ros2_probe.py initialpose FRAME_ID X,Y,Z
        publishes one geometry_msgs/PoseWithCovarianceStamped on /initialpose (reliable, as
        RViz's "2D Pose Estimate"), once the localizer subscribes.
    ros2_probe.py relocalize -
        calls NODE/relocalize (std_srvs/Trigger); prints the response.
"""

from __future__ import annotations

import argparse
import array
import json
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Path
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import String
from std_srvs.srv import Trigger


def listen(node, out: str, prefix: str) -> None:
    handle = open(out, "a", buffering=1)  # noqa: SIM115 (open until the process ends)

    def on_pose(message: PoseStamped) -> None:
        stamp = message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec
        position, orientation = message.pose.position, message.pose.orientation
        record = {
            "kind": "pose",
            "stamp_ns": stamp,
            "frame_id": message.header.frame_id,
            "position": [position.x, position.y, position.z],
            "orientation": [orientation.x, orientation.y, orientation.z, orientation.w],
        }
        handle.write(json.dumps(record) + "\n")

    def on_status(message: String) -> None:
        handle.write(json.dumps({"kind": "status", "status": json.loads(message.data)}) + "\n")

    def on_path(message: Path) -> None:
        last = message.poses[-1].header.stamp if message.poses else None
        stamp = None if last is None else last.sec * 1_000_000_000 + last.nanosec
        record = {"kind": "path", "poses": len(message.poses), "last_stamp_ns": stamp}
        handle.write(json.dumps(record) + "\n")

    def on_diagnostics(message: DiagnosticArray) -> None:
        for status in message.status:
            record = {
                "kind": "diagnostics",
                "name": status.name,
                "level": int.from_bytes(status.level, "little"),
                "message": status.message,
                "values": {pair.key: pair.value for pair in status.values},
            }
            handle.write(json.dumps(record) + "\n")

    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    subscriptions = [
        node.create_subscription(PoseStamped, f"{prefix}/pose", on_pose, reliable),
        node.create_subscription(String, f"{prefix}/status", on_status, reliable),
        node.create_subscription(Path, f"{prefix}/path", on_path, latched),
    ]
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, reliable)
    print("listening", flush=True)
    announced = []

    def check_matched() -> None:
        # Statuses published before the match are not re-sent (volatile): say when it is.
        if not announced and all(s.get_publisher_count() > 0 for s in subscriptions):
            announced.append(True)
            print("matched", flush=True)

    node.create_timer(0.05, check_matched)
    rclpy.spin(node)


def image(height: int, width: int, pixels: bytes, encoding: str, stamp_ns: int) -> Image:
    message = Image()
    message.header.stamp.sec, message.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    message.header.frame_id = "camera"
    message.height, message.width, message.encoding = height, width, encoding
    message.step = width * 3
    message.data = array.array("B", pixels)
    return message


def malformed(node, frame_path: str, good_stamp_ns: int) -> None:
    frame = np.load(frame_path)  # (480, 640, 3) uint8 rgb
    publisher = node.create_publisher(Image, "/camera/rgb/image_color", 10)
    give_up = time.monotonic() + 60
    while publisher.get_subscription_count() < 1 and time.monotonic() < give_up:
        time.sleep(0.05)
    height, width = frame.shape[:2]
    good = frame.tobytes()
    half = np.ascontiguousarray(frame[::2, ::2])
    messages = [
        image(height, width, good[:-100], "rgb8", 1_000_000_001),
        image(height, width, good, "yuv422", 1_000_000_002),
        image(1, 1, bytes(3), "rgb8", 1_000_000_003),
        image(height // 2, width // 2, half.tobytes(), "rgb8", 1_000_000_004),
        image(height, width, good, "rgb8", good_stamp_ns),
    ]
    for message in messages:
        publisher.publish(message)
        time.sleep(0.7)
    time.sleep(1.0)
    print("published", flush=True)


def initial_pose(node, frame_id: str, position: str) -> None:
    publisher = node.create_publisher(PoseWithCovarianceStamped, "/initialpose", 10)
    give_up = time.monotonic() + 30
    while publisher.get_subscription_count() < 1 and time.monotonic() < give_up:
        time.sleep(0.05)
    # The writer sees the reader before the reader has matched the writer; a volatile sample
    # published in between is not delivered (a person clicks in RViz long after).
    time.sleep(1.0)
    message = PoseWithCovarianceStamped()
    message.header.frame_id = frame_id
    message.pose.pose.position.x, message.pose.pose.position.y, message.pose.pose.position.z = (
        float(value) for value in position.split(",")
    )
    message.pose.pose.orientation.w = 1.0
    publisher.publish(message)
    time.sleep(1.0)  # delivered before the node goes
    print("published", flush=True)


def relocalize(node, prefix: str) -> None:
    client = node.create_client(Trigger, f"{prefix}/relocalize")
    if not client.wait_for_service(timeout_sec=30):
        raise SystemExit(f"no service {prefix}/relocalize")
    future = client.call_async(Trigger.Request())
    rclpy.spin_until_future_complete(node, future, timeout_sec=30)
    response = future.result()
    print(f"response success={response.success} message={response.message}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=("listen", "malformed", "initialpose", "relocalize"))
    parser.add_argument("path")
    parser.add_argument("stamp", nargs="?", default="5")
    parser.add_argument("--node", default="/cloudvslam_localizer")
    args = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node("cloudvslam_test_probe")
    try:
        if args.mode == "listen":
            listen(node, args.path, args.node)
        elif args.mode == "malformed":
            malformed(node, args.path, int(args.stamp))
        elif args.mode == "initialpose":
            initial_pose(node, args.path, args.stamp)
        else:
            relocalize(node, args.node)
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
