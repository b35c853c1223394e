"""A drop-in for ``loss.backward()`` that combines the action and AFP gradients (paper Sec. 3.4, App. A).

One-sided PCGrad over the full gradient vector: only the AFP gradient is projected, and only when it
conflicts with the action gradient (``g_afp . g_act < 0``):

    g_afp <- g_afp - (g_afp . g_act / |g_act|^2) g_act ;   grad = g_act + lam * g_afp

Because the result is linear in the two gradients it is always ``c_act * g_act + c_afp * g_afp``, and the
two coefficients depend only on the 2x2 Gramian of the gradients. The module is built from those pieces so
other execution strategies can reuse them:

- :func:`take_grads` - one loss's gradients (``None`` for parameters it does not reach);
- :func:`gramian` - ``[<a,a>, <a,f>, <f,f>]`` as one float64 device tensor (no sync, all-reducible);
- :func:`pcgrad_coefficients` - ``(c_act, c_afp)`` from the Gramian (the projection decision);
- :func:`combine` - accumulate ``c_act * g_act + c_afp * g_afp`` into ``p.grad`` in fresh storage;
- :func:`take_grads_batched` / :func:`gramian_stacked` - both gradients from ONE backward vmapped over the two
  losses and their Gramian (``afp_backward(..., route="batched")``: exact, the FLOPs of two passes; see
  docs/performance.md for when it pays).

(A caller that can get the Gramian another way can also skip :func:`combine` and run one backward of
``c_act * L_act + c_afp * L_afp``, which has the same gradient.) :class:`PCGradSchedule` is the
approximate K-step option built that way: exact coefficients every K steps, one weighted backward between.

The result is *accumulated* into ``p.grad`` exactly like ``backward()``: unused parameters keep
``p.grad is None``, and the gradients autograd hands back are never modified in place (autograd may return
one tensor for several parameters, or an expanded view). The user keeps their optimiser, scheduler,
clipping and AMP scaler. Under ``torch.distributed`` both gradients are averaged across ranks before the
projection, so every rank takes the same decision on the global batch (wrap a DDP model's forward in
``ddp.no_sync()``: afp does the gradient reduction itself); there a parameter unused on every rank gets a
zero gradient, as under DDP.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Iterable, Literal, NamedTuple, Sequence

import torch
import torch.distributed as dist

from afp.grounding import GroundingLoss

Mode = Literal["pcgrad", "weighted"]
Route = Literal["two-pass", "batched"]
Grads = list["torch.Tensor | None"]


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


class Gram(NamedTuple):
    """The 2x2 Gramian of (g_act, g_afp) as host floats: ``|g_act|^2``, ``g_act . g_afp``, ``|g_afp|^2``."""

    act_act: float
    act_afp: float
    afp_afp: float


def _params(params: Iterable[torch.nn.Parameter] | Iterable[tuple[str, torch.nn.Parameter]]) -> list[torch.nn.Parameter]:
    out, seen = [], set()
    for p in params:
        if isinstance(p, tuple):
            p = p[1]
        if p.requires_grad and id(p) not in seen:  # a parameter listed twice would get its gradient twice
            seen.add(id(p))
            out.append(p)
    if not out:
        raise ValueError("afp_backward got no parameters that require grad")
    return out


def take_grads(loss: torch.Tensor, params: Sequence[torch.Tensor], retain_graph: bool) -> Grads:
    """Per-parameter gradients of ``loss``; ``None`` where the loss does not depend on a parameter.

    The tensors are autograd's own: they may alias each other or be expanded views, so callers must not
    modify them in place (:func:`combine` never does).
    """
    if not loss.requires_grad:
        return [None] * len(params)
    return list(torch.autograd.grad(loss, list(params), retain_graph=retain_graph, allow_unused=True))


def _acc_dtype(t: torch.Tensor) -> torch.dtype:
    return torch.float64 if t.dtype == torch.float64 else torch.float32


def _block_dot(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``x . y`` for one parameter block, accumulated in float32 (float64 for float64 gradients)."""
    dt = _acc_dtype(x) if x.dtype == y.dtype else torch.float64
    return torch.dot(x.reshape(-1).to(dt), y.reshape(-1).to(dt)).to(torch.float64)


