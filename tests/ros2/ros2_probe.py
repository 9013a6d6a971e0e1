"""An independent rclpy node for the ROS 2 tests, run as its own process (not cloudvslam's
node code: plain rclpy and the message packages).

    ros2_probe.py listen OUT.jsonl [--node /cloudvslam_localizer]
        subscribes to NODE/pose (reliable), NODE/status, NODE/path and
        NODE/pose_with_covariance (reliable, transient local) and /diagnostics; writes one
        JSON line per message (a path: its length and last stamp; diagnostics: each status's
        level, message and values).
    ros2_probe.py malformed FRAME.npy STAMP_NS
        publishes on /camera/rgb/image_color: a truncated image, an unknown encoding, a 1x1
        image, a half-size image, then FRAME (rgb8, 640x480, stamped STAMP_NS), 0.7 s apart.
    ros2_probe.py initialpose FRAME_ID X,Y,Z
        publishes one geometry_msgs/PoseWithCovarianceStamped on /initialpose (reliable, as
        RViz's "2D Pose Estimate"), once the localizer subscribes.
    ros2_probe.py relocalize -
        calls NODE/relocalize (std_srvs/Trigger); prints the response.
    ros2_probe.py robot ROBOT.json OUT.jsonl
        a robot's TF: ROBOT.json holds "mount" (base_link -> CAMERA, a 4x4 row list) and
        "odometry" ({stamp_ns: odom -> base_link}); publishes the mount on /tf_static (transient
        local) and, for each colour image, odom -> base_link at its stamp and the next on /tf;
        writes each
        map -> odom heard on /tf to OUT.jsonl (stamp_ns, matrix).
    ros2_probe.py lifecycle TRANSITION
        calls NODE/change_state with TRANSITION (configure, activate, deactivate, cleanup,
        shutdown; "get" only reads), then NODE/get_state; prints "state LABEL".
    ros2_probe.py parameters -
        lists NODE's parameters and describes them (rcl_interfaces services, as
        `ros2 param describe` does); prints one JSON line per parameter: name, type, value,
        description, read_only.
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

    def on_pose_covariance(message: PoseWithCovarianceStamped) -> None:
        stamp = message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec
        record = {
            "kind": "pose_covariance",
            "stamp_ns": stamp,
            "frame_id": message.header.frame_id,
            "position": [getattr(message.pose.pose.position, axis) for axis in "xyz"],
            "covariance": list(message.pose.covariance),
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
    node.create_subscription(
        PoseWithCovarianceStamped, f"{prefix}/pose_with_covariance", on_pose_covariance, latched
    )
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


def transform(parent: str, child: str, stamp_ns: int, matrix):
    """A geometry_msgs/TransformStamped of a (4, 4) parent_from_child."""
    from geometry_msgs.msg import TransformStamped
    from scipy.spatial.transform import Rotation

    matrix = np.asarray(matrix, dtype=np.float64)
    message = TransformStamped()
    message.header.frame_id, message.child_frame_id = parent, child
    message.header.stamp.sec, message.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    t, q = message.transform.translation, message.transform.rotation
    t.x, t.y, t.z = (float(value) for value in matrix[:3, 3])
    q.x, q.y, q.z, q.w = (float(value) for value in Rotation.from_matrix(matrix[:3, :3]).as_quat())
    return message


def robot(node, robot_path: str, out: str) -> None:
    from scipy.spatial.transform import Rotation
    from tf2_msgs.msg import TFMessage

    with open(robot_path) as file:
        described = json.load(file)
    odometry = {int(stamp): matrix for stamp, matrix in described["odometry"].items()}
    handle = open(out, "a", buffering=1)  # noqa: SIM115 (open until the process ends)
    static_qos = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    mount = node.create_publisher(TFMessage, "/tf_static", static_qos)
    mount.publish(
        TFMessage(transforms=[transform("base_link", described["camera"], 0, described["mount"])])
    )
    tf = node.create_publisher(TFMessage, "/tf", QoSProfile(depth=100))

    stamps = sorted(odometry)

    def on_image(message: Image) -> None:
        # The odometry at this image's stamp and the next one's: a robot's odometry runs ahead
        # of its camera's images (only the first image's may come after it).
        stamp = message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec
        if stamp not in odometry:
            return
        at = stamps.index(stamp)
        transforms = [
            transform("odom", "base_link", ahead, odometry[ahead]) for ahead in stamps[at : at + 2]
        ]
        tf.publish(TFMessage(transforms=transforms))

    def on_tf(message: TFMessage) -> None:
        for entry in message.transforms:
            if (entry.header.frame_id, entry.child_frame_id) != ("map", "odom"):
                continue
            t, q = entry.transform.translation, entry.transform.rotation
            matrix = np.eye(4)
            matrix[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
            matrix[:3, 3] = [t.x, t.y, t.z]
            stamp = entry.header.stamp.sec * 1_000_000_000 + entry.header.stamp.nanosec
            handle.write(json.dumps({"stamp_ns": stamp, "matrix": matrix.tolist()}) + "\n")

    image_qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    node.create_subscription(Image, "/camera/rgb/image_color", on_image, image_qos)
    node.create_subscription(TFMessage, "/tf", on_tf, QoSProfile(depth=100))
    print("listening", flush=True)
    rclpy.spin(node)


def lifecycle(node, transition: str, prefix: str) -> None:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    if transition != "get":
        ids = {
            "configure": Transition.TRANSITION_CONFIGURE,
            "activate": Transition.TRANSITION_ACTIVATE,
            "deactivate": Transition.TRANSITION_DEACTIVATE,
            "cleanup": Transition.TRANSITION_CLEANUP,
            "shutdown": Transition.TRANSITION_UNCONFIGURED_SHUTDOWN,
        }
        request = ChangeState.Request()
        request.transition.id = ids[transition]
        changed = call(node, node.create_client(ChangeState, f"{prefix}/change_state"), request)
        print(f"changed success={changed.success}", flush=True)
        if transition == "shutdown":
            return  # finalized: the node's process ends, nothing is left to ask its state
    state = call(node, node.create_client(GetState, f"{prefix}/get_state"), GetState.Request())
    print(f"state {state.current_state.label}", flush=True)


def call(node, client, request):
    if not client.wait_for_service(timeout_sec=30):
        raise SystemExit(f"no service {client.srv_name}")
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=30)
    return future.result()


def parameters(node, prefix: str) -> None:
    from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters

    listed = call(
        node,
        node.create_client(ListParameters, f"{prefix}/list_parameters"),
        ListParameters.Request(),
    )
    names = list(listed.result.names)
    described = call(
        node,
        node.create_client(DescribeParameters, f"{prefix}/describe_parameters"),
        DescribeParameters.Request(names=names),
    )
    values = call(
        node,
        node.create_client(GetParameters, f"{prefix}/get_parameters"),
        GetParameters.Request(names=names),
    )
    fields = {1: "bool_value", 2: "integer_value", 3: "double_value", 4: "string_value"}
    for descriptor, value in zip(described.descriptors, values.values, strict=True):
        field = fields.get(value.type)
        record = {
            "name": descriptor.name,
            "type": int(descriptor.type),
            "value": None if field is None else getattr(value, field),
            "description": descriptor.description,
            "read_only": bool(descriptor.read_only),
        }
        print(json.dumps(record), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    modes = ("listen", "malformed", "initialpose", "relocalize", "parameters", "robot")
    modes += ("lifecycle",)
    parser.add_argument("mode", choices=modes)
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
        elif args.mode == "robot":
            robot(node, args.path, args.stamp)
        elif args.mode == "lifecycle":
            lifecycle(node, args.path, args.node)
        elif args.mode == "parameters":
            parameters(node, args.node)
        else:
            relocalize(node, args.node)
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
