"""The AFP options both plugin configs add, and the training forward that adds the AFP loss.

Everything afp-side goes through public API: the adapter comes from afp's registry by name
(``afp.get_adapter``), attention through the protocol's ``adapter.attention_capture(policy, batch)``, the
loss through ``afp.pool_mask_to_grid`` / ``afp.afp_loss``, and PCGrad through :mod:`afp.pcgrad`'s building
blocks (``take_grads``, ``gramian``, ``pcgrad_coefficients``). So a policy type here reads a-bar exactly as
``afp finetune`` does with the same adapter, and combines the two gradients with the same rule.

Why a surrogate loss. ``lerobot-train`` calls ``accelerator.backward(loss)`` once on what ``forward``
returns; one-sided PCGrad needs the action and AFP gradients separately. So with ``afp_mode="pcgrad"`` the
forward takes both gradients itself (two backward passes through the shared graph, as ``afp finetune``),
decides the projection from their Gramian, and returns :func:`pcgrad_surrogate`: a loss whose *value* is
``L_act + afp_lam * L_AFP`` (what LeRobot logs as ``loss``) and whose *gradient* is
``c_act * g_act + c_afp * g_afp``, the PCGrad gradient. ``backward()`` on it only hands that stored
gradient to the parameters (no third pass through the model), so optimiser, clipping, AMP scaling and
DDP's gradient averaging apply to it as to any loss.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Sequence

import torch

from afp.kit import Gram, UserError, gramian, is_conflict, pcgrad_coefficients, take_grads
from afp.kit.lerobot import MASK_PREFIX, is_mask_key

#: ``afp_mode`` values: PCGrad (as ``afp finetune``'s default), the plain weighted sum, or no AFP term.
MODES = ("pcgrad", "weighted", "off")


class AFPPluginError(UserError, ValueError):
    """A bad AFP option or batch for a plugin policy; the message names the fix."""


def drop_mask_features(features: dict[str, Any]) -> None:
    """Mask features are supervision for L_AFP, never policy inputs (and must not be normalised)."""
    for key in [k for k in features if is_mask_key(k)]:
        del features[key]


@dataclass
class AFPOptions:
    """The AFP fields of both configs. Put it before the policy's config in the bases (its
    ``validate_features`` drops the mask features, then defers to the policy's)."""

    afp_lam: float = 0.1  # weight of L_AFP
    afp_mode: str = "pcgrad"  # "pcgrad" (one-sided PCGrad, afp finetune's default), "weighted" or "off"
    afp_reduction: str = "sum"  # "sum" (paper) or "mean" (reference code)
    afp_per_layer: bool = False
    afp_eps: float = 0.01  # samples whose pooled mask sums below eps are left out
    afp_detach_normaliser: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()  # type: ignore[misc]
        if self.afp_mode not in MODES:
            raise AFPPluginError(f"afp_mode must be one of {', '.join(MODES)}, got {self.afp_mode!r} "
                                 "(e.g. --policy.afp_mode=pcgrad)")
        if not math.isfinite(float(self.afp_lam)) or self.afp_lam < 0:
            raise AFPPluginError(f"afp_lam must be a finite number >= 0, got {self.afp_lam} (e.g. --policy.afp_lam=0.1)")
        if self.afp_reduction not in ("sum", "mean"):
            raise AFPPluginError(f"afp_reduction must be 'sum' or 'mean', got {self.afp_reduction!r}")

    def validate_features(self) -> None:
        drop_mask_features(self.input_features)
        super().validate_features()  # type: ignore[misc]


@functools.cache
def adapter_named(name: str) -> Any:
    """The afp adapter registered as ``name`` (built once; capture keeps no state between calls)."""
    from afp.kit import get_adapter

    return get_adapter(name)


class _StoredGradient(torch.autograd.Function):
    """Forward: ``value`` unchanged. Backward: ``grad_out * g`` for each parameter (``g`` fixed in forward)."""

    @staticmethod
    def forward(ctx: Any, value: torch.Tensor, grads: Sequence[torch.Tensor], *params: torch.Tensor) -> torch.Tensor:
        ctx.grads = grads
        return value.detach().clone()

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[Any, ...]:
        grads, ctx.grads = ctx.grads, None  # released after the one backward it serves
        # In place: the stored tensors are this function's own (times 1.0 is exact; an AMP scale scales them).
        return (None, None, *[g.mul_(grad_out.to(g.dtype)) for g in grads])


