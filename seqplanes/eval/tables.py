"""Plain-text tables of an evaluation summary in the paper's layout: relative pose (COLMAP row beside ours), 3D plane
AP, correspondence, segmentation and per-pixel / per-plane recall (the last two alone for single-view summaries);
and the scene protocol's scene depth, single-view planar depth and pose errors."""

from __future__ import annotations

import math
from collections.abc import Sequence

from seqplanes.eval.metrics import AP_SETTINGS


def _num(v, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}"


def _pct(v) -> str:
    return "-" if v is None else f"{100.0 * v:.1f}%"


def render_table(title: str, groups: Sequence[tuple[str, int]], header: Sequence[str],
                 rows: Sequence[Sequence[str]]) -> str:
    """A text table: ``groups`` are (label, number of columns) spanning ``header`` after the first (row-name) column."""
    cols = len(header)
    if any(len(r) != cols for r in rows) or sum(n for _, n in groups) not in (0, cols - 1):
        raise ValueError(f"table {title!r}: {cols} header columns, rows of {[len(r) for r in rows]}, groups {groups}")
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    # widen columns so each group label fits over its span
    start = 1
    for label, n in groups:
        span = sum(widths[start : start + n]) + 3 * (n - 1)
        if len(label) > span:
            widths[start + n - 1] += len(label) - span
        start += n

    def line(cells):
        parts = [str(cells[0]).ljust(widths[0])] + [str(c).rjust(w) for c, w in zip(cells[1:], widths[1:])]
        return " | ".join(parts)

    out = [title]
    if groups:
        start, parts = 1, [" " * widths[0]]
        for label, n in groups:
            span = sum(widths[start : start + n]) + 3 * (n - 1)
            parts.append(label.center(span))
            start += n
        out.append(" | ".join(parts))
    out.append(line(header))
    out.append("-+-".join("-" * w for w in widths))
    out += [line(r) for r in rows]
    return "\n".join(out)


def pose_table(summary: dict, name: str = "seqplanes") -> str:
    """Relative pose: translation and rotation median / mean / shares; COLMAP (rotation only) first if present."""
    header = ["Method", "Med.", "Mean", "<=1m", "<=0.5m", "<=0.2m", "Med.", "Mean", "<=30deg", "<=15deg", "<=10deg"]
    rows = []
    colmap = summary.get("colmap")
    if colmap:
        r = colmap["rotation"]
        label = f"COLMAP SIFT+E (rot. only, {colmap['failures']} fail)"
        rows.append([label, "-", "-", "-", "-", "-", _num(r["median_deg"]), _num(r["mean_deg"]),
                     _pct(r["le_30deg"]), _pct(r["le_15deg"]), _pct(r["le_10deg"])])
    t, r = summary["pose"]["translation"], summary["pose"]["rotation"]
    rows.append([name, _num(t["median_m"]), _num(t["mean_m"]), _pct(t["le_1m"]), _pct(t["le_0.5m"]), _pct(t["le_0.2m"]),
                 _num(r["median_deg"]), _num(r["mean_deg"]), _pct(r["le_30deg"]), _pct(r["le_15deg"]),
                 _pct(r["le_10deg"])])
    title = f"Relative camera pose ({summary['pairs']} pairs)"
    if colmap:
        title += "; COLMAP failures count as 180 deg in Med./Mean and miss every threshold"
    return render_table(title, [("Translation (m)", 5), ("Rotation (deg)", 5)], header, rows)


def ap_table(summary: dict, name: str = "seqplanes") -> str:
    """3D plane AP (percent) at the three (offset, normal) settings with All / -Offset / -Normal."""
    groups, header, row = [], ["Method"], [name]
    for key, beta, alpha in AP_SETTINGS:
        groups.append((f"Offset<={beta:g}m, Normal<={alpha:g}deg", 3))
        header += ["All", "-Offset", "-Normal"]
        ap = summary["ap"][key]
        row += [_num(ap["all"]), _num(ap["no_offset"]), _num(ap["no_normal"])]
    return render_table("Average precision of 3D plane reconstruction (mask IoU >= 0.5)", groups, header, [row])


def correspondence_table(summary: dict, name: str = "seqplanes") -> str:
    c = summary["correspondence"]
    return render_table(
        "Plane correspondence", [("Correspondence", 4)], ["Method", "Precision", "Recall", "F-score", "TP"],
        [[name, _num(c["precision"], 3), _num(c["recall"], 3), _num(c["f_score"], 3), str(c["tp"])]],
    )


def segmentation_table(summary: dict, name: str = "seqplanes") -> str:
    s = summary["segmentation"]
    return render_table(
        "Plane segmentation (inside the ground-truth planar region)", [], ["Method", "VI (lower)", "RI", "SC"],
        [[name, _num(s["vi"], 3), _num(s["ri"], 3), _num(s["sc"], 3)]],
    )


def _at(thresholds: Sequence[float], values: Sequence[float], t: float):
    for x, v in zip(thresholds, values):
        if abs(x - t) < 1e-9:
            return v
    return None


