#!/usr/bin/env python3
"""The screenshot of docs/viewer.md: a run watched live in the web viewer, photographed by
headless Chromium (Debian's ``chromium``).

    python scripts/viewer_screenshot.py --dataset ../shared/datasets/7scenes_redkitchen \
        --map-frames 0:500 --query-frames 500:560:2 --work /tmp/shot --out docs/viewer.png
    python scripts/viewer_screenshot.py --out room.png   # a small synthetic room instead

Maps the dataset's ``--map-frames`` (kept in ``--work``; without ``--dataset``, a small
synthesized room's first lap), localizes ``--query-frames`` with ``--viz live``'s session,
and photographs the served viewer once the frames are logged. Prints the PNG's path and size.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import socket
import struct
import subprocess
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

from PIL import Image

from cloudvslam.assembly import load_map, make_localizer, started_backend
from cloudvslam.building import build_database
from cloudvslam.config import LocalizationConfig
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.playback import run_sequence
from cloudvslam.synth import SynthSettings, synthesize
from cloudvslam.viz.live import free_port
from cloudvslam.viz.session import start_viz

ROOM = SynthSettings(
    scene="room",
    width=320,
    height=240,
    fx=262.5,
    fy=262.5,
    cx=159.5,
    cy=119.5,
    fps=10.0,
    lap_seconds=12.0,
)
LAP = int(ROOM.fps * ROOM.lap_seconds)
WINDOW = (1400, 860)


def make_inputs(work: Path) -> tuple[Path, Path]:
    """The synthetic room and its map of the first lap, in ``work``."""
    scene, database = work / "scene", work / "map.db"
    if not scene.exists():
        synthesize(scene, ROOM, workers=1)
    if not database.exists():
        build_database(open_dataset(scene), database, selection=FrameSelection(0, LAP))
    return scene, database


def make_map(dataset: Path, frames: FrameSelection, work: Path) -> Path:
    """The map of ``dataset``'s ``frames`` (default settings), in ``work``."""
    database = work / "map.db"
    if not database.exists():
        build_database(open_dataset(dataset), database, selection=frames)
    return database


def localize_live(
    scene: Path, database: Path, frames: FrameSelection, config: LocalizationConfig, work: Path
):
    """The frames localized with the live viewer on; the session (still serving)."""
    session = start_viz("live", work / "run", scene, database, frames, config.search.plane)
    loaded = load_map(database)
    with started_backend(config, database, loaded) as backend:
        localizer = make_localizer(loaded, config, backend)
        localizer.search.trace = session.logger.search_recorder
        run_sequence(
            open_dataset(scene),
            localizer,
            frames,
            progress=session.logger.progress,
            with_depth=localizer.needs_depth,
        )
    session.close()
    return session


