"""Property tests of the numerical core against independent formulas: pooling, L_AFP, PCGrad, metrics, mask store.

Each property is checked against a separate computation (exact fractions, float64 numpy, analytic
gradients), not against the code's own helpers. They complement the per-module hypothesis tests in
``test_grounding.py``, ``test_metrics.py`` and ``test_pcgrad.py`` (ranges, finiteness, LP-exact EMD).
Case counts come from the hypothesis profile (``tests/conftest.py``): ``ci`` by default (fast),
``long`` (10,000 cases per test) with ``AFP_HYPOTHESIS_PROFILE=long`` or ``pytest --hypothesis-profile=long``.
"""

from __future__ import annotations

import tempfile
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from afp import afp_loss, pool_mask_to_grid
from afp.mask_store import MaskStore, MaskStoreError
from afp.metrics import emd, soft_iou
from afp.pcgrad import Gram, combine, gramian, pcgrad_coefficients
from afp.protocol import TokenGrid, ViewGrid

seeds = st.integers(0, 2**31 - 1)


def _grid(*shapes: tuple[int, int]) -> TokenGrid:
    views, start = [], 0
    for i, (r, c) in enumerate(shapes):
        views.append(ViewGrid(f"observation.images.cam{i}", start, r, c))
        start += r * c
    return TokenGrid(tuple(views))


