"""Line plots drawn with Pillow (no matplotlib here): the per-pixel / per-plane depth and normal recall curves of
an evaluation, as PNG files."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from seqplanes.io.atomic import atomic_path

PALETTE = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189), (140, 86, 75))


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType: fixed-size bitmap font
        return ImageFont.load_default()


def _nice_ticks(lo: float, hi: float, count: int = 6) -> np.ndarray:
    """Round tick values covering [lo, hi] (steps of 1, 2, 2.5 or 5 times a power of ten)."""
    span = max(hi - lo, 1e-12)
    raw = span / max(count - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    first = math.ceil(lo / step - 1e-9) * step
    return np.arange(first, hi + step * 1e-6, step)


def line_plot(
    path: str | Path,
    series: Sequence[tuple[str, Sequence[float], Sequence[float]]],
    xlabel: str,
    ylabel: str,
    title: str = "",
    xlim: tuple[float, float] | None = None,
    ylim: tuple[float, float] | None = None,
    size: tuple[int, int] = (640, 480),
) -> Path:
    """Write a PNG line plot of ``series`` = [(label, xs, ys), ...] with axes, ticks, grid and a legend."""
    if not series:
        raise ValueError("line_plot needs at least one series")
    for label, xs, ys in series:
        if len(xs) != len(ys) or len(xs) == 0:
            raise ValueError(f"series {label!r} has {len(xs)} x values and {len(ys)} y values (need equal, > 0)")
    W, H = size
    xs_all = np.concatenate([np.asarray(s[1], float) for s in series])
    ys_all = np.concatenate([np.asarray(s[2], float) for s in series])
    x0, x1 = xlim or (float(xs_all.min()), float(xs_all.max()))
    y0, y1 = ylim or (float(ys_all.min()), float(ys_all.max()))
    if x1 <= x0:
        x0, x1 = x0 - 0.5, x0 + 0.5
    if y1 <= y0:
        y0, y1 = y0 - 0.5, y0 + 0.5
    left, right, top, bottom = 70, 20, 40 if title else 20, 55
    pw, ph = W - left - right, H - top - bottom

    def px(x, y):
        return left + (x - x0) / (x1 - x0) * pw, top + (1.0 - (y - y0) / (y1 - y0)) * ph

    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    small, normal = _font(13), _font(15)
    # grid and ticks
    for xt in _nice_ticks(x0, x1):
        u, _ = px(xt, y0)
        d.line([(u, top), (u, top + ph)], fill=(225, 225, 225))
        d.line([(u, top + ph), (u, top + ph + 5)], fill="black")
        d.text((u, top + ph + 8), f"{xt:g}", fill="black", font=small, anchor="mt")
    for yt in _nice_ticks(y0, y1):
        _, v = px(x0, yt)
        d.line([(left, v), (left + pw, v)], fill=(225, 225, 225))
        d.line([(left - 5, v), (left, v)], fill="black")
        d.text((left - 8, v), f"{yt:g}", fill="black", font=small, anchor="rm")
    d.rectangle([left, top, left + pw, top + ph], outline="black")
    d.text((left + pw / 2, H - 8), xlabel, fill="black", font=normal, anchor="md")
    ylab = Image.new("RGBA", (ph, 22), (255, 255, 255, 0))
    ImageDraw.Draw(ylab).text((ph / 2, 11), ylabel, fill="black", font=normal, anchor="mm")
    ylab = ylab.rotate(90, expand=True)
    img.paste(ylab, (4, top), ylab)
    if title:
        d.text((left + pw / 2, 12), title, fill="black", font=normal, anchor="mt")
    # series, clipped to the plot box
    for i, (_, xs, ys) in enumerate(series):
        color = PALETTE[i % len(PALETTE)]
        pts = [px(min(max(x, x0), x1), min(max(y, y0), y1)) for x, y in zip(xs, ys)]
        if len(pts) > 1:
            d.line(pts, fill=color, width=2)
        for u, v in pts:
            d.ellipse([u - 3, v - 3, u + 3, v + 3], fill=color)
    # legend (bottom right, inside the box)
    rows = [s[0] for s in series]
    lw = max(int(d.textlength(r, font=small)) for r in rows) + 40
    lx, ly = left + pw - lw - 10, top + ph - 20 * len(rows) - 10
    d.rectangle([lx, ly, lx + lw, ly + 20 * len(rows) + 4], fill="white", outline=(150, 150, 150))
    for i, label in enumerate(rows):
        color = PALETTE[i % len(PALETTE)]
        yy = ly + 12 + 20 * i
        d.line([(lx + 6, yy), (lx + 28, yy)], fill=color, width=2)
        d.text((lx + 34, yy), label, fill="black", font=small, anchor="lm")
    with atomic_path(path, "plot") as tmp:
        img.save(tmp, format="PNG")
    return Path(path)


RECALL_PLOTS = ("depth_recall.png", "normal_recall.png")  # the files plot_recall_curves writes into its folder


def plot_recall_curves(recall: dict, out_dir: str | Path, name: str = "seqplanes") -> list[Path]:
    """``depth_recall.png`` and ``normal_recall.png`` (per-pixel and per-plane recall in percent) in ``out_dir``.

    ``recall`` is the ``"recall"`` entry of an evaluation summary (fractions, thresholds in m / degrees).
    """
    out_dir = Path(out_dir)
    paths = []
    for kind, xkey, xlabel, fname in (
        ("depth", "depth_thresholds_m", "depth error threshold (m)", RECALL_PLOTS[0]),
        ("normal", "normal_thresholds_deg", "normal error threshold (deg)", RECALL_PLOTS[1]),
    ):
        xs = list(recall[xkey])
        series = [
            (f"{name} per-pixel", xs, [100 * v for v in recall[f"per_pixel_{kind}"]]),
            (f"{name} per-plane", xs, [100 * v for v in recall[f"per_plane_{kind}"]]),
        ]
        paths.append(line_plot(out_dir / fname, series, xlabel, "recall (%)", f"{kind} recall (mask IoU > 0.5)",
                               xlim=(0.0, max(xs)), ylim=(0.0, 100.0)))
    return paths
