"""Minimal PNG charts drawn with OpenCV (no plotting library is a dependency of rigd).

Line charts (error vs step, loss curves) and grouped bar charts (metric per method), white
background, axes with tick labels, a legend. Enough for docs/figures; not a plotting library.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

# BGR, colour-blind-safe (Okabe–Ito)
PALETTE = [(178, 114, 0), (0, 159, 230), (115, 158, 0), (0, 94, 213), (167, 121, 204),
           (66, 228, 240), (233, 180, 86), (0, 0, 0)]
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About ``n`` round tick values covering [lo, hi]."""
    if not math.isfinite(lo) or not math.isfinite(hi) or hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(1, n)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    start = math.floor(lo / step) * step
    ticks = []
    t = start
    while t <= hi + 1e-9 * step:
        ticks.append(round(t, 10))
        t += step
    return ticks


def _fmt(v: float) -> str:
    return f"{v:g}" if abs(v) < 1e4 else f"{v:.0e}"


def _text(img, s: str, org, scale=0.45, color=(40, 40, 40), thick=1) -> None:
    cv2.putText(img, s, (int(org[0]), int(org[1])), FONT, scale, color, thick, cv2.LINE_AA)


def _text_w(s: str, scale=0.45) -> int:
    return cv2.getTextSize(s, FONT, scale, 1)[0][0]


