import math
import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from hypothesis import given, settings
from hypothesis import strategies as st

from afp import afp_backward, afp_loss


def _two_losses(seed: int, conflict: bool):
    torch.manual_seed(seed)
    p = torch.nn.Parameter(torch.randn(5))
    target_act = torch.randn(5)
    target_afp = -target_act * 2 if conflict else target_act * 0.5 + 0.1
    act = ((p - target_act) ** 2).sum()
    aux = ((p - target_afp) ** 2).sum()
    return p, act, aux


def manual(p, act, aux, lam):
    g_act = torch.autograd.grad(act, p, retain_graph=True)[0]
    g_afp = torch.autograd.grad(aux, p, retain_graph=True)[0]
    dot = g_afp @ g_act
    if dot < 0:
        g_afp = g_afp - dot / (g_act @ g_act) * g_act
    return g_act + lam * g_afp, bool(dot < 0)


@pytest.mark.parametrize("conflict", [True, False])
def test_one_sided_projection_matches_the_paper_rule(conflict):
    p, act, aux = _two_losses(0, conflict)
    expected, proj = manual(p, act, aux, lam=0.7)
    stats = afp_backward(act, aux, [p], lam=0.7)
    assert stats.projected is proj is conflict
    assert torch.allclose(p.grad, expected, atol=1e-6)
    assert (stats.cosine < 0) is conflict


def test_weighted_mode_is_the_plain_sum_and_grads_accumulate():
    p, act, aux = _two_losses(1, True)
    ref = torch.autograd.grad(act + 0.3 * aux, p, retain_graph=True)[0]
    p.grad = torch.ones(5)
    afp_backward(act, aux, [("p", p)], lam=0.3, mode="weighted")
    assert torch.allclose(p.grad, ref + 1)


def test_zero_afp_loss_without_grad_falls_back_to_action_gradient():
    p, act, _ = _two_losses(2, True)
    ref = torch.autograd.grad(act, p, retain_graph=True)[0]
    empty = afp_loss(torch.rand(2, 3, requires_grad=True), torch.zeros(2, 3))
    stats = afp_backward(act, empty, [p], lam=1.0)
    assert torch.allclose(p.grad, ref) and not stats.projected and stats.g_afp_norm == 0


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_losses_are_refused(bad):
    p, act, aux = _two_losses(3, True)
    with pytest.raises(FloatingPointError):
        afp_backward(act * bad, aux, [p], lam=1.0)
    with pytest.raises(ValueError):
        afp_backward(act, aux, [p], lam=-1.0)
    with pytest.raises(ValueError):
        afp_backward(act, aux, [p], lam=1.0, mode="both")


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 100_000), lam=st.floats(0, 10))
def test_projected_afp_gradient_never_opposes_action_gradient(seed, lam):
    g = torch.Generator().manual_seed(seed)
    a, b = torch.nn.Parameter(torch.randn(4, generator=g)), torch.nn.Parameter(torch.randn(3, generator=g))
    ta, _ = torch.randn(4, generator=g), torch.randn(3, generator=g)  # the second draw keeps the seeded stream
    act = ((a - ta) ** 2).sum() + (b ** 2).sum()
    aux = ((a + ta) ** 2).sum() * torch.rand(1, generator=g).item()
    g_act = torch.cat(torch.autograd.grad(act, [a, b], retain_graph=True))
    stats = afp_backward(act, aux, [a, b], lam=lam)
    total = torch.cat([a.grad, b.grad])
    assert torch.isfinite(total).all()
    # after projection, the AFP part has a non-negative component along g_act
    afp_part = (total - g_act) / lam if lam > 1e-6 else None
    if afp_part is not None:
        # float32 rounding of ``total`` (~8 eps |g_act|) is magnified by 1 / lam in ``afp_part``
        rounding = 8 * torch.finfo(torch.float32).eps * g_act.norm() ** 2 / lam
        assert afp_part @ g_act >= -1e-3 * (1 + g_act.norm() * afp_part.norm()) - rounding
    assert -1 - 1e-9 <= stats.cosine <= 1 + 1e-9


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _data():
    torch.manual_seed(0)
    return torch.randn(8, 3), torch.randn(8), torch.randn(8, 3)


def _step(model: torch.nn.Linear, x: torch.Tensor, y: torch.Tensor, z: torch.Tensor):
    act = ((model(x).squeeze(-1) - y) ** 2).mean()
    aux = ((model.weight - z.mean(0)) ** 2).sum() - (model(x).sum() * 0.01)
    return act, aux


