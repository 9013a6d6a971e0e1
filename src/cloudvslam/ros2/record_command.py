"""``cloudvslam ros2 record``: topics into a ROS 2 bag (ROS 1 has ``rosbag record``), on the
shared command frame of ``cloudvslam.ros.common.commands``. No ``from __future__ import
annotations``: typer reads the annotations where the command is defined."""

import time
from pathlib import Path
from typing import Annotated, Any

import typer

from cloudvslam.ros.common.commands import EXTRA_ARGUMENTS, say, shuts_down


def register_record(app: typer.Typer, front: Any) -> None:
    """``record`` (ROS 2 only: ROS 1 has ``rosbag record``)."""

    @app.command(context_settings=EXTRA_ARGUMENTS)
    @shuts_down(front)
    def record(
        context: typer.Context,
        out: Annotated[Path, typer.Option("--out", "-o", help="The bag folder to write (new).")],
        topics: Annotated[
            list[str] | None,
            typer.Option("--topic", "-t", help="A topic to record (repeat); default: a run's."),
        ] = None,
        storage: Annotated[str, typer.Option(help="mcap or sqlite3.")] = "mcap",
        duration: Annotated[
            float | None, typer.Option(help="Stop after this many seconds (default: Ctrl-C).")
        ] = None,
    ) -> None:
        """Record topics into a ROS 2 bag (what `ros2 bag record` does, without ros2cli)."""
        from cloudvslam.outputs import check_absent

        check_absent(out)  # before rclpy and the node
        from cloudvslam.ros2.recorder import DEFAULT_TOPICS, Recorder  # imports rclpy

        front.start_settings("cloudvslam_recorder", context.args, anonymous=True)
        recorder = Recorder(front.node, out, list(topics or DEFAULT_TOPICS), storage)
        say(f"recording into {out} until " + (f"{duration:g} s" if duration else "Ctrl-C"))
        started = time.monotonic()
        try:
            while front.running() and (duration is None or time.monotonic() - started < duration):
                for topic in recorder.subscribe_found():
                    say(f"recording {topic}")
                time.sleep(0.1)
        except KeyboardInterrupt:
            pass
        recorder.close()
        counts = ", ".join(f"{topic} {count}" for topic, count in sorted(recorder.counts.items()))
        say(f"wrote {out}: {counts or 'no message'}")
        front.shutdown("done")