class _Axes:
    def __init__(self, size, title, xlabel, ylabel, xlim, ylim):
        self.w, self.h = size
        self.img = np.full((self.h, self.w, 3), 255, np.uint8)
        self.l, self.r, self.t, self.b = 70, 20, 40, 50
        self.xt = _nice_ticks(*xlim)
        self.yt = _nice_ticks(*ylim)
        self.x0, self.x1 = min(self.xt[0], xlim[0]), max(self.xt[-1], xlim[1])
        self.y0, self.y1 = min(self.yt[0], ylim[0]), max(self.yt[-1], ylim[1])
        _text(self.img, title, ((self.w - _text_w(title, 0.55)) / 2, 24), 0.55, thick=1)
        _text(self.img, xlabel, ((self.w - _text_w(xlabel)) / 2, self.h - 10))
        ylab = np.full((20, _text_w(ylabel) + 4, 3), 255, np.uint8)
        _text(ylab, ylabel, (2, 15))
        ylab = cv2.rotate(ylab, cv2.ROTATE_90_COUNTERCLOCKWISE)
        y = max(0, (self.h - ylab.shape[0]) // 2)
        hh = min(ylab.shape[0], self.h - y)
        self.img[y:y + hh, 2:2 + ylab.shape[1]] = ylab[:hh]
        for v in self.yt:
            py = self.py(v)
            cv2.line(self.img, (self.l, py), (self.w - self.r, py), (225, 225, 225), 1)
            _text(self.img, _fmt(v), (self.l - 6 - _text_w(_fmt(v), 0.4), py + 4), 0.4)
        cv2.rectangle(self.img, (self.l, self.t), (self.w - self.r, self.h - self.b), (60, 60, 60), 1)

    def px(self, x: float) -> int:
        return int(round(self.l + (x - self.x0) / (self.x1 - self.x0) * (self.w - self.l - self.r)))

    def py(self, y: float) -> int:
        return int(round(self.h - self.b - (y - self.y0) / (self.y1 - self.y0)
                         * (self.h - self.t - self.b)))

    def xticks(self, labels: list[tuple[float, str]] | None = None) -> None:
        items = labels if labels is not None else [(v, _fmt(v)) for v in self.xt]
        for v, s in items:
            x = self.px(v)
            cv2.line(self.img, (x, self.h - self.b), (x, self.h - self.b + 4), (60, 60, 60), 1)
            _text(self.img, s, (x - _text_w(s, 0.4) / 2, self.h - self.b + 18), 0.4)

    def legend(self, names: list[str]) -> None:
        x, y = self.w - self.r - 10 - max(_text_w(n, 0.42) for n in names) - 26, self.t + 8
        cv2.rectangle(self.img, (x - 6, y - 4), (self.w - self.r - 4, y + 18 * len(names)),
                      (255, 255, 255), -1)
        for i, n in enumerate(names):
            c = PALETTE[i % len(PALETTE)]
            cv2.line(self.img, (x, y + 8 + 18 * i), (x + 18, y + 8 + 18 * i), c, 3)
            _text(self.img, n, (x + 24, y + 13 + 18 * i), 0.42)


def line_chart(path: str | Path, series: dict[str, tuple[list[float], list[float]]], title: str,
               xlabel: str, ylabel: str, size: tuple[int, int] = (720, 420),
               ylim: tuple[float, float] | None = None) -> Path:
    """PNG line chart: ``series`` name → (xs, ys). NaN points are skipped. Returns the path."""
    xs = [x for s in series.values() for x in s[0]]
    ys = [y for s in series.values() for y in s[1] if math.isfinite(y)]
    if not xs or not ys:
        raise ValueError(f"line_chart {path}: expected data points, got none")
    if ylim is None:
        pad = 0.05 * (max(ys) - min(ys) or 1.0)
        ylim = (min(ys) - pad, max(ys) + pad)
    ax = _Axes(size, title, xlabel, ylabel, (min(xs), max(xs)), ylim)
    for i, (_, (sx, sy)) in enumerate(series.items()):
        pts = [(ax.px(x), ax.py(y)) for x, y in zip(sx, sy, strict=True) if math.isfinite(y)]
        c = PALETTE[i % len(PALETTE)]
        for a, b in zip(pts, pts[1:], strict=False):
            cv2.line(ax.img, a, b, c, 2, cv2.LINE_AA)
        if len(pts) < 40:
            for p in pts:
                cv2.circle(ax.img, p, 3, c, -1, cv2.LINE_AA)
    ax.xticks()
    ax.legend(list(series))
    return _write(path, ax.img)


def bar_chart(path: str | Path, groups: list[str], series: dict[str, list[float]], title: str,
              ylabel: str, size: tuple[int, int] = (760, 420)) -> Path:
    """PNG grouped bars: for each group label, one bar per series (name → values per group)."""
    vals = [v for vs in series.values() for v in vs if math.isfinite(v)]
    if not vals:
        raise ValueError(f"bar_chart {path}: expected values, got none")
    ax = _Axes(size, title, "", ylabel, (0, len(groups)), (0, max(vals) * 1.1))
    n = len(series)
    width = 0.8 / n
    for i, (_, vs) in enumerate(series.items()):
        c = PALETTE[i % len(PALETTE)]
        for g, v in enumerate(vs):
            if not math.isfinite(v):
                continue
            x0 = ax.px(g + 0.1 + i * width)
            x1 = ax.px(g + 0.1 + (i + 1) * width) - 2
            cv2.rectangle(ax.img, (x0, ax.py(v)), (x1, ax.py(0)), c, -1)
    ax.xticks([(g + 0.5, name) for g, name in enumerate(groups)])
    ax.legend(list(series))
    return _write(path, ax.img)


def colorize(disp: np.ndarray, vmax: float) -> np.ndarray:
    """(H, W) disparity px → (H, W, 3) BGR turbo colour map, 0 and NaN shown black."""
    d = np.nan_to_num(np.asarray(disp, np.float32), nan=0.0)
    u8 = np.clip(d / max(vmax, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    out = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)
    out[d <= 0] = 0
    return out


def image_grid(path: str | Path, rows: list[list[tuple[str, np.ndarray]]], tile_w: int = 256) -> Path:
    """PNG grid of labelled tiles; each tile is an (H, W, 3) BGR image, resized to ``tile_w``."""
    tiles = []
    for row in (r for r in rows if r):
        cells = []
        for label, im in row:
            h = int(round(im.shape[0] * tile_w / im.shape[1]))
            t = cv2.resize(im, (tile_w, h), interpolation=cv2.INTER_AREA)
            bar = np.full((20, tile_w, 3), 255, np.uint8)
            _text(bar, label, (4, 15), 0.42)
            cells.append(np.vstack([bar, t]))
        hmax = max(c.shape[0] for c in cells)
        cells = [np.vstack([c, np.full((hmax - c.shape[0], tile_w, 3), 255, np.uint8)]) for c in cells]
        tiles.append(np.hstack(cells))
    wmax = max(t.shape[1] for t in tiles)
    tiles = [np.hstack([t, np.full((t.shape[0], wmax - t.shape[1], 3), 255, np.uint8)]) for t in tiles]
    return _write(path, np.vstack(tiles))


def _write(path, img) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
    return path
