"""Hand-made cases with known answers for seqplanes.eval.metrics (pose, AP, correspondence, segmentation, recall)."""

import math

import numpy as np
import pytest

from seqplanes import geometry as g
from seqplanes.eval import metrics as em
from seqplanes.types import FramePlanes

# ------------------------------------------------------------------------------------------------
# helpers: a tiny synthetic frame with block-shaped planes
# ------------------------------------------------------------------------------------------------


def block_segmentation(height=8, width=12, splits=(4, 8)):
    """Columns [0, s0) -> plane 0, [s0, s1) -> plane 1, [s1, W) -> plane 2 (or -1 when only 2 splits)."""
    seg = np.full((height, width), -1, dtype=np.int64)
    edges = (0, *splits, width)
    for k in range(len(edges) - 1):
        seg[:, edges[k] : edges[k + 1]] = k
    return seg


def frame_planes(seg, normals, offsets, scores=None, depth=None, K=None):
    P = len(offsets)
    return FramePlanes(
        segmentation=np.asarray(seg, np.int32),
        normals=np.asarray(normals, np.float64).reshape(P, 3),
        offsets=np.asarray(offsets, np.float64),
        scores=np.ones(P) if scores is None else np.asarray(scores, np.float64),
        depth=np.zeros(seg.shape, np.float32) if depth is None else np.asarray(depth, np.float32),
        K=np.eye(3) if K is None else K,
        query_index=np.arange(P),
    )


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


# ------------------------------------------------------------------------------------------------
# relative pose
# ------------------------------------------------------------------------------------------------


def test_relative_pose_errors_known_rotation_and_translation():
    rng = np.random.default_rng(3)
    gt = g.make_pose(g.so3_exp(unit(rng.normal(size=3)) * 0.7), rng.normal(size=3))
    axis = unit([0.3, -1.0, 0.2])
    pred = g.make_pose(gt[:3, :3] @ g.so3_exp(axis * math.radians(12.5)), gt[:3, 3] + np.array([0.3, 0.0, -0.4]))
    t_err, r_err = em.relative_pose_errors(pred[None], gt[None])
    assert t_err[0] == pytest.approx(0.5, abs=1e-12)
    assert r_err[0] == pytest.approx(12.5, abs=1e-9)


def test_translation_stats_hand_computed():
    s = em.translation_stats(np.array([0.1, 0.3, 0.7, 1.5]))
    assert s == pytest.approx({"median_m": 0.5, "mean_m": 0.65, "le_1m": 0.75, "le_0.5m": 0.5, "le_0.2m": 0.25})


def test_rotation_stats_boundaries_inclusive_and_failures_as_180():
    # exactly 10 and 30 degrees count as "<=" hits
    s = em.rotation_stats(np.array([10.0, 30.0]))
    assert s["le_10deg"] == 0.5 and s["le_30deg"] == 1.0
    s = em.rotation_stats(np.array([5.0, 12.0, np.inf, 40.0]))
    assert s == pytest.approx(
        {"median_deg": 26.0, "mean_deg": (5 + 12 + 180 + 40) / 4, "le_30deg": 0.5, "le_15deg": 0.5, "le_10deg": 0.25}
    )


def test_translation_stats_rejects_failures_and_empty():
    with pytest.raises(ValueError):
        em.translation_stats(np.array([0.1, np.inf]))
    with pytest.raises(ValueError):
        em.rotation_stats(np.array([]))


# ------------------------------------------------------------------------------------------------
# masks and segmentation
# ------------------------------------------------------------------------------------------------


def test_mask_iou_hand_computed():
    gt = np.array([[0, 0, 1, 1, -1]])
    pred = np.array([[0, 0, 0, 1, 1]])
    iou = em.mask_iou(pred, 2, gt, 2)
    np.testing.assert_allclose(iou, [[2 / 3, 1 / 4], [0.0, 1 / 3]])


def test_mask_iou_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        em.mask_iou(np.zeros((2, 3), int), 1, np.zeros((3, 2), int), 1)
    with pytest.raises(ValueError, match="labels"):
        em.mask_iou(np.full((2, 2), 3), 2, np.zeros((2, 2), int), 1)


