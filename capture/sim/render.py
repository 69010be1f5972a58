"""Rendering textured planes through a SimCamera, with a z-buffer and anti-aliasing.

For a pinhole camera a plane maps to the image by a homography, and with the plane's metric
coordinates (x, y) and the camera depth z of a point on it, ``z·[u, v, 1]ᵀ = G·[x, y, 1]ᵀ`` where
``G = K·[R·a | R·b | R·o + t]`` (a, b: the plane's in-plane unit axes, o: its corner, all in world
coordinates). Hence ``G⁻¹·[u, v, 1]ᵀ = (x/z, y/z, 1/z)``: inverse depth and the inside-the-
rectangle test are *affine* in pixel coordinates, so each plane costs one cv2.warpPerspective of
its texture and a few affine maps over its bounding box, composed with a z-buffer on 1/z.

Anti-aliasing: colour is rendered at ``supersample``× the output size (per axis) and box-filtered
down (cv2.INTER_AREA), which anti-aliases surface edges; textures are made at about one texel per
output pixel, so texture sampling itself is a magnification (no texture aliasing).

Lens distortion: the image is rendered as a pinhole image with the camera's own K, R, t (on a
canvas large enough for the distorted field of view) and then resampled with one cv2.remap whose
map takes each distorted pixel to its undistorted position (cv2.undistortPoints, iterated to
convergence). The map is cached per camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from capture.sim.cameras import SimCamera


@dataclass
class TexturedPlane:
    """A textured rectangle in the world.

    texture: (Ht, Wt, 3) uint8 RGB; texel (0, 0) is at the corner ``origin``.
    R: (3, 3) plane → world rotation; column 0 = texture +x (columns), column 1 = texture +y
        (rows), column 2 = normal.
    origin: (3,) world position (m) of the texture's outer top-left corner.
    size_m: (width, height) of the rectangle (m), covered exactly by the texture.
    """

    texture: np.ndarray
    R: np.ndarray
    origin: np.ndarray
    size_m: tuple[float, float]

    def corners(self) -> np.ndarray:
        """(4, 3) world corners: origin, +x, +x+y, +y."""
        w, h = self.size_m
        a, b = self.R[:, 0], self.R[:, 1]
        o = np.asarray(self.origin, dtype=np.float64)
        return np.stack([o, o + w * a, o + w * a + h * b, o + h * b])

    def point(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """World points (…, 3) at plane coordinates (x_m, y_m) (m)."""
        x = np.asarray(x_m, dtype=np.float64)[..., None]
        y = np.asarray(y_m, dtype=np.float64)[..., None]
        return self.origin + x * self.R[:, 0] + y * self.R[:, 1]


def supersample_matrix(s: int) -> np.ndarray:
    """(3, 3) map from output pixel coordinates to the s× supersampled image's coordinates.

    Pixel centres: output pixel u covers supersampled pixels s·u … s·u + s − 1, so
    U = s·u + (s − 1)/2.
    """
    return np.array([[s, 0.0, (s - 1) / 2.0], [0.0, s, (s - 1) / 2.0], [0.0, 0.0, 1.0]])


def plane_to_pixel(K: np.ndarray, R: np.ndarray, t: np.ndarray, plane: TexturedPlane) -> np.ndarray:
    """(3, 3) G with ``z·[u, v, 1] = G·[x_m, y_m, 1]`` for plane-metric coordinates."""
    Ra = R @ plane.R[:, 0]
    Rb = R @ plane.R[:, 1]
    Ro = R @ np.asarray(plane.origin, dtype=np.float64) + t
    return K @ np.stack([Ra, Rb, Ro], axis=1)


def _bbox(G: np.ndarray, plane: TexturedPlane, width: int, height: int):
    """Integer pixel bounding box (x0, y0, x1, y1) of the plane's image, clipped; None if empty
    or if the plane is seen exactly edge-on (G singular: it covers no pixel area)."""
    if abs(np.linalg.det(G)) <= 1e-12 * max(1.0, float(np.abs(G).max())) ** 3:
        return None
    w, h = plane.size_m
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=np.float64)
    p = corners @ G.T
    if np.any(p[:, 2] <= 1e-9):
        # A corner behind (or at) the camera: its projection is unbounded, test every pixel.
        return 0, 0, width, height
    uv = p[:, :2] / p[:, 2:3]
    x0 = max(0, int(np.floor(uv[:, 0].min())))
    y0 = max(0, int(np.floor(uv[:, 1].min())))
    x1 = min(width, int(np.ceil(uv[:, 0].max())) + 1)
    y1 = min(height, int(np.ceil(uv[:, 1].max())) + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def _hit(Ginv: np.ndarray, plane: TexturedPlane, xs: np.ndarray, ys: np.ndarray, dtype):
    """Inverse depth and inside-mask of the plane at pixel coordinates (broadcast arrays)."""
    g = Ginv.astype(dtype)
    invd = g[2, 0] * xs + g[2, 1] * ys + g[2, 2]
    px = g[0, 0] * xs + g[0, 1] * ys + g[0, 2]
    py = g[1, 0] * xs + g[1, 1] * ys + g[1, 2]
    w, h = plane.size_m
    inside = (invd > 0) & (px >= 0) & (py >= 0) & (px <= w * invd) & (py <= h * invd)
    return invd, inside


def _coverage_mask(G: np.ndarray, plane: TexturedPlane, box) -> np.ndarray:
    """(y1−y0, x1−x0) uint8 {0, 1}: pixels of ``box`` whose centre lies on the plane's rectangle."""
    x0, y0, x1, y1 = box
    w, h = plane.size_m
    p = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=np.float64) @ G.T
    xs = np.arange(x0, x1, dtype=np.float32)[None, :]
    if np.all(p[:, 2] > 1e-9):
        # All corners in front: the image is a convex quad, so each row's inside part is one
        # span [xl, xr], found by intersecting the row's centre line with the 4 edges (cheap,
        # per row), then two compares per pixel. Exact for pixel centres, unlike cv2.fillPoly,
        # which rounds span ends to whole pixels (≈ +0.5 px fattening).
        uv = p[:, :2] / p[:, 2:3]
        yrow = np.arange(y0, y1, dtype=np.float64)
        xl = np.full(yrow.shape, np.inf)
        xr = np.full(yrow.shape, -np.inf)
        for i in range(4):
            (ax, ay), (bx, by) = uv[i], uv[(i + 1) % 4]
            if ay == by:
                continue
            lo, hi = min(ay, by), max(ay, by)
            ok = (yrow >= lo) & (yrow <= hi)
            x = ax + (yrow - ay) * (bx - ax) / (by - ay)
            xl = np.where(ok, np.minimum(xl, x), xl)
            xr = np.where(ok, np.maximum(xr, x), xr)
        xl = xl.astype(np.float32)[:, None]
        xr = xr.astype(np.float32)[:, None]
        return ((xs >= xl) & (xs <= xr)).view(np.uint8)
    ys = np.arange(y0, y1, dtype=np.float32)[:, None]
    _, inside = _hit(np.linalg.inv(G), plane, xs, ys, np.float32)
    return inside.view(np.uint8)


