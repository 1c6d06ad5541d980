"""The report's pictures, drawn with matplotlib's Agg canvas (no display, no pyplot state): training curves,
per-ability bars, annotated camera strips, relevance heatmaps over the BEV and BEV trajectories of the styles.
Every function returns PNG bytes."""

from __future__ import annotations

import io
import math

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.ticker import MaxNLocator

from ..core.style import NAMED_STYLES

STYLE_COLORS = dict(zip(NAMED_STYLES, ("#1f77b4", "#2ca02c", "#d62728")))  # conservative, moderate, aggressive
DIST_COLOR = "#ffdc00"  # the simulator's distance-label colour (sim/visualize.py)
TTC_COLOR = "#ff28c8"  # its TTC-label colour
DPI = 100


def png_bytes(fig: Figure, dpi: int = DPI) -> bytes:
    buf = io.BytesIO()
    # no "Software" text chunk: the files carry no URL of any kind
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None}, facecolor="white", bbox_inches="tight",
                pad_inches=0.08)
    return buf.getvalue()


def image_png(img: np.ndarray) -> bytes:
    """A uint8 (H, W, 3) array as PNG bytes."""
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", np.ascontiguousarray(img), extension=".png")


# ------------------------------------------------------------------------------------------------- curves


def _ema(y: np.ndarray, alpha: float) -> np.ndarray:
    """TensorBoard's smoothing: an exponential moving average started at 0 and debiased."""
    out = np.empty_like(y, dtype=float)
    acc = 0.0
    for i, v in enumerate(y):
        acc = alpha * acc + (1 - alpha) * v
        out[i] = acc / (1 - alpha ** (i + 1))
    return out


def _thin(x: np.ndarray, y: np.ndarray, max_points: int = 2000):
    if len(x) <= max_points:
        return x, y
    idx = np.unique(np.linspace(0, len(x) - 1, max_points).round().astype(int))
    return x[idx], y[idx]


