"""Pure-NumPy top-down (bird's-eye view) renderer, for people: debugging, videos, relevance-label overlays.

No OpenGL: this is also what to use where EGL is missing. Shapes are rasterised with vectorised edge functions
evaluated on pixel centres, restricted to each shape's bounding box; shapes are painted in order (later wins).

Image layout (``ego_up=True``): the ego is at the image centre facing up; what is to the ego's right (ego-frame
+y) is on the right of the image, what is ahead (+x) is above. ``extent_m`` is the distance from the centre to
each image edge. With ``ego_up=False`` the image is still centred on the ego but not rotated: world +x is up and
world +y is right.
"""

from __future__ import annotations

import math

import numpy as np

from crispdrive.sim.scene import SEMANTIC_PALETTE, Boxes, EgoPose, Semantic, StaticScene

BACKGROUND_RGB = (68, 82, 60)
PEDESTRIAN_RGB = (255, 40, 40)
EGO_RGB = (40, 210, 60)
EGO_TICK_RGB = (255, 255, 255)
ROUTE_RGB = (0, 230, 255)


def semantic_to_rgb(mask: np.ndarray) -> np.ndarray:
    """Colour a semantic mask (any shape, integer class ids) with ``SEMANTIC_PALETTE``: (..., 3) uint8.
    Ids beyond the palette are shown with the last palette colour."""
    mask = np.asarray(mask)
    if not np.issubdtype(mask.dtype, np.integer):
        raise TypeError(f"semantic_to_rgb expects an integer mask, got dtype {mask.dtype}")
    return SEMANTIC_PALETTE[np.clip(mask, 0, len(SEMANTIC_PALETTE) - 1)]


