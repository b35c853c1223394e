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
    ta, tb = torch.randn(4, generator=g), torch.randn(3, generator=g)
    act = ((a - ta) ** 2).sum() + (b ** 2).sum()
    aux = ((a + ta) ** 2).sum() * torch.rand(1, generator=g).item()
    g_act = torch.cat(torch.autograd.grad(act, [a, b], retain_graph=True))
    stats = afp_backward(act, aux, [a, b], lam=lam)
    total = torch.cat([a.grad, b.grad])
    assert torch.isfinite(total).all()
    # after projection, the AFP part has a non-negative component along g_act
    afp_part = (total - g_act) / lam if lam > 1e-6 else None
    if afp_part is not None:
        assert afp_part @ g_act >= -1e-3 * (1 + g_act.norm() * afp_part.norm())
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
    for rank in (0, 1):
        wg, bg, projected, cosine = results[rank]
        assert torch.allclose(wg, model.weight.grad, atol=1e-6)
        assert torch.allclose(bg, model.bias.grad, atol=1e-6)
        assert projected == single.projected
        assert abs(cosine - single.cosine) < 1e-6