# -- pooling ---------------------------------------------------------------------------------------------
def _exact_cell_means(m: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Area average of each cell with exact rational overlaps (pixel y covers [y, y+1))."""
    h, w = m.shape

    def weights(n_in: int, n_out: int) -> list[list[Fraction]]:
        out = []
        for i in range(n_out):
            lo, hi = Fraction(i * n_in, n_out), Fraction((i + 1) * n_in, n_out)
            out.append([max(Fraction(0), min(hi, y + 1) - max(lo, Fraction(y))) / (hi - lo) for y in range(n_in)])
        return out

    wr, wc = weights(h, rows), weights(w, cols)
    res = np.zeros((rows, cols))
    for i in range(rows):
        for j in range(cols):
            res[i, j] = sum(float(wr[i][y] * wc[j][x]) * m[y, x] for y in range(h) for x in range(w)
                            if wr[i][y] and wc[j][x])
    return res.reshape(-1)


@given(h=st.integers(1, 9), w=st.integers(1, 9), rows=st.integers(1, 5), cols=st.integers(1, 5), seed=seeds)
def test_pooling_equals_exact_rational_area_average(h, w, rows, cols, seed):
    m = np.random.default_rng(seed).random((h, w))
    out = pool_mask_to_grid([torch.from_numpy(m)[None]], _grid((rows, cols)))[0].double().numpy()
    np.testing.assert_allclose(out, _exact_cell_means(m, rows, cols), atol=2e-6)


@given(h=st.integers(1, 24), w=st.integers(1, 24), shapes=st.lists(st.tuples(st.integers(1, 6), st.integers(1, 6)),
       min_size=1, max_size=3), b=st.integers(1, 3), alpha=st.floats(0, 1), seed=seeds)
def test_pooling_is_linear_monotone_and_concatenates_views(h, w, shapes, b, alpha, seed):
    rng = np.random.default_rng(seed)
    grid = _grid(*shapes)
    m1 = [torch.from_numpy(rng.random((b, h, w))).float() for _ in shapes]
    m2 = [torch.from_numpy(rng.random((b, h, w))).float() for _ in shapes]
    p1, p2 = pool_mask_to_grid(m1, grid), pool_mask_to_grid(m2, grid)
    mix = pool_mask_to_grid([alpha * x + (1 - alpha) * y for x, y in zip(m1, m2)], grid)
    assert torch.allclose(mix, alpha * p1 + (1 - alpha) * p2, atol=1e-5)
    hi = pool_mask_to_grid([torch.maximum(x, y) for x, y in zip(m1, m2)], grid)
    assert (hi >= torch.maximum(p1, p2) - 1e-6).all()
    # views in grid order, each pooled on its own; a mapping by short camera name gives the same
    per_view = torch.cat([pool_mask_to_grid([m], _grid(s)) for m, s in zip(m1, shapes)], dim=1)
    assert torch.equal(p1, per_view)
    by_name = {f"cam{i}": m for i, m in enumerate(m1)}
    assert torch.equal(pool_mask_to_grid(by_name, grid), p1)


# -- L_AFP -----------------------------------------------------------------------------------------------
def _loss_formula(a: np.ndarray, w: np.ndarray, eps: float) -> tuple[float, np.ndarray, int]:
    """Mean over kept samples of ||a/sum a - w/sum w||^2, and its analytic gradient d/da."""
    keep = (w.sum(1) >= eps) & (a.sum(1) > 0)
    grad = np.zeros_like(a)
    if not keep.any():
        return 0.0, grad, 0
    n = keep.sum()
    total = 0.0
    for i in np.flatnonzero(keep):
        s = a[i].sum()
        d = a[i] / s - w[i] / w[i].sum()
        total += (d ** 2).sum()
        grad[i] = (2 * d / s - 2 * (d * a[i]).sum() / s ** 2) / n
    return total / n, grad, int(n)


@given(b=st.integers(1, 6), n=st.integers(1, 40), seed=seeds, empty=st.floats(0, 1), zero_att=st.floats(0, 1))
def test_loss_and_gradient_equal_the_formula(b, n, seed, empty, zero_att):
    rng = np.random.default_rng(seed)
    a = rng.random((b, n)) * (rng.random((b, 1)) >= zero_att)
    w = rng.random((b, n)) * (rng.random((b, 1)) >= empty)
    want, want_grad, used = _loss_formula(a, w, 0.01)
    at = torch.from_numpy(a).requires_grad_()
    gl = afp_loss(at, torch.from_numpy(w))
    assert gl.n_used == used
    assert gl.loss.item() == pytest.approx(want, rel=1e-9, abs=1e-12)
    if used:
        gl.loss.backward()
        np.testing.assert_allclose(at.grad.numpy(), want_grad, rtol=1e-7, atol=1e-10)
    else:
        assert not gl.loss.requires_grad


@given(b=st.integers(1, 4), n=st.integers(1, 30), layers=st.integers(1, 4), k=st.floats(1e-3, 1e3), seed=seeds)
def test_loss_is_scale_invariant_zero_at_the_mask_and_layer_consistent(b, n, layers, k, seed):
    rng = np.random.default_rng(seed)
    a = torch.from_numpy(rng.random((b, n)) + 1e-3)
    w = torch.from_numpy(rng.random((b, n)) + 1e-3)
    base = afp_loss(a, w).loss.item()
    assert afp_loss(a * k, w).loss.item() == pytest.approx(base, rel=1e-9, abs=1e-15)
    assert afp_loss(a, w * k if (w * k).sum(1).min() >= 0.01 else w).loss.item() == pytest.approx(base, rel=1e-9, abs=1e-15)
    assert afp_loss(w.clone(), w).loss.item() == pytest.approx(0.0, abs=1e-15)
    same = a[None].expand(layers, b, n)
    assert afp_loss(same, w, per_layer=True).loss.item() == pytest.approx(base, rel=1e-9, abs=1e-15)
    assert afp_loss(same, w).loss.item() == pytest.approx(base, rel=1e-9, abs=1e-15)


# -- PCGrad ----------------------------------------------------------------------------------------------
@st.composite
def _grad_blocks(draw):
    """Parameter blocks (sizes, dtypes) with gradients from either loss or both or neither."""
    sizes = draw(st.lists(st.integers(1, 12), min_size=1, max_size=6))
    kinds = draw(st.lists(st.sampled_from(["both", "act", "afp", "none"]), min_size=len(sizes), max_size=len(sizes)))
    return sizes, kinds, draw(seeds), draw(st.floats(0, 20)), draw(st.sampled_from(["pcgrad", "weighted"])), \
        draw(st.booleans()), draw(st.booleans())


@given(_grad_blocks())
def test_gramian_coefficients_and_combine_equal_the_pcgrad_formula(case):
    sizes, kinds, seed, lam, mode, conflict, accumulate = case
    rng = np.random.default_rng(seed)
    ga = [rng.standard_normal(s) if k in ("both", "act") else None for s, k in zip(sizes, kinds)]
    gf = [rng.standard_normal(s) if k in ("both", "afp") else None for s, k in zip(sizes, kinds)]
    if conflict:  # push the AFP gradient against the action gradient where both exist
        gf = [None if f is None else (f - 3 * a if a is not None else f) for a, f in zip(ga, gf)]
    va = np.concatenate([a if a is not None else np.zeros(s) for a, s in zip(ga, sizes)])
    vf = np.concatenate([f if f is not None else np.zeros(s) for f, s in zip(gf, sizes)])
    t = [None if x is None else torch.from_numpy(x).float() for x in ga]
    u = [None if x is None else torch.from_numpy(x).float() for x in gf]
    # float64 dots of the float32 gradients
    ta = np.concatenate([x.double().numpy() if x is not None else np.zeros(s) for x, s in zip(t, sizes)])
    tf = np.concatenate([x.double().numpy() if x is not None else np.zeros(s) for x, s in zip(u, sizes)])
    g = gramian(t, u)
    assert g.dtype == torch.float64
    np.testing.assert_allclose(g.numpy(), [ta @ ta, ta @ tf, tf @ tf], rtol=1e-5, atol=1e-6)
    gram = Gram(*map(float, g))
    c_act, c_afp = pcgrad_coefficients(gram, lam, mode)
    if mode == "pcgrad" and ta @ tf < 0 and ta @ ta > 0:
        want = va + lam * (vf - (ta @ tf) / (ta @ ta) * va)
    else:
        want = va + lam * vf
    params = [torch.zeros(s, requires_grad=True) for s in sizes]
    prior = [torch.from_numpy(rng.standard_normal(s)).float() if accumulate else None for s in sizes]
    for p, q in zip(params, prior):
        p.grad = None if q is None else q.clone()
    combine(params, t, u, c_act, c_afp)
    got, exp = [], []
    for p, q, k, s, start in zip(params, prior, kinds, sizes, np.cumsum([0, *sizes[:-1]])):
        if k == "none" and q is None:
            assert p.grad is None  # like backward(): an unused parameter keeps None
            continue
        got.append(p.grad.double().numpy())
        exp.append(want[start : start + s] + (0 if q is None else q.double().numpy()))
    if got:
        scale = 1 + np.abs(np.concatenate(exp)).max()
        np.testing.assert_allclose(np.concatenate(got), np.concatenate(exp), atol=2e-5 * scale * (1 + lam))
    if mode == "pcgrad" and not accumulate and ta @ ta > 0:
        # the projected AFP part never opposes the action gradient
        assert (want - va) @ va >= -1e-6 * (1 + np.abs(want).max() * np.abs(va).max() * len(va))


# -- metrics ---------------------------------------------------------------------------------------------
@given(shape=st.tuples(st.integers(1, 4), st.integers(1, 30)), seed=seeds, binary=st.booleans(),
       rescale=st.sampled_from(["none", "max", "minmax"]))
def test_soft_iou_equals_the_formula(shape, seed, binary, rescale):
    rng = np.random.default_rng(seed)
    a, m = rng.random(shape), rng.random(shape)
    if binary:
        m = (m > 0.5).astype(np.float64)
    x = a.copy()
    if rescale != "none":
        lo = x.min(-1, keepdims=True) if rescale == "minmax" else 0.0
        span = x.max(-1, keepdims=True) - lo
        x = np.where(span > 0, (x - lo) / np.where(span > 0, span, 1), 0.0)
    inter, union = (x * m).sum(-1), (x + m - x * m).sum(-1)
    want = np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)
    got = soft_iou(torch.from_numpy(a), torch.from_numpy(m), rescale=rescale).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    if rescale == "none":
        assert np.allclose(soft_iou(torch.from_numpy(m), torch.from_numpy(a), rescale="none").numpy(), got)
    if binary and m.sum(-1).min() > 0:
        assert np.allclose(soft_iou(torch.from_numpy(m), torch.from_numpy(m), rescale="none").numpy(), 1.0)


@given(rows=st.integers(1, 4), cols=st.integers(1, 4), seed=seeds, k=st.floats(1e-3, 1e3), shift=st.integers(0, 3))
def test_emd_is_a_scale_invariant_metric(rows, cols, seed, k, shift):
    rng = np.random.default_rng(seed)
    n = rows * cols
    a, b, c = (torch.from_numpy(rng.random((1, n)) + 1e-3) for _ in range(3))
    ab, ba = emd(a, b, (rows, cols)).item(), emd(b, a, (rows, cols)).item()
    assert ab == pytest.approx(ba, rel=1e-7, abs=1e-9) and ab >= -1e-12
    assert emd(a * k, b, (rows, cols)).item() == pytest.approx(ab, rel=1e-6, abs=1e-9)
    assert emd(a, a * k, (rows, cols)).item() == pytest.approx(0.0, abs=1e-9)
    ac, bc = emd(a, c, (rows, cols)).item(), emd(b, c, (rows, cols)).item()
    assert ac <= ab + bc + 1e-7  # triangle inequality
    # a point mass moved by `shift` cells along a row costs exactly `shift`
    if shift < cols:
        p, q = torch.zeros(1, n, dtype=torch.float64), torch.zeros(1, n, dtype=torch.float64)
        p[0, 0], q[0, shift] = 1.0, 1.0
        assert emd(p, q, (rows, cols)).item() == pytest.approx(float(shift), abs=1e-9)


# -- mask store ------------------------------------------------------------------------------------------
@st.composite
def _episodes(draw):
    cams = draw(st.lists(st.sampled_from(["top", "wrist", "front"]), min_size=1, max_size=3, unique=True))
    sizes = {c: (draw(st.integers(1, 9)), draw(st.integers(1, 9))) for c in cams}
    lengths = draw(st.lists(st.integers(1, 6), min_size=1, max_size=4))
    order = draw(st.permutations(range(len(lengths))))
    return cams, sizes, lengths, order, draw(seeds), draw(st.integers(1, 3))


@given(_episodes())
def test_mask_store_round_trips_and_serves_random_access(case):
    cams, sizes, lengths, order, seed, open_files = case
    rng = np.random.default_rng(seed)
    data = {ep: {c: rng.random((n, *sizes[c])).astype(np.float32) for c in cams} for ep, n in enumerate(lengths)}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "store"
        store = MaskStore(root, create=True)
        for ep in order:  # written in any order
            store.write_episode(ep, {c: torch.from_numpy(m) for c, m in data[ep].items()})
        store.close()
        store = MaskStore(root, open_files=open_files)  # fewer open files than episodes: the LRU evicts
        assert store.episodes() == list(range(len(lengths)))
        assert store.cameras == {c: list(sizes[c]) for c in cams}
        queries = [(ep, int(f), c) for ep, n in enumerate(lengths) for f in range(n) for c in cams]
        for i in rng.permutation(len(queries)):
            ep, f, c = queries[i]
            want = torch.from_numpy(data[ep][c][f]).to(torch.float16).float()
            assert torch.equal(store.get(ep, f, c), want)
        for ep in range(len(lengths)):
            back = store.read_episode(ep)
            assert set(back) == set(cams)
            for c in cams:
                assert torch.equal(back[c], torch.from_numpy(data[ep][c]).to(torch.float16).float())
        store.check_matches(dict(enumerate(lengths)), cams)
        with pytest.raises(MaskStoreError):
            store.check_matches({**dict(enumerate(lengths)), 0: lengths[0] + 1}, cams)
        with pytest.raises(MaskStoreError):
            store.get(0, lengths[0], cams[0])
        store.close()
