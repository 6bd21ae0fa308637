"""Per-pair keypoint verification: the choice rule on hand-made hypotheses, degenerate pairs, metric scale from depth,
scale consistency along a chain, keypoint poses on rendered pairs, planes fitted to points, plane votes."""

import numpy as np
import pytest

from seqplanes import geometry as g
from seqplanes.errors import InputError
from seqplanes.features.verify import (
    VerifiedPose,
    VerifyOptions,
    choose_pose,
    needs_retry,
    rotation_residual_px,
    sampson_distance,
    stronger,
    triangulate,
)
from seqplanes.fusion.point_planes import (
    PlaneHits,
    PlanePoints,
    PointPlaneOptions,
    refit_frame_offsets,
    refit_track_planes,
    vote_matches,
    with_keypoint_matches,
)
from seqplanes.fusion.scale import consistent_scales
from seqplanes.types import (
    FramePlanes,
    FrameSummary,
    MatchedPixels,
    PairPrediction,
    PoseEvidence,
    TrackPlane,
    TwoViewHypotheses,
)

W, H = 640, 480
K = g.intrinsics_from_fov(60.0, W, H)


def _project(X_cam):
    uv, z = g.project_points(K, X_cam)
    return uv, z


def corner_scene(rng, n=200):
    """Points on two walls of a corner (x = -1 and z = 4 in camera a) and the depth map camera a sees of them."""
    pts = []
    for _ in range(n):
        if rng.random() < 0.5:
            pts.append([-1.0, rng.uniform(-1, 1), rng.uniform(2.5, 4.0)])
        else:
            pts.append([rng.uniform(-1, 1.5), rng.uniform(-1, 1), 4.0])
    X = np.array(pts)
    # planes in camera a: n . X = d with d > 0 (normals away from the camera)
    normals = np.array([[-1.0, 0, 0], [0, 0, 1.0]])
    offsets = np.array([1.0, 4.0])
    depth = np.stack([g.planar_depth(g.plane_to_param(normals[k], offsets[k])[None], K, H, W)[0] for k in range(2)])
    d = np.where(depth > 0, depth, np.inf).min(0)
    seg = np.where(depth[0] > 0, 0, -1)
    seg = np.where((depth[1] > 0) & (depth[1] <= np.where(depth[0] > 0, depth[0], np.inf)), 1, seg)
    planes = FramePlanes(segmentation=seg.astype(np.int32), normals=normals, offsets=offsets, scores=np.ones(2),
                         depth=np.where(np.isfinite(d), d, 0).astype(np.float32), K=K, query_index=np.arange(2))
    return X, planes


def pair_matches(X_a, a_from_b, noise_px=0.0, rng=None):
    X_b = g.transform_points(g.invert(a_from_b), X_a)
    uv_a, za = _project(X_a)
    uv_b, zb = _project(X_b)
    ok = (za > 0) & (zb > 0) & (uv_a[:, 0] > 0) & (uv_a[:, 0] < W) & (uv_a[:, 1] > 0) & (uv_a[:, 1] < H) \
        & (uv_b[:, 0] > 0) & (uv_b[:, 0] < W) & (uv_b[:, 1] > 0) & (uv_b[:, 1] < H)
    if noise_px:
        uv_a = uv_a + rng.normal(0, noise_px, uv_a.shape)
        uv_b = uv_b + rng.normal(0, noise_px, uv_b.shape)
    return MatchedPixels(uv_a[ok], uv_b[ok]), ok


def unit(T):
    T = np.array(T, dtype=np.float64)
    T[:3, 3] /= np.linalg.norm(T[:3, 3])
    return T


def rot(deg, axis=(0, 1, 0)):
    a = np.asarray(axis, np.float64)
    return g.so3_exp(np.radians(deg) * a / np.linalg.norm(a))


@pytest.fixture
def corner():
    rng = np.random.default_rng(0)
    X, planes = corner_scene(rng)
    gt = g.make_pose(rot(5.0), np.array([0.3, 0.02, 0.1]))
    m, _ = pair_matches(X, gt, 0.3, rng)
    return X, planes, gt, m


def test_sampson_distance_and_triangulation_are_exact_on_clean_matches(corner):
    X, planes, gt, _ = corner
    m, ok = pair_matches(X, gt)
    assert np.max(sampson_distance(m, K, K, gt)) < 1e-6
    shifted = MatchedPixels(m.xy_a + [0.0, 3.0], m.xy_b)  # moved 3 px off its epipolar line, roughly
    assert np.median(sampson_distance(shifted, K, K, gt)) > 0.5
    Xt, angle = triangulate(m, K, K, gt)
    np.testing.assert_allclose(Xt, X[ok], atol=1e-6)
    assert np.all(angle > 0)
    # parallax after compensating the rotation alone is what the translation explains
    assert np.median(rotation_residual_px(m, K, K, gt[:3, :3])) > 5.0


