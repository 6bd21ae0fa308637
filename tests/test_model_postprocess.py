"""Inference post-processing on hand-made network outputs: segmentation, planar depth, matches, filter."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from seqplanes import geometry
from seqplanes.model.postprocess import consistent_matches, frame_planes, mutual_nearest_matches, pair_prediction
from seqplanes.types import FramePlanes

W, H = 32, 24  # image size; masks at H/4 x W/4 = 6 x 8
K = np.array([[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]])


def _logits(classes):
    out = torch.full((len(classes), 3), -5.0)
    for i, c in enumerate(classes):
        out[i, c] = 5.0
    return out


def _encoding(classes, masks, params):
    """Batch of one: ``masks`` are [N, 6, 8] logits."""
    return {
        "logits": _logits(classes)[None],
        "mask_logits": torch.as_tensor(masks, dtype=torch.float32)[None],
        "params": torch.as_tensor(params, dtype=torch.float32)[None],
        "K": torch.as_tensor(K, dtype=torch.float32)[None],
    }


def _block_masks():
    """q0 left half, q1 right-top, q2 right-bottom (each +10 inside, -10 outside), q3 everywhere +10."""
    m = np.full((4, 6, 8), -10.0)
    m[0, :, :4] = 10
    m[1, :3, 4:] = 10
    m[2, 3:, 4:] = 10
    m[3] = 10
    return m


PARAMS = [[0.0, 0.0, 0.5], [0.0, 0.5, 0.5], [0.3, 0.0, 0.3], [0.0, 0.0, 1.0]]


def _expected_blocks(q_right_bottom: int) -> np.ndarray:
    """Ground-truth segmentation at full resolution: each low-res cell covers 4 x 4 pixels."""
    seg = np.empty((H, W), dtype=np.int32)
    seg[:, :16] = 0
    seg[:12, 16:] = 1
    seg[12:, 16:] = q_right_bottom
    return seg


def test_known_masks_give_known_segmentation_and_depth():
    # q2 is classified non-plane, q3 no-object (its all-on mask must be ignored)
    enc = _encoding([1, 1, 0, 2], _block_masks(), PARAMS)
    fp = frame_planes(enc, 0, (W, H), K)
    assert fp.num_planes == 2 and list(fp.query_index) == [0, 1]
    np.testing.assert_array_equal(fp.segmentation, _expected_blocks(-1))  # the non-plane query wins there
    np.testing.assert_array_equal(fp.areas, [16 * 24, 16 * 12])
    p = np.array(PARAMS[:2])
    np.testing.assert_allclose(fp.normals, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(fp.offsets, 1 / np.linalg.norm(p, axis=1), rtol=1e-6)
    np.testing.assert_allclose(fp.params, p, atol=1e-6)
    depth_all = geometry.planar_depth(p, K, H, W)
    expected = np.where(fp.segmentation == 0, depth_all[0], np.where(fp.segmentation == 1, depth_all[1], 0.0))
    np.testing.assert_allclose(fp.depth, expected, rtol=1e-6)
    assert fp.depth.dtype == np.float32 and np.allclose(fp.depth[:, :16], 2.0)  # p = (0, 0, 0.5): z = 2 m
    np.testing.assert_allclose(fp.scores, torch.softmax(torch.tensor([-5.0, 5.0, -5.0]), 0)[1].item(), rtol=1e-6)
    assert fp.segmentation.dtype == np.int32 and fp.segmentation.shape == (H, W)


def test_pixels_below_the_mask_floor_are_non_plane():
    m = _block_masks()
    m[2] = -40.0  # the non-plane query sees nothing either (it would otherwise win: see the next test)
    m[0, 3:, 4:] = -30.0
    m[1, 3:, 4:] = -30.0  # below 0.001 everywhere in the right-bottom block, even after upsampling
    fp = frame_planes(_encoding([1, 1, 0, 2], m, PARAMS), 0, (W, H))
    np.testing.assert_array_equal(fp.segmentation, _expected_blocks(-1))
    fp_low_floor = frame_planes(_encoding([1, 1, 0, 2], m, PARAMS), 0, (W, H), mask_floor=1e-15)
    assert (fp_low_floor.segmentation[12:, 16:] >= 0).all()


def test_plane_classified_third_query_owns_its_block():
    fp = frame_planes(_encoding([1, 1, 1, 2], _block_masks(), PARAMS), 0, (W, H), K)
    np.testing.assert_array_equal(fp.segmentation, _expected_blocks(2))
    assert list(fp.query_index) == [0, 1, 2]


def test_no_plane_query_keeps_the_best_one_and_empty_planes_are_dropped():
    logits = torch.tensor([[5.0, 0.0, -5.0], [-5.0, 1.0, 5.0], [-5.0, -1.0, 5.0], [-5.0, -5.0, 5.0]])
    m = _block_masks()
    m[1, :, 4:] = 10.0  # q1 covers the whole right half
    enc = _encoding([0, 2, 2, 2], m, PARAMS)
    enc["logits"] = logits[None]
    fp = frame_planes(enc, 0, (W, H), K)
    # q1 has the highest plane probability; q0 (non-plane) wins the left half, q1 the right half
    assert list(fp.query_index) == [1]
    seg = np.full((H, W), -1, dtype=np.int32)
    seg[:, 16:] = 0
    np.testing.assert_array_equal(fp.segmentation, seg)
    # a kept plane whose mask never wins is dropped and the rest renumbered
    m = _block_masks()
    m[1] = -10.0
    m[1, 0, 0] = 9.0  # loses to q0's +10 everywhere
    fp = frame_planes(_encoding([1, 1, 1, 2], m, PARAMS), 0, (W, H), K)
    assert list(fp.query_index) == [0, 2]
    assert set(np.unique(fp.segmentation)) == {-1, 0, 1}


# -- pair matches ------------------------------------------------------------------------------------


def _planes(query_index, normals, offsets):
    normals = np.asarray(normals, dtype=np.float64)
    P = len(query_index)
    return FramePlanes(segmentation=np.zeros((2, 2), np.int32), normals=normals, offsets=np.asarray(offsets, float),
                       scores=np.ones(P), depth=np.zeros((2, 2), np.float32), K=K,
                       query_index=np.asarray(query_index), areas=np.ones(P, np.int64))


def _perm_corr(perm, N=6, value=0.9, noise=0.01, seed=0):
    rng = np.random.default_rng(seed)
    C = rng.uniform(0, noise, (N, N))
    for i, j in enumerate(perm):
        C[i, j] = value
    return C


def test_mutual_nearest_recovers_a_known_permutation():
    perm = [3, 0, 5, 1, 4, 2]
    C = _perm_corr(perm)
    matches, values = mutual_nearest_matches(C, np.arange(6), np.arange(6), theta=0.17)
    np.testing.assert_array_equal(matches, np.stack([np.arange(6), perm], 1))
    np.testing.assert_allclose(values, 0.9)


def test_threshold_is_relative_to_the_smaller_of_max_row_and_max_column_sums():
    C = np.eye(6) * 0.5
    C[0, 1:] = 0.1  # row 0 sums to 1.0; columns 1..5 to 0.6
    C[4, 4] = 0.2  # weak but mutual (column 4: 0.1 vs 0.2)
    assert np.isclose(C.sum(1).max(), 1.0) and np.isclose(C.sum(0).max(), 0.6)
    everything = np.arange(6)
    # theta 0.25: tau = 0.25 * min(1.0, 0.6) = 0.15 < 0.2 (with the max it would be 0.25 and drop (4, 4))
    m, v = mutual_nearest_matches(C, everything, everything, theta=0.25)
    assert m.tolist() == [[i, i] for i in range(6)]
    np.testing.assert_allclose(v, [0.5, 0.5, 0.5, 0.5, 0.2, 0.5])
    # theta 0.4: tau = 0.24 > 0.2
    m, _ = mutual_nearest_matches(C, everything, everything, theta=0.4)
    assert m.tolist() == [[i, i] for i in (0, 1, 2, 3, 5)]
    # tau comes from the full C, before non-plane rows are zeroed: without row 0, tau = 0.35 * 0.6 = 0.21
    # drops (4, 4); a tau from the masked C (0.35 * 0.5 = 0.175) would keep it
    m, _ = mutual_nearest_matches(C, everything[1:], everything, theta=0.35)
    assert m.tolist() == [[i, i] for i in (1, 2, 3, 5)]


def test_only_kept_queries_match_and_masking_can_create_new_mutual_pairs():
    C = _perm_corr([0, 1, 2, 3, 4, 5], noise=0.0)
    C[2, 3] = 0.6  # second best of row 2
    m, _ = mutual_nearest_matches(C, np.array([0, 1, 2, 4]), np.array([0, 1, 3, 4, 5]), theta=0.17)
    # query 3 of a and query 2 of b are not planes: no match uses them; row 2's best allowed column is 3
    assert m.tolist() == [[0, 0], [1, 1], [2, 3], [4, 4]]


def test_pair_prediction_maps_queries_to_plane_indices_and_filters_geometry():
    perm = [3, 0, 5, 1, 4, 2]
    C = _perm_corr(perm)
    rng = np.random.default_rng(1)
    n = rng.normal(size=(6, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = rng.uniform(1.0, 3.0, 6)
    # true motion: X_a = R X_b + t; plane k of b (query perm[k]... ) is plane k of a moved into b
    R = geometry.so3_exp(np.array([0.1, -0.2, 0.05]))
    T = geometry.make_pose(R, np.array([0.3, -0.1, 0.2]))
    n_b, d_b = geometry.transform_plane(geometry.invert(T), n, d)
    # planes_a: queries 0..5 in order; planes_b: plane k has query perm[k] (k order scrambled on purpose)
    order_b = [2, 0, 1, 5, 3, 4]  # plane index k_b -> query of b
    q_to_kb = {q: k for k, q in enumerate(order_b)}
    nb_k = np.zeros((6, 3))
    db_k = np.zeros(6)
    for qa, qb in enumerate(perm):
        nb_k[q_to_kb[qb]] = n_b[qa]
        db_k[q_to_kb[qb]] = d_b[qa]
    planes_a = _planes(range(6), n, d)
    planes_b = _planes(order_b, nb_k, db_k)
    out = {"corr": torch.tensor(C)[None], "cam_a_from_cam_b": torch.tensor(T)[None]}
    pred = pair_prediction(out, planes_a, planes_b, 4, 5)
    assert (pred.a, pred.b) == (4, 5)
    expected = sorted([qa, q_to_kb[qb]] for qa, qb in enumerate(perm))
    assert sorted(pred.matches.tolist()) == expected
    np.testing.assert_allclose(pred.match_scores, 0.9)
    np.testing.assert_allclose(pred.cam_a_from_cam_b, T, atol=1e-12)
    # with a wrong pose (90 deg about a normal-mixing axis) the filter removes matches it makes inconsistent
    T_bad = geometry.make_pose(geometry.so3_exp(np.array([np.pi / 2, 0.0, 0.0])), np.zeros(3)) @ T
    out_bad = {"corr": torch.tensor(C)[None], "cam_a_from_cam_b": torch.tensor(T_bad)[None]}
    bad = pair_prediction(out_bad, planes_a, planes_b, 4, 5)
    ok = consistent_matches(np.array(expected), planes_a, planes_b, T_bad, 45.0, 1.0)
    assert len(bad.matches) == int(ok.sum()) < 6


@pytest.mark.parametrize(("shift", "rot_deg", "kept"), [(0.9, 0.0, True), (1.1, 0.0, False),
                                                         (0.0, 44.0, True), (0.0, 46.0, False)])
def test_geometric_filter_limits(shift, rot_deg, kept):
    # one plane z = 2 seen by both cameras; the predicted pose is off by a shift along z / a tilt about x
    planes = _planes([0], [[0.0, 0.0, 1.0]], [2.0])
    T = geometry.make_pose(geometry.so3_exp(np.array([np.radians(rot_deg), 0.0, 0.0])), np.array([0.0, 0.0, shift]))
    assert bool(consistent_matches(np.array([[0, 0]]), planes, planes, T, 45.0, 1.0)[0]) == kept


def test_no_planes_no_matches():
    planes = _planes([], np.zeros((0, 3)), np.zeros(0))
    out = {"corr": torch.rand(1, 4, 4), "cam_a_from_cam_b": torch.eye(4)[None]}
    pred = pair_prediction(out, planes, planes, 0, 1)
    assert pred.matches.shape == (0, 2) and pred.match_scores.shape == (0,)
