"""Printed tables (paper layout) and Pillow recall plots of an evaluation summary."""

import numpy as np
import pytest
from PIL import Image

from seqplanes.eval import plots, tables
from seqplanes.eval.metrics import AP_SETTINGS, DEPTH_RECALL_THRESHOLDS_M, NORMAL_RECALL_THRESHOLDS_DEG


@pytest.fixture
def summary():
    n = len(DEPTH_RECALL_THRESHOLDS_M)
    return {
        "pairs": 3,
        "pose": {
            "translation": {"median_m": 0.3, "mean_m": 0.45, "le_1m": 1.0, "le_0.5m": 2 / 3, "le_0.2m": 0.0},
            "rotation": {"median_deg": 4.3, "mean_deg": 17.16, "le_30deg": 0.876, "le_15deg": 0.841, "le_10deg": 0.797},
        },
        "ap": {k: {"all": 51.08, "no_offset": 51.73, "no_normal": 55.08} for k, _, _ in AP_SETTINGS},
        "correspondence": {"precision": 0.576, "recall": 0.552, "f_score": 0.564, "tp": 10192},
        "segmentation": {"vi": 0.777, "ri": 0.938, "sc": 0.836},
        "recall": {
            "depth_thresholds_m": list(DEPTH_RECALL_THRESHOLDS_M),
            "per_pixel_depth": list(np.linspace(0.1, 0.8, n)),
            "per_plane_depth": list(np.linspace(0.05, 0.65, n)),
            "normal_thresholds_deg": list(NORMAL_RECALL_THRESHOLDS_DEG),
            "per_pixel_normal": list(np.linspace(0.3, 0.82, n)),
            "per_plane_normal": list(np.linspace(0.2, 0.67, n)),
        },
        "plane_params": {"normal_error_deg": 10.32, "offset_error_mm": 191.09},
        "colmap": {"rotation": {"median_deg": 10.9, "mean_deg": 31.0, "le_30deg": 0.678, "le_15deg": 0.56,
                                "le_10deg": 0.484}, "failures": 1},
    }


def test_pose_table_has_colmap_row_first_and_paper_units(summary):
    text = tables.pose_table(summary)
    lines = text.splitlines()
    colmap_row = next(i for i, x in enumerate(lines) if x.startswith("COLMAP"))
    ours_row = next(i for i, x in enumerate(lines) if x.startswith("seqplanes"))
    assert colmap_row < ours_row
    assert "1 fail" in lines[colmap_row] and "10.90" in lines[colmap_row] and "67.8%" in lines[colmap_row]
    cells = [c.strip() for c in lines[ours_row].split("|")]
    assert cells == ["seqplanes", "0.30", "0.45", "100.0%", "66.7%", "0.0%", "4.30", "17.16", "87.6%", "84.1%",
                     "79.7%"]
    assert "Translation (m)" in text and "Rotation (deg)" in text
    summary["colmap"] = None
    assert "COLMAP" not in tables.pose_table(summary)


def test_ap_correspondence_segmentation_recall_tables(summary):
    ap = tables.ap_table(summary).splitlines()
    assert "Offset<=1m, Normal<=30deg" in ap[1] and "Offset<=0.2m, Normal<=5deg" in ap[1]
    assert [c.strip() for c in ap[-1].split("|")][1:] == ["51.08", "51.73", "55.08"] * 3
    corr = tables.correspondence_table(summary).splitlines()[-1]
    assert [c.strip() for c in corr.split("|")] == ["seqplanes", "0.576", "0.552", "0.564", "10192"]
    seg = tables.segmentation_table(summary).splitlines()[-1]
    assert [c.strip() for c in seg.split("|")] == ["seqplanes", "0.777", "0.938", "0.836"]
    rec = [c.strip() for c in tables.recall_table(summary).splitlines()[-1].split("|")]
    d = summary["recall"]
    assert rec[1] == f"{100 * d['per_pixel_depth'][1]:.2f}/{100 * d['per_plane_depth'][1]:.2f}"  # @0.10 m
    assert rec[4] == f"{100 * d['per_pixel_normal'][-1]:.2f}/{100 * d['per_plane_normal'][-1]:.2f}"  # @30 deg
    assert rec[5:] == ["10.32", "191.09"]
    assert tables.format_tables(summary).count("\n\n") == 4


def test_render_table_checks_shapes():
    with pytest.raises(ValueError):
        tables.render_table("t", [], ["a", "b"], [["1"]])


def test_nice_ticks():
    np.testing.assert_allclose(plots._nice_ticks(0.0, 0.6), [0.0, 0.2, 0.4, 0.6])
    np.testing.assert_allclose(plots._nice_ticks(0.0, 100.0), [0, 20, 40, 60, 80, 100])
    np.testing.assert_allclose(plots._nice_ticks(0.0, 30.0), [0, 10, 20, 30])
    np.testing.assert_allclose(plots._nice_ticks(2.5, 30.0, count=12), 2.5 * np.arange(1, 13))


def test_line_plot_draws_points_where_the_data_says(tmp_path):
    path = plots.line_plot(tmp_path / "p.png", [("a", [0.3], [50.0]), ("b", [0.6], [100.0])], "x", "y",
                           xlim=(0.0, 0.6), ylim=(0.0, 100.0), size=(400, 300))
    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape == (300, 400, 3)
    left, right, top, bottom = 70, 20, 20, 55  # the plot box of line_plot without a title
    u = left + 0.5 * (400 - left - right)
    v = top + 0.5 * (300 - top - bottom)
    assert tuple(img[int(v), int(u)]) == plots.PALETTE[0]
    assert tuple(img[top + 1, 400 - right - 2]) == plots.PALETTE[1]  # (0.6, 100): the top-right corner
    with pytest.raises(ValueError):
        plots.line_plot(tmp_path / "q.png", [("a", [1, 2], [1])], "x", "y")


def test_plot_recall_curves_writes_two_pngs(summary, tmp_path):
    paths = plots.plot_recall_curves(summary["recall"], tmp_path / "plots")
    assert [p.name for p in paths] == ["depth_recall.png", "normal_recall.png"]
    for p in paths:
        im = Image.open(p)
        assert im.size == (640, 480) and im.format == "PNG"
        colours = {tuple(c) for c in np.asarray(im.convert("RGB")).reshape(-1, 3)}
        assert plots.PALETTE[0] in colours and plots.PALETTE[1] in colours