def tile_images(images: np.ndarray, cols: int = 3, pad: int = 2, pad_value: int = 255) -> np.ndarray:
    """Tile (N, H, W, C) images row-major into a grid with ``cols`` columns and ``pad`` pixels between them."""
    images = np.asarray(images)
    n, h, w = images.shape[:3]
    cols = max(1, min(cols, n))
    rows = -(-n // cols)
    out = np.full(
        (rows * h + (rows - 1) * pad, cols * w + (cols - 1) * pad) + images.shape[3:], pad_value, images.dtype
    )
    for i in range(n):
        r, c = divmod(i, cols)
        out[r * (h + pad) : r * (h + pad) + h, c * (w + pad) : c * (w + pad) + w] = images[i]
    return out


# ---------------------------------------------------------------------------------------------------------------
# Rasterisation primitives (pixel coordinates: (col, row) floats, pixel (r, c) has its centre at (c+.5, r+.5))


def _fill_convex(
    img: np.ndarray, poly: np.ndarray, color: tuple[int, int, int] | np.ndarray, dilate_px: float = 0.0
) -> None:
    """Fill a convex polygon given as (V, 2) (col, row) vertices, either winding. ``dilate_px`` > 0 pushes every
    edge outwards by that many pixels (within the bounding box grown by the same amount), so that features thinner
    than a pixel, such as lane markings seen from far above, still cover at least one pixel."""
    hgt, wid = img.shape[:2]
    cmin, rmin = poly.min(axis=0) - dilate_px
    cmax, rmax = poly.max(axis=0) + dilate_px
    c0, c1 = max(0, math.ceil(cmin - 0.5)), min(wid, math.floor(cmax - 0.5) + 1)
    r0, r1 = max(0, math.ceil(rmin - 0.5)), min(hgt, math.floor(rmax - 0.5) + 1)
    if c0 >= c1 or r0 >= r1:
        return
    x, y = poly[:, 0], poly[:, 1]
    area2 = float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    if abs(area2) < 1e-12:
        return
    sgn = 1.0 if area2 > 0 else -1.0
    xs = np.arange(c0, c1, dtype=np.float64) + 0.5
    ys = np.arange(r0, r1, dtype=np.float64) + 0.5
    mask = None
    nv = poly.shape[0]
    for i in range(nv):
        px, py = poly[i]
        qx, qy = poly[(i + 1) % nv]
        ex, ey = (qx - px) * sgn, (qy - py) * sgn
        # cross(e, p - a) = ex*(y - py) - ey*(x - px) >= 0 means "inside" for a positive-area polygon
        thr = -dilate_px * math.hypot(ex, ey)
        e = (ex * (ys - py))[:, None] - (ey * (xs - px))[None, :] >= thr
        mask = e if mask is None else (mask & e)
    img[r0:r1, c0:c1][mask] = color


def _segment_poly(a: np.ndarray, b: np.ndarray, thickness_px: float) -> np.ndarray | None:
    d = b - a
    length = float(np.hypot(d[0], d[1]))
    if length < 1e-9:
        return None
    d = d / length
    nrm = np.array([-d[1], d[0]]) * (thickness_px / 2.0)
    ext = d * (thickness_px / 2.0)  # square caps, so consecutive segments join without gaps
    return np.array([a - ext + nrm, b + ext + nrm, b + ext - nrm, a - ext - nrm])


def _draw_polyline(img: np.ndarray, pts: np.ndarray, thickness_px: float, color) -> None:
    hgt, wid = img.shape[:2]
    for i in range(len(pts) - 1):
        a, b = pts[i], pts[i + 1]
        # skip segments entirely outside the image
        if max(a[0], b[0]) < -thickness_px or min(a[0], b[0]) > wid + thickness_px:
            continue
        if max(a[1], b[1]) < -thickness_px or min(a[1], b[1]) > hgt + thickness_px:
            continue
        poly = _segment_poly(a, b, thickness_px)
        if poly is not None:
            _fill_convex(img, poly, color)


# ---------------------------------------------------------------------------------------------------------------


class _View:
    """World xy -> (col, row) pixel coordinates for an ego-centred image."""

    def __init__(self, ego: EgoPose, extent_m: float, pixels: int, ego_up: bool) -> None:
        self.ego = ego
        self.scale = pixels / (2.0 * extent_m)  # pixels per metre
        self.half = extent_m
        self.rot = float(ego.yaw) if ego_up else 0.0

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world xy -> (..., 2) (col, row)."""
        c, s = math.cos(self.rot), math.sin(self.rot)
        dx = xy[..., 0] - self.ego.x
        dy = xy[..., 1] - self.ego.y
        fwd = c * dx + s * dy  # ego-frame x (or world dx when not rotating)
        right = -s * dx + c * dy  # ego-frame y
        return np.stack([(right + self.half) * self.scale, (self.half - fwd) * self.scale], axis=-1)


def _rect_corners(cx, cy, length, width, yaw) -> np.ndarray:
    """(K, 4, 2) world xy corners of oriented rectangles (x along heading, y to its right)."""
    c, s = np.cos(yaw), np.sin(yaw)
    lx = np.array([0.5, 0.5, -0.5, -0.5])[None, :] * np.asarray(length)[:, None]
    ly = np.array([-0.5, 0.5, 0.5, -0.5])[None, :] * np.asarray(width)[:, None]
    x = np.asarray(cx)[:, None] + c[:, None] * lx - s[:, None] * ly
    y = np.asarray(cy)[:, None] + s[:, None] * lx + c[:, None] * ly
    return np.stack([x, y], axis=-1)


def _to_u8(rgb) -> tuple[int, int, int]:
    a = np.asarray(rgb, dtype=np.float64).reshape(3)
    if a.max() <= 1.0:
        a = a * 255.0
    a = np.clip(np.round(a), 0, 255).astype(int)
    return int(a[0]), int(a[1]), int(a[2])


def render_bev(
    static: StaticScene,
    boxes: Boxes,
    ego: EgoPose,
    extent_m: float = 40.0,
    pixels: int = 256,
    ego_size: tuple[float, float] = (4.6, 2.0),
    route: np.ndarray | None = None,
    highlight: dict[int, tuple] | None = None,
    ego_up: bool = True,
) -> np.ndarray:
    """Ego-centred top-down image, (pixels, pixels, 3) uint8.

    static: road surface / markings (drawn with their own colours, lowest z first).
    boxes: actors, drawn as oriented rectangles with their ``colors`` (pedestrians always red), lowest centre
        first. ``boxes`` may include the ego; the ego is also drawn on top (green, white heading triangle) from
        ``ego`` and ``ego_size`` = (length, width).
    route: optional (P, 2) world-xy polyline, drawn as a thin cyan line.
    highlight: optional {box_index: rgb} (rgb as 0-255 ints or 0-1 floats): outline those boxes in that colour.
    """
    if extent_m <= 0:
        raise ValueError(f"extent_m={extent_m!r} must be positive")
    if not isinstance(pixels, (int, np.integer)) or pixels <= 0:
        raise ValueError(f"pixels={pixels!r} must be a positive integer")
    img = np.empty((pixels, pixels, 3), dtype=np.uint8)
    img[:] = BACKGROUND_RGB
    view = _View(ego, extent_m, pixels, ego_up)
    line_px = max(1.5, pixels / 170.0)

    # -- static triangles: cull to the view, then paint lowest first
    tris = static.triangles
    if tris.shape[0]:
        px = view.to_px(tris[:, :, :2].astype(np.float64))  # (M, 3, 2)
        lo, hi = px.min(axis=1), px.max(axis=1)
        keep = (hi[:, 0] >= 0) & (lo[:, 0] <= pixels) & (hi[:, 1] >= 0) & (lo[:, 1] <= pixels)
        idx = np.nonzero(keep)[0]
        if idx.size:
            order = idx[np.argsort(tris[idx, :, 2].mean(axis=1), kind="stable")]
            cols = np.clip(np.round(static.colors[order] * 255.0), 0, 255).astype(np.uint8)
            # thin features (markings, stop lines, ...) are dilated by half a pixel so they never vanish
            dil = np.where(static.semantic[order] == Semantic.ROAD, 0.0, 0.5)
            for j, t in enumerate(order):
                _fill_convex(img, px[t], cols[j], dil[j])

    # -- boxes
    k = len(boxes)
    corners_px = None
    if k:
        corners = _rect_corners(boxes.centers[:, 0], boxes.centers[:, 1], boxes.sizes[:, 0], boxes.sizes[:, 1],
                                boxes.yaws.astype(np.float64))
        corners_px = view.to_px(corners)  # (K, 4, 2)
        cols = np.clip(np.round(boxes.colors * 255.0), 0, 255).astype(np.uint8)
        cols[boxes.semantic == Semantic.PEDESTRIAN] = PEDESTRIAN_RGB
        lo, hi = corners_px.min(axis=1), corners_px.max(axis=1)
        visible = (hi[:, 0] >= 0) & (lo[:, 0] <= pixels) & (hi[:, 1] >= 0) & (lo[:, 1] <= pixels)
        for i in np.argsort(boxes.centers[:, 2], kind="stable"):
            if visible[i]:
                _fill_convex(img, corners_px[i], cols[i])

    # -- route
    if route is not None:
        route = np.asarray(route, dtype=np.float64)
        if route.ndim != 2 or route.shape[1] < 2:
            raise ValueError(f"route must be a (P, 2) array of world xy points, got shape {route.shape}")
        if route.shape[0] >= 2:
            _draw_polyline(img, view.to_px(route[:, :2]), line_px, ROUTE_RGB)

    # -- highlights: outlines slightly outside the box
    if highlight:
        for bi, rgb in highlight.items():
            if not 0 <= int(bi) < k:
                raise IndexError(f"highlight index {bi} out of range for {k} boxes")
            b = int(bi)
            c = _rect_corners(boxes.centers[b : b + 1, 0], boxes.centers[b : b + 1, 1],
                              boxes.sizes[b : b + 1, 0] + 2 * line_px / view.scale,
                              boxes.sizes[b : b + 1, 1] + 2 * line_px / view.scale,
                              boxes.yaws[b : b + 1].astype(np.float64))
            pts = view.to_px(c[0])
            _draw_polyline(img, np.concatenate([pts, pts[:1]]), line_px, _to_u8(rgb))

    # -- ego: green box with a white nose tick
    el, ew = float(ego_size[0]), float(ego_size[1])
    ec = _rect_corners(np.array([ego.x]), np.array([ego.y]), np.array([el]), np.array([ew]),
                       np.array([float(ego.yaw)]))
    _fill_convex(img, view.to_px(ec[0]), EGO_RGB)
    # heading tick: a white triangle from the middle of the ego to its nose
    ch, sh = math.cos(ego.yaw), math.sin(ego.yaw)
    local = np.array([[0.5 * el, 0.0], [0.0, -0.3 * ew], [0.0, 0.3 * ew]])
    tick = np.stack([ego.x + ch * local[:, 0] - sh * local[:, 1], ego.y + sh * local[:, 0] + ch * local[:, 1]], 1)
    _fill_convex(img, view.to_px(tick), EGO_TICK_RGB, dilate_px=0.5)
    return img