def pcgrad_surrogate(action_loss: torch.Tensor, afp_loss: torch.Tensor, params: Sequence[torch.nn.Parameter],
                     lam: float) -> tuple[torch.Tensor, dict[str, float]]:
    """``(loss, stats)``: ``loss`` has the value ``L_act + lam * L_AFP`` and, w.r.t. ``params``, the gradient
    of one-sided PCGrad, ``c_act * g_act + c_afp * g_afp`` with ``(c_act, c_afp)`` from the Gramian.

    Both gradients are taken here (``afp.pcgrad.take_grads``; the model's graph is freed afterwards), then
    combined once into one stored gradient; parameters neither loss reaches are left out (their ``grad``
    stays None, as with ``afp_backward``). ``stats``: cosine, projection (0/1), norms and ``c_act``, for
    LeRobot's log. Non-finite gradients raise :class:`FloatingPointError` before anything is applied.
    """
    ps = list(dict.fromkeys(p for p in params if p.requires_grad))
    value = action_loss.detach() + lam * afp_loss.detach().to(action_loss.device)
    g_act = take_grads(action_loss, ps, retain_graph=afp_loss.requires_grad)
    g_afp = take_grads(afp_loss, ps, retain_graph=False)
    gram = Gram(*gramian(g_act, g_afp).tolist())  # the one device sync
    if not all(math.isfinite(v) for v in gram):
        raise FloatingPointError(f"the gradients are not finite (|g_act|^2={gram.act_act}, |g_afp|^2={gram.afp_afp}); "
                                 "refusing to apply them")
    c_act, c_afp = pcgrad_coefficients(gram, lam, "pcgrad")
    used, grads = [], []
    for p, a, f in zip(ps, g_act, g_afp):
        if a is None and f is None:
            continue
        if a is None:
            g = f * c_afp
        elif f is None:
            g = a * c_act
        else:
            g = torch.add(a * c_act, f.to(a.dtype), alpha=c_afp)
        used.append(p)
        grads.append(g.to(p.dtype))
    del g_act, g_afp
    denom = math.sqrt(gram.act_act * gram.afp_afp)
    stats = {
        "afp_cosine": gram.act_afp / denom if denom > 0 else 0.0,
        "afp_projected": float(is_conflict(gram)),
        "afp_c_act": float(c_act),
        "afp_g_act_norm": math.sqrt(gram.act_act),
        "afp_g_afp_norm": math.sqrt(gram.afp_afp),
    }
    if not used:  # no parameter reached: a plain (constant) loss
        return value, stats
    return _StoredGradient.apply(value, grads, *used), stats


def _is_sharded(p: torch.Tensor) -> bool:
    """An FSDP2 (DTensor) or FSDP1 (flat) parameter: autograd reaches the unsharded copies, not these."""
    return type(p).__name__ in ("DTensor", "FlatParameter") or bool(getattr(p, "_is_flat_param", False))


def afp_forward(policy: Any, adapter_name: str, parent_forward: Any, batch: dict[str, Any], *args: Any,
                **kwargs: Any) -> Any:
    """``parent_forward`` under the adapter's attention capture, plus the AFP term when training with masks:
    ``L_act + afp_lam * L_AFP`` (``weighted``) or its PCGrad surrogate (``pcgrad``, see the module docstring)."""
    from afp.kit import afp_loss, pool_mask_to_grid

    masks = {k[len(MASK_PREFIX):]: batch[k] for k in list(batch) if is_mask_key(k)}
    batch = {k: v for k, v in batch.items() if not is_mask_key(k)}
    cfg = policy.config
    if not policy.training or cfg.afp_mode == "off" or cfg.afp_lam == 0:
        return parent_forward(batch, *args, **kwargs)
    # Under torch.no_grad (a validation pass in train mode) there is no gradient to combine: weighted value.
    pcgrad = cfg.afp_mode == "pcgrad" and torch.is_grad_enabled()
    if pcgrad and kwargs.get("reduction", "mean") != "mean":
        raise AFPPluginError("afp_mode=pcgrad returns one scalar loss carrying the combined gradient, so per-sample "
                             f"losses (reduction={kwargs['reduction']!r}, lerobot-train's sample weighting) cannot "
                             "be combined; use --policy.afp_mode=weighted or turn sample weighting off")
    adapter = adapter_named(adapter_name)
    grid = adapter.token_grid(policy, batch)
    missing = [v.camera for v in grid.views if v.camera.split(".")[-1] not in masks]
    if missing:
        raise AFPPluginError(
            f"afp_lam={cfg.afp_lam} needs relevance masks as dataset features "
            f"{[MASK_PREFIX + c.split('.')[-1] for c in missing]}; the batch has none for {missing}"
        )
    masks = {c: (m[:, -1] if m.dim() == 5 else m) for c, m in masks.items()}  # observation history -> current
    with adapter.attention_capture(policy, batch) as rec:
        loss, info = parent_forward(batch, *args, **kwargs)
    attention = rec.layer_attention if cfg.afp_per_layer else rec.attention
    w = pool_mask_to_grid(masks, rec.grid).to(device=attention.device)
    gl = afp_loss(attention, w, reduction=cfg.afp_reduction, per_layer=cfg.afp_per_layer, eps=cfg.afp_eps,
                  detach_normaliser=cfg.afp_detach_normaliser)
    info = dict(info)
    info["action_loss"] = float(torch.as_tensor(loss).detach().mean())
    info.update(gl.info())
    if not pcgrad:
        return loss + cfg.afp_lam * gl.loss, info
    params = list(policy.parameters())
    if any(_is_sharded(p) for p in params):
        raise AFPPluginError("afp_mode=pcgrad takes the two gradients with torch.autograd.grad, which does not reach "
                             "FSDP-sharded parameters; under FSDP use --policy.afp_mode=weighted (or afp finetune's "
                             "FSDP2 option for PCGrad)")
    surrogate, stats = pcgrad_surrogate(loss, gl.loss, params, cfg.afp_lam)
    info.update(stats)
    return surrogate, info


class AFPForward:
    """The training forward both plugin policies share: put it before the LeRobot policy in the bases
    (``class PI05AFPPolicy(AFPForward, PI05Policy)``) and name the afp adapter in ``afp_adapter``."""

    afp_adapter: str = ""  # the afp adapter that reads the policy's attention

    def forward(self, batch: dict[str, Any], *args: Any, **kwargs: Any) -> Any:
        return afp_forward(self, self.afp_adapter, super().forward, batch, *args, **kwargs)