def test_keypoint_pose_wins_and_takes_its_metres_from_the_network_depth(corner):
    X, planes, gt, m = corner
    net = g.make_pose(rot(15.0) @ gt[:3, :3], gt[:3, 3] * 1.4)  # 15 degrees off, 40% too long
    hyp = TwoViewHypotheses(m, essential=unit(gt), essential_inliers=np.ones(len(m), bool))
    v = choose_pose(net, hyp, K, K, planes, (W, H))
    assert v.evidence.source == "keypoints" and v.evidence.scale_source == "depth"
    assert g.rotation_error_deg(v.cam_a_from_cam_b[:3, :3], gt[:3, :3]) < 1e-6
    # scale from the depth of the matches: exact up to the 0.3 px noise (<= 2%)
    assert abs(np.linalg.norm(v.cam_a_from_cam_b[:3, 3]) / np.linalg.norm(gt[:3, 3]) - 1) < 0.02
    assert v.evidence.inliers_keypoints > 0.95 * len(m) > v.evidence.inliers_network
    assert len(v.evidence.inliers) == v.evidence.inliers_keypoints


def test_rule_falls_back_to_the_network(corner):
    X, planes, gt, m = corner
    net = g.make_pose(rot(3.0) @ gt[:3, :3], gt[:3, 3])
    # no keypoint pose (RANSAC found none): the network's pose, scored on the matches
    v = choose_pose(net, TwoViewHypotheses(m), K, K, planes, (W, H))
    assert v.evidence.source == "network" and np.array_equal(v.cam_a_from_cam_b, net)
    # too few matches for the minimum inlier count
    few = m.subset(np.arange(len(m)) < 10)
    v = choose_pose(net, TwoViewHypotheses(few, essential=unit(gt), essential_inliers=np.ones(10, bool)), K, K,
                    planes, (W, H), VerifyOptions(min_inliers=20))
    assert v.evidence.source == "network" and "inliers" in v.evidence.reason
    # a keypoint pose that explains as few matches as the network's (here: the network's pose is exact)
    hyp = TwoViewHypotheses(m, essential=unit(net @ g.make_pose(rot(0.8, (1, 0, 0)), np.zeros(3))),
                            essential_inliers=np.ones(len(m), bool))
    v = choose_pose(gt, hyp, K, K, planes, (W, H))
    assert v.evidence.source == "network" and v.evidence.inliers_network >= v.evidence.inliers_keypoints
    # a keypoint rotation far from the network's
    v = choose_pose(net, TwoViewHypotheses(m, essential=unit(gt), essential_inliers=np.ones(len(m), bool)), K, K,
                    planes, (W, H), VerifyOptions(max_disagreement_deg=2.0))
    assert v.evidence.source == "network" and "deg" in v.evidence.reason
    # ... unless keypoints are forced; and "network" never takes them
    forced = choose_pose(net, TwoViewHypotheses(few, essential=unit(gt)), K, K, planes, (W, H),
                         VerifyOptions(poses="keypoints"))
    assert forced.evidence.source == "keypoints"
    never = choose_pose(net, TwoViewHypotheses(m, essential=unit(gt)), K, K, planes, (W, H),
                        VerifyOptions(poses="network"))
    assert never.evidence.source == "network" and never.evidence.inliers_keypoints > 100


def test_a_weak_keypoint_pose_far_from_the_network_is_not_taken(corner):
    """Fewer inliers than weak_below_inliers (12) and more than 30 deg from the network's rotation: the network's
    pose; the same keypoint pose closer to the network, or on more inliers, is taken."""
    X, planes, gt, m = corner

    def source(n_matches, net_deg):
        sub = m.subset(np.arange(len(m)) < n_matches)
        net = g.make_pose(rot(net_deg) @ gt[:3, :3], gt[:3, 3])
        hyp = TwoViewHypotheses(sub, essential=unit(gt), essential_inliers=np.ones(len(sub), bool))
        return choose_pose(net, hyp, K, K, planes, (W, H)).evidence

    weak = source(11, 40.0)
    assert weak.source == "network" and "weak keypoint pose (11 inliers" in weak.reason
    assert source(11, 25.0).source == "keypoints"
    assert source(12, 40.0).source == "keypoints"
    assert source(200, 90.0).source == "keypoints"


