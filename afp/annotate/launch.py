"""Wire a source, backends and an output folder into an :class:`AnnotateApp` (what the CLI and tests call)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from afp.annotate.export import safe_name
from afp.annotate.propagate import make_propagator
from afp.annotate.segment import make_segmenter
from afp.annotate.server import AnnotateApp
from afp.annotate.session import Session, StoreTarget
from afp.annotate.sources import LeRobotInfo, SourceError, is_lerobot_dataset, open_source
from afp.constants import MASK_STORE_DIRNAME


@dataclass
class LaunchOptions:
    source: Path
    out: Path | None = None
    segmenter: str = "random-walker"
    propagator: str = "flow"
    sam2_checkpoint: str | None = None
    propagator_checkpoint: str | None = None
    scenario: str | None = None
    episode: str | None = None
    mask_store: Path | None = None
    camera: str = "main"
    episode_index: int = 0


def default_out(source: Path) -> Path:
    """``<parent of SOURCE>/afp_annotations``: beside the data, never inside a frame folder."""
    return source.resolve().parent / "afp_annotations"


def check_writable(path: Path, what: str) -> None:
    """Refuse, before any server starts, an output path that could never be written (nothing is created)."""
    import os

    from afp.atomic import UnwritableError

    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise UnwritableError(f"{what} {path}: {p} is a file, not a folder; choose another {what}")
    if not os.access(p, os.W_OK | os.X_OK):
        raise UnwritableError(f"{what} {path}: {p} is not writable; fix its permissions or choose another {what}")


def create_app(opts: LaunchOptions) -> AnnotateApp:
    """Build the backends once, then an app that opens sessions (LeRobot: per chosen episode and camera).

    Backend errors (a SAM 2 checkpoint missing) raise here, before any server starts: the user is told at
    the command line. Source errors (empty folder, mixed sizes) are kept and shown in the page.
    """
    src = Path(opts.source).expanduser()
    if not src.exists():
        raise SourceError(f"{src} does not exist (expected a folder of frames, a video file or a LeRobot dataset)")
    src = src.resolve()
    out = (opts.out or default_out(src)).expanduser().resolve()
    check_writable(out, "--out")
    if opts.mask_store:
        check_writable(Path(opts.mask_store).expanduser(), "--mask-store")
    segmenter = make_segmenter(opts.segmenter, checkpoint=opts.sam2_checkpoint)
    ckpt = opts.propagator_checkpoint or (opts.sam2_checkpoint if opts.propagator == "sam2-video" else None)
    propagator = make_propagator(opts.propagator, segmenter, checkpoint=ckpt)
    lerobot = src.is_dir() and is_lerobot_dataset(src)
    choices: dict = {}
    if lerobot:
        info = LeRobotInfo.read(src)
        choices = {"episodes": info.n_episodes, "cameras": [c.rsplit(".", 1)[-1] for c in info.cameras]}

    def open_session(episode: int | None, camera: str | None) -> Session:
        if lerobot:
            ep = 0 if episode is None else int(episode)
            cam = camera or choices["cameras"][0]
            source = open_source(src, episode=ep, camera=cam)
            store = StoreTarget(Path(opts.mask_store) if opts.mask_store else src / MASK_STORE_DIRNAME, ep, cam)
            scenario = opts.scenario or src.name
            name = opts.episode or f"episode_{ep:06d}_{safe_name(cam, 'camera')}"
        else:
            source = open_source(src)
            store = StoreTarget(Path(opts.mask_store), opts.episode_index, opts.camera) if opts.mask_store else None
            scenario = opts.scenario or (src.parent.name or "scenario")
            name = opts.episode or source.name
        return Session(source, out, scenario=scenario, episode=name, segmenter=segmenter,
                       propagator=propagator, store=store)

    app = AnnotateApp(open_session, source_root=src, out_dir=out, choices=choices)
    app.open(None, None)
    return app
