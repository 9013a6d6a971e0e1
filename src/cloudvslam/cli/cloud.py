"""The cloud side and the camera: the master robots send frames to, a camera process."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cloudvslam.cli.common import (
    console,
    error_console,
    localization_config,
    sigterm_as_interrupt,
)
from cloudvslam.errors import ConfigError
from cloudvslam.flags import (
    FramesOption,
    IntrinsicsOption,
    LocalizationFlags,
    localization_options,
    parse_intrinsics,
    parse_selection,
)


@localization_options
def serve(
    db: Annotated[Path, typer.Option("--db", help="Landmark database.")],
    localization: LocalizationFlags,
    listen: Annotated[
        str, typer.Option(help="HOST:PORT to listen on (0.0.0.0 opens it to the network).")
    ] = "127.0.0.1:7447",
    token_file: Annotated[
        Path | None,
        typer.Option(
            help="File holding the shared secret robots must give (else CLOUDVSLAM_TOKEN)."
        ),
    ] = None,
    tls_cert: Annotated[
        Path | None, typer.Option(help="TLS: this master's certificate (PEM).")
    ] = None,
    tls_key: Annotated[Path | None, typer.Option(help="TLS: its private key (PEM).")] = None,
    tls_client_ca: Annotated[
        Path | None,
        typer.Option(help="Mutual TLS: robots must show a certificate of this CA (PEM)."),
    ] = None,
    insecure: Annotated[
        bool,
        typer.Option(help="Listen beyond loopback without a token (a closed lab network only)."),
    ] = False,
) -> None:
    """The master in the cloud: robots send frames (`localize --backend remote`), get poses."""
    from cloudvslam.remote.client import DEFAULT_PORT
    from cloudvslam.remote.protocol import parse_address
    from cloudvslam.remote.security import check_exposure, read_token, server_tls
    from cloudvslam.remote.server import serve as serve_robots

    settings = localization_config(localization.config, localization.overrides())
    if settings.backend.name == "remote":
        raise ConfigError("serve runs the search itself: --backend inline, process, ray or ros")
    host, port = parse_address(listen, DEFAULT_PORT)
    token = read_token(token_file)
    check_exposure(host, token, insecure)
    tls = server_tls(tls_cert, tls_key, tls_client_ca)
    context = None if tls is None else tls.context()
    link = ("TLS" if tls else "plain TCP") + (", token" if token else ", no token")

    def ready(where: tuple[str, int]) -> None:
        error_console.print(
            f"ready: serving robots on {where[0]}:{where[1]} ({link}) with the "
            f"{settings.backend.name} backend ({settings.backend.workers} workers); Ctrl-C stops"
        )

    with sigterm_as_interrupt():
        try:
            sessions = serve_robots(db, settings, host, port, ready, token, context)
        except KeyboardInterrupt:
            sessions = []
    for session in sessions:
        console.print(f"robot {session.robot}: {session.stats}")


def camera(
    dataset: Annotated[Path, typer.Argument(help="Dataset to play.")],
    socket_path: Annotated[
        Path, typer.Option("--socket", help="Unix socket the robot connects to.")
    ],
    frames: FramesOption = None,
    rate: Annotated[float, typer.Option(help="Speed factor of the recorded times.")] = 1.0,
    jpeg: Annotated[
        bool, typer.Option(help="Deliver the colour files' JPEG bytes too, as a JPEG camera.")
    ] = False,
    wait: Annotated[float, typer.Option(help="Seconds to wait for the robot.")] = 60.0,
    intrinsics: IntrinsicsOption = None,
) -> None:
    """A camera in a process of its own: plays a dataset at its rate into shared memory for
    `localize --camera SOCKET` (so that a robot's CPU budget does not pay for decoding)."""
    from cloudvslam.camera import play_camera
    from cloudvslam.datasets import open_dataset

    if rate <= 0:
        raise ConfigError(f"--rate must be positive, got {rate}")
    selection = parse_selection(frames)
    source = open_dataset(dataset, parse_intrinsics(intrinsics))
    indices = list(selection.indices(len(source)))
    released = play_camera(source, indices, rate, socket_path, jpeg, wait)
    error_console.print(f"camera: released {released} of {len(indices)} frames")
