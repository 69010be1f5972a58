"""fuse_sides: one center disparity from the side pairs, by the smaller σ per pixel."""

from __future__ import annotations

import pytest
import torch

from online.fusion import fuse_sides


def _maps(d: float, s: float, shape=(1, 1, 2, 3)):
    return torch.full(shape, d), torch.full(shape, s)


def test_each_pixel_takes_the_pair_with_the_smaller_sigma():
    dr, sr = _maps(4.0, 0.0)
    dl, sl = _maps(9.0, 0.0)
    sl[..., 0, :] = -1.0  # the left pair is surer on the top row only
    d, s = fuse_sides({"right": (dr, sr), "left": (dl, sl)})
    assert (d[..., 0, :] == 9.0).all() and (d[..., 1, :] == 4.0).all()
    assert (s[..., 0, :] == -1.0).all() and (s[..., 1, :] == 0.0).all()


def test_ties_keep_the_first_view_and_disparities_come_in_reference_px():
    # the right camera twice as far as the reference: its 8 px are 4 reference px
    d, _ = fuse_sides({"right": _maps(8.0, 0.5), "left": _maps(3.0, 0.5)},
                      {"right": 2.0, "left": 1.0})
    assert (d == 4.0).all()


def test_no_side_view_is_an_error():
    with pytest.raises(ValueError, match="at least one side view"):
        fuse_sides({})
