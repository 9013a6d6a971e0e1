"""Pieces of the Ray backend that need no cluster: codecs, wire sizes, addresses, statistics."""

from __future__ import annotations

import os

import numpy as np
import pytest
from ray_fixtures import require_ray

require_ray()

from testing.processes import free_port  # noqa: E402
from testing.ray_cluster import processes_in_group  # noqa: E402

from cloudvslam.backends.ray.runtime import check_reachable  # noqa: E402
from cloudvslam.backends.ray.transport import database_path_of  # noqa: E402
from cloudvslam.backends.ray.wire_stats import WireStats, wire_bytes  # noqa: E402
from cloudvslam.backends.ray.worker import memory_of_process  # noqa: E402
from cloudvslam.errors import BackendError, ConfigError, FrameError  # noqa: E402
from cloudvslam.evaluation import percentile_summary  # noqa: E402
from cloudvslam.image_codec import decode_image, encode_image  # noqa: E402
from cloudvslam.types import Camera, Features, QueryFeatures  # noqa: E402


def textured_image(seed=0, height=120, width=160):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


@pytest.mark.parametrize("codec", ["png", "raw"])
def test_lossless_codecs_give_back_the_same_pixels(codec):
    image = textured_image()
    np.testing.assert_array_equal(decode_image(encode_image(image, codec)), image)
    grey = image[:, :, 0].copy()
    np.testing.assert_array_equal(decode_image(encode_image(grey, codec)), grey)


def test_jpeg_is_smaller_and_close():
    smooth = np.tile(np.linspace(0, 255, 160, dtype=np.uint8), (120, 1))
    image = np.dstack([smooth, smooth[::-1], smooth.T[:120, :120].repeat(2, axis=1)[:, :160]])
    encoded = encode_image(image, "jpeg")
    assert len(encoded.payload) < image.nbytes / 5
    assert np.abs(decode_image(encoded).astype(int) - image).mean() < 3


def test_bad_codecs_and_payloads_are_errors():
    with pytest.raises(ConfigError, match="codec"):
        encode_image(textured_image(), "gif")
    broken = encode_image(textured_image(), "jpeg")
    broken.payload = b"not a jpeg"
    with pytest.raises(FrameError, match="cannot decode"):
        decode_image(broken)


def test_wire_bytes_counts_the_arrays_once():
    rng = np.random.default_rng(0)
    features = Features(
        rng.uniform(0, 640, (2000, 2)).astype(np.float32),
        rng.integers(0, 256, (2000, 32), dtype=np.uint8),
    )
    query = QueryFeatures(3, 100, Camera(640, 480, 525.0, 525.0, 319.5, 239.5), features)
    arrays = 2000 * 8 + 2000 * 32
    assert arrays < wire_bytes(query) < arrays + 1000


def test_wire_stats_per_frame():
    stats = WireStats(frames=4, query_bytes=400)
    assert stats.to_dict() == {"frames": 4, "query_features_bytes_per_frame": 100}


def test_database_locations():
    assert database_path_of("/data/map.db") == "/data/map.db"
    assert database_path_of("file:///data/map.db") == "/data/map.db"
    with pytest.raises(ConfigError, match="every node can read"):
        database_path_of("s3://bucket/map.db")


def test_unreachable_and_malformed_addresses():
    with pytest.raises(ConfigError, match="not a Ray address"):
        check_reachable("head-without-port")
    with pytest.raises(BackendError, match="cannot connect"):
        check_reachable(f"127.0.0.1:{free_port()}", timeout_s=2.0)


def test_an_address_that_is_not_a_ray_head_fails_fast():
    """Something else listening there (a web server, a silent port): a clear error, no hang."""
    import socket
    import threading

    def serve(listener: socket.socket, reply: bytes) -> None:
        connection, _ = listener.accept()
        with connection:
            connection.recv(64)
            if reply:
                connection.sendall(reply)
            threading.Event().wait(3)

    for reply, message in (
        (b"HTTP/1.0 505 Invalid\r\n\r\n", "not as a Ray cluster"),
        (b"", "does not answer"),
    ):
        with socket.socket() as listener:
            listener.bind(("127.0.0.1", 0))
            listener.listen()
            thread = threading.Thread(target=serve, args=(listener, reply), daemon=True)
            thread.start()
            port = listener.getsockname()[1]
            with pytest.raises(BackendError, match=message):
                check_reachable(f"127.0.0.1:{port}", timeout_s=1.0)


def test_percentiles_and_memory():
    empty = percentile_summary([])
    assert empty["count"] == 0 and empty["p50"] is None and empty["p95"] is None
    stats = percentile_summary([*range(1, 101), float("nan")])  # NaN (no timing) is left out
    assert stats["count"] == 100 and stats["max"] == 100 and stats["mean"] == 50.5
    assert 49 <= stats["p50"] <= 51 and 94 <= stats["p95"] <= 96
    memory = memory_of_process()
    assert memory["rss"] >= memory["uss"] > 0
    assert os.getpid() in [pid for pid, _ in processes_in_group(os.getpgid(0))]