def test_pure_rotation_keeps_keypoint_rotation_and_network_translation(corner):
    X, planes, _, _ = corner
    gt = g.make_pose(rot(4.0, (0.2, 1, 0)), np.zeros(3))
    m, _ = pair_matches(X, gt, 0.2, np.random.default_rng(1))
    net = g.make_pose(rot(10.0) @ gt[:3, :3], np.array([0.05, 0.0, 0.0]))
    # the five-point solver returns some rotation and a meaningless translation direction
    ess = g.make_pose(gt[:3, :3] @ rot(0.3, (1, 0, 0)), np.array([0.0, 1.0, 0.0]))
    v = choose_pose(net, TwoViewHypotheses(m, essential=ess, essential_inliers=np.ones(len(m), bool)), K, K, planes,
                    (W, H))
    assert v.evidence.source == "keypoints-rotation" and v.evidence.parallax_px < 1.0
    assert g.rotation_error_deg(v.cam_a_from_cam_b[:3, :3], gt[:3, :3]) < 0.05
    np.testing.assert_array_equal(v.cam_a_from_cam_b[:3, 3], net[:3, 3])


def test_identical_frames_give_the_identity_rotation(corner):
    X, planes, _, _ = corner
    uv, _ = _project(X)
    m = MatchedPixels(uv, uv.copy())
    net = g.make_pose(rot(6.0), np.array([0.1, 0.0, 0.0]))
    v = choose_pose(net, TwoViewHypotheses(m, essential=g.make_pose(np.eye(3), np.array([1.0, 0, 0])),
                                           essential_inliers=np.ones(len(m), bool)), K, K, planes, (W, H))
    assert v.evidence.source == "keypoints-rotation"
    assert g.rotation_error_deg(v.cam_a_from_cam_b[:3, :3], np.eye(3)) < 1e-6


def test_planar_scene_takes_the_decomposition_closest_to_the_network(corner):
    X, planes, gt, _ = corner
    wall = X[X[:, 2] == 4.0]
    m, _ = pair_matches(wall, gt)
    twisted = g.make_pose(rot(20.0, (1, 0, 0)) @ gt[:3, :3], np.array([0.0, 1.0, 0.0]))
    net = g.make_pose(rot(4.0) @ gt[:3, :3], gt[:3, 3])
    everything = np.ones(len(m), bool)
    hyp = TwoViewHypotheses(m, essential=twisted, essential_inliers=everything, homography=unit(gt),
                            homography_inliers=everything)
    v = choose_pose(net, hyp, K, K, planes, (W, H))
    assert v.evidence.source == "keypoints"
    assert g.rotation_error_deg(v.cam_a_from_cam_b[:3, :3], gt[:3, :3]) < 1e-6


def test_options_are_validated():
    for bad in (dict(poses="both"), dict(sampson_px=0), dict(min_inliers=2), dict(min_inlier_ratio=1.5),
                dict(max_disagreement_deg=float("nan")), dict(retry_below_inliers=-1),
                dict(retry_below_inliers=2.5), dict(weak_below_inliers=-1), dict(max_weak_disagreement_deg=0),
                dict(bridge=1)):
        with pytest.raises(InputError):
            VerifyOptions(**bad)


def _verified(source, inliers):
    return VerifiedPose(np.eye(4), PoseEvidence(source, "", 50, inliers, 0, 5.0, 1.0, "network", 0))


def test_weak_keypoint_poses_are_retried_and_the_stronger_one_is_kept():
    opts = VerifyOptions()  # retry below 20 inliers
    assert needs_retry(_verified("network", 0), opts)
    assert needs_retry(_verified("keypoints", 19), opts)
    assert not needs_retry(_verified("keypoints", 20), opts)
    assert needs_retry(_verified("keypoints-rotation", 12), opts)
    assert not needs_retry(_verified("keypoints", 12), VerifyOptions(retry_below_inliers=0))
    assert not needs_retry(_verified("network", 0), VerifyOptions(poses="network"))
    weak, strong, net = _verified("keypoints", 12), _verified("keypoints", 40), _verified("network", 0)
    assert stronger(weak, strong) is strong and stronger(strong, weak) is strong
    assert stronger(weak, net) is weak and stronger(net, weak) is weak
    tie = _verified("keypoints", 12)
    assert stronger(weak, tie) is weak  # the first (coarser, cheaper) keypoints on a tie
    net2 = _verified("network", 0)
    assert stronger(net, net2) is net2


class _OctaveSift:
    """Stands in for SiftMatcher in verify_pair: hypotheses by octave, and which octaves were asked for."""

    def __init__(self, by_octave):
        from seqplanes.features.sift import SiftOptions

        self.options = SiftOptions()
        self.by_octave = by_octave
        self.asked = []

    def hypotheses(self, kp_a, kp_b, K_a, K_b, max_error_px=1.0, seed=0):
        self.asked.append(kp_a)
        return self.by_octave[kp_a]


class _Feats:
    octave = 0  # the default keypoints' octave (FrameFeatures.octave)

    def at(self, octave):
        return octave