_SMALL_BLOCK = 1 << 16  # elements: blocks below this are concatenated and reduced together


def _add_gram_terms(terms: list[list[torch.Tensor]], a: torch.Tensor | None, f: torch.Tensor | None) -> None:
    """Append one block's ``<a,a>``, ``<a,f>``, ``<f,f>`` (those both sides of which exist) to the Gramian's terms."""
    if a is not None:
        terms[0].append(_block_dot(a, a))
    if f is not None:
        terms[2].append(_block_dot(f, f))
    if a is not None and f is not None:
        terms[1].append(_block_dot(a, f))


def gramian(g_act: Grads, g_afp: Grads) -> torch.Tensor:
    """``[|g_act|^2, g_act . g_afp, |g_afp|^2]`` over all blocks: a float64 tensor on the gradients' device.

    Blocks are reduced in float32 (whatever the gradient dtype: bf16 gradients do not give bf16 dots) and
    summed in float64. Nothing is copied to the host, so the result can be all-reduced (shard-local dots
    under FSDP sum to the global ones) and read with a single device sync. Small blocks (biases, norms: most
    of a transformer's parameter tensors, few of its elements) are concatenated per dtype and reduced with
    three dots in all instead of three per block: per-block kernel launches were a visible share of the
    PCGrad step on the tiny VLA builds.
    """
    terms: list[list[torch.Tensor]] = [[], [], []]
    device = None
    groups: dict[tuple, tuple[list[torch.Tensor], list[torch.Tensor]]] = {}  # small blocks, by kind and dtypes
    for a, f in zip(g_act, g_afp):
        x = a if a is not None else f
        if x is None:
            continue
        device = x.device
        if x.numel() < _SMALL_BLOCK:
            key = (a is not None, f is not None, None if a is None else a.dtype, None if f is None else f.dtype,
                   x.device)
            ga, gf = groups.setdefault(key, ([], []))
            if a is not None:
                ga.append(a.reshape(-1))
            if f is not None:
                gf.append(f.reshape(-1))
            continue
        _add_gram_terms(terms, a, f)
    for ga, gf in groups.values():
        _add_gram_terms(terms, torch.cat(ga) if ga else None, torch.cat(gf) if gf else None)
    zero = torch.zeros((), dtype=torch.float64, device=device)
    return torch.stack([torch.stack(t).sum() if t else zero for t in terms])


def gramian_stacked(pairs: Sequence[torch.Tensor | None]) -> torch.Tensor:
    """:func:`gramian` of gradients held as ``[2, *shape]`` blocks (row 0 action, row 1 AFP), e.g. from
    :func:`take_grads_batched`: one ``[2, n] @ [n, 2]`` product per block reads each gradient once for all three
    terms (three dots read them four times). Accumulated in float32 (float64 for float64 blocks) as :func:`gramian`.
    """
    total = None
    small: dict[tuple, list[torch.Tensor]] = {}
    for g in pairs:
        if g is None:
            continue
        flat = g.reshape(2, -1).to(_acc_dtype(g))
        if flat.shape[1] < _SMALL_BLOCK:
            small.setdefault((flat.dtype, flat.device), []).append(flat)
            continue
        m = (flat @ flat.T).to(torch.float64)
        total = m if total is None else total + m
    for blocks in small.values():
        flat = torch.cat(blocks, dim=1)
        m = (flat @ flat.T).to(torch.float64)
        total = m if total is None else total + m
    if total is None:
        return torch.zeros(3, dtype=torch.float64)
    return torch.stack([total[0, 0], total[0, 1], total[1, 1]])


