"""Propagation: carry each layer's key-frame alphas through the whole episode.

Backends share :class:`Propagator`. The default, ``flow``, needs no weights: dense optical flow (OpenCV
DIS, or Farneback) warps the alpha one frame at a time and moves the point prompts with it; the
segmenter then re-segments each frame from the warped prompts, using the warped alpha as a prior (its
core and its far outside become seeds, the band around the edge is left for the image to decide), so
errors do not accumulate the way pure warping drifts. A colour model of the key frame's object keeps
prior seeds off an occluder that moved in front. Between two key frames the frame is predicted from
both sides and the two are blended by temporal distance, so a correction on frame k changes only the
frames between its neighbouring key frames ("propagation is redone between key frames").

``sam2-video`` runs ``transformers.Sam2VideoModel`` from a local checkpoint, conditioning on every
key-frame mask. ``matanyone`` is a hook for users who installed MatAnyone themselves (non-commercial
licence: never an afp dependency); its code is not copied here, only its public ``InferenceCore`` called.
Third parties can add more with :func:`register_propagator`.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Protocol, Sequence

import numpy as np

from afp.annotate.segment import Point, Segmenter, SegmenterError, _local_checkpoint, load_local_model
from afp.errors import UserError

FrameReader = Callable[[int], np.ndarray]
Progress = Callable[[int, int, str], None]


class PropagationError(UserError, RuntimeError):
    """Propagation cannot run (no key frame, missing backend or checkpoint)."""


@dataclass(frozen=True)
class KeyFrame:
    """One layer's annotation on one frame: the alpha the annotator accepted and the points behind it."""

    alpha: np.ndarray  # [H, W] float32 in [0, 1]
    points: tuple[Point, ...] = ()

    def digest(self) -> str:
        h = hashlib.sha1(np.ascontiguousarray(self.alpha, np.float32).tobytes())
        h.update(repr(tuple((round(x, 2), round(y, 2), int(l)) for x, y, l in self.points)).encode())
        return h.hexdigest()


class Propagator(Protocol):
    name: str

    def propagate(self, read_frame: FrameReader, n_frames: int, keys: Mapping[int, KeyFrame],
                  progress: Progress | None = None) -> np.ndarray:
        """Alpha for every frame, ``[n_frames, H, W]`` float32; key frames keep their own alpha."""
        ...


