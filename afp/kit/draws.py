"""Per-sample random draws: randomness that must not depend on how a batch is split over processes.

A flow-matching policy (SmolVLA, pi0.5) draws a noise tensor and a time per sample in every training
forward, from the global RNG. Under ``torchrun`` each rank draws for its own share, so the draws, and the
update, would depend on the number of processes. The trainer therefore gives every sample of a step one
seed, a pure function of (run seed, step, the sample's position in the step's global batch), and opens
:func:`sample_seeds` around each forward; an adapter whose policy draws per sample wraps the policy's
sampling functions with :func:`seeded_sampling`, which draws each sample's row by the policy's own function
under that sample's seed. So one process and N processes, or ``grad_accum=K`` and a K-times larger batch,
feed the policy the same noise and time. Outside a trainer (no seeds open) nothing changes.
"""

from __future__ import annotations

import contextlib
import contextvars
from typing import Any, Callable, Iterator, Sequence

import torch

from afp.kit.hooks import patched_attributes

_SEEDS: contextvars.ContextVar[tuple[int, ...] | None] = contextvars.ContextVar("afp_sample_seeds", default=None)


@contextlib.contextmanager
def sample_seeds(seeds: Sequence[int] | None) -> Iterator[None]:
    """Inside the block, :func:`current_sample_seeds` returns ``seeds`` (one per sample of the batch)."""
    token = _SEEDS.set(None if seeds is None else tuple(int(s) for s in seeds))
    try:
        yield
    finally:
        _SEEDS.reset(token)


def current_sample_seeds() -> tuple[int, ...] | None:
    """The per-sample seeds the trainer opened for this forward, or None (draw as the policy would)."""
    return _SEEDS.get()


def per_sample_rows(draw: Callable[[], torch.Tensor], seeds: Sequence[int], device: torch.device | str) -> torch.Tensor:
    """``draw()`` (one sample's row, batch dimension 1) once per seed, each under its own seed; concatenated.

    The global RNG is restored after each row (``fork_rng``), so what the policy draws afterwards (dropout)
    is unaffected by how many rows were drawn here.
    """
    device = torch.device(device)
    devices = [device.index if device.index is not None else torch.cuda.current_device()] if device.type == "cuda" else []
    rows = []
    for s in seeds:
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(s)
            rows.append(draw())
    return torch.cat(rows, dim=0)


@contextlib.contextmanager
def seeded_sampling(model: Any, noise: str = "sample_noise", time: str = "sample_time") -> Iterator[None]:
    """While open (and only when the trainer opened :func:`sample_seeds`), ``model.<noise>(shape, device)`` and
    ``model.<time>(bsize, device)`` draw each sample's row under its seed, by the model's own functions.

    Both are LeRobot's flow-matching signatures (SmolVLA's ``VLAFlowMatching``, pi0.5's ``PI05Pytorch``).
    A batch whose size differs from the number of seeds is an error, not a silent mix.
    """
    seeds = current_sample_seeds()
    if seeds is None:
        yield
        return
    own_noise, own_time = getattr(model, noise), getattr(model, time)

    def check(n: int, what: str) -> None:
        if n != len(seeds):
            raise RuntimeError(f"{what}: a batch of {n} samples but {len(seeds)} per-sample seeds were opened")

    def noise_fn(shape: Sequence[int], device: Any) -> torch.Tensor:
        check(int(shape[0]), noise)
        return per_sample_rows(lambda: own_noise((1, *shape[1:]), device), seeds, device)

    def time_fn(bsize: int, device: Any) -> torch.Tensor:
        check(int(bsize), time)
        return per_sample_rows(lambda: own_time(1, device), seeds, device)

    with patched_attributes(model, "per-sample seeded sampling", **{noise: noise_fn, time: time_fn}):
        yield