def photograph(url: str, out: Path, wait_s: float) -> None:
    """Headless Chromium (software WebGL, a fixed window) opens ``url``; after ``wait_s`` of
    real time (the viewer's WebAssembly must load, which virtual time does not wait for), the
    page is captured through the DevTools protocol."""
    port = free_port("127.0.0.1")
    browser = subprocess.Popen(
        [
            "chromium",
            "--headless=new",
            "--no-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--hide-scrollbars",
            f"--window-size={WINDOW[0]},{WINDOW[1]}",
            f"--remote-debugging-port={port}",
            url,
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        page = _page_socket(port)
        time.sleep(wait_s)
        answer = page.call("Page.captureScreenshot", {"format": "png"})
        save_small_png(base64.b64decode(answer["data"]), out)
    finally:
        browser.terminate()
        browser.wait(timeout=30)


def save_small_png(png: bytes, out: Path, colours: int = 128) -> None:
    """The screenshot with a palette of ``colours`` (a few times smaller; the viewer's flat
    colours survive it)."""
    image = Image.open(io.BytesIO(png)).convert("RGB")
    image.quantize(colours, method=Image.Quantize.MEDIANCUT).save(out, optimize=True)


def _page_socket(port: int, timeout_s: float = 60.0) -> DevTools:
    """The DevTools connection of the browser's first page, once it is up."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as reply:
                pages = [item for item in json.load(reply) if item.get("type") == "page"]
            if pages:
                return DevTools(pages[0]["webSocketDebuggerUrl"])
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"chromium's DevTools did not answer on port {port}")
        time.sleep(0.5)


class DevTools:
    """A minimal WebSocket client (RFC 6455, text frames) for Chromium's DevTools protocol."""

    def __init__(self, address: str) -> None:
        parsed = urllib.parse.urlparse(address)
        self.socket = socket.create_connection((parsed.hostname, parsed.port), timeout=60)
        key = base64.b64encode(os.urandom(16)).decode()
        request = (
            f"GET {parsed.path} HTTP/1.1\r\nHost: {parsed.hostname}:{parsed.port}\r\n"
            f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            "Sec-WebSocket-Version: 13\r\n\r\n"
        )
        self.socket.sendall(request.encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.socket.recv(1)
        if b" 101 " not in head.split(b"\r\n")[0]:
            raise RuntimeError(f"DevTools refused the WebSocket: {head[:80]!r}")
        self.next_id = 0

    def call(self, method: str, params: dict) -> dict:
        self.next_id += 1
        self._send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self._receive())
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]

    def _send(self, text: str) -> None:
        payload, mask = text.encode(), os.urandom(4)
        length = len(payload)
        if length < 126:
            header = struct.pack("!BB", 0x81, 0x80 | length)
        elif length < 65536:
            header = struct.pack("!BBH", 0x81, 0x80 | 126, length)
        else:
            header = struct.pack("!BBQ", 0x81, 0x80 | 127, length)
        masked = bytes(byte ^ mask[index % 4] for index, byte in enumerate(payload))
        self.socket.sendall(header + mask + masked)

    def _receive(self) -> str:
        parts = []
        while True:
            first, second = self._exactly(2)
            length = second & 0x7F
            if length == 126:
                (length,) = struct.unpack("!H", self._exactly(2))
            elif length == 127:
                (length,) = struct.unpack("!Q", self._exactly(8))
            parts.append(self._exactly(length))
            if first & 0x80:  # the final fragment
                return b"".join(parts).decode()

    def _exactly(self, count: int) -> bytes:
        data = b""
        while len(data) < count:
            chunk = self.socket.recv(count - len(data))
            if not chunk:
                raise RuntimeError("DevTools closed the connection")
            data += chunk
        return data


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/viewer.png"))
    parser.add_argument("--work", type=Path, default=None, help="keep the map (and scene) here")
    parser.add_argument("--wait-s", type=float, default=60.0, help="page time before the shot")
    parser.add_argument("--dataset", type=Path, default=None, help="a dataset (default: a room)")
    parser.add_argument("--map-frames", type=FrameSelection.parse, default=None)
    parser.add_argument("--query-frames", type=FrameSelection.parse, default=None)
    arguments = parser.parse_args()
    work = arguments.work or Path(tempfile.mkdtemp(prefix="viewer_screenshot_"))
    work.mkdir(parents=True, exist_ok=True)
    if arguments.dataset is None:
        scene, database = make_inputs(work)
        queries = arguments.query_frames or FrameSelection(LAP, LAP + 60, 2)
        config = LocalizationConfig.model_validate({"search": {"radius_m": 0.3}})
    else:
        if arguments.map_frames is None or arguments.query_frames is None:
            parser.error("--dataset needs --map-frames and --query-frames")
        scene = arguments.dataset
        database = make_map(scene, arguments.map_frames, work)
        queries, config = arguments.query_frames, LocalizationConfig()
    session = localize_live(scene, database, queries, config, work)
    assert session.url is not None  # live mode serves
    time.sleep(1.0)
    photograph(session.url, arguments.out.resolve(), arguments.wait_s)
    print(f"{arguments.out} ({arguments.out.stat().st_size / 1e3:.0f} kB) of {session.url}")


if __name__ == "__main__":
    main()
