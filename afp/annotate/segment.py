"""Key-frame segmentation: point prompts (and optionally a prior alpha) -> a continuous alpha map.

Backends share one small interface, :class:`Segmenter`. The default, ``random-walker``, needs no
weights: scikit-image's random walker gives, for every pixel, the probability that a random walk
started there reaches a positive seed before a negative one. That probability is a continuous map that
follows image edges and is soft where the image is ambiguous, which is what AFP's relevance masks want.
``grabcut`` (OpenCV) is a second weight-free option with feathered edges. ``sam2`` runs SAM 2 through
the ``transformers`` classes from a *local* checkpoint folder (nothing is downloaded).

Points are ``(x, y, label)`` in pixel coordinates of the frame, label 1 positive and 0 negative.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np

from afp.errors import UserError

Point = tuple[float, float, int]


class SegmenterError(UserError, RuntimeError):
    """A segmentation backend cannot run (missing package, missing checkpoint, bad prompt)."""


class Segmenter(Protocol):
    name: str

    def segment(self, image: np.ndarray, points: Sequence[Point], prior: np.ndarray | None = None,
                seeds: np.ndarray | None = None) -> np.ndarray:
        """``image`` [H, W, 3] uint8 -> alpha [H, W] float32 in [0, 1].

        ``prior``: an alpha this frame is expected to look like (seeded segmenters use its core and far
        outside as seeds). ``seeds``: extra hard seeds at frame size (0 none, 1 object, 2 background),
        applied after the prior's and before the clicks; backends that cannot use them ignore them.
        """
        ...


def _check(image: np.ndarray, points: Sequence[Point], prior: np.ndarray | None) -> None:
    if image.ndim != 3 or image.shape[2] != 3:
        raise SegmenterError(f"expected an RGB image [H, W, 3], got shape {image.shape}")
    if prior is not None and prior.shape != image.shape[:2]:
        raise SegmenterError(f"prior alpha {prior.shape} does not match the frame {image.shape[:2]}")
    for p in points:
        if len(p) != 3 or int(p[2]) not in (0, 1):
            raise SegmenterError(f"a point must be (x, y, label) with label 0 or 1, got {p!r}")


def _disk(labels: np.ndarray, x: float, y: float, r: int, value: int) -> None:
    h, w = labels.shape
    xi, yi = int(np.clip(np.floor(x), 0, w - 1)), int(np.clip(np.floor(y), 0, h - 1))
    y0, y1, x0, x1 = max(yi - r, 0), min(yi + r + 1, h), max(xi - r, 0), min(xi + r + 1, w)
    yy, xx = np.ogrid[y0:y1, x0:x1]
    labels[y0:y1, x0:x1][(yy - yi) ** 2 + (xx - xi) ** 2 <= r * r] = value


def seed_labels(
    shape: tuple[int, int], points: Sequence[Point], prior: np.ndarray | None = None, *, scale: float = 1.0,
    seed_radius: int | None = None, prior_core: float = 0.9, prior_margin: float | None = None,
    seeds: np.ndarray | None = None, image_lab: np.ndarray | None = None, border_background: bool = True,
) -> np.ndarray:
    """Seed image for seeded segmenters: 0 unknown, 1 object, 2 background, at ``shape`` (already scaled).

    Why each rule: clicks become small disks (one pixel is too weak a seed); a prior alpha (a warped
    mask, or the propagated mask of a frame being corrected) gives object seeds in its eroded core and
    background seeds far outside it, leaving a band around the edge for the image to decide; without any
    prior the frame border is background (``border_background``; without it, and no negative click, a
    single positive click would label everything), except near positive clicks, so an object that enters
    from the border (a robot arm) is kept by clicking on it near the border. On a frame with a prior, a
    negative click also removes the prior's object seeds whose colour (``image_lab``) is close to the
    colour under the click: one click takes back a leak instead of a single pixel. User clicks always win
    over prior-derived seeds.
    """
    from scipy import ndimage

    h, w = shape
    r = seed_radius if seed_radius is not None else max(1, int(round(0.015 * min(h, w))))
    labels = np.zeros((h, w), np.int32)
    pos = [(x * scale, y * scale) for x, y, lab in points if int(lab) == 1]
    neg = [(x * scale, y * scale) for x, y, lab in points if int(lab) == 0]
    if prior is not None:
        fg = prior > 0.5
        if fg.any():
            margin = prior_margin if prior_margin is not None else max(3.0, 0.06 * min(h, w))
            inside = ndimage.distance_transform_edt(fg)
            outside = ndimage.distance_transform_edt(~fg)
            core = (prior > prior_core) & (inside > max(1.5, 0.25 * min(float(inside.max()), margin)))
            if image_lab is not None and neg:
                core &= ~_similar_to_clicks(image_lab, neg, r)
                # What is left of a removed leak is speckle: keep only substantial pieces of the core.
                comp, n = ndimage.label(core)
                if n > 1:
                    areas = np.bincount(comp.ravel())[1:]
                    keep = np.flatnonzero(areas >= 0.2 * areas.max()) + 1
                    core = np.isin(comp, keep)
            labels[core] = 1
            labels[outside > margin] = 2
        else:
            labels[:] = 2 if not pos else 0
    if prior is None and (border_background or not neg):
        border = max(1, r)
        labels[:border, :] = 2
        labels[-border:, :] = 2
        labels[:, :border] = 2
        labels[:, -border:] = 2
        for x, y in pos:  # keep a clicked object that touches the border from being cut by it
            _disk(labels, x, y, 4 * r + 2, 0)
    if seeds is not None:
        if seeds.shape != (h, w):
            raise SegmenterError(f"seed map {seeds.shape} does not match the working size {(h, w)}")
        labels[seeds == 1] = 1
        labels[seeds == 2] = 2
    # Clicks override prior seeds in their neighbourhood, then are stamped themselves.
    for x, y in pos + neg:
        _disk(labels, x, y, 2 * r + 1, 0)
    for x, y in neg:
        _disk(labels, x, y, r, 2)
    for x, y in pos:
        _disk(labels, x, y, r, 1)
    return labels


def _similar_to_clicks(lab: np.ndarray, clicks: Sequence[tuple[float, float]], r: int) -> np.ndarray:
    """Pixels whose Lab colour is within the local colour spread of any clicked patch (at least 10 dE)."""
    h, w = lab.shape[:2]
    out = np.zeros((h, w), bool)
    for x, y in clicks:
        xi, yi = int(np.clip(x, 0, w - 1)), int(np.clip(y, 0, h - 1))
        rr = max(2, 2 * r)
        patch = lab[max(yi - rr, 0):yi + rr + 1, max(xi - rr, 0):xi + rr + 1].reshape(-1, 3)
        mean = patch.mean(0)
        tol = max(10.0, 2.5 * float(np.sqrt(((patch - mean) ** 2).sum(1).mean())))
        out |= np.sqrt(((lab - mean) ** 2).sum(-1)) < tol
    return out


def _resize(arr: np.ndarray, hw: tuple[int, int], *, nearest: bool = False) -> np.ndarray:
    import cv2

    h, w = hw
    if arr.shape[:2] == (h, w):
        return arr
    shrinking = arr.shape[0] > h
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    return cv2.resize(arr, (w, h), interpolation=interp)


def _work_size(hw: tuple[int, int], max_side: int) -> tuple[tuple[int, int], float]:
    h, w = hw
    s = min(1.0, max_side / max(h, w))
    return (max(1, int(round(h * s))), max(1, int(round(w * s)))), s


def soften(alpha: np.ndarray, *, gain: float = 2.0, sigma: float = 0.6) -> np.ndarray:
    """Contrast around 0.5, then a small blur: crisp inside and outside, a thin continuous edge.

    Random-walker probabilities decay slowly across large unseeded regions; ``gain`` keeps that decay
    from spreading a haze over the background while still leaving a graded edge.
    """
    import cv2

    a = np.clip((alpha.astype(np.float32) - 0.5) * gain + 0.5, 0.0, 1.0)
    if sigma > 0:
        a = cv2.GaussianBlur(a, (0, 0), sigma)
    return np.clip(a, 0.0, 1.0).astype(np.float32)


@dataclass
class RandomWalkerSegmenter:
    """scikit-image random walker on a CIE-Lab image, run at most ``max_side`` pixels wide for speed.

    ``mode="bf"`` (a direct sparse solve) because at this size it is ~30x faster than conjugate gradients,
    which converge slowly when large regions are far from every seed (measured: 0.15 s vs 5 s at 128x96).
    """

    # skimage's default (130) and higher make low-contrast table texture act like walls, so probabilities
    # between seeds become arbitrary (measured: a split, occluded disk at 48x64 gave IoU 0.26 at beta 250,
    # 0.92 at 90; 6 synthetic episodes propagated: 0.973 vs 0.976 mean IoU).
    beta: float = 90.0
    max_side: int = 160
    gain: float = 2.0
    name: str = "random-walker"

    def segment(self, image: np.ndarray, points: Sequence[Point], prior: np.ndarray | None = None,
                seeds: np.ndarray | None = None) -> np.ndarray:
        _check(image, points, prior)
        from afp.extras import require_package

        require_package("skimage", "annotate")
        from skimage.color import rgb2lab
        from skimage.segmentation import random_walker

        hw = image.shape[:2]
        if (not any(int(p[2]) == 1 for p in points) and (prior is None or not (prior > 0.5).any())
                and (seeds is None or not (seeds == 1).any())):
            return np.zeros(hw, np.float32)
        (sh, sw), s = _work_size(hw, self.max_side)
        small = _resize(image, (sh, sw))
        small_prior = None if prior is None else _resize(prior.astype(np.float32), (sh, sw))
        small_seeds = None if seeds is None else _resize(seeds.astype(np.uint8), (sh, sw), nearest=True)
        lab = rgb2lab(small).astype(np.float64)
        labels = seed_labels((sh, sw), points, small_prior, scale=s, seeds=small_seeds, image_lab=lab)
        if not (labels == 1).any():
            return np.zeros(hw, np.float32)
        if not (labels == 2).any():
            return np.ones(hw, np.float32)
        with warnings.catch_warnings():  # "probability range outside [0, 1]" by ~tol: clipped below
            warnings.simplefilter("ignore", UserWarning)
            prob = random_walker(lab, labels, beta=self.beta, mode="bf", channel_axis=-1,
                                 return_full_prob=True)[0]
        return soften(_resize(prob.astype(np.float32), hw), gain=self.gain)


@dataclass
class GrabCutSegmenter:
    """OpenCV GrabCut (colour GMMs + graph cut) seeded from the points, edges feathered by ``feather`` px."""

    iterations: int = 4
    feather: float = 1.2
    max_side: int = 256
    name: str = "grabcut"

    def segment(self, image: np.ndarray, points: Sequence[Point], prior: np.ndarray | None = None,
                seeds: np.ndarray | None = None) -> np.ndarray:
        _check(image, points, prior)
        import cv2

        hw = image.shape[:2]
        if (not any(int(p[2]) == 1 for p in points) and (prior is None or not (prior > 0.5).any())
                and (seeds is None or not (seeds == 1).any())):
            return np.zeros(hw, np.float32)
        (sh, sw), s = _work_size(hw, self.max_side)
        small = np.ascontiguousarray(_resize(image, (sh, sw))[..., ::-1])  # OpenCV wants BGR
        small_prior = None if prior is None else _resize(prior.astype(np.float32), (sh, sw))
        small_seeds = None if seeds is None else _resize(seeds.astype(np.uint8), (sh, sw), nearest=True)
        lab = cv2.cvtColor(np.ascontiguousarray(small[..., ::-1]).astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab)
        seeds = seed_labels((sh, sw), points, small_prior, scale=s, seeds=small_seeds, image_lab=lab)
        mask = np.full((sh, sw), cv2.GC_PR_BGD, np.uint8)
        if small_prior is not None:
            mask[small_prior > 0.5] = cv2.GC_PR_FGD
        else:  # grow "probably object" around each positive click so GrabCut has a colour model to start
            for x, y, lab in points:
                if int(lab) == 1:
                    tmp = np.zeros((sh, sw), np.int32)
                    _disk(tmp, x * s, y * s, max(3, int(0.12 * min(sh, sw))), 1)
                    mask[tmp == 1] = cv2.GC_PR_FGD
        mask[seeds == 1] = cv2.GC_FGD
        mask[seeds == 2] = cv2.GC_BGD
        if not (mask == cv2.GC_BGD).any() and not (mask == cv2.GC_PR_BGD).any():
            return np.ones(hw, np.float32)
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.grabCut(small, mask, None, bgd, fgd, self.iterations, cv2.GC_INIT_WITH_MASK)
        hard = np.isin(mask, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.float32)
        alpha = _resize(hard, hw)
        if self.feather > 0:
            alpha = cv2.GaussianBlur(alpha, (0, 0), self.feather)
        return np.clip(alpha, 0.0, 1.0).astype(np.float32)


def load_local_model(path: Path, model_class: str, processor_class: str, device: str | None,
                     error: type[Exception], what: str) -> tuple[Any, Any, str]:
    """``(model in eval mode on the device, processor, device)``: the ``transformers`` classes named, loaded
    from a local folder only (device default: CUDA where available); a load failure raises ``error``."""
    from afp.extras import require_package

    require_package("transformers", "masker")
    import torch
    import transformers

    try:
        model = getattr(transformers, model_class).from_pretrained(str(path), local_files_only=True).eval()
        processor = getattr(transformers, processor_class).from_pretrained(str(path), local_files_only=True)
    except (OSError, ValueError) as e:
        raise error(f"could not load {what} from {path}: {e}") from e
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    model.to(device)
    return model, processor, device


def _local_checkpoint(path: str | os.PathLike[str] | None, what: str) -> Path:
    if not path:
        raise SegmenterError(
            f"the {what} backend needs a local checkpoint folder (pass --sam2-checkpoint DIR, a folder with "
            "config.json and model weights saved by transformers); nothing is downloaded")
    p = Path(path).expanduser()
    if not p.exists():
        raise SegmenterError(f"{what} checkpoint {p} does not exist")
    if p.is_dir() and not (p / "config.json").exists():
        raise SegmenterError(f"{what} checkpoint folder {p} has no config.json "
                             "(expected a transformers save_pretrained folder)")
    return p


class Sam2Segmenter:
    """SAM 2 (``transformers.Sam2Model``) from a local folder; the mask logits' sigmoid is the alpha."""

    name = "sam2"

    def __init__(self, checkpoint: str | os.PathLike[str] | None, *, device: str | None = None) -> None:
        path = _local_checkpoint(checkpoint, "sam2")
        self.model, self.processor, self.device = load_local_model(
            path, "Sam2Model", "Sam2Processor", device, SegmenterError, "SAM 2")
        self.checkpoint = str(path)

    def segment(self, image: np.ndarray, points: Sequence[Point], prior: np.ndarray | None = None,
                seeds: np.ndarray | None = None) -> np.ndarray:
        _check(image, points, prior)
        import torch

        hw = image.shape[:2]
        if not any(int(p[2]) == 1 for p in points):
            if prior is not None:
                return prior.astype(np.float32)
            return np.zeros(hw, np.float32)
        pts = [[[[float(x), float(y)] for x, y, _ in points]]]
        labs = [[[int(lab) for _, _, lab in points]]]
        inputs = self.processor(images=image, input_points=pts, input_labels=labs, return_tensors="pt").to(self.device)
        with torch.no_grad():
            out = self.model(**inputs, multimask_output=False)
        logits = self.processor.post_process_masks(out.pred_masks.cpu(), inputs["original_sizes"].cpu(),
                                                   binarize=False)[0]
        alpha = torch.sigmoid(logits.float()).reshape(-1, *hw)[0].numpy()
        return np.clip(alpha, 0.0, 1.0).astype(np.float32)


SEGMENTERS = ("random-walker", "grabcut", "sam2")


def make_segmenter(name: str, *, checkpoint: str | None = None) -> Segmenter:
    """Build a segmenter by name; unknown names list the known ones."""
    if name == "random-walker":
        return RandomWalkerSegmenter()
    if name == "grabcut":
        return GrabCutSegmenter()
    if name == "sam2":
        return Sam2Segmenter(checkpoint)
    raise SegmenterError(f"unknown segmenter {name!r}; choose one of {', '.join(SEGMENTERS)}")
