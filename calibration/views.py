"""Left-to-right order of view names, including the moving-eye rig's numbered stops.

``capture.multiview.ordered_views`` knows left/center/right/top/bottom; a moving-eye rig with
more than three stops names them ``left2, left, center, right, right2`` (see
capture/movingeye.py), which must sort by position too, or a calibration would list and preview
its stops out of order and pick the wrong ends of the rail.
"""

from __future__ import annotations

import re

_NUMBERED = re.compile(r"(left|right|top|bottom)(\d+)")


def rig_order(names) -> list[str]:
    """Names ordered left → right (left2, left, center, right, right2), then top → bottom,
    then any other names sorted."""
    def key(name: str):
        m = _NUMBERED.fullmatch(name)
        base, k = (m.group(1), int(m.group(2))) if m else (name, 1)
        if base in ("left", "center", "right"):
            return (0, {"left": -k, "center": 0, "right": k}[base], name)
        if base in ("top", "bottom"):
            return (1, -k if base == "top" else k, name)
        return (2, 0, name)

    return sorted(names, key=key)
