"""PCGradSchedule: the approximate K-step option (exact PCGrad every K steps, one weighted backward between)."""

import pytest
import torch

from afp.pcgrad import PCGradSchedule, afp_backward


class _CountBackward(torch.autograd.Function):
    """Identity whose backward counts how often autograd runs through the shared trunk."""

    calls = 0

    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        _CountBackward.calls += 1
        return g


def _model(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.Tanh(), torch.nn.Linear(6, 3))


def _losses(model: torch.nn.Module, step: int):
    """Action and AFP losses through a shared trunk; the AFP target opposes the action target (conflicts)."""
    g = torch.Generator().manual_seed(100 + step)
    x, y = torch.randn(8, 4, generator=g), torch.randn(8, 3, generator=g)
    h = _CountBackward.apply(model[1](model[0](x)))
    out = model[2](h)
    act = ((out - y) ** 2).mean()
    afp = ((out + 2 * y) ** 2).mean() + 0.1 * h.square().mean()
    return act, afp


def _grads(model):
    return [p.grad.clone() for p in model.parameters()]


def test_every_one_equals_afp_backward_exactly():
    a, b = _model(), _model()
    sched = PCGradSchedule(every=1)
    for step in range(4):
        s1 = sched.backward(*_losses(a, step), a.named_parameters(), lam=0.6)
        s2 = afp_backward(*_losses(b, step), b.named_parameters(), lam=0.6)
        assert sched.last_exact and s1 == s2
        for x, y in zip(_grads(a), _grads(b)):
            assert torch.equal(x, y)
        a.zero_grad(set_to_none=True)
        b.zero_grad(set_to_none=True)


def test_k3_runs_one_backward_between_exact_steps_with_the_stored_coefficients():
    model, lam = _model(1), 0.8
    ps = list(model.parameters())
    sched = PCGradSchedule(every=3)
    stored = None
    kinds, projected = [], []
    for step in range(7):
        act, afp = _losses(model, step)
        # reference gradients taken separately on the same graph (before the schedule's backward)
        g_act = torch.autograd.grad(act, ps, retain_graph=True)
        g_afp = torch.autograd.grad(afp, ps, retain_graph=True)
        _CountBackward.calls = 0
        stats = sched.backward(act, afp, ps, lam=lam)
        kinds.append(sched.last_exact)
        flat_a, flat_f = torch.cat([g.flatten() for g in g_act]), torch.cat([g.flatten() for g in g_afp])
        if step % 3 == 0:
            assert sched.last_exact and _CountBackward.calls == 2  # the two-gradient step
            dot = float(flat_a @ flat_f)
            projected.append(dot < 0)
            ratio = dot / float(flat_a @ flat_a) if dot < 0 else 0.0
            assert sched.ratio == pytest.approx(ratio, rel=1e-5)
            stored = (1 - lam * ratio, lam)
            assert stats.projected is (dot < 0)
        else:
            assert not sched.last_exact and _CountBackward.calls == 1  # ONE weighted backward
            assert sched.coefficients(lam) == pytest.approx(stored)
        expected = [stored[0] * a + stored[1] * f for a, f in zip(g_act, g_afp)]
        for p, e in zip(ps, expected):
            assert torch.allclose(p.grad, e, atol=1e-6)
        if step % 3:
            # and the stored coefficients are not this step's own: exact PCGrad would differ here
            dot = float(flat_a @ flat_f)
            own = 1 - lam * dot / float(flat_a @ flat_a) if dot < 0 else 1.0
            assert own != pytest.approx(stored[0], rel=1e-4)
        model.zero_grad(set_to_none=True)
    assert kinds == [True, False, False, True, False, False, True]
    assert any(projected)  # the case includes real projections


def test_state_round_trip_and_bad_input():
    model = _model(2)
    sched = PCGradSchedule(every=4)
    for step in range(2):
        sched.backward(*_losses(model, step), model.parameters(), lam=0.5)
    resumed = PCGradSchedule(every=4)
    resumed.load_state_dict(sched.state_dict())
    assert resumed.state_dict() == sched.state_dict()
    resumed.backward(*_losses(model, 2), model.parameters(), lam=0.5)
    assert not resumed.last_exact  # keeps its place in the cycle
    with pytest.raises(ValueError, match="every"):
        PCGradSchedule(every=2).load_state_dict(sched.state_dict())
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="every must be"):
            PCGradSchedule(every=bad)  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="no exact"):
        PCGradSchedule(every=2).coefficients(0.5)
    act, afp = _losses(model, 3)
    with pytest.raises(FloatingPointError):
        resumed.backward(act * float("nan"), afp, model.parameters(), lam=0.5)


# -- the trainer's afp.pcgrad_every ------------------------------------------------------------------------------


def _act_cfg(dataset, out, steps: int, *extra: str):
    from afp.config import load_config

    tiny = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4"]
    return load_config(options={"adapter": "act", "dataset": str(dataset), "output_dir": str(out), "steps": steps,
                                "batch_size": 4}, sets=[*tiny, "afp.lam=10", "log_every=1", "save_every=3", *extra])


def test_trainer_kstep_runs_its_cycle_and_resumes_in_it(toy_dataset, tmp_path):
    """afp.pcgrad_every=3 in the trainer: exact steps (1, 4) log the cosine, the weighted steps between do not;
    a run stopped at step 4 (mid-cycle) and resumed ends bit for bit where the straight run ends."""
    import json

    from safetensors.torch import load_file

    from afp.trainer import finetune

    def weights(out):
        return load_file(str(out / "checkpoints" / "step_00000005" / "trainable.safetensors"))

    straight, split = tmp_path / "k3", tmp_path / "split"
    finetune(_act_cfg(toy_dataset, straight, 5, "afp.pcgrad_every=3"), progress=False)
    rows = [json.loads(x) for x in (straight / "log.jsonl").read_text().splitlines()]
    assert ["cosine" in r for r in rows] == [True, False, False, True, False]
    assert all("projection_rate" in r for r in rows)  # weighted steps report the decision they reuse
    assert finetune(_act_cfg(toy_dataset, split, 5, "afp.pcgrad_every=3"), progress=False, stop_after=4).interrupted
    finetune(_act_cfg(toy_dataset, split, 5, "afp.pcgrad_every=3"), progress=False, resume=True)
    a, b = weights(straight), weights(split)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("extra,match", [(["afp.pcgrad_every=0"], "pcgrad_every"),
                                         (["afp.pcgrad_every=4", "afp.mode=weighted"], "mode=pcgrad only"),
                                         (["afp.pcgrad_every=4", "grad_accum=2"], "grad_accum")])
def test_kstep_config_errors_name_the_fix(tmp_path, extra, match):
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=match):
        _act_cfg(tmp_path, tmp_path / "out", 2, *extra)
