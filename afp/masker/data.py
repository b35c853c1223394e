"""Clips of ``T`` frames for training and validation, with the reference recipe's augmentations.

Training clips are sampled at a random speed (frame step in ``[speed_min, speed_max]``: below 1 frames
repeat, above 1 they skip) and reversed with probability ``reverse_prob``; frames are resized so the
short side is a random size in ``[short_side_min, short_side]`` and cropped to a square so clips from
differently shaped episodes batch together. Every random choice comes from a generator seeded by
``(seed, epoch, index)``, so a resumed run sees exactly the clips it would have seen.

Validation windows are consecutive, non-overlapping, full-frame (short side ``short_side``).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from afp.masker.config import DataConfig
from afp.masker.sources import Episode


@dataclass
class Clip:
    frames: torch.Tensor  # [T, 3, H, W]
    masks: torch.Tensor  # [T, H, W]
    instruction: str | None
    scenario: str
    episode: str


def resize_short_side(x: torch.Tensor, short: int) -> torch.Tensor:
    """Resize ``[..., C, H, W]`` so ``min(H, W) == short`` (bilinear, antialiased when shrinking)."""
    h, w = x.shape[-2:]
    scale = short / min(h, w)
    size = (max(1, round(h * scale)), max(1, round(w * scale)))
    if size == (h, w):
        return x
    lead = x.shape[:-3]
    y = F.interpolate(x.reshape(-1, *x.shape[-3:]), size=size, mode="bilinear", align_corners=False,
                      antialias=scale < 1)
    return y.reshape(*lead, *y.shape[-3:])


def split_episodes(episodes: list[Episode], val_fraction: float, seed: int) -> tuple[list[Episode], list[Episode]]:
    """Hold out ``ceil(val_fraction * n)`` episodes per scenario (at least one left for training)."""
    if val_fraction <= 0:
        return list(episodes), []
    by_scen: dict[str, list[Episode]] = {}
    for e in episodes:
        by_scen.setdefault(e.scenario, []).append(e)
    train, val = [], []
    rng = random.Random(seed)
    for scen in sorted(by_scen):
        eps = sorted(by_scen[scen], key=lambda e: e.name)
        rng.shuffle(eps)
        k = min(len(eps) - 1, math.ceil(val_fraction * len(eps))) if len(eps) > 1 else 0
        val.extend(eps[:k])
        train.extend(eps[k:])
    return train, val


def _load_clip(ep: Episode, indices: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    imgs, masks = [], []
    for i in indices:
        img, m = ep.load(i)
        imgs.append(img)
        masks.append(m)
    return torch.stack(imgs), torch.stack(masks)


class TrainClips:
    """``clips_per_episode`` random clips per episode per epoch; ``get(i, epoch)`` is deterministic."""

    def __init__(self, episodes: list[Episode], cfg: DataConfig, num_frames: int, seed: int) -> None:
        if not episodes:
            raise ValueError("no training episodes")
        self.episodes, self.cfg, self.t, self.seed = episodes, cfg, num_frames, seed
        self.short_min = cfg.short_side_min or cfg.short_side
        if self.short_min > cfg.short_side:
            raise ValueError(f"data.short_side_min ({self.short_min}) > data.short_side ({cfg.short_side})")
        if cfg.speed_min > cfg.speed_max:
            raise ValueError(f"data.speed_min ({cfg.speed_min}) > data.speed_max ({cfg.speed_max})")

    def __len__(self) -> int:
        return len(self.episodes) * self.cfg.clips_per_episode

    def frame_indices(self, n: int, rng: random.Random) -> list[int]:
        speed = rng.uniform(self.cfg.speed_min, self.cfg.speed_max)
        span = (self.t - 1) * speed
        if span > n - 1:  # too short for this speed: fit the clip into the episode
            speed = (n - 1) / max(self.t - 1, 1)
            span = (self.t - 1) * speed
        start = rng.uniform(0, max(0.0, n - 1 - span))
        idx = [min(n - 1, max(0, round(start + k * speed))) for k in range(self.t)]
        if rng.random() < self.cfg.reverse_prob:
            idx.reverse()
        return idx

    def get(self, i: int, epoch: int) -> Clip:
        rng = random.Random(f"{self.seed}/{epoch}/{i}")
        ep = self.episodes[i % len(self.episodes)]
        idx = self.frame_indices(ep.n_frames, rng)
        frames, masks = _load_clip(ep, idx)
        if ep.load_foreground is not None and rng.random() < self.cfg.recomposite_prob:
            frames = self._recomposite(ep, idx, masks, rng)
        short = rng.randint(self.short_min, self.cfg.short_side)
        frames = resize_short_side(frames, short)
        masks = resize_short_side(masks[:, None], short)[:, 0]
        if self.cfg.crop:
            h, w = frames.shape[-2:]
            y0, x0 = rng.randint(0, h - short), rng.randint(0, w - short)
            frames = frames[..., y0 : y0 + short, x0 : x0 + short]
            masks = masks[..., y0 : y0 + short, x0 : x0 + short]
            if short != self.cfg.short_side:  # batch at one size
                frames = F.interpolate(frames, size=(self.cfg.short_side,) * 2, mode="bilinear", align_corners=False)
                masks = F.interpolate(masks[:, None], size=(self.cfg.short_side,) * 2, mode="bilinear",
                                      align_corners=False)[:, 0]
        return Clip(frames.clamp(0, 1).contiguous(), masks.clamp(0, 1).contiguous(), ep.instruction, ep.scenario, ep.name)

    def _recomposite(self, ep: Episode, idx: list[int], alpha: torch.Tensor, rng: random.Random) -> torch.Tensor:
        """New background from another episode's frame: ``alpha * fg + (1 - alpha) * bg``."""
        other = self.episodes[rng.randrange(len(self.episodes))]
        bg, _ = other.load(rng.randrange(other.n_frames))
        fg = torch.stack([ep.load_foreground(i) for i in idx])
        bg = F.interpolate(bg[None], size=fg.shape[-2:], mode="bilinear", align_corners=False)
        a = alpha[:, None]
        return a * fg + (1 - a) * bg


