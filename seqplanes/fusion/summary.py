"""What fusion keeps of a frame: its planes reduced to a :class:`~seqplanes.types.FrameSummary` (mask outlines as
polygons, mean colours) as soon as it is encoded, so fusion never needs the images again.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon

from seqplanes.types import FramePlanes, FrameSummary

EMPTY = Polygon()  # the empty outline


def _drop_small(geom, min_area: float):
    """Remove polygon parts and holes smaller than ``min_area`` from a (Multi)Polygon."""
    parts = geom.geoms if isinstance(geom, MultiPolygon) else [geom]
    kept = []
    for part in parts:
        if part.is_empty or part.area < min_area:
            continue
        holes = [h for h in part.interiors if Polygon(h).area >= min_area]
        kept.append(Polygon(part.exterior, holes))
    if not kept:
        return EMPTY
    return kept[0] if len(kept) == 1 else MultiPolygon(kept)


def mask_outlines(segmentation: np.ndarray, num_planes: int, simplify_px: float = 1.0, min_area_px: float = 4.0):
    """Outline of every plane's mask as a shapely (Multi)Polygon with holes, in pixel coordinates.

    Args:
        segmentation: ``[H, W]`` int plane index per pixel, ``-1`` (or anything outside ``[0, P)``) elsewhere.
        num_planes: ``P``.
        simplify_px: Douglas-Peucker tolerance (pixels); 1 px removes the pixel staircase of slanted edges
            while keeping the outline within a pixel of the mask.
        min_area_px: parts and holes smaller than this (pixels) are dropped (speckle).

    Returns:
        a tuple of ``P`` geometries; pixel ``(u, v)`` covers ``[u, u+1] x [v, v+1]``, so a mask of columns
        ``u0..u1-1`` and rows ``v0..v1-1`` has the outline ``box(u0, v0, u1, v1)``.
    """
    seg = np.asarray(segmentation)
    if seg.ndim != 2:
        raise ValueError(f"segmentation must be [H, W], got {seg.shape}")
    H, W = seg.shape
    padded = np.full((H, W + 2), -1, dtype=np.int64)
    padded[:, 1:-1] = seg
    padded[(padded < 0) | (padded >= num_planes)] = -1
    # horizontal runs: a boundary at x between columns x-1 and x; consecutive boundaries of a row bound a run
    rows, xs = np.nonzero(padded[:, 1:] != padded[:, :-1])
    same_row = rows[:-1] == rows[1:]
    v, u0, u1 = rows[:-1][same_row], xs[:-1][same_row], xs[1:][same_row]
    label = padded[v, u0 + 1]
    keep = label >= 0
    v, u0, u1, label = v[keep], u0[keep], u1[keep], label[keep]
    # stack identical runs of consecutive rows into one rectangle: far fewer boxes for the union
    order = np.lexsort((v, u1, u0, label))
    v, u0, u1, label = v[order], u0[order], u1[order], label[order]
    new = np.ones(len(v), dtype=bool)
    new[1:] = (label[1:] != label[:-1]) | (u0[1:] != u0[:-1]) | (u1[1:] != u1[:-1]) | (v[1:] != v[:-1] + 1)
    group = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    last_v = np.zeros(len(first), dtype=np.int64)
    np.maximum.at(last_v, group, v)
    boxes = shapely.box(u0[first], v[first], u1[first], last_v + 1)
    box_label = label[first]
    out = []
    for k in range(num_planes):
        sel = boxes[box_label == k]
        if len(sel) == 0:
            out.append(EMPTY)
            continue
        geom = shapely.union_all(sel)
        if simplify_px > 0:
            simple = geom.simplify(simplify_px, preserve_topology=True)
            # a sliver one or two pixels wide collapses under simplification: keep its pixel outline then
            geom = simple if simple.area >= 0.8 * geom.area else geom
        out.append(_drop_small(geom, min_area_px))
    return tuple(out)


def plane_colors(image: np.ndarray, segmentation: np.ndarray, num_planes: int) -> np.ndarray:
    """Mean colour ``[P, 3]`` (float, 0-255) of each plane's pixels; the image is sampled at the nearest pixel
    when its size differs from the segmentation's. Planes without pixels get grey (128)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3], got {image.shape}")
    h, w = segmentation.shape
    H, W = image.shape[:2]
    if (H, W) != (h, w):
        rows = np.minimum(((np.arange(h) + 0.5) * H / h).astype(np.int64), H - 1)
        cols = np.minimum(((np.arange(w) + 0.5) * W / w).astype(np.int64), W - 1)
        image = image[rows][:, cols]
    seg = segmentation.ravel()
    ok = (seg >= 0) & (seg < num_planes)
    lab = seg[ok]
    count = np.bincount(lab, minlength=num_planes)[:num_planes].astype(np.float64)
    pix = image.reshape(-1, 3)[ok].astype(np.float64)
    sums = np.stack([np.bincount(lab, weights=pix[:, c], minlength=num_planes)[:num_planes] for c in range(3)], 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count[:, None] > 0, sums / count[:, None], 128.0)


def summarize_frame(
    planes: FramePlanes, image: np.ndarray, simplify_px: float = 1.0, min_area_px: float = 4.0
) -> FrameSummary:
    """Reduce one frame to what fusion needs: planes, merge weights, mask outlines and colours."""
    P = planes.num_planes
    h, w = planes.segmentation.shape
    return FrameSummary(
        K=np.asarray(planes.K, dtype=np.float64),
        width=int(w),
        height=int(h),
        normals=np.asarray(planes.normals, dtype=np.float64).reshape(P, 3),
        offsets=np.asarray(planes.offsets, dtype=np.float64).reshape(P),
        weights=np.asarray(planes.areas, dtype=np.float64) * np.asarray(planes.scores, dtype=np.float64),
        outlines=mask_outlines(planes.segmentation, P, simplify_px, min_area_px),
        colors=plane_colors(image, planes.segmentation, P),
        areas=np.asarray(planes.areas, dtype=np.int64).reshape(P),
    )


def sample_outline(outline, count: int) -> np.ndarray:
    """About ``count`` points ``[m, 2]`` on a grid inside ``outline`` (pixel coordinates); its representative point
    when the grid misses a sliver, none for an empty outline."""
    if outline.is_empty:
        return np.zeros((0, 2))
    x0, y0, x1, y1 = outline.bounds
    step = max(np.sqrt(outline.area / max(count, 1)), 1e-6)
    xs, ys = np.meshgrid(np.arange(x0 + step / 2, x1, step), np.arange(y0 + step / 2, y1, step))
    xy = np.column_stack([xs.ravel(), ys.ravel()])
    xy = xy[shapely.contains_xy(outline, xy[:, 0], xy[:, 1])]
    if len(xy) == 0:
        pt = outline.representative_point()
        xy = np.array([[pt.x, pt.y]])
    return xy
