"""benchmarks.guided_bound.error_budget: Bad-2 split into the hint's kept pixels and its holes,
a label-free fusion and the oracle bound, on maps whose errors are placed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.guided_bound import error_budget


def test_the_budget_counts_each_error_where_it_is_and_the_oracle_takes_the_best() -> None:
    gt = np.full((4, 5), 10.0, np.float32)
    gt[3, 4] = 0.0  # no ground truth: counted nowhere (19 pixels count)
    keep = np.zeros((4, 5), bool)
    keep[:, :3] = True  # 12 kept pixels, 7 holes with ground truth
    hint = np.where(keep, 10.0, np.nan).astype(np.float32)
    hint[0, 0] = hint[0, 1] = 20.0  # two wrong hints
    fill = np.where(keep, hint, 10.0).astype(np.float32)
    fill[0, 3] = fill[1, 3] = fill[2, 3] = 0.0  # three wrong fills
    guided = fill.copy()
    guided[0, 3] = 10.0  # the stage mends one of them
    unguided = np.full((4, 5), 10.0, np.float32)
    unguided[0, 0] = unguided[1, 1] = 13.0  # wrong on one of the hint's errors, and one more
    unguided[1, 3] = unguided[2, 4] = 30.0
    unguided[3, 4] = 99.0  # no ground truth there
    b = error_budget(gt, keep, {"hint": hint, "fill": fill, "guided": guided,
                                "unguided": unguided})
    pct = 100 / 19
    assert b["fill kept"] == pytest.approx(2 * pct) and b["fill holes"] == pytest.approx(3 * pct)
    assert b["guided"] == pytest.approx(4 * pct) and b["guided holes"] == pytest.approx(2 * pct)
    assert b["unguided kept"] == pytest.approx(2 * pct)
    assert b["unguided holes"] == pytest.approx(2 * pct)
    assert b["hint | net"] == pytest.approx(4 * pct)  # the hint's 2 + the net's 2 in the holes
    # kept: both wrong only at (0, 0); holes: all three wrong only at (1, 3)
    assert b["oracle kept"] == pytest.approx(pct) and b["oracle holes"] == pytest.approx(pct)
    assert b["kept share"] == pytest.approx(12 * pct)
    for k in ("fill", "guided", "unguided", "hint | net"):
        assert b[k] == pytest.approx(b[f"{k} kept"] + b[f"{k} holes"])
        assert b["oracle"] <= b[k]
