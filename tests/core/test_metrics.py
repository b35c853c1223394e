import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from afp.metrics import emd, soft_iou
from afp.protocol import TokenGrid, ViewGrid


def test_soft_iou_values():
    m = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    assert soft_iou(torch.tensor([[2.0, 2.0, 0.0, 0.0]]), m).item() == pytest.approx(1.0)  # rescaled by max
    assert soft_iou(torch.tensor([[0.0, 0.0, 5.0, 5.0]]), m).item() == pytest.approx(0.0)
    assert soft_iou(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), m).item() == pytest.approx(0.5)
    x = torch.tensor([[0.5, 0.5]])
    y = torch.tensor([[1.0, 0.0]])
    assert soft_iou(x, y, rescale="none").item() == pytest.approx(0.5 / (1.5 + 0.5 - 0.5))


def test_emd_point_masses_move_by_cell_distance():
    a = torch.zeros(1, 16)
    m = torch.zeros(1, 16)
    a[0, 0] = 1.0
    m[0, 3] = 1.0  # same row, 3 cells right
    assert emd(a, m, (4, 4)).item() == pytest.approx(3.0)
    m = torch.zeros(1, 16)
    m[0, 5] = 1.0  # one down, one right
    assert emd(a, m, (4, 4)).item() == pytest.approx(math.sqrt(2))
    assert emd(m, m, (4, 4)).item() == pytest.approx(0.0, abs=1e-12)


def _lp_emd(a, b, rows, cols):
    r, c = np.divmod(np.arange(rows * cols), cols)
    pts = np.stack([r, c], 1).astype(float)
    cost = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1))
    n = rows * cols
    a_eq = np.zeros((2 * n, n * n))
    for i in range(n):
        a_eq[i, i * n : (i + 1) * n] = 1
        a_eq[n + i, i::n] = 1
    b = b * (a.sum() / b.sum())
    # the last marginal constraint is implied by the others; dropping it keeps the LP well posed
    res = linprog(cost.ravel(), A_eq=a_eq[:-1], b_eq=np.concatenate([a, b])[:-1], bounds=(0, None), method="highs")
    assert res.status == 0, res.message
    return res.fun


@settings(max_examples=15, deadline=None)
@given(rows=st.integers(1, 4), cols=st.integers(1, 4), seed=st.integers(0, 10_000))
def test_emd_equals_an_independent_linear_program(rows, cols, seed):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(1, rows * cols, generator=g) + 1e-3
    m = torch.rand(1, rows * cols, generator=g) + 1e-3
    ours = emd(a, m, (rows, cols)).item()
    ad, md = a.double(), m.double()
    ref = _lp_emd((ad / ad.sum()).numpy()[0], (md / md.sum()).numpy()[0], rows, cols)
    assert ours == pytest.approx(ref, rel=1e-6, abs=1e-9)


def test_emd_is_per_view_and_skips_empty_views():
    g = TokenGrid((ViewGrid("a", 0, 1, 3), ViewGrid("b", 3, 1, 2)))
    a = torch.tensor([[1.0, 0, 0, 1.0, 0.0]])
    m = torch.tensor([[0.0, 0, 1.0, 0.0, 0.0]])  # view b's mask is empty -> only view a counts
    assert emd(a, m, g).item() == pytest.approx(2.0)
    assert math.isnan(emd(a, torch.zeros(1, 5), g).item())


@settings(max_examples=40, deadline=None)
@given(b=st.integers(1, 3), n=st.integers(1, 25), seed=st.integers(0, 10_000), zero=st.booleans())
def test_metric_properties(b, n, seed, zero):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(b, n, generator=g) * (0 if zero else 1)
    m = torch.rand(b, n, generator=g)
    s = soft_iou(a, m)
    assert torch.isfinite(s).all() and (s >= 0).all() and (s <= 1 + 1e-9).all()
    e = emd(a + 1e-6, m, (1, n))
    assert torch.isfinite(e).all() and (e >= -1e-9).all() and (e <= n).all()


@pytest.mark.parametrize("fn", [soft_iou, lambda a, m: emd(a, m, (2, 2))])
def test_metrics_reject_bad_shapes_and_values(fn):
    with pytest.raises(ValueError):
        fn(torch.rand(2, 4), torch.rand(2, 5))
    with pytest.raises(ValueError):
        fn(torch.full((1, 4), float("nan")), torch.rand(1, 4))
    with pytest.raises(ValueError):
        fn(-torch.rand(1, 4), torch.rand(1, 4))