def is_conflict(gram: Gram) -> bool:
    """Whether the AFP gradient opposes a non-zero action gradient (PCGrad then projects it)."""
    return gram.act_afp < 0 and gram.act_act > 0


def pcgrad_coefficients(gram: Gram, lam: float, mode: Mode = "pcgrad") -> tuple[float, float]:
    """``(c_act, c_afp)`` with ``grad = c_act * g_act + c_afp * g_afp``.

    ``g_act + lam * (g_afp - (dot / |g_act|^2) g_act)`` when projecting, else ``g_act + lam * g_afp``.
    """
    if mode == "pcgrad" and is_conflict(gram):
        return 1.0 - lam * gram.act_afp / gram.act_act, float(lam)
    return 1.0, float(lam)


def combine(params: Sequence[torch.Tensor], g_act: Grads, g_afp: Grads, c_act: float, c_afp: float,
            *, consume: bool = False, chunk_bytes: int = 256 << 20) -> None:
    """Accumulate ``c_act * g_act + c_afp * g_afp`` into ``p.grad`` like ``backward()`` does.

    Each sum is computed out of place into new, non-aliased storage (so it is safe to adopt as ``p.grad``
    and to modify later); parameters with neither gradient keep their ``p.grad`` (``None`` stays ``None``).
    Blocks go in chunks of about ``chunk_bytes`` (fused ``_foreach`` kernels per chunk); with ``consume`` the
    entries of ``g_act``/``g_afp`` are set to ``None`` chunk by chunk, so the peak is the two gradients plus
    one chunk rather than three full gradients.
    """
    chunk: list[int] = []
    size = 0
    for i, (a, f) in enumerate(zip(g_act, g_afp)):
        if a is None and f is None:
            continue
        chunk.append(i)
        size += (a if a is not None else f).numel() * (a if a is not None else f).element_size()  # type: ignore[union-attr]
        if size >= chunk_bytes:
            _combine_chunk(params, g_act, g_afp, c_act, c_afp, chunk, consume)
            chunk, size = [], 0
    if chunk:
        _combine_chunk(params, g_act, g_afp, c_act, c_afp, chunk, consume)


def _combine_chunk(params: Sequence[torch.Tensor], g_act: Grads, g_afp: Grads, c_act: float, c_afp: float,
                   idx: list[int], consume: bool) -> None:
    both = [i for i in idx if g_act[i] is not None and g_afp[i] is not None]
    only_act = [i for i in idx if g_act[i] is not None and g_afp[i] is None]
    only_afp = [i for i in idx if g_act[i] is None and g_afp[i] is not None]
    out: dict[int, torch.Tensor] = {}
    if both:
        sums = torch._foreach_mul([g_act[i] for i in both], c_act)  # type: ignore[misc]
        torch._foreach_add_(sums, [g_afp[i] for i in both], alpha=c_afp)  # type: ignore[misc]
        out.update(zip(both, sums))
    for sel, grads, c in ((only_act, g_act, c_act), (only_afp, g_afp, c_afp)):
        if sel:
            out.update(zip(sel, torch._foreach_mul([grads[i] for i in sel], c)))  # type: ignore[misc]
    if consume:
        for i in idx:
            g_act[i] = g_afp[i] = None
    existing, adds = [], []
    for i, g in out.items():
        p = params[i]
        if p.grad is None:
            p.grad = g.to(p.dtype)  # adopted: ``g`` is a new tensor nobody else holds
        else:
            existing.append(p.grad)
            adds.append(g.to(p.grad.dtype))
    if existing:
        torch._foreach_add_(existing, adds)


# Parameter lists whose batched backward worked (True) or failed (False), by the parameters' ids: the first
# batched call on a list keeps the graph so that it can fall back to two passes if vmap refuses an op.
_BATCHED_OK: dict[tuple[int, ...], bool] = {}