def test_verify_pair_retries_a_weak_pose_with_finer_keypoints(corner):
    """12 clean matches at octave 0 (a weak keypoint pose, 1 deg off), 60 at octave -1 (exact): the retry keeps the
    octave -1 pose; a strong octave-0 pose is kept without computing the finer keypoints."""
    from seqplanes.features.verify import verify_pair

    X, planes, gt, m = corner
    off = g.make_pose(rot(1.0) @ gt[:3, :3], gt[:3, 3])
    m_off, _ = pair_matches(X, off)
    few = MatchedPixels(m_off.xy_a[:12], m_off.xy_b[:12])
    many = MatchedPixels(m.xy_a[:60], m.xy_b[:60])
    net = g.make_pose(rot(15.0) @ gt[:3, :3], gt[:3, 3])
    pair = PairPrediction(a=0, b=1, cam_a_from_cam_b=net, matches=np.zeros((0, 2), int), match_scores=np.zeros(0))
    hyp = {0: TwoViewHypotheses(few, essential=unit(off), essential_inliers=np.ones(12, bool)),
           -1: TwoViewHypotheses(many, essential=unit(gt), essential_inliers=np.ones(60, bool))}
    sift = _OctaveSift(hyp)
    kw = dict(feats_a=_Feats(), feats_b=_Feats(), planes_a=planes, K_a=K, K_b=K, size_a=(W, H))
    out = verify_pair(pair, sift, options=VerifyOptions(), **kw)
    assert sift.asked == [0, -1]
    assert out.evidence.source == "keypoints" and out.evidence.inliers_keypoints >= 55
    assert g.rotation_error_deg(out.cam_a_from_cam_b[:3, :3], gt[:3, :3]) < 0.05
    # retrying only network-posed pairs (the old behaviour) keeps the weak octave-0 pose
    sift = _OctaveSift(hyp)
    out = verify_pair(pair, sift, options=VerifyOptions(retry_below_inliers=0), **kw)
    assert sift.asked == [0] and out.evidence.inliers_keypoints == 12
    assert abs(g.rotation_error_deg(out.cam_a_from_cam_b[:3, :3], gt[:3, :3]) - 1.0) < 0.05
    # a strong first pose: no retry
    sift = _OctaveSift({0: hyp[-1], -1: hyp[0]})
    out = verify_pair(pair, sift, options=VerifyOptions(), **kw)
    assert sift.asked == [0] and out.evidence.inliers_keypoints >= 55


def _evidence(inliers):
    return PoseEvidence("keypoints", "", len(inliers), len(inliers), 0, 5.0, 1.0, "depth", len(inliers), inliers)


def test_consistent_scales_recover_the_ratio_of_consecutive_translations():
    rng = np.random.default_rng(3)
    world_from_cam = [np.eye(4), g.make_pose(rot(2.0), np.array([0.2, 0.0, 0.05])),
                      g.make_pose(rot(4.0), np.array([0.5, 0.01, 0.1]))]
    X_w = np.column_stack([rng.uniform(-2, 2, 300), rng.uniform(-1, 1, 300), rng.uniform(3, 6, 300)])
    pairs = []
    for a, wrong_scale in ((0, 1.3), (1, 0.6)):  # each pair's scale off by its own factor
        T = g.relative_pose(world_from_cam[a], world_from_cam[a + 1])
        m, _ = pair_matches(g.transform_points(g.invert(world_from_cam[a]), X_w), T)
        bad = T.copy()
        bad[:3, 3] *= wrong_scale
        pairs.append(PairPrediction(a, a + 1, bad, np.zeros((0, 2), np.int64), np.zeros(0), _evidence(m)))
    out, report = consistent_scales(pairs, K, sigma_prior=0.3)
    assert report.pairs == 2 and report.links == 1
    t0, t1 = (np.linalg.norm(p.cam_a_from_cam_b[:3, 3]) for p in out)
    g0, g1 = (np.linalg.norm(g.relative_pose(world_from_cam[a], world_from_cam[a + 1])[:3, 3]) for a in (0, 1))
    assert abs((t1 / t0) / (g1 / g0) - 1) < 0.01  # the ratio is fixed by the shared points
    # the overall scale is the geometric mean of the two priors (1.3 and 0.6 cancel to 0.88)
    assert abs(t0 / g0 - np.sqrt(1.3 * 0.6)) < 0.05
    assert {p.evidence.scale_source for p in out} == {"chain"}



def _misscaled_pairs(world_from_cam, X_w, spec):
    """Keypoint pairs ``(a, b)`` of ``spec`` matched on the points ``X_w``, each pose's translation times its wrong
    scale (what each pair's own depth scale gives)."""
    pairs = []
    for (a, b), wrong_scale in spec:
        T = g.relative_pose(world_from_cam[a], world_from_cam[b])
        m, _ = pair_matches(g.transform_points(g.invert(world_from_cam[a]), X_w), T)
        bad = T.copy()
        bad[:3, 3] *= wrong_scale
        pairs.append(PairPrediction(a, b, bad, np.zeros((0, 2), np.int64), np.zeros(0), _evidence(m)))
    return pairs

