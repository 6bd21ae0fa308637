"""Shared dataset pieces: COCO mask formats, instance selection, correspondences and co-visibility."""

import numpy as np
import pytest
import torch

from seqplanes import geometry as g
from seqplanes.datasets import samples as s


def test_rle_known_strings():
    # runs [1, 1, 2]: "112"; runs [3, 2, 5, 1]: runs from the fourth on are stored as the difference to the
    # run two before, so the fourth is 1 - 2 = -1 -> low 5 bits 31 (sign bit set, no more) -> 31 + 48 = "O"
    assert s.rle_string_from_counts([1, 1, 2]) == "112"
    assert s.rle_string_from_counts([3, 2, 5, 1]) == "325O"
    assert s.rle_counts_from_string("325O") == [3, 2, 5, 1]
    # 40 = 0b01000 | 1 << 5: two characters, "X" (8 + 32 + 48) then "1" (1 + 48)
    assert s.rle_string_from_counts([40]) == "X1" and s.rle_counts_from_string("X1") == [40]
    # a 2x2 mask with only (row 1, col 0) set: column-major [0, 1, 0, 0] -> runs [1, 1, 2]
    mask = s.decode_rle({"size": [2, 2], "counts": "112"})
    assert mask.tolist() == [[False, False], [True, False]]
    assert s.decode_rle({"size": [2, 2], "counts": [1, 1, 2]}).tolist() == mask.tolist()


def test_rle_round_trip_large_runs():
    rng = np.random.default_rng(0)
    mask = np.zeros((37, 53), bool)
    mask[3:30, 5:40] = True
    mask[rng.random(mask.shape) < 0.05] ^= True
    rle = s.encode_rle(mask)
    np.testing.assert_array_equal(s.decode_rle(rle), mask)
    full = np.ones((40, 50), bool)  # starts with a zero-length run of zeros; one run of 2000 needs 3 characters
    np.testing.assert_array_equal(s.decode_rle(s.encode_rle(full)), full)
    with pytest.raises(ValueError, match="H \\* W"):
        s.decode_rle({"size": [2, 2], "counts": [1, 1]})
    with pytest.raises(ValueError, match="truncated"):
        s.rle_counts_from_string("1\x60")  # 0x60 - 48 = 0x30: "more" set on the last character
    with pytest.raises(ValueError, match="size"):
        s.decode_rle({"counts": "1"})


def test_rectangle_polygon_rasterises_exactly():
    # cv2.findContours of a filled rectangle gives its corner pixels; the rasterised polygon is the rectangle
    H, W = 12, 16
    mask = np.zeros((H, W), bool)
    mask[2:7, 3:11] = True
    poly = [[3, 2, 3, 6, 10, 6, 10, 2]]
    np.testing.assert_array_equal(s.rasterize_polygons(poly, H, W), mask)
    np.testing.assert_array_equal(s.annotation_mask(poly, H, W), mask)
    # several polygons: union; a single point polygon: one pixel
    two = s.rasterize_polygons([[0, 0, 1, 0, 1, 1, 0, 1], [15, 11]], H, W)
    assert two.sum() == 5 and two[11, 15] and two[1, 1]


def test_polygon_holes_are_filled_like_pycocotools_merge():
    outer = [0, 0, 0, 9, 9, 9, 9, 0]
    inner = [3, 3, 3, 6, 6, 6, 6, 3]
    assert s.rasterize_polygons([outer, inner], 10, 10).all()


def test_annotation_mask_dispatch_and_errors():
    rle = s.encode_rle(np.eye(4, dtype=bool))
    np.testing.assert_array_equal(s.annotation_mask(rle, 4, 4), np.eye(4, dtype=bool))
    with pytest.raises(ValueError, match="RLE of size"):
        s.annotation_mask(rle, 5, 4)
    with pytest.raises(ValueError, match="polygon list or an RLE"):
        s.annotation_mask("abc", 4, 4)
    with pytest.raises(ValueError, match="even number"):
        s.rasterize_polygons([[1, 2, 3]], 4, 4)


def test_plane_ids_from_corr():
    ids_a, ids_b = s.plane_ids_from_corr(3, 4, [[2, 0], [0, 3]])
    assert ids_a.tolist() == [1, 2, 3]
    assert ids_b.tolist() == [3, 4, 5, 1]
    with pytest.raises(ValueError, match="outside"):
        s.plane_ids_from_corr(2, 2, [[2, 0]])
    with pytest.raises(ValueError, match="two planes"):
        s.plane_ids_from_corr(2, 2, [[0, 0], [1, 0]])


def _frame_inputs():
    H, W = 8, 10
    masks = np.zeros((4, H, W), bool)
    masks[0, :2] = True  # 20 px
    masks[1, 2:6, :5] = True  # 20 px (ties keep source order)
    masks[2, 2:8, 5:] = True  # 30 px
    masks[3, 7, :2] = True  # 2 px
    params = np.array([[0, 1, 0.5], [0, -1, 0.2], [1, 0, 0.3], [0, 0, 1.0]], float)
    image = np.full((H, W, 3), 200, np.uint8)
    K = np.array([[10.0, 0, 5], [0, 10, 4], [0, 0, 1]])
    depth = np.full((H, W), 2.0, np.float32)
    depth[0, 0] = np.nan
    depth[0, 1] = -1.0
    return image, K, depth, masks, params