def recall_table(summary: dict, name: str = "seqplanes") -> str:
    """Per-pixel / per-plane recall (percent) at depth 0.10 / 0.60 m and normal 5 / 30 deg, and the plane errors."""
    rc, pp = summary["recall"], summary["plane_params"]

    def pair(kind: str, t: float) -> str:
        th = rc["depth_thresholds_m"] if kind == "depth" else rc["normal_thresholds_deg"]
        px, pl = _at(th, rc[f"per_pixel_{kind}"], t), _at(th, rc[f"per_plane_{kind}"], t)
        return "-" if px is None or pl is None else f"{100 * px:.2f}/{100 * pl:.2f}"

    row = [name, pair("depth", 0.10), pair("depth", 0.60), pair("normal", 5.0), pair("normal", 30.0),
           _num(pp["normal_error_deg"]), _num(pp["offset_error_mm"])]
    return render_table(
        "Per-pixel/per-plane recall (percent) and plane parameter errors (Hungarian-matched)",
        [("Depth", 2), ("Normal", 2), ("Errors", 2)],
        ["Method", "@0.10m", "@0.60m", "@5deg", "@30deg", "Normal(deg)", "Offset(mm)"], [row],
    )


def format_tables(summary: dict, name: str = "seqplanes") -> str:
    """Every table of a summary, separated by blank lines; a single-view summary (``pose`` / ``ap`` /
    ``correspondence`` ``None``) gives PlaneRecTR's ScanNetv1 tables only: segmentation, then recall and errors."""
    tables = (("pose", pose_table), ("ap", ap_table), ("correspondence", correspondence_table),
              ("segmentation", segmentation_table), ("recall", recall_table))
    return "\n\n".join(f(summary, name) for key, f in tables if summary.get(key) is not None)


def _depth_row(label: str, d: dict) -> list[str]:
    return [label, str(d["views"]), _num(d["coverage"], 3), _num(d["delta1"], 3), _num(d["delta1_covered"], 3),
            _num(d["abs_rel"], 3)]


_DEPTH_HEADER = ["Views", "n", "Coverage", "delta1", "delta1 (covered)", "AbsRel"]


def scene_tables(summary: dict, name: str = "seqplanes") -> str:
    """The scene protocol (``SequenceEvaluation.as_dict``): scene depth on used / novel views, single-view planar
    depth, pose errors."""
    sd, sv, poses = summary["scene_depth"], summary["single_view_depth"], summary["poses"]
    al = sd["alignment"]
    w, h = sd["resolution"]
    rows = [_depth_row("used", sd["used"])] + ([_depth_row("novel", sd["novel"])] if sd["novel"] else [])
    both = sd.get("with_points")
    if both:
        rows += [_depth_row("used, planes + points", both["used"])] + (
            [_depth_row("novel, planes + points", both["novel"])] if both["novel"] else [])
    spacing = "frames chosen from the video" if summary["stride"] is None else f"stride {summary['stride']}"
    title = (f"Scene depth of {name} ({summary['frames_used']} of {summary['views']} views used, {spacing}; "
             f"{sd['tracks']} plane meshes ray-cast at {w}x{h}; alignment {al['mode']} by "
             f"{al['method']}, scale {al['scale']:.3f})\ndelta1: share of the valid ground-truth pixels within a "
             "factor 1.25 (misses fail); delta1 (covered) and AbsRel: on the pixels a plane covers")
    out = [render_table(title, [], _DEPTH_HEADER, rows)]
    sw, sh = sv["resolution"]
    out.append(render_table(
        f"Single-view planar depth against ground-truth depth (predictions at {sw}x{sh}, ground truth resampled)",
        [], _DEPTH_HEADER, [_depth_row("used", sv)]))
    sc = sv.get("scale")
    if sc and sc["views"]:
        slope = "n/a" if sc["depth_slope"] is None else f"{sc['depth_slope']:.2f}"
        out.append(f"Single-view scale: per-view factor (median true / predicted depth) {sc['ratio_median']:.3f} "
                   f"(quartiles {sc['ratio_p25']:.3f} - {sc['ratio_p75']:.3f}); delta1 (covered) with each view "
                   f"scaled {sc['delta1_scaled']:.3f}; depth slope {slope} (1: the predicted depth follows how far "
                   "each view looks, 0: one depth for every view)")
    if poses is None:
        out.append("Poses: a single frame, no pose errors")
    else:
        out.append(
            f"Poses ({poses['frames']} frames, {poses['pairs']} adjacent pairs): ATE {poses['ate_m']:.3f} m "
            f"(Sim(3)-aligned, scale {poses['sim3_scale']:.3f}); per pair rotation median "
            f"{poses['rotation_median_deg']:.2f} deg (max {poses['rotation_max_deg']:.2f}), translation median "
            f"{poses['translation_median_m']:.3f} m, direction median "
            f"{poses['translation_direction_median_deg']:.1f} deg")
    return "\n\n".join(out)
