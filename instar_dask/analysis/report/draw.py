"""Shared drawing of the report: figure size and percentile constants, the quantity tables, and
helpers that draw on private matplotlib Figures (Agg canvas) and save them as PNGs."""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Resolution of every figure [dots per inch]; figure sizes are fixed, so pixel sizes are too.
DPI = 100
#: zlib level of the PNGs (lossless at every level; 1 is the fastest).
PNG_COMPRESS_LEVEL = 1
#: rcParams of every figure (:func:`style`): titles at a fixed height above their panel
#: (matplotlib otherwise measures every tick label of a panel's row again to place each title).
STYLE = {"axes.titley": 1.0}

STATS = ("p0.135", "p16", "p50", "p84", "p99.865")
DEG = 180.0 / math.pi
ANGLE_QUANTITIES = ("alpha", "beta", "alpha_total")
#: Flow angles are drawn only while the planet-relative speed exceeds this [m/s] (undefined at hover).
MIN_ANGLE_SPEED = 50.0
KEY_EVENTS = ("entry_interface", "peak_deceleration", "parachute_deployment", "touchdown")

# name, label, unit, scale (display = SI * scale), unit and scale of a difference to the truth
TRAJECTORY_QUANTITIES = (
    ("altitude", "altitude", "km", 1e-3, "m", 1.0),
    ("speed", "planet-relative speed", "m/s", 1.0, "m/s", 1.0),
    ("mach", "Mach number", "1", 1.0, "1", 1.0),
    ("dynamic_pressure", "dynamic pressure", "kPa", 1e-3, "Pa", 1.0),
    ("alpha", "angle of attack α", "deg", DEG, "deg", DEG),
    ("beta", "sideslip angle β", "deg", DEG, "deg", DEG),
    ("alpha_total", "total angle of attack α_T", "deg", DEG, "deg", DEG),
    ("axial_force_coefficient", "axial force coefficient C_A", "1", 1.0, "1", 1.0),
)
ATMOSPHERE_QUANTITIES = (
    ("density", "density", "kg/m³", 1.0, True),
    ("pressure", "pressure", "Pa", 1.0, True),
    ("temperature", "temperature", "K", 1.0, False),
)
# display unit of a parameter: SI unit -> (display unit, scale)
PARAM_DISPLAY = {"rad": ("deg", DEG), "rad s-1": ("deg/h", DEG * 3600.0), "1": ("ppm", 1e6),
                 "m s-1": ("m/s", 1.0), "m s-2": ("m/s²", 1.0)}
SITE_AXES = ("east_longitude", "latitude", "radius")
SITE_LABELS = {"east_longitude": "Δ East longitude [m]", "latitude": "Δ latitude [m]",
               "radius": "Δ radius [m]"}


@dataclass
class _Figure:
    """A figure written into the report directory: its file name, title, caption, pixel size."""

    name: str
    title: str
    caption: str
    width: int
    height: int


def _bands(summary, var: str, scale: float = 1.0) -> dict | None:
    if summary is None or var not in summary.data_vars:
        return None
    da = summary[var]
    stats = [str(s) for s in da["stat"].values]
    vals = np.asarray(da.values, dtype=float)
    out = {s: vals[stats.index(s)] * scale for s in STATS + ("mean",) if s in stats}
    return out if all(s in out for s in STATS) else None


# ------------------------------------------------------------------------------------------
# Figure helpers (private Figure objects on the Agg canvas)
# ------------------------------------------------------------------------------------------


def style():
    """The context every figure is drawn in (:data:`STYLE`)."""
    import matplotlib as mpl

    return mpl.rc_context(STYLE)


