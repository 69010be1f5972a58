"""The view vocabulary: the names of a rig's camera positions, their order, and which view
defines disparity units.

Views are ``left``, ``center``, ``right`` (and ``top``, ``bottom`` for a cross); a moving-eye rig
with more than three stops numbers the outer ones ``left2, left, center, right, right2`` (see
capture/movingeye.py). The center view is the reference image; the *reference side view* — whose
baseline is the unit of disparity — is ``right`` when present, else the first side view in rig
order.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

CENTER = "center"
#: Every plain view name, in rig order (left → right, then top → bottom).
VIEW_NAMES = ("left", "center", "right", "top", "bottom")
#: The standard three-camera line.
TRIPLET = ("left", "center", "right")

_NUMBERED = re.compile(r"(left|right|top|bottom)(\d+)")


def _key(name: str) -> tuple[int, int, str]:
    m = _NUMBERED.fullmatch(name)
    base, k = (m.group(1), int(m.group(2))) if m else (name, 1)
    if base in ("left", "center", "right"):
        return (0, {"left": -k, "center": 0, "right": k}[base], name)
    if base in ("top", "bottom"):
        return (1, -k if base == "top" else k, name)
    return (2, 0, name)


def rig_order(names: Iterable[str]) -> list[str]:
    """Names ordered left → right (left2, left, center, right, right2), then top → bottom,
    then any other names sorted."""
    return sorted(names, key=_key)


def side_views(names: Iterable[str]) -> list[str]:
    """Every view but the center, in rig order."""
    return [v for v in rig_order(names) if v != CENTER]


def reference_view(names: Iterable[str]) -> str:
    """The side view whose baseline is the unit of disparity: ``right`` when present, else the
    first side view in rig order. Raises ValueError when there is no side view."""
    sides = side_views(names)
    if not sides:
        raise ValueError(f"expected at least one side view besides center, got {sorted(names)}")
    return "right" if "right" in sides else sides[0]


def reference_first(names: Iterable[str]) -> list[str]:
    """The side views with the reference first: right, left, bottom, top, then others sorted
    (the order the loss walks them; ``2-images`` keeps only the first)."""
    sides = side_views(names)
    known = [v for v in ("right", "left", "bottom", "top") if v in sides]
    return known + sorted(v for v in sides if v not in known)
