import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from afp import afp_loss, pool_mask_to_grid
from afp.protocol import ImageFit, TokenGrid, ViewGrid


def grid1(rows=2, cols=2, fit=ImageFit()):
    return TokenGrid((ViewGrid("observation.images.top", 0, rows, cols, fit),))


def test_pooling_is_exact_area_average():
    m = torch.zeros(1, 4, 4)
    m[0, :2, :2] = 1.0
    w = pool_mask_to_grid({"top": m}, grid1())
    assert torch.allclose(w, torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    # Non-divisible sizes: a 3x3 image onto 2x2 cells, cell (0,0) covers 1.5x1.5 pixels.
    m = torch.zeros(1, 3, 3)
    m[0, 0, 0] = 1.0
    w = pool_mask_to_grid({"top": m}, grid1())
    assert torch.allclose(w[0, 0], torch.tensor(1.0 / 2.25))
    assert torch.allclose(w[0, 1:], torch.zeros(3))


def test_pad_cells_get_zero_left_top_and_centre():
    mask = torch.ones(1, 32, 64)  # wide image into a square target: rows get padded
    lt = pool_mask_to_grid([mask], grid1(4, 4, ImageFit(64, 64, "keep_aspect", "left_top"))).view(4, 4)
    assert torch.all(lt[:2] == 0) and torch.allclose(lt[2:], torch.ones(2, 4))
    ce = pool_mask_to_grid([mask], grid1(4, 4, ImageFit(64, 64, "keep_aspect", "centre"))).view(4, 4)
    assert torch.all(ce[0] == 0) and torch.all(ce[3] == 0) and torch.allclose(ce[1:3], torch.ones(2, 4))


def test_multi_camera_order_follows_grid_and_keys_may_be_full_or_short():
    g = TokenGrid((ViewGrid("observation.images.top", 0, 1, 1), ViewGrid("observation.images.wrist", 5, 1, 2)))
    w = pool_mask_to_grid({"wrist": torch.ones(2, 4, 4), "observation.images.top": torch.zeros(2, 4, 4)}, g)
    assert w.shape == (2, 3)
    assert torch.allclose(w, torch.tensor([[0.0, 1.0, 1.0]] * 2))


@pytest.mark.parametrize(
    "masks,match",
    [
        ({"top": torch.ones(2, 1, 1, 4, 4)}, "must be"),
        ({"top": torch.ones(2, 4, 4, dtype=torch.int64)}, "float"),
        ({"top": torch.full((2, 4, 4), 1.5)}, r"\[0, 1\]"),
        ({"top": torch.full((2, 4, 4), float("nan"))}, "NaN"),
        ({"top": torch.ones(2, 0, 4)}, "empty"),
        ({"other": torch.ones(2, 4, 4)}, "no mask for camera"),
    ],
)
def test_pooling_rejects_bad_masks(masks, match):
    with pytest.raises((ValueError, KeyError), match=match):
        pool_mask_to_grid(masks, grid1())


@settings(max_examples=40, deadline=None)
@given(h=st.integers(1, 20), w=st.integers(1, 20), rows=st.integers(1, 6), cols=st.integers(1, 6),
       pad=st.sampled_from(["left_top", "centre"]), seed=st.integers(0, 10_000))
def test_pooling_properties(h, w, rows, cols, pad, seed):
    g = torch.Generator().manual_seed(seed)
    m = torch.rand(2, h, w, generator=g)
    out = pool_mask_to_grid([m], grid1(rows, cols))
    assert out.shape == (2, rows * cols) and torch.isfinite(out).all()
    assert out.min() >= -1e-6 and out.max() <= 1 + 1e-6
    # area averaging preserves the mean exactly (no fit)
    assert torch.allclose(out.mean(dim=1), m.mean(dim=(1, 2)), atol=1e-5)
    fitted = pool_mask_to_grid([m], grid1(rows, cols, ImageFit(16, 16, "keep_aspect", pad)))
    assert torch.isfinite(fitted).all() and fitted.max() <= 1 + 1e-6


def test_loss_matches_formula_and_gradient():
    a = torch.tensor([[1.0, 3.0], [2.0, 2.0]], requires_grad=True)
    w = torch.tensor([[1.0, 0.0], [0.5, 0.5]])
    gl = afp_loss(a, w)
    expected = ((torch.tensor([0.25, 0.75]) - torch.tensor([1.0, 0.0])) ** 2).sum() / 2  # 2nd sample is 0
    assert torch.allclose(gl.loss, expected)
    gl.loss.backward()
    assert a.grad is not None and torch.isfinite(a.grad).all()
    mean = afp_loss(a.detach(), w, reduction="mean")
    assert torch.allclose(mean.loss, expected / 2)


def test_empty_masks_are_left_out_and_counted():
    a = torch.rand(3, 4, requires_grad=True)
    w = torch.tensor([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.001]])
    gl = afp_loss(a, w)
    assert (gl.n_used, gl.n_empty_mask) == (1, 2)
    only = afp_loss(a[1:2], w[1:2])
    assert torch.allclose(gl.loss, only.loss)