def _figure(width_in: float, height_in: float):
    """A private Figure on the Agg canvas, laid out by :func:`_fixed_layout` when saved."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


#: Fixed margins [in] of every figure (a layout engine measures every text of a figure again
#: before it is drawn: ~40 % of the report's drawing time): left (tick labels and y label),
#: right, bottom (tick labels and x label), top (axes titles), the figure title's band, and the
#: gaps between panels that carry their own labels or share them (a figure legend's band is
#: measured).
MARGINS_IN = {"left": 0.95, "right": 0.3, "bottom": 0.6, "top": 0.35, "suptitle": 0.4,
              "wgap": 1.0, "wgap_shared": 0.35, "hgap": 0.75, "hgap_shared": 0.35}


def _fixed_layout(fig) -> None:
    """Place the figure's grid of panels with the fixed margins of :data:`MARGINS_IN`."""
    axes = [ax for ax in fig.axes if ax.get_subplotspec() is not None]
    if not axes:
        return
    nrows, ncols = axes[0].get_subplotspec().get_gridspec().get_geometry()
    m = MARGINS_IN
    w, h = fig.get_size_inches()
    top = m["top"] + (m["suptitle"] if fig._suptitle is not None else 0.0)
    legend_in = 0.0
    for leg in fig.legends:  # measured: a legend's rows depend on its entries
        leg.set_loc("lower center")
        leg.set_bbox_to_anchor((0.5, 0.04 / h), transform=fig.transFigure)
        legend_in = max(legend_in, leg.get_window_extent(fig.canvas.get_renderer()).height / fig.dpi + 0.08)
    bottom = m["bottom"] + legend_in

    def shared(kind):
        if len(axes) < 2:
            return False
        group = axes[0].get_shared_x_axes() if kind == "x" else axes[0].get_shared_y_axes()
        return all(group.joined(axes[0], ax) for ax in axes[1:])

    wgap = m["wgap_shared"] if shared("y") else m["wgap"]
    hgap = m["hgap_shared"] if shared("x") else m["hgap"]
    axw = (w - m["left"] - m["right"] - (ncols - 1) * wgap) / ncols
    axh = (h - top - bottom - (nrows - 1) * hgap) / nrows
    fig.subplots_adjust(left=m["left"] / w, right=1.0 - m["right"] / w, bottom=bottom / h, top=1.0 - top / h,
                        wspace=wgap / axw if ncols > 1 else 0.0, hspace=hgap / axh if nrows > 1 else 0.0)
    if fig._suptitle is not None:
        fig._suptitle.set_y(1.0 - 0.12 / h)
        fig._suptitle.set_va("top")


def _save(fig, out_dir: Path, name: str, title: str, caption: str) -> _Figure:
    _fixed_layout(fig)
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    (out_dir / name).write_bytes(png_bytes(rgba, DPI))
    return _Figure(name, title, caption, rgba.shape[1], rgba.shape[0])


def png_bytes(rgba: np.ndarray, dpi: float, level: int = PNG_COMPRESS_LEVEL) -> bytes:
    """A PNG of the image ``rgba`` (height, width, 4) uint8: 8-bit RGB when it is opaque, else
    RGBA; scanlines unfiltered, zlib ``level``; the resolution ``dpi`` in a pHYs chunk.

    Written here rather than by Pillow, whose encoder tries every scanline filter on every row:
    plots (flat colours) compress as well unfiltered, in about half the time (25 vs 55-80 ms
    for a report figure) and into smaller files."""
    h, w, _ = rgba.shape
    img = rgba[..., :3] if bool(np.all(rgba[..., 3] == 255)) else rgba
    raw = np.zeros((h, 1 + w * img.shape[2]), np.uint8)  # each scanline: filter type 0, then its pixels
    raw[:, 1:] = img.reshape(h, -1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ppm = round(dpi / 0.0254)
    return (b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2 if img.shape[2] == 3 else 6, 0, 0, 0))
            + chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1))
            + chunk(b"IDAT", zlib.compress(raw.tobytes(), level)) + chunk(b"IEND", b""))


