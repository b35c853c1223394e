"""``afp annotate SOURCE``: start the local annotation page for a frame folder, video or LeRobot dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from afp.cli.errors import AfpTyper
from afp.cli.options import out_option
from afp.errors import UserError

app = AfpTyper(
    help="Annotate continuous task-relevance masks in a local browser page (paper Appendix B).",
    no_args_is_help=True,
    epilog="Examples:\n\n  afp annotate frames/ --out labels/\n\n  afp annotate demo.mp4 --port 8800\n\n"
    "  afp annotate path/to/lerobot_dataset   (choose episode and camera in the page)",
)


Opt = typer.Option


@app.callback(invoke_without_command=True)
def annotate(
    source: Annotated[Path, typer.Argument(help="A folder of frames, a video file, or a LeRobot dataset root.")],
    out: Annotated[Optional[Path], out_option("Output folder (default: <SOURCE's parent>/afp_annotations).")] = None,
    port: Annotated[int, Opt(help="Port to listen on (0 picks a free one).")] = 8765,
    host: Annotated[str, Opt(help="Address to bind. Anything but 127.0.0.1 exposes your data to the network.")] = (
        "127.0.0.1"),
    segmenter: Annotated[str, Opt(help="Key-frame backend: random-walker (no weights), grabcut, sam2.")] = (
        "random-walker"),
    propagator: Annotated[str, Opt(help="Propagation backend: flow (no weights), flow-farneback, sam2-video, "
                                        "matanyone.")] = "flow",
    sam2_checkpoint: Annotated[Optional[Path], Opt(help="Local SAM 2 folder (transformers save_pretrained) for "
                                                        "sam2 / sam2-video.")] = None,
    matanyone_checkpoint: Annotated[Optional[Path], Opt(help="Local MatAnyone checkpoint (MatAnyone installed by "
                                                             "you).")] = None,
    scenario: Annotated[Optional[str], Opt(help="Scenario folder name in the output (default: SOURCE's parent "
                                                "name).")] = None,
    episode: Annotated[Optional[str], Opt(help="Episode folder name in the output (default: SOURCE's name).")] = None,
    mask_store: Annotated[Optional[Path], Opt(help="Also allow saving into this afp mask store (LeRobot sources "
                                                   "default to <dataset>/afp_masks).")] = None,
    camera: Annotated[str, Opt(help="Camera short name used in the mask store for frame folders and videos.")] = "main",
    episode_index: Annotated[int, Opt(help="Episode index used in the mask store for frame folders and "
                                           "videos.")] = 0,
) -> None:
    """Start the server and print its URL; Ctrl+C stops it (work is autosaved as you go)."""
    from afp.annotate.launch import LaunchOptions, create_app
    from afp.annotate.server import make_server, url_of

    if not 0 <= port <= 65535:
        raise UserError(f"--port must be in 0..65535, got {port}")
    prop_ckpt = matanyone_checkpoint if propagator == "matanyone" else sam2_checkpoint
    opts = LaunchOptions(source=source, out=out, segmenter=segmenter, propagator=propagator,
                         sam2_checkpoint=str(sam2_checkpoint) if sam2_checkpoint else None,
                         propagator_checkpoint=str(prop_ckpt) if prop_ckpt else None, scenario=scenario,
                         episode=episode, mask_store=mask_store, camera=camera, episode_index=episode_index)
    web = create_app(opts)
    try:
        server = make_server(web, host=host, port=port)
    except OSError as e:
        import errno

        fix = "another --port, or --port 0 for a free one" if e.errno == errno.EADDRINUSE else "check --host"
        raise UserError(f"cannot listen on {host}:{port}: {e.strerror or e} ({fix})") from e
    if host not in ("127.0.0.1", "localhost", "::1"):
        typer.echo(f"warning: listening on {host}: anyone who can reach this machine can read these frames and masks",
                   err=True)
    if web.error:
        typer.echo(f"note: the source cannot be annotated as it is: {web.error}", err=True)
    typer.echo(f"afp annotate: {url_of(server)}  (output: {web.out_dir})")
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        typer.echo("stopped; work so far is autosaved")
    finally:
        server.server_close()


def register(root: typer.Typer) -> None:
    """Mount as the single command ``afp annotate SOURCE ...`` (what ``afp.cli.main`` calls)."""
    root.command("annotate", help=app.info.help, epilog=app.info.epilog, no_args_is_help=True,
                 context_settings={"help_option_names": ["-h", "--help"]})(annotate)