def test_segmentation_perfect_and_relabelled():
    gt = block_segmentation()
    gt[0, :] = -1  # some non-plane pixels
    assert em.segmentation_scores(gt, gt) == pytest.approx((0.0, 1.0, 1.0))
    relabelled = np.where(gt >= 0, 2 - gt, -1)
    assert em.segmentation_scores(relabelled, gt) == pytest.approx((0.0, 1.0, 1.0))


def test_segmentation_hand_computed_case():
    # region of 4 GT pixels: gt (0,0,1,1), pred (0,0,0,1); pixels outside the GT planar region are ignored
    gt = np.array([[0, 0, 1, 1, -1, -1]])
    pred = np.array([[0, 0, 0, 1, 1, -1]])
    vi, ri, sc = em.segmentation_scores(pred, gt)
    # RI by enumerating the 6 pixel pairs: 3 agree
    assert ri == pytest.approx(0.5)
    # VI = H(G|P) + H(P|G): 0.75 * H(2/3, 1/3) + 0.5 * H(1/2, 1/2)
    h = lambda *p: -sum(x * math.log2(x) for x in p if x > 0)
    assert vi == pytest.approx(0.75 * h(2 / 3, 1 / 3) + 0.5 * h(0.5, 0.5))
    # symmetric covering: GT covered (2*2/3 + 2*1/2) / 4, prediction covered (3*2/3 + 1*1/2) / 4
    assert sc == pytest.approx(0.5 * (7 / 12 + 5 / 8))


def test_segmentation_without_gt_planes_is_none():
    assert em.segmentation_scores(np.zeros((3, 3), int), np.full((3, 3), -1)) is None


# ------------------------------------------------------------------------------------------------
# recall curves and best-match errors
# ------------------------------------------------------------------------------------------------


def make_gt(seg, normals, offsets, depth):
    return em.FrameGT(np.asarray(seg), np.asarray(normals, float), np.asarray(offsets, float), depth, np.eye(3))


def test_depth_recall_curve_of_known_depth_error():
    seg = block_segmentation(4, 10, splits=(6,))  # plane 0: 24 px, plane 1: 16 px
    gt_depth = np.where(seg == 0, 2.0, 3.0)
    normals = [unit([0, 0, 1]), unit([1, 0, 1])]
    gt = make_gt(seg, normals, [2.0, 3.0], gt_depth)
    pred_depth = gt_depth + np.where(seg == 0, 0.12, 0.0)  # plane 0 off by 12 cm everywhere
    acc = em.RecallCounts.empty()
    acc.add_frame(frame_planes(seg, normals, [2.0, 3.0], depth=pred_depth), gt)
    c = acc.curves()
    t = np.array(c["depth_thresholds_m"])
    np.testing.assert_allclose(t, np.arange(1, 13) * 0.05)
    expect_pixel = np.where(t >= 0.12, 1.0, 16 / 40)
    expect_plane = np.where(t >= 0.12, 1.0, 0.5)
    np.testing.assert_allclose(c["per_pixel_depth"], expect_pixel)
    np.testing.assert_allclose(c["per_plane_depth"], expect_plane)
    np.testing.assert_allclose(c["per_pixel_normal"], 1.0)
    np.testing.assert_allclose(c["per_plane_normal"], 1.0)