def _event_lines(ax, events: dict, label: bool) -> None:
    lo, hi = ax.get_xlim()
    for name in KEY_EVENTS:
        t = events.get(name)
        if t is None or not lo <= t <= hi:
            continue
        ax.axvline(t, color="0.55", lw=0.7, ls=":", zorder=0)
        if label:
            ax.text(t, 1.0, " " + name.replace("_", " "), transform=ax.get_xaxis_transform(),
                    rotation=90, va="top", ha="right", fontsize=7, color="0.35")


def _robust_limits(robust=(), core=(), *, log: bool = False, pad: float = 0.08, q=(2.0, 98.0)):
    """Axis limits: the ``q`` percentiles (over time) of each ``robust`` array and the full range
    of each ``core`` array, padded; None when nothing is finite. Keeps isolated noise (the top of
    the atmosphere window) from flattening the rest of a plot."""
    spans = []
    for arrays, qq in ((robust, q), (core, (0.0, 100.0))):
        for a in arrays:
            if a is None:
                continue
            v = np.asarray(a, dtype=float).ravel()
            v = v[np.isfinite(v) & (v > 0)] if log else v[np.isfinite(v)]
            if v.size:
                lo, hi = np.percentile(v, qq)
                spans.append((np.log10(lo), np.log10(hi)) if log else (float(lo), float(hi)))
    if not spans:
        return None
    lo, hi = min(a for a, _ in spans), max(b for _, b in spans)
    span = hi - lo if hi > lo else max(abs(hi), 1.0) * 1e-3
    lo, hi = lo - pad * span, hi + pad * span
    return (10 ** lo, 10 ** hi) if log else (lo, hi)


def _draw_band(ax, x, b: dict, *, color="C0", labels=True, vertical=False, log=False, floor=None):
    """Median with 16–84 % and 0.135–99.865 % bands; ``vertical``: bands along x, y = ``x``."""
    lo3, lo1, med, hi1, hi3 = (b[s] for s in STATS)
    if log and floor is not None:  # non-positive lower percentiles: draw the band to the axis edge
        lo3, lo1 = np.where(lo3 > 0, lo3, floor), np.where(lo1 > 0, lo1, floor)
    fill = ax.fill_betweenx if vertical else ax.fill_between
    fill(x, lo3, hi3, color=color, alpha=0.18, lw=0, label="0.135–99.865 %" if labels else None)
    fill(x, lo1, hi1, color=color, alpha=0.42, lw=0, label="16–84 %" if labels else None)
    if vertical:
        ax.plot(med, x, color=color, lw=1.2, label="median" if labels else None)
    else:
        ax.plot(x, med, color=color, lw=1.2, label="median" if labels else None)


def _finite_window(t, *arrays):
    ok = np.zeros(t.shape, bool)
    for a in arrays:
        if a is not None:
            ok |= np.isfinite(a)
    return ok


# ------------------------------------------------------------------------------------------
# Subsampling and number formatting
# ------------------------------------------------------------------------------------------


def _subsample(n: int, cap: int, seed: int) -> np.ndarray:
    if n <= cap:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, cap, replace=False))


def _shown(shown: int, total: int) -> str:
    """'(5,000 of 50,000 shown)' for a sample, '(1,000)' for everything."""
    return f"({shown:,} of {total:,} shown)" if shown < total else f"({total:,})"


def _num(x: float, sigma: float | None = None) -> str:
    """A number with enough digits to resolve a hundredth of ``sigma`` (or 4 significant)."""
    if x is None or not math.isfinite(x):
        return "–"
    ref = abs(sigma) if sigma is not None and math.isfinite(sigma) and sigma > 0 else None
    mag = max(abs(x), ref or 0.0)
    if mag == 0:
        return "0"
    if ref is not None and 1e-3 <= mag < 1e9:
        dec = max(0, 2 - int(math.floor(math.log10(ref))))
        if dec <= 8:
            return f"{x:.{dec}f}"
    if 1e-3 <= mag < 1e6:
        return f"{x:.4g}"
    return f"{x:.4e}"

