"""Colour-depth pairing by stamp (``ros.common.depth_pairing``), without ROS: the nearest depth
within the slop pairs, converted as the offline reader converts it; none in time, or one of
another size, is said in the note and leaves the frame to the RGB pose."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np

from cloudvslam.images import fill_image_message
from cloudvslam.ros.common import depth_pairing
from cloudvslam.ros.common.depth_pairing import DepthOutcome, DepthPairer

SHAPE = (4, 6)
MS = 1_000_000


def depth_message(metres: np.ndarray, encoding: str = "32FC1") -> SimpleNamespace:
    return fill_image_message(SimpleNamespace(), metres, encoding)


def test_the_nearest_depth_within_the_slop_pairs():
    pairer = DepthPairer("/depth", slop_s=0.015, wait_s=0.0)
    for stamp_ms, value in ((0, 1.0), (33, 2.0), (66, 3.0)):
        pairer.add(depth_message(np.full(SHAPE, value, np.float32)), stamp_ms * MS)
    pairing = pairer.pair(40 * MS, time.perf_counter(), SHAPE)
    assert pairing.outcome is DepthOutcome.PAIRED and pairing.note == ""
    np.testing.assert_array_equal(pairing.depth_m, np.full(SHAPE, 2.0, np.float32))
    # The 0 ms and 33 ms images are gone: a later frame pairs with 66 ms or nothing.
    assert pairer.pair(20 * MS, time.perf_counter(), SHAPE).outcome is DepthOutcome.MISSING
    np.testing.assert_array_equal(
        pairer.pair(70 * MS, time.perf_counter(), SHAPE).depth_m, np.full(SHAPE, 3.0)
    )


def test_millimetres_become_metres_and_zero_invalid():
    pairer = DepthPairer("/depth", slop_s=0.0, wait_s=0.0)
    millimetres = np.arange(24, dtype=np.uint16).reshape(SHAPE) * 250
    pairer.add(depth_message(millimetres, "16UC1"), 5 * MS)
    depth = pairer.pair(5 * MS, time.perf_counter(), SHAPE).depth_m
    assert np.isnan(depth[0, 0])
    np.testing.assert_allclose(depth.ravel()[1:], np.arange(1, 24) * 0.25, rtol=1e-6)


def test_no_depth_in_time_falls_back_and_says_why():
    pairer = DepthPairer("/camera/depth/image", slop_s=0.015, wait_s=0.0)
    pairing = pairer.pair(100 * MS, time.perf_counter(), SHAPE)
    assert pairing.outcome is DepthOutcome.MISSING and pairing.depth_m is None
    assert "no depth on /camera/depth/image within 15 ms" in pairing.note
    assert "none received yet" in pairing.note and "the RGB pose" in pairing.note
    pairer.add(depth_message(np.ones(SHAPE, np.float32)), 150 * MS)
    assert "the nearest 50.0 ms away" in pairer.pair(100 * MS, time.perf_counter(), SHAPE).note


def test_a_depth_arriving_while_the_frame_waits_pairs():
    pairer = DepthPairer("/depth", slop_s=0.001, wait_s=5.0)
    pairer.add(depth_message(np.ones(SHAPE, np.float32)), 0)  # the depth stream is alive
    later = threading.Timer(0.05, pairer.add, (depth_message(np.ones(SHAPE, np.float32)), 7 * MS))
    later.start()
    pairing = pairer.pair(7 * MS, time.perf_counter(), SHAPE)
    later.join()
    assert pairing.outcome is DepthOutcome.PAIRED


def test_a_depth_of_another_size_is_malformed():
    pairer = DepthPairer("/depth", slop_s=0.0, wait_s=0.0)
    pairer.add(depth_message(np.ones((2, 3), np.float32)), 0)
    pairing = pairer.pair(0, time.perf_counter(), SHAPE)
    assert pairing.outcome is DepthOutcome.MALFORMED and pairing.depth_m is None
    assert "depth is 3x2, the colour image 6x4" in pairing.note
    pairer.add(depth_message(np.ones(SHAPE, np.uint8), "mono8"), 0)
    assert "not a depth encoding" in pairer.pair(0, time.perf_counter(), SHAPE).note


def test_the_first_frame_waits_for_the_first_depth():
    """The first colour image may come before the first depth image (their topics have
    connections of their own): it waits for it as a later frame would."""
    pairer = DepthPairer("/depth", slop_s=0.001, wait_s=5.0)
    later = threading.Timer(0.05, pairer.add, (depth_message(np.ones(SHAPE, np.float32)), 7 * MS))
    later.start()
    pairing = pairer.pair(7 * MS, time.perf_counter(), SHAPE)
    later.join()
    assert pairing.outcome is DepthOutcome.PAIRED


def test_a_camera_that_sends_no_depth_costs_the_wait_of_its_first_frames_only(monkeypatch):
    monkeypatch.setattr(depth_pairing, "ALIVE_S", 0.2)
    pairer = DepthPairer("/depth", slop_s=0.001, wait_s=0.5)
    started = time.perf_counter()
    assert pairer.pair(7 * MS, started, SHAPE).outcome is DepthOutcome.MISSING
    assert time.perf_counter() - started >= 0.5  # the first frame waited; the grace is over
    late = time.perf_counter()
    pairing = pairer.pair(40 * MS, late, SHAPE)
    assert pairing.outcome is DepthOutcome.MISSING and "none received yet" in pairing.note
    assert time.perf_counter() - late < 0.4  # no wait