def test_all_empty_batch_gives_zero_without_grad_or_nan():
    a = torch.rand(2, 4, requires_grad=True)
    gl = afp_loss(a, torch.zeros(2, 4))
    assert gl.loss.item() == 0.0 and not gl.loss.requires_grad and gl.n_used == 0
    z = afp_loss(torch.zeros(2, 4, requires_grad=True), torch.ones(2, 4))
    assert z.n_zero_attention == 2 and z.loss.item() == 0.0


def test_per_layer_variant():
    a = torch.rand(3, 2, 5)
    w = torch.rand(2, 5) + 0.1
    per = afp_loss(a, w, per_layer=True).loss
    manual = torch.stack([afp_loss(a[i], w).loss for i in range(3)]).mean()
    assert torch.allclose(per, manual)
    assert torch.allclose(afp_loss(a, w).loss, afp_loss(a.mean(0), w).loss)


@pytest.mark.parametrize(
    "a,w,match",
    [
        (torch.rand(2, 3), torch.rand(2, 4), "disagree"),
        (torch.rand(2, 3, 4, 5), torch.rand(2, 3), "attention must be"),
        (torch.rand(2, 3), torch.rand(3), "w must be"),
        (torch.full((2, 3), float("nan")), torch.rand(2, 3), "NaN"),
        (-torch.rand(2, 3), torch.rand(2, 3), "non-negative"),
    ],
)
def test_loss_rejects_bad_input(a, w, match):
    with pytest.raises(ValueError, match=match):
        afp_loss(a, w)


@settings(max_examples=60, deadline=None)
@given(b=st.integers(1, 5), n=st.integers(1, 30), seed=st.integers(0, 10_000), zero_frac=st.floats(0, 1))
def test_loss_properties_never_nan(b, n, seed, zero_frac):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(b, n, generator=g)
    w = torch.rand(b, n, generator=g) * (torch.rand(b, 1, generator=g) > zero_frac)
    gl = afp_loss(a.requires_grad_(), w)
    assert torch.isfinite(gl.loss)
    assert gl.loss >= 0 and gl.loss <= 2 + 1e-6  # two distributions differ by at most 2 in squared L2
    if gl.loss.requires_grad:
        gl.loss.backward()
        assert torch.isfinite(a.grad).all()


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_loss_moves_cpu_masks_to_the_attention_device_and_dtype(device):
    """The loader's masks are CPU float64/32; attention lives on the policy's device (CUDA in practice)."""
    a = torch.tensor([[1.0, 3.0], [2.0, 2.0]], device=device, dtype=torch.float32, requires_grad=True)
    w = torch.tensor([[1.0, 0.0], [0.5, 0.5]], dtype=torch.float64)  # CPU, another dtype
    gl = afp_loss(a, w)
    assert gl.loss.device == a.device and gl.loss.dtype == torch.float32
    gl.loss.backward()
    assert a.grad is not None and a.grad.device == a.device


def test_two_cameras_sharing_a_mask_key_are_refused():
    from afp.errors import UserError
    from afp.mask_store import short_camera_names

    g = TokenGrid((ViewGrid("observation.images.top.rgb", 0, 1, 1), ViewGrid("observation.images.wrist.rgb", 1, 1, 1)))
    masks = {"observation.images.top.rgb": torch.ones(1, 4, 4), "observation.images.wrist.rgb": torch.zeros(1, 4, 4)}
    with pytest.raises(UserError, match="'observation.images.top.rgb' and 'observation.images.wrist.rgb' both map"):
        pool_mask_to_grid(masks, g)
    with pytest.raises(UserError, match="mask key 'rgb'"):
        short_camera_names(["observation.images.top.rgb", "observation.images.wrist.rgb"])
    # a full key next to its own short name, or repeated keys, are one camera, not a clash
    assert short_camera_names(["observation.images.top", "top", "observation.images.top"]) == {
        "observation.images.top": "top", "top": "top"}


def test_mask_store_refuses_two_cameras_with_one_key(tmp_path):
    from afp.mask_store import CameraNameClash, MaskStore

    s = MaskStore(tmp_path / "m", create=True)
    with pytest.raises(CameraNameClash, match="both map"):
        s.write_episode(0, {"observation.images.top.rgb": torch.rand(2, 4, 4),
                            "observation.images.wrist.rgb": torch.rand(2, 4, 4)})
    assert s.episodes() == [] and s.cameras == {}


def test_mask_errors_are_user_errors_with_one_line_messages():
    from afp.errors import UserError

    for masks in ({"top": torch.ones(2, 4, 4, dtype=torch.int64)}, {"other": torch.ones(2, 4, 4)}):
        with pytest.raises(UserError) as e:
            pool_mask_to_grid(masks, grid1())
        assert "\n" not in str(e.value) and not str(e.value).startswith("'")
