"""A drop-in for ``loss.backward()`` that combines the action and AFP gradients (paper Sec. 3.4, App. A).

One-sided PCGrad over the full gradient vector: only the AFP gradient is projected, and only when it
conflicts with the action gradient (``g_afp . g_act < 0``):

    g_afp <- g_afp - (g_afp . g_act / |g_act|^2) g_act ;   grad = g_act + lam * g_afp

The result is *accumulated* into ``p.grad`` exactly like ``backward()``, so the user keeps their
optimiser, scheduler, clipping and AMP scaler. Under ``torch.distributed`` both gradients are averaged
across ranks before the projection, so every rank takes the same decision on the global batch (wrap a
DDP model's forward in ``ddp.no_sync()``: afp does the gradient reduction itself).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Iterable, Literal

import torch
import torch.distributed as dist

from afp.grounding import GroundingLoss

Mode = Literal["pcgrad", "weighted"]


@dataclass
class PCGradStats:
    """What happened in one combined backward. ``cosine`` is NaN in weighted mode (not computed)."""

    cosine: float
    projected: bool
    g_act_norm: float
    g_afp_norm: float
    dot: float

    def to_dict(self) -> dict[str, float]:
        d = asdict(self)
        d["projected"] = float(self.projected)
        return d


def _params(params: Iterable[torch.nn.Parameter] | Iterable[tuple[str, torch.nn.Parameter]]) -> list[torch.nn.Parameter]:
    out = []
    for p in params:
        if isinstance(p, tuple):
            p = p[1]
        if p.requires_grad:
            out.append(p)
    if not out:
        raise ValueError("afp_backward got no parameters that require grad")
    return out


def _grads(loss: torch.Tensor, params: list[torch.nn.Parameter], retain_graph: bool) -> list[torch.Tensor]:
    """Per-parameter gradients of ``loss`` (zeros where a parameter is unused)."""
    if not loss.requires_grad:
        return [torch.zeros_like(p) for p in params]
    gs = torch.autograd.grad(loss, params, retain_graph=retain_graph, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, gs)]


def _dot(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    """Full-vector dot product: float32 BLAS per parameter block, blocks summed in float64.

    No flattened copy of the gradient vector is made (it costs more than the dot itself for big models).
    """
    return float(sum(float(torch.dot(x.reshape(-1), y.reshape(-1))) for x, y in zip(a, b)))


def _all_reduce_mean(grads: list[torch.Tensor]) -> list[torch.Tensor]:
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return grads
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= dist.get_world_size()
    out, i = [], 0
    for g in grads:
        out.append(flat[i : i + g.numel()].view_as(g))
        i += g.numel()
    return out


def _accumulate(params: list[torch.nn.Parameter], grads: list[torch.Tensor]) -> None:
    """Add gradients into ``p.grad`` like ``backward()`` does (fresh tensors are adopted, not copied)."""
    for p, g in zip(params, grads):
        if p.grad is None:
            p.grad = g if g.dtype == p.dtype else g.to(p.dtype)
        else:
            p.grad.add_(g)


def afp_backward(
    action_loss: torch.Tensor,
    afp_loss: torch.Tensor | GroundingLoss,
    params: Iterable[torch.nn.Parameter] | Iterable[tuple[str, torch.nn.Parameter]],
    lam: float,
    mode: Mode = "pcgrad",
) -> PCGradStats:
    """Backward of ``L_act + lam * L_AFP`` with one-sided PCGrad (``mode="pcgrad"``) or plain weighting.

    ``mode="weighted"`` runs a single backward of the weighted sum (the cheap option); ``"pcgrad"``
    needs the two gradients separately (two backward passes through the shared graph).
    """
    if isinstance(afp_loss, GroundingLoss):
        afp_loss = afp_loss.loss
    if mode not in ("pcgrad", "weighted"):
        raise ValueError(f"mode must be 'pcgrad' or 'weighted', got {mode!r}")
    if not math.isfinite(float(lam)) or lam < 0:
        raise ValueError(f"lam must be a finite number >= 0, got {lam}")
    if action_loss.dim() != 0 or afp_loss.dim() != 0:
        raise ValueError("action_loss and afp_loss must be scalars")
    for name, loss in (("action_loss", action_loss), ("afp_loss", afp_loss)):
        if not torch.isfinite(loss.detach()):
            raise FloatingPointError(f"{name} is {float(loss.detach())}; refusing to back-propagate it")
    ps = _params(params)
    distributed = dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1
    if mode == "weighted" and not distributed:
        total = action_loss + lam * afp_loss if afp_loss.requires_grad else action_loss
        total.backward(inputs=ps)
        return PCGradStats(float("nan"), False, float("nan"), float("nan"), float("nan"))
    g_act = _all_reduce_mean(_grads(action_loss, ps, retain_graph=afp_loss.requires_grad))
    g_afp = _all_reduce_mean(_grads(afp_loss, ps, retain_graph=False))
    dot, n_act2, n_afp2 = _dot(g_afp, g_act), _dot(g_act, g_act), _dot(g_afp, g_afp)
    projected = mode == "pcgrad" and dot < 0 and n_act2 > 0
    # grad = g_act + lam * (g_afp - c * g_act) = (1 - lam * c) * g_act + lam * g_afp, computed in place.
    act_scale = 1.0 - float(lam) * dot / n_act2 if projected else 1.0
    if act_scale != 1.0:
        torch._foreach_mul_(g_act, act_scale)
    if lam:
        torch._foreach_add_(g_act, g_afp, alpha=float(lam))
    _accumulate(ps, g_act)
    denom = math.sqrt(float(n_act2) * float(n_afp2))
    cosine = float(dot) / denom if denom > 0 else 0.0
    return PCGradStats(cosine, projected, math.sqrt(float(n_act2)), math.sqrt(float(n_afp2)), float(dot))