def take_grads_batched(action_loss: torch.Tensor, afp_loss: torch.Tensor,
                       params: Sequence[torch.Tensor]) -> Grads | None:
    """Both losses' gradients from ONE backward pass vmapped over the two losses (``is_grads_batched``).

    Same arithmetic as two :func:`take_grads` calls (two backward passes): the engine walks the graph once with
    every op batched over the pair, so the FLOPs are those of two passes but each kernel runs once on twice the
    data (fewer launches and Python/dispatcher overhead; what a GPU gains from). Returns ``None`` -- the graph
    still intact, so the caller takes two passes -- when vmap cannot batch some op of the graph (e.g. a custom
    ``autograd.Function`` without a vmap rule); that is decided on the first call for a parameter list and
    remembered (a warning says why once). Each block is ``[2, *p.shape]`` (row 0 the action gradient, row 1
    the AFP gradient); a parameter reached by only one loss gets zeros in the other row.
    """
    key = tuple(id(p) for p in params)
    known = _BATCHED_OK.get(key)
    if known is False:
        return None
    dt = torch.promote_types(action_loss.dtype, afp_loss.dtype)
    pair = torch.stack([action_loss.to(dt), afp_loss.to(action_loss.device, dt)])
    eye = torch.eye(2, dtype=pair.dtype, device=pair.device)
    try:
        grads = torch.autograd.grad(pair, list(params), grad_outputs=eye, is_grads_batched=True,
                                    retain_graph=known is None, allow_unused=True)
    except RuntimeError as e:
        if known:  # the graph may be half freed: no fallback possible (a new model with recycled ids?)
            raise
        _BATCHED_OK[key] = False
        warnings.warn(f"afp: the batched PCGrad backward is not available for this model ({str(e).splitlines()[0]}); "
                      "using two backward passes", stacklevel=3)
        return None
    _BATCHED_OK[key] = True
    return list(grads)


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def _all_reduce_mean(params: Sequence[torch.Tensor], grads: Grads) -> Grads:
    """Average gradients over ranks in one flat all-reduce (``None`` counts as zero)."""
    flat = torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1) for p, g in zip(params, grads)])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= dist.get_world_size()
    out: Grads = []
    i = 0
    for p in params:
        out.append(flat[i : i + p.numel()].view_as(p))
        i += p.numel()
    return out


def _validate(action_loss: torch.Tensor, afp_loss: torch.Tensor | GroundingLoss, lam: float,
              mode: str) -> tuple[torch.Tensor, float]:
    if isinstance(afp_loss, GroundingLoss):
        afp_loss = afp_loss.loss
    if mode not in ("pcgrad", "weighted"):
        raise ValueError(f"mode must be 'pcgrad' or 'weighted', got {mode!r}")
    if not math.isfinite(float(lam)) or lam < 0:
        raise ValueError(f"lam must be a finite number >= 0, got {lam}")
    if action_loss.dim() != 0 or afp_loss.dim() != 0:
        raise ValueError("action_loss and afp_loss must be scalars")
    return afp_loss, float(lam)


def _loss_pair(action_loss: torch.Tensor, afp_loss: torch.Tensor) -> torch.Tensor:
    return torch.stack([action_loss.detach().to(torch.float64),
                        afp_loss.detach().to(action_loss.device, torch.float64)])


def _weighted_backward(action_loss: torch.Tensor, afp_loss: torch.Tensor, ps: Sequence[torch.Tensor],
                       c_act: float, c_afp: float) -> None:
    """ONE backward of ``c_act * L_act + c_afp * L_afp`` (under torch.distributed: averaged over ranks)."""
    _check_losses(_loss_pair(action_loss, afp_loss).tolist())  # the one sync
    act = action_loss if c_act == 1.0 else c_act * action_loss  # weighted mode: the plain sum, no extra node
    total = act + c_afp * afp_loss if afp_loss.requires_grad else act
    if not _distributed():
        total.backward(inputs=list(ps))
        return
    g = _all_reduce_mean(ps, take_grads(total, ps, retain_graph=False))
    combine(ps, g, [None] * len(ps), 1.0, 0.0, consume=True)