def test_consistent_scales_tie_a_bridge_to_the_pairs_it_shares_frames_with():
    """Pairs (0, 1), (1, 2) and the bridge (0, 2), each scale off by its own factor: every two share a frame, so all
    three ratios are fixed by the shared points."""
    rng = np.random.default_rng(4)
    world_from_cam = [np.eye(4), g.make_pose(rot(2.0), np.array([0.2, 0.0, 0.05])),
                      g.make_pose(rot(4.0), np.array([0.5, 0.01, 0.1]))]
    X_w = np.column_stack([rng.uniform(-2, 2, 300), rng.uniform(-1, 1, 300), rng.uniform(3, 6, 300)])
    pairs = _misscaled_pairs(world_from_cam, X_w, (((0, 1), 1.3), ((1, 2), 0.6), ((0, 2), 1.8)))
    out, report = consistent_scales(pairs, K, sigma_prior=0.3)
    assert report.pairs == 3 and report.links == 3
    ratio = [np.linalg.norm(p.cam_a_from_cam_b[:3, 3])
             / np.linalg.norm(g.relative_pose(world_from_cam[p.a], world_from_cam[p.b])[:3, 3]) for p in out]
    assert max(ratio) / min(ratio) < 1.01  # one scale for all three
    assert abs(ratio[0] - (1.3 * 0.6 * 1.8) ** (1 / 3)) < 0.05  # the geometric mean of the priors


def test_consistent_scales_leave_an_unlinked_pair_its_own_scale_and_source():
    """Regression (issue 27): once any two pairs were linked, every solved pair was labelled ``"chain"``, also one
    sharing no frame with another (its scale is its own depth scale, untouched)."""
    rng = np.random.default_rng(3)
    world_from_cam = [np.eye(4), g.make_pose(rot(2.0), np.array([0.2, 0.0, 0.05])),
                      g.make_pose(rot(4.0), np.array([0.5, 0.01, 0.1])), g.make_pose(rot(6.0), np.array([0.8, 0, 0.1])),
                      g.make_pose(rot(8.0), np.array([1.1, 0.02, 0.1]))]
    X_w = np.column_stack([rng.uniform(-2, 2, 300), rng.uniform(-1, 1, 300), rng.uniform(3, 6, 300)])
    pairs = _misscaled_pairs(world_from_cam, X_w, (((0, 1), 1.3), ((1, 2), 0.6), ((3, 4), 1.2)))  # (3, 4) alone
    out, report = consistent_scales(pairs, K, sigma_prior=0.3)
    assert report.pairs == 3 and report.links == 1 and report.factors[2] == 1.0
    assert [p.evidence.scale_source for p in out] == ["chain", "chain", "depth"]
    assert out[2] is pairs[2]  # pose and evidence as they were


def _summary(normals, offsets):
    P = len(offsets)
    return FrameSummary(K=K, width=W, height=H, normals=np.asarray(normals, float), offsets=np.asarray(offsets, float),
                        weights=np.ones(P), outlines=(None,) * P, colors=np.zeros((P, 3)))


def test_plane_refit_recovers_the_ground_truth_offset_from_a_perturbed_start():
    rng = np.random.default_rng(4)
    n = np.array([0.0, 0.0, 1.0])
    X = np.column_stack([rng.uniform(-1, 1, 40), rng.uniform(-1, 1, 40), np.full(40, 2.0) + rng.normal(0, 0.01, 40)])
    X[:5, 2] = 1.2  # a few points on something in front of the wall
    pts = PlanePoints(k=np.zeros(40, np.int64), X=X)
    (s,), refit = refit_frame_offsets([_summary([n], [2.6])], [pts])
    assert refit == 1 and abs(s.offsets[0] - 2.0) < 0.01
    # tracks: offset and, from points spanning the plane, the normal too (start 8 degrees off)
    n_off = rot(8.0, (1, 0, 0)) @ n
    merged, stats = refit_track_planes([TrackPlane(((0, 0),), n_off, 2.5)], [pts], np.eye(4)[None])
    (fit,) = merged
    n_fit, d_fit = fit.normal, fit.offset
    assert stats == {"offset_refit": 1, "normal_refit": 1}
    assert np.degrees(np.arccos(n_fit @ n)) < 1.0 and abs(d_fit - 2.0) < 0.02
    # too few points: the prior stays
    few = PlanePoints(k=np.zeros(2, np.int64), X=X[5:7])
    (s,), refit = refit_frame_offsets([_summary([n], [2.6])], [few])
    assert refit == 0 and s.offsets[0] == 2.6