def curves_figure(title: str, scalars: dict[str, tuple[np.ndarray, np.ndarray]], max_panels: int = 16,
                  cols: int = 4) -> bytes:
    """A grid of small panels, one per scalar tag: the raw values (thin) and an exponential moving average."""
    tags = list(scalars)[:max_panels]
    rows = max(1, math.ceil(len(tags) / cols))
    fig = Figure(figsize=(3.2 * cols, 2.3 * rows + 0.5))
    fig.suptitle(title, fontsize=12)
    for i, tag in enumerate(tags):
        ax = fig.add_subplot(rows, cols, i + 1)
        x, y = scalars[tag]
        finite = np.isfinite(y)
        x, y = x[finite], y[finite]
        if len(x) == 0:
            ax.text(0.5, 0.5, "no finite values", ha="center", va="center", transform=ax.transAxes, fontsize=8)
        else:
            alpha = min(0.95, max(0.0, 1.0 - 8.0 / len(x))) if len(x) > 10 else 0.0
            xs, ys = _thin(x, y)
            ax.plot(xs, ys, color="#1f77b4", alpha=0.35 if alpha else 1.0, lw=0.8, marker="o" if len(x) < 12 else None,
                    ms=3)
            if alpha:
                xe, ye = _thin(x, _ema(y, alpha))
                ax.plot(xe, ye, color="#1f77b4", lw=1.6)
            pos = y[y > 0]
            if len(pos) == len(y) and len(y) > 2 and pos.max() / max(pos.min(), 1e-12) > 100:
                ax.set_yscale("log")
        ax.set_title(tag, fontsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if i >= len(tags) - cols:
            ax.set_xlabel("step", fontsize=7)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return png_bytes(fig)


# ------------------------------------------------------------------------------------------------- abilities


def abilities_figure(columns: list[str], ours: list[tuple[str, str, list[tuple[float | None, float | None]]]],
                     paper: list[tuple[str, list[tuple[float | None, float | None]]]]) -> bytes:
    """Grouped bars per ability: our agents (solid, one colour per agent, darker to lighter for conservative, moderate,
    aggressive; error bars = std over seeds) and the paper's rows (hatched grey). `ours`: (label, agent key, values)."""
    series = [(lbl, key, vals, False) for lbl, key, vals in ours] + [(lbl, "", vals, True) for lbl, vals in paper]
    n = max(1, len(series))
    width = 0.84 / n
    fig = Figure(figsize=(13.5, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    cmap = colormaps["tab10"]
    agents = list(dict.fromkeys(key for _, key, _, p in series if not p))
    shade = dict(zip(NAMED_STYLES, (1.0, 0.72, 0.45)))
    x = np.arange(len(columns))
    for k, (lbl, key, vals, is_paper) in enumerate(series):
        means = np.array([np.nan if m is None else m for m, _ in vals], float)
        stds = np.array([0.0 if s is None else s for _, s in vals], float)
        style = lbl.rsplit("(", 1)[-1].rstrip(")") if "(" in lbl else ""
        if is_paper:
            color, alpha = "#9a9a9a", shade.get(style, 0.72) * 0.8
        else:
            color, alpha = cmap(agents.index(key) % 10), shade.get(style, 0.9)
        ax.bar(x - 0.42 + width * (k + 0.5), np.nan_to_num(means), width, yerr=np.where(np.isnan(means), 0, stds),
               color=color, alpha=alpha, hatch="//" if is_paper else None, edgecolor="#444444" if is_paper else color,
               capsize=1.5, label=("paper: " if is_paper else "") + lbl, error_kw={"lw": 0.7})
    ax.set_xticks(x)
    ax.set_xticklabels(columns, fontsize=9)
    ax.set_ylabel("ability score (% of routes succeeded)", fontsize=9)
    ax.set_ylim(0, 100)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=min(4, n), loc="upper center", bbox_to_anchor=(0.5, -0.08), frameon=False)
    fig.tight_layout()
    return png_bytes(fig)


# ------------------------------------------------------------------------------------------------- camera strips


def strip_figure(img: np.ndarray, steps: list[int], context: int, dt: float, row_labels: list[str],
                 title: str) -> bytes:
    """The real-vs-imagined strip of world_model/visualize.py with time labels under its columns and the camera /
    row kind beside its rows."""
    h, w = img.shape[:2]
    ncol = len(steps)
    col_w = (w + 1) / ncol
    nrow = len(row_labels)
    row_h = (h + 3) / max(1, nrow)
    scale = 1.6
    fig = Figure(figsize=(w * scale / DPI + 1.9, h * scale / DPI + 0.9))
    ax = fig.add_axes((1.7 / (w * scale / DPI + 1.9), 0.6 / (h * scale / DPI + 0.9),
                       (w * scale / DPI) / (w * scale / DPI + 1.9), (h * scale / DPI) / (h * scale / DPI + 0.9)))
    ax.imshow(img, interpolation="nearest")
    ax.set_xticks([(k + 0.5) * col_w for k in range(ncol)])
    ax.set_xticklabels([f"{s * dt:.0f} s" if (s * dt) % 1 < 1e-6 else f"{s * dt:.1f} s" for s in steps], fontsize=8)
    ax.set_yticks([(r + 0.5) * row_h for r in range(nrow)])
    ax.set_yticklabels(row_labels, fontsize=8)
    ax.tick_params(length=0)
    for side in ("top", "right", "bottom", "left"):
        ax.spines[side].set_visible(False)
    ax.set_title(title, fontsize=9, loc="left")
    return png_bytes(fig)


# ------------------------------------------------------------------------------------------------- relevance


def _grid_overlay(ax, bev: np.ndarray, grid: np.ndarray | None, cmap: str, vmin: float, vmax: float, title: str,
                  labels_dist: np.ndarray, labels_ttc: np.ndarray, fig: Figure, cbar_label: str | None):
    hpx, wpx = bev.shape[:2]
    ax.imshow(bev, extent=(0, wpx, hpx, 0), interpolation="nearest")
    g = labels_dist.shape[0]
    im = None
    if grid is not None:
        # colour and opacity both grow with the value, so the road stays visible under low weights
        cm = colormaps[cmap]
        z = np.clip((np.asarray(grid, float) - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
        rgba = cm(z)
        rgba[..., 3] = 0.12 + 0.78 * z
        ax.imshow(rgba, extent=(0, wpx, hpx, 0), interpolation="nearest")
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        im = ScalarMappable(norm=Normalize(vmin, vmax), cmap=cm)
    cw, ch = wpx / g, hpx / g
    for k in range(1, g):
        ax.axhline(k * ch, color="white", lw=0.3, alpha=0.5)
        ax.axvline(k * cw, color="white", lw=0.3, alpha=0.5)
    for r in range(g):
        for c in range(g):
            if labels_ttc[r, c]:
                ax.add_patch(Rectangle((c * cw + 1, r * ch + 1), cw - 2, ch - 2, fill=False, ec=TTC_COLOR, lw=1.8))
            elif labels_dist[r, c]:
                ax.add_patch(Rectangle((c * cw + 1, r * ch + 1), cw - 2, ch - 2, fill=False, ec=DIST_COLOR, lw=1.4,
                                       ls="--"))
    ax.set_xlim(0, wpx)
    ax.set_ylim(hpx, 0)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)
    if im is not None:
        cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        cb.ax.tick_params(labelsize=7)
        if cbar_label:
            cb.set_label(cbar_label, fontsize=7)


def relevance_figure(bev: np.ndarray, maps: list[tuple[str, np.ndarray, str, float, float, str]],
                     labels_dist: np.ndarray, labels_ttc: np.ndarray, title: str) -> bytes:
    """The ego-centred BEV with the label grid, then one panel per relevance map (title, (G, G) values, colormap,
    vmin, vmax, colorbar label) over the same BEV. Labelled cells are outlined: yellow dashed = distance label,
    magenta = TTC label."""
    n = 1 + len(maps)
    fig = Figure(figsize=(3.3 * n, 3.6))
    fig.suptitle(title, fontsize=10)
    ax = fig.add_subplot(1, n, 1)
    _grid_overlay(ax, bev, None, "", 0, 1, "BEV, labelled regions", labels_dist, labels_ttc, fig, None)
    for k, (name, grid, cmap, vmin, vmax, cbl) in enumerate(maps):
        ax = fig.add_subplot(1, n, k + 2)
        _grid_overlay(ax, bev, grid, cmap, vmin, vmax, name, labels_dist, labels_ttc, fig, cbl)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return png_bytes(fig)


# ------------------------------------------------------------------------------------------------- trajectories


def trajectories_figure(panels: list[dict]) -> bytes:
    """One panel per route: its road map (a non-rotated BEV, world +x up and +y right as render_bev draws it) and
    the ego trajectory of each style. Each panel: {"title", "bev" (P, P, 3), "center" (x, y), "extent" (m),
    "tracks": [{"label", "style", "xy" (T, 2), "dt" (s)}], "route" (R, 2) or None}."""
    n = len(panels)
    fig = Figure(figsize=(5.4 * n, 6.6))
    cmap = colormaps["tab10"]
    for i, p in enumerate(panels):
        ax = fig.add_subplot(1, n, i + 1)
        cx, cy = p["center"]
        e = p["extent"]
        # render_bev(ego_up=False): image column <-> world y (left to right), image row <-> world x (top = +x)
        ax.imshow(p["bev"], extent=(cy - e, cy + e, cx - e, cx + e), interpolation="nearest")
        if p.get("route") is not None and len(p["route"]):
            r = np.asarray(p["route"], float)
            ax.plot(r[:, 1], r[:, 0], color="#00e6ff", lw=1.0, ls=":", alpha=0.9, label="route")
        for k, tr in enumerate(p["tracks"]):
            xy = np.asarray(tr["xy"], float).reshape(-1, 2)
            if not len(xy):
                continue
            color = STYLE_COLORS.get(tr.get("style") or "", cmap(k % 10))
            ax.plot(xy[:, 1], xy[:, 0], color=color, lw=2.0, label=tr["label"], alpha=0.95)
            dt = float(tr.get("dt") or 0.0)
            if dt > 0:  # a dot every second
                every = max(1, int(round(1.0 / dt)))
                ax.plot(xy[::every, 1], xy[::every, 0], "o", color=color, ms=2.5)
            ax.plot(xy[0, 1], xy[0, 0], "o", mfc="white", mec=color, ms=7)
            ax.plot(xy[-1, 1], xy[-1, 0], "s", color=color, ms=6, mec="black", mew=0.6)
        lo = np.min([np.asarray(t["xy"], float).reshape(-1, 2).min(0) for t in p["tracks"] if len(t["xy"])], axis=0)
        hi = np.max([np.asarray(t["xy"], float).reshape(-1, 2).max(0) for t in p["tracks"] if len(t["xy"])], axis=0)
        mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2 + 12.0, 25.0)
        half = min(half, e)
        ax.set_xlim(mid[1] - half, mid[1] + half)
        ax.set_ylim(mid[0] - half, mid[0] + half)
        ax.set_xlabel("world y (m)", fontsize=8)
        ax.set_ylabel("world x (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_title(p["title"], fontsize=9)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.11), frameon=False, ncol=1)
    fig.tight_layout()
    return png_bytes(fig)