def test_normal_recall_and_iou_threshold():
    seg = block_segmentation(4, 10, splits=(5,))  # two planes of 20 px
    n0, n1 = unit([0, 0, 1]), unit([1, 0, 1])
    gt = make_gt(seg, [n0, n1], [2.0, 3.0], np.ones(seg.shape))
    tilted = g.so3_exp(np.array([0.0, 1.0, 0.0]) * math.radians(7.0)) @ n0
    pred_seg = seg.copy()
    pred_seg[:, 5:] = -1
    pred_seg[:, 5:7] = 1  # plane 1 predicted on 8 of its 20 pixels: IoU 0.4 < 0.5, not matched
    acc = em.RecallCounts.empty()
    acc.add_frame(frame_planes(pred_seg, [tilted, n1], [2.0, 3.0], depth=np.ones(seg.shape)), gt)
    c = acc.curves()
    t = np.array(c["normal_thresholds_deg"])
    np.testing.assert_allclose(c["per_plane_normal"], np.where(t >= 7.0, 0.5, 0.0))
    np.testing.assert_allclose(c["per_pixel_normal"], np.where(t >= 7.0, 0.5, 0.0))
    # depth is exact on plane 0, plane 1 unmatched
    np.testing.assert_allclose(c["per_plane_depth"], 0.5)


def test_recall_averages_pixels_per_frame_and_pools_planes():
    seg = block_segmentation(4, 10, splits=(5,))
    n = [unit([0, 0, 1]), unit([1, 0, 1])]
    gt = make_gt(seg, n, [2.0, 3.0], np.ones(seg.shape))
    acc = em.RecallCounts.empty()
    acc.add_frame(frame_planes(seg, n, [2.0, 3.0], depth=np.ones(seg.shape)), gt)  # perfect
    acc.add_frame(frame_planes(np.full_like(seg, -1), np.zeros((0, 3)), np.zeros(0)), gt)  # nothing predicted
    c = acc.curves()
    np.testing.assert_allclose(c["per_pixel_depth"], 0.5)
    np.testing.assert_allclose(c["per_plane_depth"], 0.5)
    assert acc.num_frames == 2 and acc.num_gt_planes == 4


def test_best_match_plane_errors_permutation_and_known_offset():
    normals = np.array([unit([0, 0, 1]), unit([1, 0, 0.2]), unit([0, -1, 0.3])])
    offsets = np.array([2.0, 1.5, 1.2])
    gt_p = g.plane_to_param(normals, offsets)
    pred_off = offsets.copy()
    pred_off[1] += 0.1
    pred_p = g.plane_to_param(normals, pred_off)[[2, 0, 1]]
    n_err, d_err = em.best_match_plane_errors(pred_p, gt_p)
    assert n_err == pytest.approx(0.0, abs=1e-6)
    assert d_err == pytest.approx(100.0 / 3)
    assert em.best_match_plane_errors(np.zeros((0, 3)), gt_p) is None


# ------------------------------------------------------------------------------------------------
# merging and AP
# ------------------------------------------------------------------------------------------------


def test_voc_ap_of_hand_made_ranked_list():
    # ranked: TP FP TP FP TP with 4 GT: recall steps 0.25 / 0.5 / 0.75 at envelope precisions 1, 2/3, 0.6
    scores = np.array([0.5, 0.9, 0.6, 0.8, 0.7])  # shuffled on purpose; ranking is by score
    tp = np.array([True, True, False, False, True])
    assert em.voc_average_precision(scores, tp, 4) == pytest.approx(100 * (0.25 + 0.25 * 2 / 3 + 0.25 * 0.6))
    assert em.voc_average_precision(scores, np.ones(5, bool), 5) == pytest.approx(100.0)
    assert em.voc_average_precision(np.zeros(0), np.zeros(0, bool), 0) == 0.0