def _exact_backward(action_loss: torch.Tensor, afp_loss: torch.Tensor, ps: Sequence[torch.Tensor], lam: float,
                    mode: Mode, route: Route = "two-pass") -> tuple[PCGradStats, float]:
    """The two-gradient step; also returns the projection ratio ``g_act . g_afp / |g_act|^2`` (0 if none)."""
    losses = _loss_pair(action_loss, afp_loss)
    both = action_loss.requires_grad and afp_loss.requires_grad
    stacked = take_grads_batched(action_loss, afp_loss, ps) if route == "batched" and both else None
    # backward() would fire post-accumulate-grad hooks (e.g. an optimiser stepping in backward) with the action
    # gradient alone; parameters carrying such hooks take the general route, which fires none (as before).
    if (stacked is None and not _distributed() and action_loss.requires_grad
            and all(p.grad is None and getattr(p, "_post_accumulate_grad_hooks", None) is None for p in ps)):
        return _exact_backward_into_grad(action_loss, afp_loss, ps, lam, mode, losses)
    if stacked is not None:
        g_act, g_afp = [None if g is None else g[0] for g in stacked], [None if g is None else g[1] for g in stacked]
    else:
        g_act = take_grads(action_loss, ps, retain_graph=afp_loss.requires_grad)
        g_afp = take_grads(afp_loss, ps, retain_graph=False)
    if _distributed():
        g_act, g_afp = _all_reduce_mean(ps, g_act), _all_reduce_mean(ps, g_afp)
        stacked = None
    gram_t = gramian(g_act, g_afp) if stacked is None else gramian_stacked(stacked)
    stacked = None  # combine(consume=True) frees the blocks as it goes
    host = torch.cat([losses, gram_t.to(losses.device)]).tolist()  # the one sync
    _check_losses(host[:2])
    gram = Gram(*host[2:])
    if not all(math.isfinite(v) for v in gram):
        raise FloatingPointError(f"the gradients are not finite (|g_act|^2={gram.act_act}, |g_afp|^2={gram.afp_afp}); "
                                 "refusing to apply them")
    c_act, c_afp = pcgrad_coefficients(gram, lam, mode)
    combine(ps, g_act, g_afp, c_act, c_afp, consume=True)
    return _stats(gram, mode)


def _stats(gram: Gram, mode: Mode) -> tuple[PCGradStats, float]:
    denom = math.sqrt(gram.act_act * gram.afp_afp)
    cosine = gram.act_afp / denom if denom > 0 else 0.0
    projected = mode == "pcgrad" and is_conflict(gram)
    ratio = gram.act_afp / gram.act_act if projected else 0.0
    return PCGradStats(cosine, projected, math.sqrt(gram.act_act), math.sqrt(gram.afp_afp), gram.act_afp), ratio


