"""Every image a publisher sent is counted once by the localizer node (``ros.common.localizer``),
without ROS: localized, dropped while busy, malformed, or lost before the node (gaps in the
player's ``sent`` count, else in ROS 1's ``seq``, else DDS's events), and they add up. An
initial pose and a relocalization reach the next frame's search."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np

from cloudvslam.images import fill_image_message
from cloudvslam.ros.common.localizer import (
    HealthLevel,
    ImageHeader,
    LocalizerNode,
    LocalizerNodeOptions,
)
from cloudvslam.ros.common.map_transform import TfOutcome
from cloudvslam.ros.common.messages import tagged_frame_id
from cloudvslam.types import Camera, LocalizationResult, Status

CAMERA = Camera(32, 32, 100.0, 100.0, 16.0, 16.0)


class CountingLocalizer:
    """Stands in for ``Localizer``: every frame is LOST (the node's counting is under test)."""

    needs_depth = False

    def __init__(self) -> None:
        self.map = SimpleNamespace(cameras=[CAMERA])
        self.frames: list[int] = []
        self.prior_xyz = None
        self.searches: list[tuple] = []  # (prior, whether it was used) per frame

    def prepare(self, frame):
        return frame  # the node hands it back to localize_prepared

    def localize_prepared(self, frame, deadline_s=None, use_prior=True) -> LocalizationResult:
        self.frames.append(frame.index)
        prior = None if self.prior_xyz is None else tuple(self.prior_xyz)
        self.searches.append((prior, use_prior))
        return LocalizationResult(frame.index, frame.timestamp_ns, Status.LOST)


class RecordingLinks:
    def __init__(self) -> None:
        self.statuses: list[dict] = []

    def publish_localized(self, world_from_cam, covariance, stamp_ns, camera_frame) -> TfOutcome:
        raise AssertionError("no frame is localized here")

    def publish_unlocalized(self, stamp_ns) -> TfOutcome:
        return TfOutcome.NONE

    def covariance_wanted(self) -> bool:
        return False

    transforms = None

    def publish_status(self, text: str) -> None:
        self.statuses.append(json.loads(text))

    def running(self) -> bool:
        return True


def make_node() -> tuple[LocalizerNode, CountingLocalizer, RecordingLinks]:
    localizer, links = CountingLocalizer(), RecordingLinks()
    options = LocalizerNodeOptions(depth=False, deadline_ms=100.0, map_name="kitchen.db")
    backend = SimpleNamespace(networked=False, workers=9)
    node = LocalizerNode(localizer, backend, options, links)
    return node, localizer, links


def image(shape=(32, 32)) -> SimpleNamespace:
    return fill_image_message(SimpleNamespace(), np.zeros((*shape, 3), np.uint8), "bgr8")


def send(node: LocalizerNode, sent: int, shape=(32, 32)) -> None:
    frame_id = tagged_frame_id("camera", 100 + sent, sent * 33_000_000, sent)
    node.on_image(image(shape), ImageHeader(sent * 33_000_000, frame_id), compressed=False)


def localize_waiting(node: LocalizerNode) -> None:
    delivery = node._slot.take()
    assert delivery is not None
    node.process(delivery)


def test_gaps_in_the_players_count_are_lost_and_everything_adds_up():
    node, localizer, links = make_node()
    node.on_lost(3)  # DDS's events: the sequence below counts these images exactly
    send(node, 1)  # image 0 never came
    localize_waiting(node)
    send(node, 2)
    send(node, 3)  # replaces 2 while the node was busy: 2 is dropped
    localize_waiting(node)
    send(node, 6)  # 4 and 5 never came
    send(node, 7, shape=(8, 8))  # malformed: not the camera's size; 6 waits in the slot
    localize_waiting(node)
    node.on_lost(2)  # reported by DDS too, not counted twice
    stats = node.statistics()
    assert localizer.frames == [101, 103, 106]
    assert (stats["sent"], stats["received"], stats["lost"]) == (8, 5, 3)
    assert (stats["processed"], stats["dropped"], stats["malformed"], stats["waiting"]) == (
        3,
        1,
        1,
        0,
    )
    assert stats["processed"] + stats["dropped"] + stats["malformed"] == stats["received"]
    assert node.lost_reported == 5
    by_index = {status["index"]: status for status in links.statuses}
    assert sorted(by_index) == [101, 102, 103, 106, 107]
    assert by_index[102]["status"] == "dropped" and by_index[107]["status"] == "error"
    assert by_index[101]["lost"] == 1 and by_index[103]["dropped"] == 1
    assert links.statuses[-1]["lost_total"] == 3 and links.statuses[-1]["dropped_total"] == 1
    assert node.counts_line() == (
        "8 images sent: 5 received, 3 lost before this node; of those received 3 localized "
        "(lost 3), 1 dropped while busy, 1 malformed"
    )


def test_without_a_sequence_dds_events_count_the_lost_images():
    node, _, _ = make_node()
    header = ImageHeader(0, "camera")
    node.on_image(image(), header, compressed=False)
    node.on_lost(4)
    assert (node.statistics()["lost"], node.statistics()["sent"]) == (4, 5)


def test_ros1_seq_gaps_count_per_publisher():
    node, _, _ = make_node()
    for seq, publisher in ((10, "/a"), (11, "/a"), (3, "/b"), (14, "/a"), (4, "/b")):
        node.on_image(image(), ImageHeader(seq, "camera", seq, publisher), compressed=False)
    assert node.statistics()["lost"] == 2  # 12 and 13 of /a


def test_an_initial_pose_and_a_relocalization_reach_the_next_search():
    node, localizer, _ = make_node()
    send(node, 0)
    localize_waiting(node)
    node.on_initial_pose(np.array([1.0, 2.0, 0.5]), "map")
    send(node, 1)
    localize_waiting(node)
    assert node.request_relocalization() == "the next frame searches the whole database"
    send(node, 2)
    localize_waiting(node)
    node.on_initial_pose(np.array([9.0, 9.0, 9.0]), "odom")  # not the map frame: ignored
    node.on_initial_pose(np.array([np.nan, 0.0, 0.0]), "map")  # not finite: ignored
    send(node, 3)
    localize_waiting(node)
    assert localizer.searches == [
        (None, True),
        ((1.0, 2.0, 0.5), True),
        ((1.0, 2.0, 0.5), False),
        ((1.0, 2.0, 0.5), True),
    ]


def test_diagnostics_report_the_counts_since_the_last_report():
    node, _, _ = make_node()
    for sent in (0, 1, 2, 4):  # 3 never came
        send(node, sent)
        localize_waiting(node)
    health, stats = node.diagnostics()
    assert (health.level, health.message) == (HealthLevel.OK, "localizing")
    assert health.values["map"] == "kitchen.db" and health.values["live workers"] == "9"
    assert (health.values["images received"], health.values["lost before the node"]) == ("4", "1")
    assert (health.values["localized"], health.values["dropped while busy"]) == ("4", "0")
    health, stats = node.diagnostics(stats)  # nothing since
    assert health.level is HealthLevel.WARN and health.message.startswith("no image for")
    send(node, 5)
    send(node, 6)  # 5 dropped
    send(node, 9)  # 6 dropped, 7 and 8 lost: 4 of 5 frames since the last report missed
    localize_waiting(node)
    health, _ = node.diagnostics(stats)
    assert (health.level, health.message) == (
        HealthLevel.WARN,
        "more than half the frames not localized",
    )
    node.backend.workers = 0
    assert node.diagnostics(stats)[0].level is HealthLevel.ERROR