def render_pinhole(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int,
                   planes: list[TexturedPlane], supersample: int = 2,
                   backdrop: bool = False):
    """Render planes through a distortion-free camera.

    backdrop: planes[0] lies behind every other plane (the sim's background): it is painted
        first without a depth test, which saves a full-image z-buffer pass.
    Returns (colour (H, W, 3) uint8 premultiplied by coverage, coverage (H, W) uint8, 255 = fully
    covered); composite a background with weight ``1 − coverage/255``.
    """
    s = int(supersample)
    Ks = supersample_matrix(s) @ K
    W, H = width * s, height * s
    colour = np.zeros((H, W, 3), np.uint8)
    covered = np.zeros((H, W), np.uint8)
    zbuf = np.zeros((H, W), np.float32)
    for k, plane in enumerate(planes):
        G = plane_to_pixel(Ks, R, t, plane)
        box = _bbox(G, plane, W, H)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        win = _coverage_mask(G, plane, box)
        zb = zbuf[y0:y1, x0:x1]
        if not (backdrop and k == 0):
            Ginv = np.linalg.inv(G).astype(np.float32)
            xs = np.arange(x0, x1, dtype=np.float32)[None, :]
            ys = np.arange(y0, y1, dtype=np.float32)[:, None]
            # inverse depth is affine in pixel coordinates (module docstring); order the sum
            # so that only one full-size pass is made
            invd = (Ginv[2, 0] * xs + Ginv[2, 2]) + Ginv[2, 1] * ys
            win &= (invd > zb).view(np.uint8)
            # cv2.copyTo writes in place into the (strided) view and is much faster than
            # np.copyto(where=...) for large masks
            cv2.copyTo(invd, win, zb)
        # texture pixel (i, j) is at plane coords ((i + 0.5)·w/Wt, (j + 0.5)·h/Ht)
        ht, wt = plane.texture.shape[:2]
        sx, sy = plane.size_m[0] / wt, plane.size_m[1] / ht
        T = np.array([[sx, 0.0, 0.5 * sx], [0.0, sy, 0.5 * sy], [0.0, 0.0, 1.0]])
        shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        warped = cv2.warpPerspective(plane.texture, shift @ G @ T, (x1 - x0, y1 - y0),
                                     flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        cv2.copyTo(warped, win, colour[y0:y1, x0:x1])
        covered[y0:y1, x0:x1] |= win
    covered *= 255
    if s > 1:
        # box filter (exact for an integer factor); uint8 rounds each output to ±0.5 level
        colour = cv2.resize(colour, (width, height), interpolation=cv2.INTER_AREA)
        covered = cv2.resize(covered, (width, height), interpolation=cv2.INTER_AREA)
    return colour, covered


def depth_pass(K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int,
               planes: list[TexturedPlane]):
    """Exact per-pixel ray casting at pixel centres (no supersampling).

    Returns (invdepth (H, W) float64 in 1/m, 0 where no plane is hit; ids (H, W) int16 index of
    the nearest plane hit, −1 where none).
    """
    invbuf = np.zeros((height, width), np.float64)
    ids = np.full((height, width), -1, np.int16)
    for k, plane in enumerate(planes):
        G = plane_to_pixel(K, R, t, plane)
        box = _bbox(G, plane, width, height)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        xs = np.arange(x0, x1, dtype=np.float64)[None, :]
        ys = np.arange(y0, y1, dtype=np.float64)[:, None]
        Ginv = np.linalg.inv(G)
        invd = (Ginv[2, 0] * xs + Ginv[2, 2]) + Ginv[2, 1] * ys
        zb = invbuf[y0:y1, x0:x1]
        win = _coverage_mask(G, plane, box).view(bool) & (invd > zb)
        np.copyto(zb, invd, where=win)
        ids[y0:y1, x0:x1][win] = k
    return invbuf, ids


_MAP_CACHE: dict[bytes, tuple] = {}
_MAP_CACHE_MAX = 32


def _undistort_grid(camera: SimCamera, step: int = 4) -> np.ndarray:
    """(H, W, 2) float64 undistorted position of every pixel of ``camera``.

    The map is smooth, so it is solved exactly (iterated to convergence) on a grid every
    ``step`` px and interpolated bilinearly in between; the interpolation error is below
    1e-2 px for the distortion levels simulated here (see the tests) at 1/step² of the cost.
    """
    W, H = camera.width, camera.height
    gx = np.arange(0, W - 1 + step, step, dtype=np.float64)
    gy = np.arange(0, H - 1 + step, step, dtype=np.float64)
    GX, GY = np.meshgrid(gx, gy)
    coarse = camera.undistort_pixels(np.stack([GX.ravel(), GY.ravel()], axis=1))
    coarse = coarse.reshape(len(gy), len(gx), 2).astype(np.float32)
    us, vs = np.meshgrid(np.arange(W, dtype=np.float32) / step,
                         np.arange(H, dtype=np.float32) / step)
    # remap of the coarse grid with coarse-grid coordinates = bilinear interpolation; subtract
    # the identity first so float32 keeps sub-millipixel precision of the small remainder
    ident = np.stack([GX, GY], axis=-1).astype(np.float32)
    fine = cv2.remap(coarse - ident, us, vs, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return fine.astype(np.float64) + np.stack(np.meshgrid(np.arange(W), np.arange(H)), axis=-1)


def _distortion_map(camera: SimCamera, max_grow: float = 1.6):
    """Cached (mapx, mapy (H, W) float32 canvas coords, canvas K, canvas (w, h)).

    The canvas is the pinhole image that the distorted image samples from: it spans every
    undistorted position the distorted pixels need (grown by at most ``max_grow`` per axis).
    """
    key = camera.K.tobytes() + camera.dist.tobytes() + bytes(f"{camera.width}x{camera.height}", "ascii")
    hit = _MAP_CACHE.get(key)
    if hit is not None:
        return hit
    W, H = camera.width, camera.height
    und = _undistort_grid(camera, step=4)
    lo = np.floor(und.reshape(-1, 2).min(axis=0)) - 2
    hi = np.ceil(und.reshape(-1, 2).max(axis=0)) + 2
    lo = np.maximum(lo, [-(max_grow - 1) * W / 2, -(max_grow - 1) * H / 2])
    hi = np.minimum(hi, [W - 1 + (max_grow - 1) * W / 2, H - 1 + (max_grow - 1) * H / 2])
    Kc = camera.K.copy()
    Kc[0, 2] -= lo[0]
    Kc[1, 2] -= lo[1]
    size = (int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
    mapx = (und[..., 0] - lo[0]).astype(np.float32)
    mapy = (und[..., 1] - lo[1]).astype(np.float32)
    if len(_MAP_CACHE) >= _MAP_CACHE_MAX:
        _MAP_CACHE.pop(next(iter(_MAP_CACHE)))
    _MAP_CACHE[key] = (mapx, mapy, Kc, size)
    return _MAP_CACHE[key]


def render_view(camera: SimCamera, planes: list[TexturedPlane], supersample: int = 2,
                background: np.ndarray | tuple | None = None, backdrop: bool = False) -> np.ndarray:
    """Render planes through ``camera`` (lens distortion included): (H, W, 3) uint8 RGB.

    background: (H, W, 3) uint8 image or an RGB colour for pixels no plane covers (default grey).
    backdrop: planes[0] is behind every other plane (see render_pinhole).
    """
    if camera.has_distortion:
        mapx, mapy, Kc, (cw, ch) = _distortion_map(camera)
        col, cov = render_pinhole(Kc, camera.R, camera.t, cw, ch, planes, supersample, backdrop)
        col = cv2.remap(col, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        cov = cv2.remap(cov, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    else:
        col, cov = render_pinhole(camera.K, camera.R, camera.t, camera.width, camera.height,
                                  planes, supersample, backdrop)
    if background is None:
        background = (128, 128, 128)
    bg = np.asarray(background, dtype=np.float32)
    if bg.ndim == 3 and bg.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"background: expected ({camera.height}, {camera.width}, 3), got {bg.shape}")
    if cov.min() == 255:
        return col
    out = col.astype(np.float32) + (1.0 - cov[..., None].astype(np.float32) / 255.0) * bg
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def render_plane_texture(camera: SimCamera, texture: np.ndarray, rvec, tvec, size_m,
                         background: np.ndarray | tuple | None = None,
                         supersample: int = 2) -> np.ndarray:
    """Render one textured rectangle through ``camera``: (H, W, 3) uint8 RGB.

    rvec, tvec: plane frame → world (Rodrigues vector, translation in m); the plane frame's
    origin is the texture's outer top-left corner, x along texture columns, y along rows.
    size_m: (width, height) of the rectangle (m).
    """
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))
    plane = TexturedPlane(texture, R, np.asarray(tvec, dtype=np.float64).reshape(3),
                          (float(size_m[0]), float(size_m[1])))
    return render_view(camera, [plane], supersample, background)