def test_keypoint_votes_join_planes_the_network_did_not_match():
    m = MatchedPixels(np.zeros((30, 2)), np.zeros((30, 2)))
    k_a = np.array([0] * 12 + [1] * 10 + [2] * 3 + [-1] * 5)
    k_b = np.array([3] * 11 + [0] + [1] * 10 + [2] * 3 + [-1] * 5)
    hits = PlaneHits(0, 1, m, k_a, k_b)
    votes, share = vote_matches(hits, min_votes=5)
    assert votes.tolist() == [[0, 3], [1, 1]]  # plane 2 has too few votes
    np.testing.assert_allclose(share, [11 / 12, 1.0])
    net = PairPrediction(0, 1, np.eye(4), np.array([[0, 0], [2, 2], [1, 3]]), np.array([0.9, 0.4, 0.3]))
    joined = with_keypoint_matches(net, hits)
    # keypoint votes first (marked voted, scored by their share: scores stay in [0, 1], issue 27), then the
    # network's matches that touch none of their planes
    assert joined.matches.tolist() == [[0, 3], [1, 1], [2, 2]]
    np.testing.assert_allclose(joined.match_scores, [11 / 12, 1.0, 0.4])
    assert joined.match_voted.tolist() == [True, True, False]


@pytest.mark.slow
def test_keypoint_pose_on_rendered_frames_and_a_textureless_pair():
    """examples/room frames 0 and 1 (rendered 640x480): within 0.5 deg; the same pair with every plane painted its
    mean colour (texture-less walls) and a blank pair."""
    from PIL import Image

    from seqplanes.features.sift import SiftMatcher
    from seqplanes.io.frames import read_frames

    frames = read_frames("examples/room")
    sift = SiftMatcher()
    gt = g.relative_pose(frames.gt_world_from_cam[0], frames.gt_world_from_cam[1])
    planes = FramePlanes(segmentation=np.zeros((96, 128), np.int32), normals=np.array([[0, 0, 1.0]]),
                         offsets=np.array([3.0]), scores=np.ones(1), depth=np.full((96, 128), 3.0, np.float32),
                         K=g.scale_intrinsics(frames.K, 0.2, 0.2), query_index=np.zeros(1, int))
    net = g.make_pose(rot(8.0) @ gt[:3, :3], gt[:3, 3])
    a, b = frames.images[0], frames.images[1]
    hyp = sift.hypotheses(sift.extract(a), sift.extract(b), frames.K, frames.K)
    v = choose_pose(net, hyp, frames.K, frames.K, planes, (frames.width, frames.height))
    assert v.evidence.source == "keypoints"
    assert g.rotation_error_deg(v.cam_a_from_cam_b[:3, :3], gt[:3, :3]) < 0.5
    ids = [np.asarray(Image.open(f"examples/room/planes/{n}")) for n in frames.names[:2]]
    flat = []
    for im, pid in zip((a, b), ids):
        im = im.copy()
        for i in np.unique(pid):
            im[pid == i] = im[pid == i].mean(0)
        flat.append(im)
    hyp = sift.hypotheses(sift.extract(flat[0]), sift.extract(flat[1]), frames.K, frames.K)
    v = choose_pose(net, hyp, frames.K, frames.K, planes, (frames.width, frames.height))
    # the corners and edges of flat planes still fix the pose when there are enough of them; else the network's
    if v.evidence.source == "keypoints":
        assert v.evidence.inliers_keypoints >= 20
        assert g.rotation_error_deg(v.cam_a_from_cam_b[:3, :3], gt[:3, :3]) < 2.0
    else:
        assert np.array_equal(v.cam_a_from_cam_b, net)
    # a wall without any texture: no keypoints at all, the network's pose
    blank = np.full_like(a, 128)
    hyp = sift.hypotheses(sift.extract(blank), sift.extract(blank), frames.K, frames.K)
    v = choose_pose(net, hyp, frames.K, frames.K, planes, (frames.width, frames.height))
    assert v.evidence.source == "network" and v.evidence.num_matches == 0
    assert np.array_equal(v.cam_a_from_cam_b, net)