def _worker(rank: int, world: int, port: int, out: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        x, y, z = _data()
        torch.manual_seed(1)
        model = torch.nn.Linear(3, 1)
        shard = slice(rank * 4, (rank + 1) * 4)
        act, aux = _step(model, x[shard], y[shard], z)
        stats = afp_backward(act, aux, list(model.parameters()), lam=0.5)
        out[rank] = (model.weight.grad.clone(), model.bias.grad.clone(), stats.projected, stats.cosine)
        model.zero_grad(set_to_none=True)
        act, aux = _step(model, x[shard], y[shard], z)
        batched = afp_backward(act, aux, list(model.parameters()), lam=0.5, route="batched")
        out[f"batched{rank}"] = (model.weight.grad.clone(), model.bias.grad.clone(), batched.projected, batched.cosine)
    finally:
        dist.destroy_process_group()


def test_distributed_two_processes_equal_one_process_on_combined_batch():
    x, y, z = _data()
    torch.manual_seed(1)
    model = torch.nn.Linear(3, 1)
    # Each rank's loss is the mean over its half, so the mean of the two halves' gradients equals the
    # gradient of the full-batch mean; the AFP term's batch part averages the same way.
    act_a, aux_a = _step(model, x[:4], y[:4], z)
    act_b, aux_b = _step(model, x[4:], y[4:], z)
    single = afp_backward((act_a + act_b) / 2, (aux_a + aux_b) / 2, list(model.parameters()), lam=0.5)
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        out = manager.dict()
        mp.start_processes(_worker, args=(2, _free_port(), out), nprocs=2, start_method="spawn", join=True)
        results = dict(out)
    for rank in (0, 1, "batched0", "batched1"):  # both routes decide on the global batch
        wg, bg, projected, cosine = results[rank]
        assert torch.allclose(wg, model.weight.grad, atol=1e-6)
        assert torch.allclose(bg, model.bias.grad, atol=1e-6)
        assert projected == single.projected
        assert abs(cosine - single.cosine) < 1e-6


# -- any autograd graph: aliased, expanded, reused and unused parameters ------------------------------------


def _graph_cases():
    """(name, loss builder) pairs whose gradients autograd returns aliased, expanded or partly missing."""

    def add_square(a, b, c, t):  # AddBackward hands one tensor to both a and b
        return ((a + b) ** 2).sum(), ((a - t) ** 2).sum() + ((a + b + 3 * t) ** 2).sum()

    def add_sum(a, b, c, t):  # SumBackward returns an expanded (stride 0) tensor, shared by a and b
        return (a + b).sum(), -(a + b).sum() * 0.5 + (b * t).sum()

    def used_twice(a, b, c, t):  # a reaches each loss along two paths
        return (a * a).sum() + (a * t).sum() + (b ** 2).sum(), -(a * a * 2).sum() + (a @ t) * 0.3

    def unused(a, b, c, t):  # c reaches no loss, b only the AFP loss
        return ((a - t) ** 2).sum(), ((a + t) ** 2).sum() + (b ** 2).sum() * 0.1

    return [("add_square", add_square), ("add_sum", add_sum), ("used_twice", used_twice), ("unused", unused)]


def _formula(g_act, g_afp, lam, mode):
    """The paper's rule on the flattened float64 gradient vectors (None = zero)."""
    ga = torch.cat([g.double().reshape(-1) for g in g_act])
    gf = torch.cat([g.double().reshape(-1) for g in g_afp])
    dot = ga @ gf
    projected = mode == "pcgrad" and bool(dot < 0) and bool(ga @ ga > 0)
    if projected:
        gf = gf - dot / (ga @ ga) * ga
    return ga + lam * gf, projected


def _leaves(dtype, seed):
    g = torch.Generator().manual_seed(seed)
    a, b, c = (torch.nn.Parameter(torch.randn(4, generator=g).to(dtype)) for _ in range(3))
    return a, b, c, torch.randn(4, generator=g).to(dtype)


@pytest.mark.parametrize("mode", ["pcgrad", "weighted"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("name,build", _graph_cases())
def test_any_graph_matches_the_formula_from_separate_gradients(name, build, dtype, mode):
    lam = 0.7
    a, b, c, t = _leaves(dtype, 5)
    # Reference: each loss's gradient taken on its own, one parameter at a time (no aliasing possible).
    act, aux = build(a, b, c, t)
    ref_act = [torch.autograd.grad(act, p, retain_graph=True, allow_unused=True)[0] for p in (a, b, c)]
    ref_afp = [torch.autograd.grad(aux, p, retain_graph=True, allow_unused=True)[0] for p in (a, b, c)]
    used = [ga is not None or gf is not None for ga, gf in zip(ref_act, ref_afp)]
    zero = torch.zeros(4, dtype=dtype)
    expected, projected = _formula([zero if g is None else g for g in ref_act],
                                   [zero if g is None else g for g in ref_afp], lam, mode)
    act, aux = build(a, b, c, t)
    stats = afp_backward(act, aux, [a, b, c], lam=lam, mode=mode)
    for p, is_used in zip((a, b, c), used):
        assert (p.grad is not None) is is_used, "unused parameters must keep grad None like backward()"
        if p.grad is not None:
            assert p.grad.dtype == dtype
    got = torch.cat([(zero if p.grad is None else p.grad).double() for p in (a, b, c)])
    tol = 1e-5 if dtype == torch.float32 else 2e-2
    assert torch.allclose(got, expected, rtol=tol, atol=tol * (1 + expected.abs().max())), (got, expected)
    if mode == "pcgrad":
        assert stats.projected is projected
        assert math.isfinite(stats.cosine) and isinstance(stats.dot, float)
    # The adopted gradients own their storage: no two parameters share memory.
    ptrs = [p.grad.data_ptr() for p in (a, b, c) if p.grad is not None]
    assert len(set(ptrs)) == len(ptrs)


def test_the_cases_include_real_projections_and_aliasing():
    """Guard the case list itself: some project, and autograd really aliases their gradients."""
    a, b, c, t = _leaves(torch.float32, 5)
    cases = dict(_graph_cases())
    ga, gb = torch.autograd.grad(cases["add_sum"](a, b, c, t)[0], [a, b])
    assert ga.data_ptr() == gb.data_ptr() and ga.stride() == (0,)
    ga, gb = torch.autograd.grad(cases["add_square"](a, b, c, t)[0], [a, b])
    assert ga is gb
    n_proj = 0
    for _, build in _graph_cases():
        a, b, c, t = _leaves(torch.float32, 5)
        n_proj += afp_backward(*build(a, b, c, t), [a, b, c], lam=0.7).projected
    assert 1 <= n_proj < 4


def test_bf16_gradient_dots_are_accumulated_in_float32():
    """2**14 products of 1 in bf16 would stall at 256; the Gramian must count them all."""
    p = torch.nn.Parameter(torch.ones(2**14, dtype=torch.bfloat16))
    act = p.sum()
    aux = -(p * 0.5).sum()
    stats = afp_backward(act, aux, [p], lam=1.0)
    assert stats.g_act_norm == pytest.approx(2**7)
    assert stats.dot == pytest.approx(-(2**13))
    assert stats.projected and p.grad.dtype == torch.bfloat16
    # projected: g_afp - (dot / |g_act|^2) g_act = -0.5 + 0.5 = 0, so grad = g_act
    assert torch.equal(p.grad, torch.ones_like(p))


def test_accumulates_into_existing_grads_and_keeps_none_for_unused():
    a, b, c, t = _leaves(torch.float32, 7)
    act, aux = ((a - t) ** 2).sum(), ((a + t) ** 2).sum()
    g_act = torch.autograd.grad(act, a, retain_graph=True)[0]
    g_afp = torch.autograd.grad(aux, a, retain_graph=True)[0]
    expected, _ = _formula([g_act], [g_afp], 2.0, "pcgrad")
    a.grad = torch.full((4,), 3.0)
    afp_backward(act, aux, [a, b, c], lam=2.0)
    assert torch.allclose(a.grad.double(), expected + 3.0, atol=1e-5)
    assert b.grad is None and c.grad is None


def test_non_finite_gradients_are_refused_and_grads_left_untouched():
    p = torch.nn.Parameter(torch.tensor([0.0, 1.0]))
    act = (p ** 2).sum()
    aux = torch.sqrt(p).sum()  # finite value, infinite gradient at 0
    with pytest.raises(FloatingPointError, match="not finite"):
        afp_backward(act, aux, [p], lam=1.0)
    assert p.grad is None


def test_building_blocks_compose_to_one_weighted_backward():
    """pcgrad_coefficients applied as loss weights in ONE backward give afp_backward's gradient."""
    from afp.pcgrad import Gram, gramian, pcgrad_coefficients, take_grads

    a, b, c, t = _leaves(torch.float32, 5)
    act, aux = dict(_graph_cases())["add_square"](a, b, c, t)
    ps = [a, b, c]
    gram = Gram(*gramian(take_grads(act, ps, True), take_grads(aux, ps, True)).tolist())
    c_act, c_afp = pcgrad_coefficients(gram, 0.7)
    (c_act * act + c_afp * aux).backward(retain_graph=True)
    one_pass = [None if p.grad is None else p.grad.clone() for p in ps]
    for p in ps:
        p.grad = None
    afp_backward(act, aux, ps, lam=0.7)
    for x, y in zip(one_pass, [p.grad for p in ps]):
        assert (x is None) == (y is None)
        if x is not None:
            assert torch.allclose(x, y, atol=1e-5)


def test_combine_in_small_chunks_gives_the_same_gradient_and_consumes_the_inputs():
    from afp.pcgrad import combine, take_grads

    torch.manual_seed(0)
    ps = [torch.nn.Parameter(torch.randn(n)) for n in (3, 5, 2, 7)]
    act = sum((p ** 2).sum() for p in ps[:3])
    aux = sum((p * 3).sum() for p in ps[1:])
    ga, gf = take_grads(act, ps, True), take_grads(aux, ps, True)
    whole = [torch.zeros(p.shape) for p in ps]
    for w, a, f in zip(whole, ga, gf):
        w += (0 if a is None else 0.5 * a) + (0 if f is None else 2.0 * f)
    combine(ps, ga, gf, 0.5, 2.0, consume=True, chunk_bytes=12)  # about one block per chunk
    assert all(g is None for g in ga + gf)
    for p, w in zip(ps, whole):
        assert torch.allclose(p.grad, w)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("name,build", _graph_cases())
def test_in_place_route_equals_the_general_route_bit_for_bit(name, build, dtype):
    """With every p.grad None afp_backward combines in place in p.grad; with grads present it takes the
    general out-of-place route. Adding into zero grads must give the very same bits."""
    lam = 0.7
    a, b, c, t = _leaves(dtype, 5)
    afp_backward(*build(a, b, c, t), [a, b, c], lam=lam)  # in-place route (grads None)
    fast = [None if p.grad is None else p.grad.clone() for p in (a, b, c)]
    for p in (a, b, c):
        p.grad = torch.zeros_like(p)
    afp_backward(*build(a, b, c, t), [a, b, c], lam=lam)  # general route (grads present)
    for f, p in zip(fast, (a, b, c)):
        assert torch.equal(torch.zeros_like(p) if f is None else f, p.grad)


def test_gramian_of_many_small_and_large_mixed_blocks_equals_float64_reference():
    """Small blocks are concatenated per dtype before their dots; the result must still be the exact Gramian."""
    from afp.pcgrad import _SMALL_BLOCK, gramian

    g = torch.Generator().manual_seed(3)
    shapes = [(7,), (3, 5), (_SMALL_BLOCK + 11,), (2,), (1,), (4, 4), (_SMALL_BLOCK,)]
    dtypes = [torch.float32, torch.bfloat16, torch.float32, torch.float64, torch.bfloat16, torch.float32, torch.float32]
    g_act, g_afp = [], []
    for i, (shape, dt) in enumerate(zip(shapes, dtypes)):
        a = torch.randn(shape, generator=g).to(dt)
        f = torch.randn(shape, generator=g).to(dt)
        g_act.append(None if i == 3 else a)  # act-only, afp-only and shared small blocks all occur
        g_afp.append(None if i in (4, 5) else f)
    got = gramian(g_act, g_afp)
    zero = [torch.zeros(s, dtype=torch.float64) for s in shapes]
    fa = torch.cat([(z if x is None else x.double()).reshape(-1) for z, x in zip(zero, g_act)])
    ff = torch.cat([(z if x is None else x.double()).reshape(-1) for z, x in zip(zero, g_afp)])
    ref = torch.stack([fa @ fa, fa @ ff, ff @ ff])
    assert got.dtype == torch.float64
    assert torch.allclose(got, ref, rtol=1e-5, atol=1e-3)
    assert gramian([None, None], [None, None]).tolist() == [0.0, 0.0, 0.0]


def test_post_accumulate_grad_hooks_never_see_the_action_gradient_alone():
    """The in-place route runs backward(), which fires these hooks; parameters with hooks take the general route."""
    p, act, aux = _two_losses(4, True)
    expected, _ = manual(p, act, aux, lam=0.7)
    seen = []
    p.register_post_accumulate_grad_hook(lambda t: seen.append(t.grad.clone()))
    afp_backward(act, aux, [p], lam=0.7)
    assert seen == [] and torch.allclose(p.grad, expected, atol=1e-6)


# -- the batched route: one backward vmapped over the two losses -------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("name,build", _graph_cases())
def test_batched_route_equals_two_passes(name, build, dtype):
    """Same gradients, None-ness and decision as the two-pass route on the aliasing / unused cases."""
    lam = 0.7
    a, b, c, t = _leaves(dtype, 5)
    ref = afp_backward(*build(a, b, c, t), [a, b, c], lam=lam)
    want = [None if p.grad is None else p.grad.clone() for p in (a, b, c)]
    for p in (a, b, c):
        p.grad = None
    got = afp_backward(*build(a, b, c, t), [a, b, c], lam=lam, route="batched")
    assert got.projected is ref.projected
    assert got.cosine == pytest.approx(ref.cosine, rel=1e-6, abs=1e-9)
    tol = 1e-6 if dtype == torch.float32 else 1e-2
    for w, p in zip(want, (a, b, c)):
        assert (w is None) == (p.grad is None)
        if w is not None:
            assert p.grad.dtype == dtype and torch.allclose(p.grad.double(), w.double(), rtol=tol, atol=tol)


def test_batched_route_on_a_network_equals_two_passes():
    """A small MLP with a shared trunk (the shape of our hosts: both losses through the same layers)."""
    nets = []
    for route in ("two-pass", "batched"):
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.GELU(), torch.nn.LayerNorm(16), torch.nn.Linear(16, 3))
        x, y = torch.randn(10, 6), torch.randn(10, 3)
        h = net[:3](x)
        act = ((net[3](h) - y) ** 2).mean()
        aux = -((net[3](h) - y) ** 2).mean() * 0.3 + h.softmax(-1)[:, 0].mean()
        stats = afp_backward(act, aux, net.named_parameters(), lam=0.5, route=route)
        nets.append((stats, [p.grad for p in net.parameters()]))
    (s1, g1), (s2, g2) = nets
    assert s1.projected and s2.projected and s1.dot == pytest.approx(s2.dot, rel=1e-5)
    for x, y in zip(g1, g2):
        assert torch.allclose(x, y, rtol=1e-5, atol=1e-7)


class _NoVmap(torch.autograd.Function):
    """A backward with data-dependent control flow, which vmap refuses: the batched route cannot run through it."""

    @staticmethod
    def forward(ctx, x):
        return x * 2

    @staticmethod
    def backward(ctx, g):
        return g * 2 if bool((g != 0).any()) else g


def test_batched_route_falls_back_to_two_passes_with_a_warning():
    from afp import pcgrad

    a, b, c, t = _leaves(torch.float32, 9)

    def build():
        h = _NoVmap.apply(a)
        return ((h - t) ** 2).sum(), -((h + b) ** 2).sum()

    afp_backward(*build(), [a, b], lam=0.7)
    want = [a.grad.clone(), b.grad.clone()]
    a.grad = b.grad = None
    with pytest.warns(UserWarning, match="two backward passes"):
        afp_backward(*build(), [a, b], lam=0.7, route="batched")
    assert pcgrad._BATCHED_OK[(id(a), id(b))] is False
    assert torch.equal(a.grad, want[0]) and torch.equal(b.grad, want[1])
    a.grad = b.grad = None
    afp_backward(*build(), [a, b], lam=0.7, route="batched")  # remembered: no second try, no warning
    assert torch.equal(a.grad, want[0])
    with pytest.raises(ValueError, match="route"):
        afp_backward(*build(), [a, b], lam=0.7, route="vmap")  # type: ignore[arg-type]


def test_gramian_of_stacked_blocks_equals_gramian():
    """The batched route's [2, n] @ [n, 2] Gramian (large, small, bf16, float64 and expanded blocks)."""
    from afp.pcgrad import _SMALL_BLOCK, gramian, gramian_stacked

    g = torch.Generator().manual_seed(4)
    blocks = [torch.randn(2, *s, generator=g).to(dt) for s, dt in
              [((7,), torch.float32), ((_SMALL_BLOCK + 5,), torch.float32), ((3, 4), torch.bfloat16),
               ((6,), torch.float64)]]
    blocks.append(torch.randn(2, 1, generator=g).expand(2, 9))  # stride-0 rows, as autograd returns for sums
    got = gramian_stacked(blocks + [None])
    ref = gramian([b[0] for b in blocks] + [None], [b[1] for b in blocks] + [None])
    assert got.dtype == torch.float64 and torch.allclose(got, ref, rtol=1e-5, atol=1e-4)
