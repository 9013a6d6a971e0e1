"""tf2_msgs built from share/ros2_messages/ by scripts/build_ros2_messages.sh (no wheel has it).

Its TFMessage must be a ROS installation's tf2_msgs/msg/TFMessage on the wire: Jazzy and
Kilted compare the type hash (RIHS01, REP 2011) of two endpoints of the same type name at
discovery and do not connect them when it differs. So the hash our publisher announces is
checked against the one ROS installations announce, and against an independent computation
(rosbags' REP 2011 hash over its own copies of the Jazzy and Kilted message definitions); and a
publisher and a subscriber in two rclpy processes exchange transforms on /tf.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest
from ros2_helpers import read_records
from rosbags.typesys import Stores, get_typestore
from testing.processes import start_logged, stop_group
from testing.requirements import skip_or_fail

REPOSITORY = Path(__file__).resolve().parents[2]

# What a ROS 2 Jazzy or Kilted installation's tf2_msgs announces for TFMessage (e.g. in
# `ros2 topic info -v /tf` of robot_state_publisher); unchanged since Iron, as TFMessage and
# the geometry_msgs types it holds are.
ROS_TFMESSAGE_HASH = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"

# One rclpy publisher on /tf, and what it announces: the type hash of its endpoint (what
# discovery compares) and the ones in the installed type description (share/, as the wheels').
ANNOUNCE = """
import json, sys, rclpy
from tf2_msgs.msg import TFMessage
rclpy.init()
node = rclpy.create_node("tf2_msgs_hash_check")
node.create_publisher(TFMessage, "/tf", 10)
(endpoint,) = node.get_publishers_info_by_topic("/tf")
with open(f"{sys.prefix}/share/tf2_msgs/msg/TFMessage.json") as handle:
    description = json.load(handle)
print(json.dumps({
    "topic_type": endpoint.topic_type,
    "endpoint_hash": str(endpoint.topic_type_hash),
    "description_hashes": {h["type_name"]: h["hash_string"] for h in description["type_hashes"]},
}))
"""

# A /tf subscriber (reliable, as tf2's listener) writing one JSON line per TFMessage.
LISTEN = """
import json, sys, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from tf2_msgs.msg import TFMessage
out = open(sys.argv[1], "a", buffering=1)
def on_tf(message):
    out.write(json.dumps([{
        "stamp_ns": t.header.stamp.sec * 1_000_000_000 + t.header.stamp.nanosec,
        "parent": t.header.frame_id, "child": t.child_frame_id,
        "translation": [t.transform.translation.x, t.transform.translation.y,
                        t.transform.translation.z],
        "rotation": [t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z,
                     t.transform.rotation.w],
    } for t in message.transforms]) + "\\n")