class ValWindows:
    """Consecutive ``T``-frame windows covering every frame of every episode exactly once.

    The last window is shifted back to end at the last frame (its overlap is scored once); episodes
    shorter than ``T`` repeat their last frame.
    """

    def __init__(self, episodes: list[Episode], short_side: int, num_frames: int) -> None:
        self.episodes, self.short, self.t = episodes, short_side, num_frames
        self.items: list[tuple[int, list[int], int]] = []  # (episode, frame indices, first new position)
        for e_i, ep in enumerate(episodes):
            for idx, keep_from in window_indices(ep.n_frames, num_frames):
                self.items.append((e_i, idx, keep_from))

    def __len__(self) -> int:
        return len(self.items)

    def get(self, i: int) -> tuple[Clip, int]:
        e_i, idx, keep_from = self.items[i]
        ep = self.episodes[e_i]
        frames, masks = _load_clip(ep, idx)
        frames = resize_short_side(frames, self.short)
        masks = resize_short_side(masks[:, None], self.short)[:, 0]
        return Clip(frames, masks.clamp(0, 1), ep.instruction, ep.scenario, ep.name), keep_from


def window_indices(n: int, t: int) -> list[tuple[list[int], int]]:
    """Windows of ``t`` frame indices covering ``0..n-1`` and, for each, the first position not seen before."""
    if n <= 0:
        return []
    if n <= t:
        return [([min(i, n - 1) for i in range(t)], 0)]
    out = []
    start = 0
    while start < n:
        s = min(start, n - t)
        out.append((list(range(s, s + t)), start - s))
        start += t
    return out


def collate(clips: list[Clip], default_prompt: str) -> dict:
    """Batch clips of equal size: ``frames [B, T, 3, H, W]``, ``masks [B, T, H, W]``, prompts, ``has_text``."""
    sizes = {tuple(c.frames.shape) for c in clips}
    if len(sizes) != 1:
        raise ValueError(f"clips in a batch must share a size, got {sorted(sizes)} (set data.crop=true)")
    return {
        "frames": torch.stack([c.frames for c in clips]),
        "masks": torch.stack([c.masks for c in clips]),
        "prompts": [c.instruction or default_prompt for c in clips],
        "has_text": torch.tensor([1.0 if c.instruction else 0.0 for c in clips]),
        "scenarios": [c.scenario for c in clips],
    }
