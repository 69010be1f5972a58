"""Warping: exact integer shifts, sub-pixel interpolation, all four views, gradients."""

from __future__ import annotations

import pytest
import torch

from online.warp import inside_mask, sample_shifted, warp_to_center


def _ramp(b=1, c=2, h=6, w=9, dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    return torch.rand(b, c, h, w, generator=g, dtype=dtype)


def test_integer_shift_is_exact():
    img = _ramp()
    out = sample_shifted(img, torch.full((1, 1, 6, 9), 2.0))
    # out(u) = img(u + 2): columns 0..6 equal img columns 2..8, border repeats the last one
    torch.testing.assert_close(out[..., :7], img[..., 2:], rtol=0, atol=1e-6)
    torch.testing.assert_close(out[..., 7:], img[..., 8:9].expand(-1, -1, -1, 2), rtol=0, atol=1e-6)


def test_subpixel_is_linear_interpolation():
    img = _ramp(dtype=torch.float64)
    out = sample_shifted(img, torch.full((1, 1, 6, 9), 0.25, dtype=torch.float64))
    want = 0.75 * img[..., :-1] + 0.25 * img[..., 1:]
    torch.testing.assert_close(out[..., :-1], want)


def test_y_axis_shift():
    img = _ramp()
    out = sample_shifted(img, torch.full((1, 1, 6, 9), -1.0), axis="y")
    torch.testing.assert_close(out[..., 1:, :], img[..., :-1, :], rtol=0, atol=1e-6)


@pytest.mark.parametrize("view,shift", [("right", (0, 3)), ("left", (0, -3)),
                                        ("bottom", (3, 0)), ("top", (-3, 0))])
def test_warp_to_center_recovers_known_shift(view, shift):
    # a center image and a side view made by the rig convention with disparity 3:
    # right: I_c(u) = I_r(u - 3) → I_r is I_c rolled by −3 in x, etc.
    g = torch.Generator().manual_seed(1)
    center = torch.rand(1, 3, 16, 16, generator=g)
    side = torch.roll(center, shifts=(-shift[0], -shift[1]), dims=(-2, -1))
    warped = warp_to_center(side, torch.full((1, 1, 16, 16), 3.0), view)
    inner = (slice(None), slice(None), slice(3, 13), slice(3, 13))
    torch.testing.assert_close(warped[inner], center[inner], rtol=0, atol=1e-6)
    wrong = warp_to_center(side, torch.full((1, 1, 16, 16), 2.0), view)
    assert (wrong[inner] - center[inner]).abs().mean() > 0.1


def test_inside_mask():
    off = torch.zeros(1, 1, 2, 5)
    off[..., 0] = -0.5
    off[..., 4] = 0.5
    off[..., 2] = 2.5  # 4.5 > W − 1
    m = inside_mask(off)
    assert m[0, 0, 0].tolist() == [False, True, False, True, False]


def test_gradcheck_wrt_offset_and_image():
    img = _ramp(1, 1, 4, 5, torch.float64).requires_grad_()
    off = (torch.rand(1, 1, 4, 5, dtype=torch.float64) * 2 + 0.3).requires_grad_()
    assert torch.autograd.gradcheck(lambda i, o: sample_shifted(i, o), (img, off))


def test_bad_shapes_raise_with_message():
    with pytest.raises(ValueError, match="expected offset"):
        sample_shifted(torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 5))
    with pytest.raises(ValueError, match="expected image"):
        sample_shifted(torch.rand(3, 4, 4), torch.rand(1, 1, 4, 4))
    with pytest.raises(ValueError, match="expected a side view"):
        warp_to_center(torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 4), "front")
