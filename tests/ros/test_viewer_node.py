"""``ros localize --viz rrd`` against a real roscore (issue 23 §2: the ROS 1 localizer takes
``--viz`` too): the node's recording, read back with the Rerun SDK, holds the map and every
frame of its results folder, with its search rounds and its image as received."""

from __future__ import annotations

import json

import pytest
from ros_helpers import Collector, wait_for_subscribers
from testing.rrd_rows import assert_node_recording

pytestmark = pytest.mark.filterwarnings("ignore:notifyAll:DeprecationWarning")

COLOR_TOPIC = "/camera/rgb/image_color"
STATUS_TOPIC = "/cloudvslam_localizer/status"
PLAYED = 15  # frames 500:560:4


def test_the_ros1_viewer_records_every_frame_the_node_localized(
    nodes, test_node, tmp_path, seven_scenes, seven_scenes_db
):
    from cloudvslam.ros.ros1 import String

    out = tmp_path / "run"
    statuses = Collector(test_node, STATUS_TOPIC, String)
    localizer = nodes.start(
        "localize", "localize", "--db", str(seven_scenes_db), "--out", str(out), "--viz", "rrd"
    )
    wait_for_subscribers(COLOR_TOPIC, 1, timeout_s=120, process=localizer)
    player = nodes.start(
        "play", "play", str(seven_scenes), "--frames", "500:560:4", "--rate", "0.5",
        "--wait-subscribers", "1",
    )  # fmt: skip
    assert player.wait(timeout=120) == 0, nodes.log(player)
    arrived = statuses.wait_for(lambda messages: len(messages) >= PLAYED, timeout_s=60)
    statuses.close()
    assert arrived, f"{len(statuses.messages)} statuses of {PLAYED}:\n{nodes.log(localizer)}"
    nodes.stop(localizer)
    assert localizer.wait(timeout=60) == 0, nodes.log(localizer)
    assert f"recording in {out / 'recording.rrd'}" in nodes.log(localizer)
    sent = [json.loads(message.data) for message in statuses.messages]
    localized = assert_node_recording(out)
    assert localized == sum(status["status"] != "dropped" for status in sent) >= 10