def _gray(rgb: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


@dataclass
class ColourModel:
    """Normalised RGB histograms (16 bins per channel) of the object and of the rest of a key frame."""

    fg: np.ndarray
    bg: np.ndarray

    @classmethod
    def fit(cls, image: np.ndarray, alpha: np.ndarray) -> "ColourModel":
        idx = _bins(image)
        w = alpha.reshape(-1).astype(np.float64)
        # One pseudo-pixel per bin (Laplace smoothing): a colour seen only in a few anti-aliased edge
        # pixels of the object must not look like "surely object" where the background has it elsewhere.
        fg = np.bincount(idx, weights=w, minlength=4096) + 1.0
        bg = np.bincount(idx, weights=1.0 - w, minlength=4096) + 1.0
        return cls(fg / fg.sum(), bg / bg.sum())

    def object_probability(self, image: np.ndarray) -> np.ndarray:
        """Per pixel P(object | colour); colours seen in neither histogram get ~0.5."""
        idx = _bins(image)
        pf, pb = self.fg[idx], self.bg[idx]
        return (pf / (pf + pb)).reshape(image.shape[:2]).astype(np.float32)


def _centroid(alpha: np.ndarray) -> np.ndarray | None:
    m = alpha > 0.5
    if not m.any():
        return None
    ys, xs = np.nonzero(m)
    return np.array([xs.mean(), ys.mean()])


def _translate(alpha: np.ndarray, shift: np.ndarray) -> np.ndarray:
    import cv2

    h, w = alpha.shape
    mat = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    return cv2.warpAffine(alpha.astype(np.float32), mat, (w, h), flags=cv2.INTER_LINEAR, borderValue=0.0)


def _bins(image: np.ndarray) -> np.ndarray:
    q = (image.reshape(-1, 3) >> 4).astype(np.int64)
    return (q[:, 0] << 8) | (q[:, 1] << 4) | q[:, 2]


@dataclass
class FlowPropagator:
    """Optical-flow warping plus re-segmentation from the warped prompts (no weights needed)."""

    segmenter: Segmenter
    method: str = "dis"  # or "farneback"
    colour_gate: float = 0.35
    colour_sure: float = 0.9
    reach: float = 0.15
    whole: float = 0.8  # a mask with less than this fraction of its usual area counts as occluded
    name: str = "flow"
    _flow: object = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.method not in ("dis", "farneback"):
            raise PropagationError(f"unknown flow method {self.method!r}; choose 'dis' or 'farneback'")

    def flow(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Dense flow from gray frame ``a`` to ``b``: ``a[y, x]`` moves to ``(x, y) + flow[y, x]`` in ``b``."""
        import cv2

        if self.method == "farneback":
            return cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 3, 15, 3, 5, 1.2, 0)
        if self._flow is None:
            self._flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        return self._flow.calc(a, b, None)

    @staticmethod
    def warp(alpha: np.ndarray, flow_back: np.ndarray) -> np.ndarray:
        """Pull ``alpha`` (on frame t) onto frame t+1 with the flow from t+1 back to t."""
        import cv2

        h, w = alpha.shape
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        return cv2.remap(alpha.astype(np.float32), gx + flow_back[..., 0], gy + flow_back[..., 1],
                         interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)

    @staticmethod
    def move_points(points: Sequence[Point], flow_fwd: np.ndarray) -> list[Point]:
        h, w = flow_fwd.shape[:2]
        out = []
        for x, y, lab in points:
            xi, yi = int(np.clip(x, 0, w - 1)), int(np.clip(y, 0, h - 1))
            nx, ny = x + float(flow_fwd[yi, xi, 0]), y + float(flow_fwd[yi, xi, 1])
            if 0 <= nx < w and 0 <= ny < h:
                out.append((nx, ny, int(lab)))
        return out

    def step(self, img_next: np.ndarray, gray_t: np.ndarray, gray_next: np.ndarray, alpha: np.ndarray,
             points: Sequence[Point], colours: ColourModel,
             search: np.ndarray | None = None) -> tuple[np.ndarray, list[Point]]:
        """One frame forward (or backward: the caller passes frames in that order).

        ``search``: extra area where object-coloured pixels become object seeds (where the object is
        expected to re-appear after an occlusion).
        """
        from scipy import ndimage

        warped = self.warp(alpha, self.flow(gray_next, gray_t))
        moved = self.move_points(points, self.flow(gray_t, gray_next))
        p_obj = colours.object_probability(img_next)
        gated = warped * (p_obj > self.colour_gate)
        # Object-coloured pixels close to where the object was are object seeds: this is how a part that
        # re-emerges from behind an occluder (no warped alpha there) is picked up again.
        seeds = None
        near = np.zeros(alpha.shape, bool)
        if (warped > 0.5).any():
            reach = max(4.0, self.reach * min(alpha.shape))
            near = ndimage.distance_transform_edt(warped <= 0.5) < reach
        if search is not None:
            near |= search
        if near.any():
            sure = ndimage.binary_opening(near & (p_obj > self.colour_sure), iterations=1)
            if sure.any():
                seeds = sure.astype(np.uint8)
        kept: list[Point] = []
        for x, y, lab in moved:
            xi, yi = int(x), int(y)
            if lab == 1 and (gated[yi, xi] < 0.5):
                continue  # the point's object is no longer under it (occluded, or left the frame)
            kept.append((x, y, lab))
        if not (gated > 0.5).any() and not any(l == 1 for *_, l in kept) and seeds is None:
            return np.zeros_like(alpha, dtype=np.float32), kept
        try:
            seg = self.segmenter.segment(img_next, kept, prior=gated, seeds=seeds)
        except SegmenterError:
            seg = gated
        return np.clip(seg, 0.0, 1.0).astype(np.float32), kept

    def run_chain(self, read_frame: FrameReader, start: int, stop: int, key: KeyFrame,
                  tick: Callable[[], None] | None = None) -> dict[int, np.ndarray]:
        """Alphas for frames strictly between ``start`` and ``stop`` (exclusive), walking from ``start``.

        Occlusion memory: while the mask is whole, its centroid velocity is tracked; once it shrinks
        (hidden behind something) the last whole mask is moved on at that velocity, and object-coloured
        pixels around that prediction seed the object again when it re-appears.
        """
        from scipy import ndimage

        out: dict[int, np.ndarray] = {}
        step = 1 if stop > start else -1
        img = read_frame(start)
        colours = ColourModel.fit(img, key.alpha)
        gray = _gray(img)
        alpha, points = key.alpha.astype(np.float32), list(key.points)
        ref_area = float((alpha > 0.5).sum())
        good, good_t, vel = alpha, start, np.zeros(2)
        prev_c = _centroid(alpha)
        for t in range(start + step, stop, step):
            nxt = read_frame(t)
            g2 = _gray(nxt)
            search = None
            if ref_area > 0 and (alpha > 0.5).sum() < self.whole * ref_area:
                shift = vel * abs(t - good_t)
                ghost = _translate(good, shift) > 0.5
                if ghost.any():
                    grow = max(2, int(self.reach * min(alpha.shape) / 2))
                    search = ndimage.binary_dilation(ghost, iterations=grow)
            alpha, points = self.step(nxt, gray, g2, alpha, points, colours, search)
            area = float((alpha > 0.5).sum())
            c = _centroid(alpha)
            if ref_area > 0 and area >= self.whole * ref_area and c is not None:
                if prev_c is not None and abs(t - good_t) == 1:
                    vel = 0.5 * vel + 0.5 * (c - prev_c)
                good, good_t = alpha, t
                ref_area = 0.9 * ref_area + 0.1 * area  # the object's apparent size may drift slowly
            prev_c = c
            out[t] = alpha
            gray = g2
            if tick:
                tick()
        return out

    def propagate(self, read_frame: FrameReader, n_frames: int, keys: Mapping[int, KeyFrame],
                  progress: Progress | None = None, cache: dict | None = None) -> np.ndarray:
        if not keys:
            raise PropagationError("no key frame: add points on at least one frame before propagating")
        order = sorted(int(k) for k in keys)
        if order[0] < 0 or order[-1] >= n_frames:
            raise PropagationError(f"key frames {order} outside the episode (0..{n_frames - 1})")
        first = read_frame(order[0])
        out = np.zeros((n_frames, *first.shape[:2]), np.float32)
        chains: list[tuple[int, int]] = []  # (start key, stop): frames strictly between get predictions
        chains.append((order[0], -1))
        for a, b in zip(order, order[1:]):
            chains += [(a, b), (b, a)]
        chains.append((order[-1], n_frames))
        total = sum(abs(s - e) - 1 for s, e in chains)
        done = [0]

        def tick() -> None:
            done[0] += 1
            if progress:
                progress(done[0], total, "propagating")

        results: dict[tuple[int, int], dict[int, np.ndarray]] = {}
        for s, e in chains:
            ck = ("chain", s, e, keys[s].digest())
            if cache is not None and ck in cache:
                results[(s, e)] = cache[ck]
                done[0] += abs(s - e) - 1
                if progress:
                    progress(done[0], total, "propagating (cached)")
                continue
            results[(s, e)] = self.run_chain(read_frame, s, e, keys[s], tick)
            if cache is not None:
                cache[ck] = results[(s, e)]
        for k in order:
            out[k] = keys[k].alpha
        for t, a in results[(order[0], -1)].items():
            out[t] = a
        for t, a in results[(order[-1], n_frames)].items():
            out[t] = a
        for a, b in zip(order, order[1:]):
            fwd, bwd = results[(a, b)], results[(b, a)]
            for t in range(a + 1, b):
                w = (b - t) / (b - a)  # weight of the earlier key frame's prediction
                out[t] = w * fwd[t] + (1 - w) * bwd[t]
        if progress:
            progress(total, total, "done")
        return out


class Sam2VideoPropagator:
    """SAM 2 video (``transformers.Sam2VideoModel``) from a local folder, conditioned on every key-frame mask."""

    name = "sam2-video"

    def __init__(self, checkpoint: str | os.PathLike[str] | None, *, device: str | None = None) -> None:
        try:
            path = _local_checkpoint(checkpoint, "sam2-video")
        except SegmenterError as e:
            raise PropagationError(str(e)) from e
        self.model, self.processor, self.device = load_local_model(
            path, "Sam2VideoModel", "Sam2VideoProcessor", device, PropagationError, "SAM 2 video")
        self.checkpoint = str(path)

    def propagate(self, read_frame: FrameReader, n_frames: int, keys: Mapping[int, KeyFrame],
                  progress: Progress | None = None, cache: dict | None = None) -> np.ndarray:
        import torch

        if not keys:
            raise PropagationError("no key frame: add points on at least one frame before propagating")
        frames = [read_frame(i) for i in range(n_frames)]
        h, w = frames[0].shape[:2]
        session = self.processor.init_video_session(video=frames, inference_device=self.device)
        out = np.zeros((n_frames, h, w), np.float32)
        start = min(keys)
        done = 0
        with torch.no_grad():
            for k in sorted(keys):  # each key frame's mask conditions the memory (run once, as HF documents)
                self.processor.add_inputs_to_inference_session(
                    inference_session=session, frame_idx=int(k), obj_ids=1,
                    input_masks=(keys[k].alpha > 0.5).astype(np.float32))
                self.model(inference_session=session, frame_idx=int(k))
            for reverse in (False, True):
                if reverse and start == 0:
                    break
                for o in self.model.propagate_in_video_iterator(session, start_frame_idx=start, reverse=reverse):
                    m = self.processor.post_process_masks([o.pred_masks], original_sizes=[[h, w]], binarize=False)[0]
                    out[o.frame_idx] = torch.sigmoid(m.float()).reshape(-1, h, w)[0].cpu().numpy()
                    done += 1
                    if progress:
                        progress(min(done, n_frames), n_frames, "propagating (sam2-video)")
        for k, kf in keys.items():
            out[k] = kf.alpha
        return np.clip(out, 0.0, 1.0)


class MatAnyonePropagator:
    """Hook for MatAnyone, installed by the user (``pip install`` from its repository; non-commercial).

    Calls only its public ``InferenceCore(checkpoint).process_video(...)``: frames from the first key frame
    on are written to a temporary folder with that key frame's mask, and the alpha video it returns is
    read back. Frames before the first key frame are run in reverse order the same way.
    """

    name = "matanyone"

    def __init__(self, checkpoint: str | None) -> None:
        from afp.extras import module_available

        if not module_available("matanyone"):
            raise PropagationError(
                "the matanyone backend needs MatAnyone installed by you (it is not an afp dependency: its licence "
                "is non-commercial); install it from its repository, then pass --matanyone-checkpoint PATH")
        if not checkpoint:
            raise PropagationError("the matanyone backend needs --matanyone-checkpoint PATH "
                                   "(a local model file or folder)")
        from matanyone import InferenceCore  # type: ignore[import-not-found]

        self.core = InferenceCore(str(checkpoint))
        self.checkpoint = str(checkpoint)

    def _run(self, frames: list[np.ndarray], mask: np.ndarray) -> np.ndarray:
        import cv2
        from PIL import Image

        with tempfile.TemporaryDirectory(prefix="afp-matanyone-") as tmp:
            fdir = Path(tmp) / "frames"
            fdir.mkdir()
            for i, f in enumerate(frames):
                Image.fromarray(f).save(fdir / f"{i:05d}.png")
            mpath = Path(tmp) / "mask.png"
            Image.fromarray(((mask > 0.5) * 255).astype(np.uint8)).save(mpath)
            _, alpha_path = self.core.process_video(input_path=str(fdir), mask_path=str(mpath),
                                                    output_path=str(Path(tmp) / "out"))
            cap = cv2.VideoCapture(str(alpha_path))
            out = []
            while True:
                ok, fr = cap.read()
                if not ok:
                    break
                out.append(fr[..., 0].astype(np.float32) / 255.0)
            cap.release()
        if len(out) != len(frames):
            raise PropagationError(f"MatAnyone returned {len(out)} alpha frames for {len(frames)} input frames")
        return np.stack(out)

    def propagate(self, read_frame: FrameReader, n_frames: int, keys: Mapping[int, KeyFrame],
                  progress: Progress | None = None, cache: dict | None = None) -> np.ndarray:
        if not keys:
            raise PropagationError("no key frame: add points on at least one frame before propagating")
        k0 = min(keys)
        frames = [read_frame(i) for i in range(n_frames)]
        out = np.zeros((n_frames, *frames[0].shape[:2]), np.float32)
        out[k0:] = self._run(frames[k0:], keys[k0].alpha)
        if k0 > 0:
            out[: k0 + 1] = self._run(frames[k0::-1], keys[k0].alpha)[::-1]
        for k, kf in keys.items():
            out[k] = kf.alpha
        if progress:
            progress(n_frames, n_frames, "done")
        return np.clip(out, 0.0, 1.0)


PropagatorFactory = Callable[..., Propagator]
_REGISTRY: dict[str, PropagatorFactory] = {}


def register_propagator(name: str, factory: PropagatorFactory) -> None:
    """Add a propagation backend: ``factory(segmenter=..., checkpoint=...) -> Propagator``."""
    _REGISTRY[name] = factory


register_propagator("flow", lambda segmenter, checkpoint=None, **_: FlowPropagator(segmenter))
register_propagator("flow-farneback", lambda segmenter, checkpoint=None, **_: FlowPropagator(
    segmenter, method="farneback", name="flow-farneback"))
register_propagator("sam2-video", lambda segmenter, checkpoint=None, **_: Sam2VideoPropagator(checkpoint))
register_propagator("matanyone", lambda segmenter, checkpoint=None, **_: MatAnyonePropagator(checkpoint))


def propagator_names() -> list[str]:
    return list(_REGISTRY)


def make_propagator(name: str, segmenter: Segmenter, *, checkpoint: str | None = None) -> Propagator:
    if name not in _REGISTRY:
        raise PropagationError(f"unknown propagator {name!r}; choose one of {', '.join(_REGISTRY)}")
    return _REGISTRY[name](segmenter=segmenter, checkpoint=checkpoint)