def test_frame_sample_selection_order_and_non_plane():
    image, K, depth, masks, params = _frame_inputs()
    sample = s.frame_sample(image, K, depth, masks, params, np.array([5, 6, 7, 8]), np.eye(4),
                            max_planes=2, min_area=3)
    assert sample["labels"].tolist() == [1, 1, 0]
    assert sample["plane_ids"].tolist() == [7, 5, 0]  # largest first (30 px), ties by smaller id, at most 2
    np.testing.assert_array_equal(sample["masks"][0].numpy(), masks[2])
    # non-plane = valid-depth pixels of no source plane (not those of the dropped planes 6 and 8, nor the
    # two invalid-depth pixels)
    expected_np = ~masks.any(0) & (sample["depth"].numpy() > 0)
    np.testing.assert_array_equal(sample["masks"][2].numpy(), expected_np)
    np.testing.assert_allclose(sample["params"].numpy(), np.vstack([params[2], params[0], np.zeros(3)]))
    assert sample["image"].shape == (3, 8, 10) and sample["image"].dtype == torch.float32
    assert float(sample["image"].max()) == pytest.approx(200 / 255)
    assert sample["depth"][0, 0] == 0 and sample["depth"][0, 1] == 0 and sample["depth"][1, 1] == 2.0
    assert sample["masks"].dtype == torch.bool and sample["world_from_cam"].shape == (4, 4)
    assert set(sample) == {"image", "K", "depth", "masks", "labels", "params", "plane_ids", "world_from_cam"}


def test_frame_sample_invalid_planes_and_fully_planar():
    image, K, depth, masks, params = _frame_inputs()
    masks[3] = ~masks[:3].any(0)  # now the planes cover the image
    sample = s.frame_sample(image, K, depth, masks, params, np.arange(1, 5), np.eye(4), max_planes=10,
                            min_area=1, valid=np.array([True, False, True, True]))
    assert sample["plane_ids"].tolist() == [3, 1, 4]  # 30, 20 and 10 pixels; plane 2 is invalid
    assert sample["labels"].tolist() == [1, 1, 1]  # plane 2's pixels are not non-plane either
    empty = s.frame_sample(image, K, depth, masks[:0], params[:0], np.zeros(0, int), np.eye(4),
                           max_planes=10, min_area=1)
    assert empty["labels"].tolist() == [0] and int(empty["masks"].sum()) == int((depth > 0).sum())
    with pytest.raises(ValueError, match="do not fit"):
        s.frame_sample(image, K, depth, masks[:2], params, np.arange(4), np.eye(4), max_planes=1, min_area=1)
    with pytest.raises(ValueError, match="distinct"):
        s.frame_sample(image, K, depth, masks, params, np.array([1, 1, 2, 3]), np.eye(4), max_planes=1, min_area=1)


def test_frame_sample_resize_scales_K_and_keeps_planar_depth():
    H, W = 24, 32
    K = np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]])
    p = np.array([0.05, 0.3, 0.4])
    depth = g.planar_depth(p, K, H, W).astype(np.float32)
    masks = np.ones((1, H, W), bool)
    image = np.zeros((H, W, 3), np.uint8)
    sample = s.frame_sample(image, K, depth, masks, p[None], np.array([1]), np.eye(4), max_planes=5,
                            min_area=1, size=(16, 12))
    np.testing.assert_allclose(sample["K"].numpy(), g.scale_intrinsics(K, 0.5, 0.5), atol=1e-6)
    # nearest-neighbour depth keeps values of source pixels: within the depth change over half a source pixel
    resized = g.planar_depth(p, sample["K"].double().numpy(), 12, 16)
    np.testing.assert_allclose(sample["depth"].numpy(), resized, rtol=0.03)
    assert sample["masks"].shape == (1, 12, 16)


def test_build_pair_correspondences_and_overlap():
    H, W = 24, 32
    K = np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]])
    masks = np.zeros((3, H, W), bool)
    masks[0, :8] = masks[1, 8:16] = masks[2, 16:] = True
    view = {"image": np.zeros((H, W, 3), np.uint8), "K": K, "depth": np.full((H, W), 2.0, np.float32),
            "masks": masks, "params": np.array([[0, 0, 0.5], [0, 0.1, 0.5], [0.1, 0, 0.5]]), "valid": None}
    # b's planes are a's in reverse size order; a's plane 0 <-> b's plane 2, a's 2 <-> b's 1
    vb = dict(view, masks=masks[[2, 0, 1]].copy())
    vb["masks"][0, 16:20] = False  # b's plane 0 (a's 2) shrinks: b's instance order is 1, 2, 0
    pair = s.build_pair(view, vb, np.array([[0, 2], [2, 1]]), np.eye(4), size=None, max_planes=10, min_area=1)
    ids_a, ids_b = pair["a"]["plane_ids"].tolist(), pair["b"]["plane_ids"].tolist()
    for i, j in pair["corr"].tolist():
        assert ids_a[i] == ids_b[j] > 0
    assert len(pair["corr"]) == 2
    assert pair["overlap"] == pytest.approx(1.0)  # the same depth from the same place
    moved = g.make_pose(np.eye(3), [2.0 * 16 / 30, 0.0, 0.0])  # b seen from a shifted by half an image
    assert s.build_pair(view, vb, np.zeros((0, 2)), moved, size=None, max_planes=10,
                        min_area=1)["overlap"] == pytest.approx(0.5, abs=0.05)