rclpy.init()
node = rclpy.create_node("tf_listener_check")
node.create_subscription(
    TFMessage, "/tf", on_tf, QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
print("listening", flush=True)
rclpy.spin(node)
"""

# A /tf publisher: once the subscriber is matched, COUNT messages of two edges each.
PUBLISH = """
import sys, time, rclpy
from geometry_msgs.msg import TransformStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from tf2_msgs.msg import TFMessage
count = int(sys.argv[1])
rclpy.init()
node = rclpy.create_node("tf_publisher_check")
publisher = node.create_publisher(
    TFMessage, "/tf", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
give_up = time.monotonic() + 60
while publisher.get_subscription_count() < 1 and time.monotonic() < give_up:
    time.sleep(0.05)
def edge(index, parent, child, offset):
    transform = TransformStamped()
    transform.header.stamp.sec, transform.header.stamp.nanosec = 100 + index, 250_000_000
    transform.header.frame_id, transform.child_frame_id = parent, child
    transform.transform.translation.x = index + offset
    transform.transform.translation.y = -0.5 * index
    transform.transform.translation.z = offset
    transform.transform.rotation.z, transform.transform.rotation.w = 0.6, 0.8
    return transform
for index in range(count):
    publisher.publish(TFMessage(transforms=[
        edge(index, "map", "odom", 0.25), edge(index, "odom", "base_link", 1.5)]))
    time.sleep(0.1)
print("published", count, flush=True)
time.sleep(2)
"""


@pytest.fixture(scope="module")
def tf2_msgs_python(ros2):
    """The ROS 2 Python, checked to import tf2_msgs (with its C type support)."""
    check = subprocess.run(
        [
            ros2.python,
            "-c",
            "import rclpy; from tf2_msgs.msg import TFMessage; "
            "type(TFMessage).__import_type_support__()",
        ],
        capture_output=True,
        text=True,
        env=ros2.probe_env,
        timeout=120,
    )
    if check.returncode != 0:
        skip_or_fail(
            f"tf2_msgs is not importable ({check.stderr.strip().splitlines()[-1:]}); run "
            "scripts/setup_ros2.sh (it builds tf2_msgs)",
        )
    return ros2.python


def test_reference_hash_is_rosbags_rep2011_hash_for_jazzy_and_kilted():
    for store in (Stores.ROS2_JAZZY, Stores.ROS2_KILTED):
        typestore = get_typestore(store)
        assert typestore.hash_rihs01("tf2_msgs/msg/TFMessage") == ROS_TFMESSAGE_HASH, store


def test_announced_type_hash_is_ros_installations(ros2, tf2_msgs_python):
    run = subprocess.run(
        [tf2_msgs_python, "-c", ANNOUNCE],
        capture_output=True,
        text=True,
        env=ros2.probe_env,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    announced = json.loads(run.stdout.strip().splitlines()[-1])
    assert announced["topic_type"] == "tf2_msgs/msg/TFMessage"
    assert announced["endpoint_hash"] == ROS_TFMESSAGE_HASH
    hashes = announced["description_hashes"]
    assert hashes["tf2_msgs/msg/TFMessage"] == ROS_TFMESSAGE_HASH
    # The nested types' hashes are the installed geometry_msgs' and std_msgs' own, as rosbags
    # computes them for the distribution (the types are the same in Jazzy and Kilted).
    typestore = get_typestore(Stores.ROS2_KILTED)
    for type_name, type_hash in hashes.items():
        assert typestore.hash_rihs01(type_name) == type_hash, type_name


def test_transforms_reach_a_subscriber_in_another_process(ros2, tf2_msgs_python, tmp_path):
    records_path = tmp_path / "tf.jsonl"
    count = 5
    listener = start_logged(
        [tf2_msgs_python, "-c", LISTEN, str(records_path)], ros2.probe_env, tmp_path / "l.log"
    )
    publisher = None
    try:
        wait_for(lambda: "listening" in listener.log_path.read_text(), listener, 60)
        publisher = start_logged(
            [tf2_msgs_python, "-c", PUBLISH, str(count)], ros2.probe_env, tmp_path / "p.log"
        )
        wait_for(lambda: len(read_records(records_path)) >= count, listener, 90)
    finally:
        for process in (publisher, listener):
            if process is not None:
                stop_group(process)
    messages = read_records(records_path)
    assert len(messages) == count, publisher.log_path.read_text()
    for index, transforms in enumerate(messages):
        stamp_ns = (100 + index) * 1_000_000_000 + 250_000_000
        assert transforms == [
            {
                "stamp_ns": stamp_ns,
                "parent": "map",
                "child": "odom",
                "translation": [index + 0.25, -0.5 * index, 0.25],
                "rotation": [0.0, 0.0, 0.6, 0.8],
            },
            {
                "stamp_ns": stamp_ns,
                "parent": "odom",
                "child": "base_link",
                "translation": [index + 1.5, -0.5 * index, 1.5],
                "rotation": [0.0, 0.0, 0.6, 0.8],
            },
        ]


def test_build_script_skips_an_unchanged_build(ros2, tf2_msgs_python):
    """scripts/build_ros2_messages.sh for the venv's distribution: a second run does nothing."""
    if Path(tf2_msgs_python).parent.parent.resolve() != (REPOSITORY / ".venv").resolve():
        pytest.skip("CLOUDVSLAM_ROS2_PYTHON is not the repository's venv (the script's)")
    jazzy = subprocess.run(
        [tf2_msgs_python, "-c", "import importlib.metadata as m; m.version('ros-jazzy-rclpy')"],
        capture_output=True,
        env=ros2.env,
        timeout=120,
    )
    distro = "jazzy" if jazzy.returncode == 0 else "kilted"
    script = [str(REPOSITORY / "scripts" / "build_ros2_messages.sh"), distro]
    first = subprocess.run(script, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stdout + first.stderr
    started = time.monotonic()
    second = subprocess.run(script, capture_output=True, text=True, timeout=120)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "tf2_msgs: up to date" in second.stdout
    assert time.monotonic() - started < 30


def wait_for(condition, process, timeout_s: float) -> None:
    give_up = time.monotonic() + timeout_s
    while not condition():
        if process.poll() is not None or time.monotonic() > give_up:
            raise AssertionError(f"gave up waiting:\n{process.log_path.read_text()}")
        time.sleep(0.1)