def _exact_backward_into_grad(action_loss: torch.Tensor, afp_loss: torch.Tensor, ps: Sequence[torch.Tensor],
                              lam: float, mode: Mode, losses: torch.Tensor) -> tuple[PCGradStats, float]:
    """The two-pass step when every ``p.grad`` is None (the usual ``zero_grad(set_to_none=True)`` loop).

    The action gradient goes straight into ``p.grad`` with ``backward()`` (autograd's AccumulateGrad adopts
    its own buffer or copies it, so ``p.grad`` is ours to modify, as optimisers and clipping do) and the
    combination is done in place: ``p.grad = c_act * p.grad + c_afp * g_afp``. That saves allocating and
    writing a third full gradient (the out-of-place :func:`combine`), which showed up in ACT's profile.
    Same arithmetic as the general path; on non-finite values ``p.grad`` is reset to None (as it was).
    """
    action_loss.backward(inputs=list(ps), retain_graph=afp_loss.requires_grad)
    g_act: Grads = [p.grad for p in ps]
    g_afp = take_grads(afp_loss, ps, retain_graph=False)
    gram_t = gramian(g_act, g_afp)
    host = torch.cat([losses, gram_t.to(losses.device)]).tolist()  # the one sync
    gram = Gram(*host[2:])
    if not all(math.isfinite(v) for v in host):
        for p in ps:
            p.grad = None  # leave p.grad as it was before the call
        _check_losses(host[:2])
        raise FloatingPointError(f"the gradients are not finite (|g_act|^2={gram.act_act}, |g_afp|^2={gram.afp_afp}); "
                                 "refusing to apply them")
    c_act, c_afp = pcgrad_coefficients(gram, lam, mode)
    # In place only for float32/float64: on the CPU, in-place and out-of-place foreach multiplication of
    # bf16/fp16 round the scalar differently, so low-precision blocks take combine's out-of-place ops.
    low = [i for i, a in enumerate(g_act) if a is not None and a.dtype not in (torch.float32, torch.float64)]
    if low:
        lows = set(low)
        for p in (ps[i] for i in low):
            p.grad = None
        combine([ps[i] for i in low], [g_act[i] for i in low], [g_afp[i] for i in low], c_act, c_afp)
        g_act = [None if i in lows else a for i, a in enumerate(g_act)]
        g_afp = [None if i in lows else f for i, f in enumerate(g_afp)]
    both = [i for i, (a, f) in enumerate(zip(g_act, g_afp)) if a is not None and f is not None]
    only_act = [i for i, (a, f) in enumerate(zip(g_act, g_afp)) if a is not None and f is None]
    only_afp = [i for i, (a, f) in enumerate(zip(g_act, g_afp)) if a is None and f is not None]
    if c_act != 1.0 and (both or only_act):
        torch._foreach_mul_([g_act[i] for i in both + only_act], c_act)  # type: ignore[misc]
    if both:
        torch._foreach_add_([g_act[i] for i in both], [g_afp[i].to(g_act[i].dtype) for i in both],  # type: ignore[misc, union-attr]
                            alpha=c_afp)
    if only_afp:
        for i, g in zip(only_afp, torch._foreach_mul([g_afp[i] for i in only_afp], c_afp)):  # type: ignore[misc]
            ps[i].grad = g.to(ps[i].dtype)
    return _stats(gram, mode)


def afp_backward(
    action_loss: torch.Tensor,
    afp_loss: torch.Tensor | GroundingLoss,
    params: Iterable[torch.nn.Parameter] | Iterable[tuple[str, torch.nn.Parameter]],
    lam: float,
    mode: Mode = "pcgrad",
    route: Route = "two-pass",
) -> PCGradStats:
    """Backward of ``L_act + lam * L_AFP`` with one-sided PCGrad (``mode="pcgrad"``) or plain weighting.

    ``mode="weighted"`` runs a single backward of the weighted sum (the cheap option); ``"pcgrad"``
    needs the two gradients separately: ``route="two-pass"`` (default) runs two backward passes through the
    shared graph, ``route="batched"`` one pass vmapped over the two losses (:func:`take_grads_batched`; the same
    gradients, falls back to two passes where vmap cannot batch the graph). One device sync per call: the losses'
    finiteness and the Gramian come back to the host together. Non-finite losses or gradients raise
    :class:`FloatingPointError` and leave ``p.grad`` untouched.
    """
    afp_loss, lam = _validate(action_loss, afp_loss, lam, mode)
    if route not in ("two-pass", "batched"):
        raise ValueError(f"route must be 'two-pass' or 'batched', got {route!r}")
    ps = _params(params)
    if mode == "weighted" and not _distributed():
        _weighted_backward(action_loss, afp_loss, ps, 1.0, lam)
        return PCGradStats(float("nan"), False, float("nan"), float("nan"), float("nan"))
    return _exact_backward(action_loss, afp_loss, ps, lam, mode, route)[0]