@pytest.mark.slow
def test_reconstruct_verifies_pairs_and_records_the_pose_source(tmp_path):
    """examples/room with the oracle's poses spoiled by 5 degrees of noise: auto takes the keypoint poses (each pair
    within 1 deg), the network mode keeps the noise; every pair's evidence goes to scene.json and comes back."""
    from seqplanes.io.frames import read_frames
    from seqplanes.io.scene_json import read_scene_json, write_scene_json
    from seqplanes.pipeline import ReconstructOptions, reconstruct
    from seqplanes.predictors.oracle import OraclePredictor

    frames = read_frames("examples/room", max_frames=5)
    noisy = OraclePredictor.from_frames(frames, pose_noise_deg=5.0, seed=1)
    gt = frames.gt_world_from_cam

    def rot_errors(scene):
        return [float(g.rotation_error_deg(p.cam_a_from_cam_b[:3, :3], g.relative_pose(gt[p.a], gt[p.b])[:3, :3]))
                for p in scene.pairs]

    auto = reconstruct(frames, noisy)
    assert auto.info["pose_sources"]["keypoints"] == 4 and max(rot_errors(auto)) < 1.0
    assert all(p.evidence.inliers_keypoints >= 20 and p.evidence.scale_m > 0 for p in auto.pairs)
    # keypoint votes join planes: voted matches come first in every pair, scored in [0, 1] like the others
    assert all(p.match_voted is not None and p.match_voted[0] for p in auto.pairs)
    assert all(0.0 <= p.match_scores.min() and p.match_scores.max() <= 1.0 for p in auto.pairs)
    assert "planes_from_points" not in auto.info  # the refit is opt-in
    refit = reconstruct(frames, noisy, ReconstructOptions(point_planes=PointPlaneOptions(planes_from_points=True)))
    assert refit.info["planes_from_points"]["points"] > 0 and refit.info["planes_from_points"]["frame_planes_refit"] > 0
    network = reconstruct(frames, noisy, ReconstructOptions(verify=VerifyOptions(poses="network")))
    assert all(p.evidence is None for p in network.pairs) and min(rot_errors(network)) > 2.0
    assert "pose_sources" not in network.info
    path = write_scene_json(auto, tmp_path / "scene.json")
    back = read_scene_json(path)
    for a, b in zip(auto.pairs, back.pairs):
        assert b.match_voted.tolist() == a.match_voted.tolist()
        assert b.evidence.source == a.evidence.source and b.evidence.inliers_keypoints == a.evidence.inliers_keypoints
        assert b.evidence.scale_source == a.evidence.scale_source and b.evidence.inliers is None


@pytest.mark.slow
def test_a_network_posed_pair_is_bridged_by_keypoints(tmp_path):
    """examples/room, the oracle's poses spoiled by 5 degrees, frame 1 blanked (no keypoints): pairs (0, 1) and (1, 2)
    keep the network's pose, the bridge (0, 2) is posed by keypoints and carries frame 2 on; without bridging the
    noise of two network poses stays in the trajectory."""
    from dataclasses import replace as dc_replace

    from seqplanes.io.frames import read_frames
    from seqplanes.io.scene_json import read_scene_json, write_scene_json
    from seqplanes.pipeline import ReconstructOptions, reconstruct
    from seqplanes.predictors.oracle import OraclePredictor

    frames = read_frames("examples/room", max_frames=5)
    images = [frames.images[i] for i in range(5)]
    images[1] = np.full_like(images[1], 128)
    frames = dc_replace(frames, images=images)
    noisy = OraclePredictor.from_frames(frames, pose_noise_deg=5.0, seed=1)
    gt = frames.gt_world_from_cam

    def error_0_to(scene, i):
        est = g.relative_pose(scene.world_from_cam[0], scene.world_from_cam[i])
        return float(g.rotation_error_deg(est[:3, :3], g.relative_pose(gt[0], gt[i])[:3, :3]))

    bridged = reconstruct(frames, noisy)
    kinds = {(p.a, p.b): p.evidence.source for p in bridged.pairs}
    assert kinds[(0, 1)] == kinds[(1, 2)] == "network" and kinds[(0, 2)] == "keypoints"
    assert (1, 3) not in kinds  # tried around (1, 2), but frame 1 has no keypoints: not kept
    assert bridged.report.bridges == 1
    assert max(error_0_to(bridged, i) for i in (2, 3, 4)) < 1.0
    plain = reconstruct(frames, noisy, ReconstructOptions(verify=VerifyOptions(bridge=False)))
    assert (0, 2) not in {(p.a, p.b) for p in plain.pairs} and not plain.report.bridges
    assert min(error_0_to(plain, i) for i in (2, 3, 4)) > 2.0
    back = read_scene_json(write_scene_json(bridged, tmp_path / "scene.json"))
    assert back.report.bridges == 1 and (0, 2) in {(p.a, p.b) for p in back.pairs}