def test_merge_two_views_moves_b_and_averages_matches():
    # camera b sits 1 m in front of a; the wall z = 3 in a is at d = 2 in b; predicted at 2.2 in b
    a_from_b = g.make_pose(np.eye(3), [0.0, 0.0, 1.0])
    side = unit([1, 0, 0])
    merged = em.merge_two_views(
        normals_a=[[0, 0, 1], side],
        offsets_a=[3.0, 1.0],
        normals_b=[[0, 0, 1]],
        offsets_b=[2.2],
        cam_a_from_cam_b=a_from_b,
        matches=[[0, 0]],
        scores_a=[0.4, 0.9],
        scores_b=[0.7],
    )
    # unmatched plane of a first, then the match
    np.testing.assert_array_equal(merged.members, [[1, -1], [0, 0]])
    np.testing.assert_allclose(merged.normals, [side, [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(merged.offsets, [1.0, 3.1])
    np.testing.assert_allclose(merged.scores, [0.9, 0.7])


def test_merge_two_views_principal_normal_of_a_tilted_pair():
    n1 = unit([0.1, 0, 1])
    n2 = unit([-0.1, 0, 1])
    m = em.merge_two_views([n1], [2.0], [n2], [2.0], np.eye(4), [[0, 0]])
    np.testing.assert_allclose(m.normals[0], [0, 0, 1], atol=1e-12)


def test_merge_two_views_rejects_bad_matches():
    with pytest.raises(ValueError, match="outside"):
        em.merge_two_views([[0, 0, 1]], [1.0], [[0, 0, 1]], [1.0], np.eye(4), [[0, 1]])
    with pytest.raises(ValueError, match="one-to-one"):
        em.merge_two_views([[0, 0, 1]] * 2, [1.0, 2.0], [[0, 0, 1]], [1.0], np.eye(4), [[0, 0], [1, 0]])


def test_merged_mask_iou_rules():
    iou_a = np.array([[0.9, 0.1], [0.2, 0.6]])  # [P_a, M_a]
    iou_b = np.array([[0.8, 0.0]])  # [P_b, M_b]
    pred = em.MergedPlanes(np.zeros((3, 3)), np.zeros(3), np.ones(3), np.array([[1, -1], [-1, 0], [0, 0]]))
    gt = em.MergedPlanes(np.zeros((3, 3)), np.zeros(3), np.ones(3), np.array([[1, -1], [-1, 1], [0, 0]]))
    iou = em.merged_mask_iou(pred, gt, iou_a, iou_b)
    expect = np.array(
        [
            [0.6, 0.0, 0.2],  # single a vs: single a -> iou_a; single b -> 0; merged -> iou_a in a
            [0.0, 0.0, 0.8],  # single b vs: single a -> 0; single b (m_b = 1) -> 0.0; merged -> iou_b[0, 0]
            [0.1, 0.0, (0.9 + 0.8) / 2],  # merged vs single a -> iou_a[0, 1]; single b -> iou_b[0, 1]; both
        ]
    )
    np.testing.assert_allclose(iou, expect)


def _pair_setup(pred_offset_b=2.0):
    """Two views with 2 planes each, plane 0 shared; perfect masks; b is 1 m in front of a."""
    seg = block_segmentation(4, 10, splits=(5,))
    a_from_b = g.make_pose(np.eye(3), [0.0, 0.0, 1.0])
    front, side_a, side_b = unit([0, 0, 1]), unit([1, 0, 0]), unit([-1, 0, 0])
    gt_a = make_gt(seg, [front, side_a], [3.0, 1.0], np.ones(seg.shape))
    gt_b = make_gt(seg, [front, side_b], [2.0, 1.5], np.ones(seg.shape))
    pred_a = frame_planes(seg, [front, side_a], [3.0, 1.0], scores=[0.9, 0.8])
    pred_b = frame_planes(seg, [front, side_b], [pred_offset_b, 1.5], scores=[0.6, 0.7])
    return a_from_b, gt_a, gt_b, pred_a, pred_b, np.array([[0, 0]])


def _detections(a_from_b, gt_a, gt_b, pred_a, pred_b, pred_matches, gt_corr):
    gt_m = em.merge_two_views(gt_a.normals, gt_a.offsets, gt_b.normals, gt_b.offsets, a_from_b, gt_corr)
    pr_m = em.merge_two_views(
        pred_a.normals, pred_a.offsets, pred_b.normals, pred_b.offsets, a_from_b, pred_matches,
        pred_a.scores, pred_b.scores,
    )
    iou_a = em.mask_iou(pred_a.segmentation, pred_a.num_planes, gt_a.segmentation, gt_a.num_planes)
    iou_b = em.mask_iou(pred_b.segmentation, pred_b.num_planes, gt_b.segmentation, gt_b.num_planes)
    return em.ap_detections(pr_m, gt_m, em.merged_mask_iou(pr_m, gt_m, iou_a, iou_b))


def test_perfect_prediction_scores_ap_100():
    a_from_b, gt_a, gt_b, pred_a, pred_b, corr = _pair_setup()
    det = _detections(a_from_b, gt_a, gt_b, pred_a, pred_b, corr, corr)
    assert det.num_gt == 3
    ap = em.plane_ap([det, det])
    for key, _, _ in em.AP_SETTINGS:
        for col in em.AP_COLUMNS:
            assert ap[key][col] == pytest.approx(100.0)


def test_offset_error_fails_all_but_not_no_offset():
    # the shared plane predicted 0.5 m too far in b: merged offset (3.0 + 3.5) / 2, error 0.25 m, which fails
    # only the 0.2 m setting
    a_from_b, gt_a, gt_b, pred_a, pred_b, corr = _pair_setup(pred_offset_b=2.5)
    det = _detections(a_from_b, gt_a, gt_b, pred_a, pred_b, corr, corr)
    ap = em.plane_ap([det])
    assert ap["1m_30deg"]["all"] == pytest.approx(100.0)
    assert ap["0.5m_15deg"]["all"] == pytest.approx(100.0)
    # 0.2 m: the merged plane (score 0.9, ranked first) is a FP, the two others TP: precision envelope 2/3 over
    # the recall 0 -> 2/3 range: AP = 2/3 * 2/3
    assert ap["0.2m_5deg"]["all"] == pytest.approx(100 * 4 / 9)
    assert ap["0.2m_5deg"]["no_offset"] == pytest.approx(100.0)
    assert ap["0.2m_5deg"]["no_normal"] == pytest.approx(100 * 4 / 9)


def test_missed_match_leaves_a_duplicate_false_positive():
    # no predicted match: the shared plane appears twice (once per view); both overlap the merged GT entry through
    # their own view, the higher-scored one (0.9, view a) takes it, the other (0.6, view b) is a duplicate FP
    a_from_b, gt_a, gt_b, pred_a, pred_b, corr = _pair_setup()
    det = _detections(a_from_b, gt_a, gt_b, pred_a, pred_b, np.zeros((0, 2)), corr)
    ranked = np.argsort(-det.scores)
    flags = det.tp[("1m_30deg", "all")][ranked]
    np.testing.assert_array_equal(det.scores[ranked], [0.9, 0.8, 0.7, 0.6])
    np.testing.assert_array_equal(flags, [True, True, True, False])
    assert em.plane_ap([det])["1m_30deg"]["all"] == pytest.approx(100.0)


# ------------------------------------------------------------------------------------------------
# correspondence
# ------------------------------------------------------------------------------------------------


def test_one_swapped_correspondence_lowers_precision_as_expected():
    eye = np.eye(4)
    gt_corr = np.array([[0, 0], [1, 1], [2, 2], [3, 3]])
    assert em.correspondence_counts(gt_corr, eye, eye, gt_corr) == (4, 4, 4)
    swapped = np.array([[0, 0], [1, 2], [2, 1], [3, 3]])  # one swap breaks two matches
    c, p, n = em.correspondence_counts(swapped, eye, eye, gt_corr)
    assert (c, p, n) == (2, 4, 4)
    s = em.correspondence_scores(c, p, n)
    assert s == pytest.approx({"precision": 0.5, "recall": 0.5, "f_score": 0.5, "tp": 2})


def test_correspondence_needs_iou_half_on_both_sides():
    iou_a = np.array([[0.5, 0.0], [0.0, 0.49]])
    iou_b = np.eye(2)
    gt_corr = np.array([[0, 0], [1, 1]])
    assert em.correspondence_counts(gt_corr, iou_a, iou_b, gt_corr) == (1, 2, 2)
    s = em.correspondence_scores(1, 2, 2)
    assert s["precision"] == 0.5 and s["recall"] == 0.5 and s["tp"] == 1
    assert em.correspondence_scores(0, 0, 3) == {"precision": 0.0, "recall": 0.0, "f_score": 0.0, "tp": 0}