class PCGradSchedule:
    """APPROXIMATE PCGrad: the exact two-gradient step every ``every`` calls, one weighted backward between.

    Exact PCGrad needs two backward passes (``forward + 2 backward``); this option trades exactness for
    about ``forward + (1 + 1/K) backward``. On an exact step (the first call, then every ``every``-th) it
    runs :func:`afp_backward` and stores the projection ratio ``r = g_act . g_afp / |g_act|^2`` (0 when the
    gradients did not conflict). Every other call runs ONE backward of
    ``(1 - lam * r) * L_act + lam * L_afp``: the last exact step's coefficients (``lam`` is taken from the
    call, so a lam schedule still applies). Between exact steps nothing checks that the AFP gradient still
    does not oppose the action gradient -- that is the approximation. ``every=1`` is exact PCGrad.

    Under ``torch.distributed`` the exact steps decide on the global batch (as :func:`afp_backward`), so
    every rank holds the same ratio; the weighted steps average their one gradient across ranks.
    The returned stats of a weighted step carry NaN norms/cosine and ``projected`` of the stored decision;
    :attr:`last_exact` says which kind of step ran.
    """

    def __init__(self, every: int) -> None:
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an integer >= 1 (1 = exact PCGrad every step), got {every!r}")
        self.every = every
        self.calls = 0
        self.ratio: float | None = None  # from the last exact step
        self.projected = False
        self.last_exact = False

    def coefficients(self, lam: float) -> tuple[float, float]:
        """``(c_act, c_afp)`` the next weighted step would use (after at least one exact step)."""
        if self.ratio is None:
            raise RuntimeError("no exact PCGrad step has run yet, so there are no coefficients to reuse")
        return 1.0 - float(lam) * self.ratio, float(lam)

    def backward(
        self,
        action_loss: torch.Tensor,
        afp_loss: torch.Tensor | GroundingLoss,
        params: Iterable[torch.nn.Parameter] | Iterable[tuple[str, torch.nn.Parameter]],
        lam: float,
    ) -> PCGradStats:
        """Accumulate this step's gradient into ``p.grad`` (exact or weighted, see the class docstring)."""
        afp_loss, lam = _validate(action_loss, afp_loss, lam, "pcgrad")
        ps = _params(params)
        exact = self.ratio is None or self.calls % self.every == 0
        if exact:
            stats, ratio = _exact_backward(action_loss, afp_loss, ps, lam, "pcgrad")
            self.ratio, self.projected = ratio, stats.projected
        else:
            c_act, c_afp = self.coefficients(lam)
            _weighted_backward(action_loss, afp_loss, ps, c_act, c_afp)
            nan = float("nan")
            stats = PCGradStats(nan, self.projected, nan, nan, nan)
        self.calls += 1
        self.last_exact = exact
        return stats

    def state_dict(self) -> dict[str, float | int | bool | None]:
        """For checkpoints: a resumed run keeps its place in the K-step cycle and the stored ratio."""
        return {"every": self.every, "calls": self.calls, "ratio": self.ratio, "projected": self.projected}

    def load_state_dict(self, state: dict) -> None:
        if state.get("every") != self.every:
            raise ValueError(f"the saved schedule ran every={state.get('every')}, this one every={self.every}; "
                             "resume with the same every or start a fresh schedule")
        self.calls, self.ratio, self.projected = int(state["calls"]), state["ratio"], bool(state["projected"])


def _check_losses(values: Sequence[float]) -> None:
    for name, v in zip(("action_loss", "afp_loss"), values):
        if not math.isfinite(v):
            raise FloatingPointError(f"{name} is {v}; refusing to back-propagate it")