def test_small_images_start_sift_at_octave_minus_one():
    from seqplanes.features.sift import SiftOptions

    o = SiftOptions()
    assert o.octave_for(256, 192) == -1 and o.octave_for(384, 511) == -1  # longer side under 512
    assert o.octave_for(640, 480) == 0 and o.octave_for(512, 384) == 0
    assert o.octave_for(4000, 300) == 0  # SIFT runs at max_image_size (1024) there
    assert SiftOptions(max_image_size=400).octave_for(1600, 1200) == -1  # ... and here at 400
    assert SiftOptions(upsample_below_px=0).octave_for(64, 48) == 0
    assert SiftOptions(first_octave=-1).octave_for(2000, 1500) == -1
    assert SiftOptions(first_octave=1).octave_for(200, 100) == -1
    with pytest.raises(InputError, match="upsample_below_px"):
        SiftOptions(upsample_below_px=-1)


def test_verify_pair_on_small_images_starts_from_their_octave(corner):
    """A frame whose default keypoints are octave -1 (a small image) is verified with them; the retry octave being
    the same, there is nothing to retry."""
    from seqplanes.features.verify import verify_pair

    X, planes, gt, m = corner
    few = MatchedPixels(m.xy_a[:12], m.xy_b[:12])
    hyp = {-1: TwoViewHypotheses(few, essential=unit(gt), essential_inliers=np.ones(12, bool))}
    sift = _OctaveSift(hyp)
    small = _Feats()
    small.octave = -1
    pair = PairPrediction(a=0, b=1, cam_a_from_cam_b=gt, matches=np.zeros((0, 2), int), match_scores=np.zeros(0))
    out = verify_pair(pair, sift, feats_a=small, feats_b=small, planes_a=planes, K_a=K, K_b=K, size_a=(W, H),
                      options=VerifyOptions())
    assert sift.asked == [-1] and out.evidence.inliers_keypoints == 12


@pytest.mark.slow
def test_frame_features_of_a_small_image_are_finer():
    """examples/room frame 0 at 256x192: the default keypoints are octave -1's, at least twice octave 0's count."""
    from PIL import Image

    from seqplanes.features.sift import SiftMatcher
    from seqplanes.features.verify import FrameFeatures
    from seqplanes.io.frames import read_frames

    image = np.asarray(Image.fromarray(read_frames("examples/room").images[0]).resize((256, 192)))
    sift = SiftMatcher()
    feats = FrameFeatures(sift, image)
    assert feats.octave == -1
    assert len(feats.at(-1)) >= 2 * len(feats.at(0)) > 0
    assert len(sift.extract(image)) == len(feats.at(-1))


def test_sift_peak_threshold_and_dsp_reach_the_extractor():
    """A lower SIFT contrast threshold finds more keypoints on the same image (the option reaches pycolmap): the
    default, a third of COLMAP's, finds more than COLMAP's own; DSP descriptors keep the keypoints; bad values are
    refused."""
    from seqplanes.features.sift import COLMAP_PEAK_THRESHOLD, SiftMatcher, SiftOptions
    from seqplanes.io.frames import read_frames

    image = read_frames("examples/room").images[0]
    n_default = len(SiftMatcher().extract(image))
    n_colmap = len(SiftMatcher(SiftOptions(peak_threshold=COLMAP_PEAK_THRESHOLD)).extract(image))
    assert SiftOptions().peak_threshold < COLMAP_PEAK_THRESHOLD
    assert n_default > 1.2 * n_colmap > 0
    assert len(SiftMatcher(SiftOptions(domain_size_pooling=True)).extract(image)) > 0.5 * n_default
    for bad in (0.0, 1.5):
        with pytest.raises(InputError, match="peak_threshold"):
            SiftOptions(peak_threshold=bad)


def test_keypoints_made_in_a_worker_process_match_as_those_made_here():
    """The default keypoints pickle (their descriptors alone serve the matcher), so a forked worker can extract them:
    the same positions and descriptors, and the same matches as keypoints extracted in this process."""
    import pickle
    from pathlib import Path

    from PIL import Image

    from seqplanes import parallel
    from seqplanes.features import sift as keypoints
    from seqplanes.features.verify import FrameFeatures, default_keypoints

    room = [np.asarray(Image.open(p).convert("RGB")) for p in sorted(Path("examples/room/rgb").glob("*"))[:2]]
    sift = keypoints.SiftMatcher()
    here = [FrameFeatures(sift, im) for im in room]
    with parallel.executor(1) as pool:
        there = [pool.submit(default_keypoints, sift.options, keypoints.grey_uint8(im)).result()[0] for im in room]
    for a, b in zip(here, there, strict=True):
        np.testing.assert_array_equal(a.at(a.octave).xy, b.xy)
        np.testing.assert_array_equal(a.at(a.octave).native.data, b.native.data)
    assert len(here[0].at(here[0].octave)) > 100
    again = pickle.loads(pickle.dumps(there[1]))
    m_here = sift.match(here[0].at(here[0].octave), here[1].at(here[1].octave))
    assert len(m_here) > 50 and np.array_equal(m_here, sift.match(there[0], again))
