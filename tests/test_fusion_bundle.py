"""Keypoint bundle adjustment (fusion/bundle.py): exact synthetic tracks, priors, degenerate inputs, the pipeline."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from seqplanes import geometry as g
from seqplanes.errors import InputError
from seqplanes.fusion.bundle import BundleOptions, bundle_adjust, keypoint_tracks
from seqplanes.fusion.poses import chain_poses
from seqplanes.types import MatchedPixels, PairPrediction, PoseEvidence

W, H = 640, 480
K = g.intrinsics_from_fov(60.0, W, H)


def _rot(deg, axis=(0, 1, 0)):
    a = np.asarray(axis, np.float64)
    return g.so3_exp(np.radians(deg) * a / np.linalg.norm(a))


def _walk(n: int) -> np.ndarray:
    """``world_from_cam [n, 4, 4]``: a curved walk, turning 3 deg and stepping ~0.15 m per frame."""
    out = []
    for i in range(n):
        R = _rot(3.0 * i) @ _rot(1.0 * np.sin(i), (1, 0, 0))
        out.append(g.make_pose(R, np.array([0.15 * i, 0.02 * np.sin(i), 0.03 * i])))
    return np.array(out)


def _pixels(world_from_cam, X_w, noise_px, rng):
    """Per frame: pixel of every point (NaN where not seen), computed once so that matches of one point in one frame
    are the same keypoint in every pair."""
    out = []
    for T in world_from_cam:
        X_c = g.transform_points(g.invert(T), X_w)
        uv, z = g.project_points(K, X_c)
        uv = uv + rng.normal(0, noise_px, uv.shape)
        ok = (z > 0.1) & (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H)
        out.append(np.where(ok[:, None], uv, np.nan))
    return out


def _evidence(source, m: MatchedPixels | None, scale_m: float):
    k = 0 if m is None else len(m.xy_a)
    return PoseEvidence(source, "", k, k, 0, 5.0, scale_m, "depth", k, m)


def _pair(a, b, T, source, pixels):
    m = None
    if source == "keypoints":
        both = ~np.isnan(pixels[a][:, 0]) & ~np.isnan(pixels[b][:, 0])
        m = MatchedPixels(pixels[a][both], pixels[b][both])
    return PairPrediction(a, b, T, np.zeros((0, 2), np.int64), np.zeros(0),
                          _evidence(source, m, float(np.linalg.norm(T[:3, 3]))))


def _spoil(T, rng, rot_deg, dir_deg, scale):
    """``T`` with its rotation turned by ``rot_deg``, its translation direction by ``dir_deg`` and length times
    ``scale``."""
    axis = rng.normal(size=3)
    R = _rot(rot_deg, axis) @ T[:3, :3]
    t = T[:3, 3]
    perp = np.cross(t, rng.normal(size=3))
    t = g.so3_exp(np.radians(dir_deg) * perp / np.linalg.norm(perp)) @ t * scale
    return g.make_pose(R, t)


@pytest.fixture
def walk():
    rng = np.random.default_rng(0)
    gt = _walk(7)
    X_w = np.column_stack([rng.uniform(-2, 3.5, 600), rng.uniform(-1.2, 1.2, 600), rng.uniform(3, 7, 600)])
    return rng, gt, _pixels(gt, X_w, 0.2, rng)


def _errors(est, gt):
    rot, ratio = [], []
    for a in range(len(gt) - 1):
        E, T = g.relative_pose(est[a], est[a + 1]), g.relative_pose(gt[a], gt[a + 1])
        rot.append(float(g.rotation_error_deg(E[:3, :3], T[:3, :3])))
        ratio.append(np.linalg.norm(E[:3, 3]) / np.linalg.norm(T[:3, 3]))
    return np.array(rot), np.array(ratio)


def test_bundle_adjustment_removes_pair_errors_and_keeps_the_mean_metric_scale(walk):
    """Every pair's keypoint pose spoiled (1 deg rotation, 3 deg direction, its own scale error of -30..+40%):
    the tracks across frames fix the rotations and the ratios of consecutive baselines, and the trajectory's metres
    are the geometric mean of the pairs' scales (the network's prior)."""
    rng, gt, pixels = walk
    scales = np.array([1.4, 0.7, 1.2, 0.8, 1.3, 0.75])
    pairs = [_pair(a, a + 1, _spoil(g.relative_pose(gt[a], gt[a + 1]), rng, 1.0, 3.0, s), "keypoints", pixels)
             for a, s in enumerate(scales)]
    chained = chain_poses(pairs, len(gt))
    rot0, ratio0 = _errors(chained, gt)
    assert rot0.min() > 0.5 and np.ptp(ratio0) > 0.5  # the chain carries each pair's errors
    res = bundle_adjust(chained, pairs, K, BundleOptions(enabled=True))
    out, report = res.world_from_cam, res.report
    rot1, ratio1 = _errors(out, gt)
    assert rot1.max() < 0.1
    assert np.ptp(ratio1) / np.mean(ratio1) < 0.02  # one scale along the walk
    assert abs(np.mean(ratio1) - np.exp(np.mean(np.log(scales)))) < 0.05
    assert np.allclose(out[0], chained[0])  # camera 0 stays: world = camera 0
    assert report.multi_view_tracks > 100 and report.rms_px_after < 0.4 < report.rms_px_before
    assert report.dropped_observations == 0 and report.reason == ""


def test_the_gauge_held_by_the_farthest_frame_solves_the_walk_as_the_next_one_does(walk):
    """The two cameras that hold the solve's gauge (the first frame and the next, COLMAP's choice, or the farthest)
    change no well-posed solution, nor does Ceres' cost tolerance."""
    from seqplanes.fusion.ceres import gauge_order

    rng, gt, pixels = walk
    cam_from_world = np.linalg.inv(gt)
    assert gauge_order(cam_from_world, np.arange(7)).tolist() == [0, 6, 1, 2, 3, 4, 5]
    assert gauge_order(cam_from_world, np.array([2, 3, 4])).tolist() == [2, 4, 3]
    assert gauge_order(cam_from_world, np.array([1, 5])).tolist() == [1, 5]
    pairs = [_pair(a, a + 1, _spoil(g.relative_pose(gt[a], gt[a + 1]), rng, 1.0, 3.0, 1.0), "keypoints", pixels)
             for a in range(len(gt) - 1)]
    chained = chain_poses(pairs, len(gt))
    results = [bundle_adjust(chained, pairs, K, BundleOptions(gauge=gauge, function_tolerance=tol))
               for gauge, tol in (("next", 0.0), ("farthest", 0.0), ("farthest", 1e-6))]
    for res in results:
        rot, ratio = _errors(res.world_from_cam, gt)
        assert rot.max() < 0.1 and np.ptp(ratio) / np.mean(ratio) < 0.02
        assert res.report.rms_px_after < 0.4
    centres = [res.world_from_cam[:, :3, 3] for res in results]
    path = np.linalg.norm(gt[-1, :3, 3] - gt[0, :3, 3])
    assert max(np.abs(c - centres[0]).max() for c in centres[1:]) < 0.005 * path


def test_outlier_observations_are_cut(walk):
    rng, gt, pixels = walk
    bad = [p.copy() for p in pixels]
    seen = np.flatnonzero(~np.isnan(bad[3][:, 0]))[:20]
    bad[3][seen] += 25.0  # 20 keypoints of frame 3 mismatched by 25 px in every pair that has them
    pairs = [_pair(a, a + 1, g.relative_pose(gt[a], gt[a + 1]), "keypoints", bad) for a in range(len(gt) - 1)]
    res = bundle_adjust(chain_poses(pairs, len(gt)), pairs, K, BundleOptions(enabled=True))
    out, report = res.world_from_cam, res.report
    assert report.dropped_observations >= 20
    assert _errors(out, gt)[0].max() < 0.1


def test_a_pure_rotation_pair_keeps_its_keypoint_rotation(walk):
    """Near-pure-rotation pairs (source keypoints-rotation: keypoint rotation, the network's translation, here half
    the true one) give no track: frames 0-1 are no group of three frames the tracks join, so they keep their chained
    poses, their keypoint rotations (without them a camera would turn freely: seen on a real video, 159 deg), while
    the frames the keypoint pairs join are adjusted and placed by the chain through those pairs."""
    rng, gt, pixels = walk
    pairs = []
    for a in range(len(gt) - 1):
        T = g.relative_pose(gt[a], gt[a + 1])
        source = "keypoints-rotation" if a in (0, 1) else "keypoints"
        if source == "keypoints-rotation":
            T = g.make_pose(T[:3, :3], T[:3, 3] * 0.5)  # the network's translation, off
        pairs.append(_pair(a, a + 1, T, source, pixels))
    res = bundle_adjust(chain_poses(pairs, len(gt)), pairs, K, BundleOptions(enabled=True))
    rot, _ = _errors(res.world_from_cam, gt)
    assert rot.max() < 0.1 and res.report.groups == 1
    assert np.allclose(g.relative_pose(res.world_from_cam[0], res.world_from_cam[1]), pairs[0].cam_a_from_cam_b)


def _matches(pixels, a, b) -> MatchedPixels:
    both = ~np.isnan(pixels[a][:, 0]) & ~np.isnan(pixels[b][:, 0])
    return MatchedPixels(pixels[a][both], pixels[b][both])


def test_track_pairs_join_two_view_matches_into_long_tracks(walk):
    """Adjacent pairs that each match other points (every track two frames long, so nothing ties one baseline's
    length to the next) and pair scales off by -30..+40%: the track pairs (i, i + 2), (i, i + 3) (their essential
    matrices' unit-length poses, no scale) join the matches into tracks over several frames, and the adjusted
    trajectory has one scale, the geometric mean of the pairs'."""
    rng, gt, pixels = walk
    scales = np.array([1.4, 0.7, 1.2, 0.8, 1.3, 0.75])
    pairs = []
    for a, s in enumerate(scales):
        ids = np.flatnonzero(~np.isnan(pixels[a][:, 0]) & ~np.isnan(pixels[a + 1][:, 0]))
        m = MatchedPixels(pixels[a][ids], pixels[a + 1][ids])
        own = ids % 3 == a % 3  # a third of the common points: no point in two adjacent pairs
        T = g.relative_pose(gt[a], gt[a + 1])
        pair = _pair(a, a + 1, g.make_pose(T[:3, :3], T[:3, 3] * s), "keypoints", pixels)
        pairs.append(replace(pair, evidence=replace(pair.evidence, inliers=m.subset(own))))
    res = bundle_adjust(chain_poses(pairs, len(gt)), pairs, K)
    assert res.report.multi_view_tracks == 0  # alone: two-view tracks
    tracks = []
    for a in range(len(gt)):
        for k in (2, 3):
            if a + k < len(gt):
                T = g.relative_pose(gt[a], gt[a + k])
                unit = g.make_pose(T[:3, :3], T[:3, 3] / np.linalg.norm(T[:3, 3]))
                tracks.append(replace(_pair(a, a + k, unit, "keypoints", pixels),
                                      evidence=replace(_evidence("keypoints", _matches(pixels, a, a + k), 0.0))))
    res = bundle_adjust(chain_poses(pairs, len(gt)), pairs, K, track_pairs=tracks)
    rot, ratio = _errors(res.world_from_cam, gt)
    assert res.report.track_pairs == len(tracks) and res.report.multi_view_tracks > 100
    assert rot.max() < 0.05 and np.ptp(ratio) / np.mean(ratio) < 0.02
    assert abs(np.mean(ratio) - np.exp(np.mean(np.log(scales)))) < 0.03
    assert np.allclose(res.world_from_cam[0], np.eye(4))
    # a track pair whose frames the chain turns by more than max_track_rotation_deg is left out
    turns = np.array([g.rotation_error_deg(g.relative_pose(gt[t.a], gt[t.b])[:3, :3], np.eye(3)) for t in tracks])
    limit = float(np.median(turns))
    narrow = bundle_adjust(chain_poses(pairs, len(gt)), pairs, K, BundleOptions(max_track_rotation_deg=limit),
                           track_pairs=tracks)
    assert 0 < narrow.report.track_pairs_wide == int((turns > limit).sum())
    assert narrow.report.track_pairs == len(tracks) - narrow.report.track_pairs_wide


def test_groups_the_tracks_do_not_join_are_placed_by_the_network_pair_between_them(walk):
    """Frames 0-3 and 4-6 share no keypoints (the pair (3, 4) is the network's): each group is solved on its own and
    scaled by its own keypoint pairs, and the second is placed where the network's pose of (3, 4) puts it."""
    rng, gt, pixels = walk
    pairs = []
    for a in range(len(gt) - 1):
        T = g.relative_pose(gt[a], gt[a + 1])
        if a == 3:
            net = g.make_pose(_rot(2.0, (0, 0, 1)) @ T[:3, :3], T[:3, 3] * 1.1)  # the network's: 2 deg, 10% off
            pairs.append(PairPrediction(3, 4, net, np.zeros((0, 2), np.int64), np.zeros(0),
                                        _evidence("network", None, float(np.linalg.norm(net[:3, 3])))))
        else:
            pairs.append(_pair(a, a + 1, _spoil(T, rng, 0.5, 2.0, 1.0), "keypoints", pixels))
    res = bundle_adjust(chain_poses(pairs, len(gt)), pairs, K)
    assert res.report.groups == 2
    rot, _ = _errors(res.world_from_cam, gt)
    assert np.delete(rot, 3).max() < 0.1  # inside the groups
    assert np.allclose(g.relative_pose(res.world_from_cam[3], res.world_from_cam[4]), pairs[3].cam_a_from_cam_b)


def test_network_pairs_are_priors_and_nothing_to_adjust_is_reported():
    gt = _walk(3)
    pairs = [PairPrediction(a, a + 1, g.relative_pose(gt[a], gt[a + 1]), np.zeros((0, 2), np.int64), np.zeros(0))
             for a in range(2)]
    chained = chain_poses(pairs, 3)
    res = bundle_adjust(chained, pairs, K, BundleOptions(enabled=True))
    out, report = res.world_from_cam, res.report
    assert np.allclose(out, chained) and report.reason.startswith("no keypoint track") and report.tracks == 0
    res = bundle_adjust(chained[:1], pairs[:0], K)
    out, report = res.world_from_cam, res.report
    assert report.reason == "fewer than two frames"


def test_keypoint_tracks_join_matches_across_pairs_and_drop_ambiguous_ones():
    def pair(a, b, xa, xb):
        m = MatchedPixels(np.array(xa, float), np.array(xb, float))
        return PairPrediction(a, b, g.make_pose(np.eye(3), np.array([0.1, 0, 0])), np.zeros((0, 2), np.int64),
                              np.zeros(0), _evidence("keypoints", m, 0.1))

    pairs = [pair(0, 1, [[10, 10], [50, 50]], [[11, 10], [51, 50]]),
             pair(1, 2, [[11, 10], [51, 50]], [[12, 10], [52, 50]]),
             # the bridge links (50, 50) of frame 0 to the track's frame-2 keypoint through another frame-0 keypoint
             pair(0, 2, [[10, 10], [70, 70]], [[12, 10], [52, 50]])]
    tr = keypoint_tracks(pairs)
    assert tr.num_points == 1  # the (50, 50) track reaches frame 0 twice: dropped
    assert sorted(tr.frame.tolist()) == [0, 1, 2]
    assert np.allclose(tr.xy[np.argsort(tr.frame)], [[10, 10], [11, 10], [12, 10]])


def test_options_are_validated():
    with pytest.raises(InputError, match="sigma_px"):
        BundleOptions(sigma_px=0)
    with pytest.raises(InputError, match="max_iterations"):
        BundleOptions(max_iterations=0)
    with pytest.raises(InputError, match="refine_focal must be one of estimated, always, never"):
        BundleOptions(refine_focal="sometimes")
    with pytest.raises(InputError, match="gauge must be one of farthest, next"):
        BundleOptions(gauge="first")
    with pytest.raises(InputError, match="function_tolerance"):
        BundleOptions(function_tolerance=-1e-6)


@pytest.mark.parametrize("factor", [0.96, 1.05])
def test_a_wrong_focal_length_is_refined_from_the_tracks(walk, factor):
    """Tracks made with the true K, the adjustment started from a focal length 4% short or 5% long: refined to within
    0.3% (and the rotations still right); held, it stays as given; and a refinement beyond ``max_focal_change`` is
    refused (the focal given, the trajectory solved with it)."""
    rng, gt, pixels = walk
    pairs = [_pair(a, a + 1, _spoil(g.relative_pose(gt[a], gt[a + 1]), rng, 0.5, 2.0, 1.0), "keypoints", pixels)
             for a in range(len(gt) - 1)]
    chained = chain_poses(pairs, len(gt))
    K_wrong = K.copy()
    K_wrong[0, 0] *= factor
    K_wrong[1, 1] *= factor
    res = bundle_adjust(chained, pairs, K_wrong, BundleOptions(), refine_focal=True)
    assert abs(res.K[0, 0] / K[0, 0] - 1) < 0.003 and res.K[0, 0] == res.K[1, 1]
    assert np.allclose(res.K[:2, 2], K[:2, 2])  # the principal point is held
    assert res.report.focal_px_before == pytest.approx(K_wrong[0, 0]) and res.report.focal_px_after == res.K[0, 0]
    assert _errors(res.world_from_cam, gt)[0].max() < 0.1
    held = bundle_adjust(chained, pairs, K_wrong, BundleOptions())
    assert np.array_equal(held.K, K_wrong) and held.report.focal_px_before is None
    refused = bundle_adjust(chained, pairs, K_wrong, BundleOptions(max_focal_change=0.01), refine_focal=True)
    assert np.array_equal(refused.K, K_wrong) and refused.report.focal_px_after == K_wrong[0, 0]
    assert np.allclose(refused.world_from_cam, held.world_from_cam, atol=1e-6)


def test_the_focal_length_is_refined_only_where_it_was_estimated():
    options = BundleOptions()
    assert options.refines_focal("estimated from 30 frames (12 pairs, bundle adjustment, spread 0.9%)")
    for source in ("cameras.json", "--intrinsics K.txt", "--fov 60", "exif FocalLengthIn35mmFilm=26"):
        assert not options.refines_focal(source)
    assert BundleOptions(refine_focal="always").refines_focal("cameras.json")
    assert not BundleOptions(refine_focal="never").refines_focal("estimated from 3 frames")


def test_reconstruct_with_bundle_adjustment_records_it():
    """examples/room with the oracle's poses spoiled by 5 degrees: the keypoint poses, then the bundle adjustment,
    which brings every consecutive rotation within 0.2 deg and reports what it solved (on by default); from averaged
    start rotations (``average_rotations`` "always"; not a slow capture, so not by default) the same, and the
    summary says so."""
    from seqplanes.io.frames import read_frames
    from seqplanes.pipeline import ReconstructOptions, reconstruct
    from seqplanes.predictors.oracle import OraclePredictor

    frames = read_frames("examples/room", max_frames=5)
    noisy = OraclePredictor.from_frames(frames, pose_noise_deg=5.0, seed=1)
    scene = reconstruct(frames, noisy)
    info = scene.info["bundle"]
    assert info["tracks"] > 100 and info["rms_px_after"] < info["rms_px_before"]
    rot, _ = _errors(scene.world_from_cam, frames.gt_world_from_cam)
    assert rot.max() < 0.2
    from seqplanes.cli import format_summary

    line = [x for x in format_summary(scene, {}, 1.0).splitlines() if "bundle adjustment" in x]
    assert line and f"{info['tracks']} keypoint tracks" in line[0] and "px" in line[0]
    assert info["rotations_averaged"] == 0 and "averaged" not in line[0]  # not a slow capture
    averaged = reconstruct(frames, noisy, ReconstructOptions(bundle=BundleOptions(average_rotations="always")))
    assert averaged.info["bundle"]["rotations_averaged"] == 5
    assert _errors(averaged.world_from_cam, frames.gt_world_from_cam)[0].max() < 0.2
    line = [x for x in format_summary(averaged, {}, 1.0).splitlines() if "bundle adjustment" in x]
    assert "started from rotations of 5 frames averaged over" in line[0]
    assert "bundle" not in reconstruct(frames, noisy, ReconstructOptions(bundle=BundleOptions(enabled=False))).info


def _summary(normals, offsets):
    from shapely.geometry import box

    from seqplanes.types import FrameSummary

    P = len(offsets)
    return FrameSummary(K=K, width=W, height=H, normals=np.asarray(normals, float), offsets=np.asarray(offsets, float),
                        weights=np.ones(P), outlines=tuple(box(0, 0, W, H) for _ in range(P)), colors=np.zeros((P, 3)))


def test_frame_planes_are_rescaled_to_the_solved_points():
    """Two walls seen by two cameras; the network's offsets of frame 1 are 30% too far on one wall and 10% too near
    on the other: one factor per frame is the median over its points, a plane with enough points of its own takes
    its own factor, and a frame without points keeps its planes."""
    from seqplanes.fusion.bundle import BundleReport, BundleResult, KeypointTracks, frame_depth_scales, rescale_offsets
    from seqplanes.types import PlaneHits

    rng = np.random.default_rng(5)
    gt = _walk(3)
    # wall A: z = 5 (world), left half of the view; wall B: x = 2.5, seen on the right
    XA = np.column_stack([rng.uniform(-1.5, 0.5, 40), rng.uniform(-1, 1, 40), np.full(40, 5.0)])
    XB = np.column_stack([np.full(30, 2.5), rng.uniform(-1, 1, 30), rng.uniform(3.5, 4.8, 30)])
    X = np.concatenate([XA, XB])
    label = np.r_[np.zeros(40, int), np.ones(30, int)]
    frames, points, xys, hits = [], [], [], {}
    for i in (0, 1):
        X_c = g.transform_points(g.invert(gt[i]), X)
        uv, _ = g.project_points(K, X_c)
        frames.append(np.full(len(X), i))
        points.append(np.arange(len(X)))
        xys.append(uv)
    m = MatchedPixels(xys[0], xys[1])
    hits[(0, 1)] = PlaneHits(0, 1, m, label, label)
    tracks = KeypointTracks(np.concatenate(frames), np.concatenate(points), np.concatenate(xys), len(X))
    result = BundleResult(gt, X, tracks, BundleReport(len(X), 2 * len(X), 0, 0, 0.0, 0.0, 0.0, 1.0), K)
    summaries = []
    for i, wrong in ((0, (1.0, 1.0)), (1, (1.3, 0.9)), (2, (1.5, 1.5))):
        cam_from_world = g.invert(gt[i])
        planes = [g.transform_plane(cam_from_world, np.array([0, 0, 1.0]), np.array(5.0)),
                  g.transform_plane(cam_from_world, np.array([1.0, 0, 0]), np.array(2.5))]
        normals, offsets = [], []
        for (nrm, off), w in zip(planes, wrong):
            nrm, off = np.asarray(nrm, float).reshape(3), float(np.asarray(off).reshape(()))
            if off < 0:
                nrm, off = -nrm, -off
            normals.append(nrm)
            offsets.append(off * w)
        summaries.append(_summary(normals, offsets))
    frame = frame_depth_scales(result, hits, summaries, K, min_points=10)
    assert np.allclose(frame[0], 1.0) and np.allclose(frame[2], 1.0)  # exact planes; frame 2 has no points
    assert np.allclose(frame[1], 1 / 1.3)  # the median over 40 points on A and 30 on B is A's
    per_plane = frame_depth_scales(result, hits, summaries, K, min_points=10, min_plane_points=5)
    assert np.allclose(per_plane[1], [1 / 1.3, 1 / 0.9])
    out = rescale_offsets(summaries, per_plane)
    assert np.allclose(out[1].offsets, np.asarray(summaries[1].offsets) * [1 / 1.3, 1 / 0.9])
    assert out[2] is summaries[2] and np.allclose(out[1].normals, summaries[1].normals)


def test_a_keypoint_pair_that_disagrees_with_the_chain_is_left_out(walk):
    """A bridge (0, 2) with a wrong essential matrix (60 deg off) and the wrong matches it explains: left out of the
    tracks, so the cameras stay right and the tracks whole; the other pairs all agree with the chain and are kept."""
    rng, gt, pixels = walk
    pairs = [_pair(a, a + 1, g.relative_pose(gt[a], gt[a + 1]), "keypoints", pixels) for a in range(len(gt) - 1)]
    both = np.flatnonzero(~np.isnan(pixels[0][:, 0]) & ~np.isnan(pixels[2][:, 0]))
    wrong = MatchedPixels(pixels[0][both], pixels[2][rng.permutation(both)])  # matches of the wrong pose
    T = g.relative_pose(gt[0], gt[2])
    bridge = PairPrediction(0, 2, g.make_pose(_rot(60.0, (1, 0, 0)) @ T[:3, :3], T[:3, 3]), np.zeros((0, 2), np.int64),
                            np.zeros(0), _evidence("keypoints", wrong, float(np.linalg.norm(T[:3, 3]))))
    chained = chain_poses(pairs, len(gt))  # the bridge is not on the cheapest path: chaining ignores it
    res = bundle_adjust(chained, [*pairs, bridge], K)
    assert res.report.pairs_left_out == 1
    assert _errors(res.world_from_cam, gt)[0].max() < 0.05
    guard_off = bundle_adjust(chained, [*pairs, bridge], K, BundleOptions(max_chain_disagreement_deg=180.0))
    assert guard_off.report.pairs_left_out == 0
    assert _errors(guard_off.world_from_cam, gt)[0].max() > _errors(res.world_from_cam, gt)[0].max()
    assert res.report.tracks > 3 * guard_off.report.tracks  # its matches made most tracks ambiguous (dropped)


def test_track_pair_of_two_room_frames_is_their_essential_matrix():
    """SiftMatcher.track_pair on examples/room frames 0 and 2: inliers of one essential matrix, its rotation the
    true one; no evidence of a scale (|t| = 1, scale_m 0)."""
    from seqplanes.features.sift import SiftMatcher
    from seqplanes.io.frames import read_frames

    frames = read_frames("examples/room", max_frames=3)
    sift = SiftMatcher()
    kp = [sift.extract(np.asarray(frames.images[i])) for i in (0, 2)]
    pair = sift.track_pair(0, kp[0], 2, kp[1], frames.K, frames.K)
    T = g.relative_pose(frames.gt_world_from_cam[0], frames.gt_world_from_cam[2])
    assert pair is not None and (pair.a, pair.b) == (0, 2) and len(pair.evidence.inliers) >= 15
    assert g.rotation_error_deg(pair.cam_a_from_cam_b[:3, :3], T[:3, :3]) < 0.5
    assert np.isclose(np.linalg.norm(pair.cam_a_from_cam_b[:3, 3]), 1.0) and pair.evidence.scale_m == 0.0
    blank = sift.extract(np.zeros((frames.height, frames.width, 3), np.uint8))
    assert sift.track_pair(0, kp[0], 1, blank, frames.K, frames.K) is None


def test_track_pairs_are_predicted_saved_and_read_back(tmp_path):
    """predict matches frame i with i - 2 .. i - track_window for the tracks (examples/room, 4 frames, window 3:
    (0, 2), (1, 3), (0, 3); the default window 2: (0, 2), (1, 3)); the predictions file keeps them, a file whose
    track pair names a frame it lacks is refused, and track_window 1 makes none."""
    import dataclasses

    from seqplanes.features.sift import SiftOptions
    from seqplanes.io.frames import read_frames
    from seqplanes.io.predictions import read_predictions, write_predictions
    from seqplanes.pipeline import ReconstructOptions, predict
    from seqplanes.predictors.oracle import OraclePredictor

    frames = read_frames("examples/room", max_frames=4)
    oracle = OraclePredictor.from_frames(frames, pose_noise_deg=2.0, seed=3)
    assert sorted((p.a, p.b) for p in predict(frames, oracle).track_pairs) == [(0, 2), (1, 3)]
    pred = predict(frames, oracle, ReconstructOptions(sift=SiftOptions(track_window=3)))
    assert sorted((p.a, p.b) for p in pred.track_pairs) == [(0, 2), (0, 3), (1, 3)]
    for p in pred.track_pairs:
        T = g.relative_pose(frames.gt_world_from_cam[p.a], frames.gt_world_from_cam[p.b])
        assert g.rotation_error_deg(p.cam_a_from_cam_b[:3, :3], T[:3, :3]) < 0.5
    again = read_predictions(write_predictions(pred, tmp_path / "p.npz"))
    assert [(p.a, p.b) for p in again.track_pairs] == [(p.a, p.b) for p in pred.track_pairs]
    assert all(np.array_equal(p.evidence.inliers.xy_a, q.evidence.inliers.xy_a)
               for p, q in zip(again.track_pairs, pred.track_pairs))
    bad = dataclasses.replace(pred, track_pairs=(replace(pred.track_pairs[0], b=7),))
    with pytest.raises(InputError, match="track pair"):
        read_predictions(write_predictions(bad, tmp_path / "bad.npz"))
    assert predict(frames, oracle, ReconstructOptions(sift=SiftOptions(track_window=1))).track_pairs == ()


def test_a_slow_pan_of_near_pure_rotations_is_solved_from_the_tracks_and_the_planes_depth():
    """A slow hand-held pan (1 cm and 0.3 deg per frame, two walls 2.5-4 m away): every adjacent pair is a near-pure
    rotation (source keypoints-rotation) whose translation is the network's guess, ten times the true one in a random
    direction. The rotation pairs' matches make tracks, the solve starts from no translation with the points at the
    network planes' depth, and the trajectory comes out right in shape and in metres (the planes' depth); without
    that (``rotation_tracks`` off) nothing is solved and the chain is the network's guesses."""
    from seqplanes.eval.trajectory import compare_trajectories
    from seqplanes.types import PlaneHits

    rng = np.random.default_rng(11)
    n = 12
    gt = np.array([g.make_pose(_rot(0.3 * i) @ _rot(0.1 * np.sin(i), (1, 0, 0)),
                               np.array([0.01 * i, 0.002 * np.sin(i), 0.003 * i])) for i in range(n)])
    # wall A: z = 4 (world), wall B: x = -1.2, both with keypoints
    XA = np.column_stack([rng.uniform(-1.0, 2.0, 300), rng.uniform(-1.2, 1.2, 300), np.full(300, 4.0)])
    XB = np.column_stack([np.full(200, -1.2), rng.uniform(-1.2, 1.2, 200), rng.uniform(2.5, 4.0, 200)])
    X = np.concatenate([XA, XB])
    label = np.r_[np.zeros(300, int), np.ones(200, int)]
    pixels = _pixels(gt, X, 0.2, rng)
    pairs, hits, summaries = [], {}, []
    for i in range(n):
        cam_from_world = g.invert(gt[i])
        planes = [g.transform_plane(cam_from_world, np.array([0, 0, 1.0]), np.array(4.0)),
                  g.transform_plane(cam_from_world, np.array([-1.0, 0, 0]), np.array(1.2))]
        normals, offsets = zip(*[(np.asarray(nrm, float).reshape(3), float(np.asarray(off).reshape(())))
                                 for nrm, off in planes])
        summaries.append(_summary(normals, offsets))
    for a in range(n - 1):
        T = g.relative_pose(gt[a], gt[a + 1])
        guess = rng.normal(size=3)
        T = g.make_pose(T[:3, :3], 0.1 * guess / np.linalg.norm(guess))  # the network's: 10 cm, any direction
        both = ~np.isnan(pixels[a][:, 0]) & ~np.isnan(pixels[a + 1][:, 0])
        m = MatchedPixels(pixels[a][both], pixels[a + 1][both])
        pairs.append(PairPrediction(a, a + 1, T, np.zeros((0, 2), np.int64), np.zeros(0),
                                    _evidence("keypoints-rotation", m, 0.1)))
        hits[(a, a + 1)] = PlaneHits(a, a + 1, m, label[both], label[both])
    chained = chain_poses(pairs, n)
    before = compare_trajectories(chained, gt)["ate"]
    res = bundle_adjust(chained, pairs, K, BundleOptions(), hits=hits, summaries=summaries)
    after = compare_trajectories(res.world_from_cam, gt)
    path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    assert before > 0.2 * path and after["ate"] < 0.05 * path
    assert res.report.groups == 1 and res.report.multi_view_tracks > 100
    length = float(np.linalg.norm(np.diff(res.world_from_cam[:, :3, 3], axis=0), axis=1).sum())
    assert abs(length / path - 1) < 0.1  # metres from the planes' depth (no pair has a keypoint translation)
    # the three starts solved one by one give the same poses and points as in forked processes
    serial = bundle_adjust(chained, pairs, K, BundleOptions(processes=False), hits=hits, summaries=summaries)
    assert serial.report == res.report and np.array_equal(serial.world_from_cam, res.world_from_cam)
    assert np.array_equal(serial.points, res.points)
    old = bundle_adjust(chained, pairs, K, BundleOptions(rotation_tracks=False), hits=hits, summaries=summaries)
    assert old.report.tracks == 0 and np.allclose(old.world_from_cam, chained)


def test_only_runs_of_near_pure_rotations_are_slow_stretches():
    """A slow stretch is a run of at least ``rotation_run`` consecutive adjacent near-pure rotation pairs; an
    isolated one (a pause between pairs that carry the translation) and non-adjacent pairs are not."""
    from seqplanes.fusion.bundle import _slow_stretches

    def pair(a, b, source):
        return PairPrediction(a, b, np.eye(4), np.zeros((0, 2), np.int64), np.zeros(0), _evidence(source, None, 0.0))

    sources = ["keypoints-rotation", "keypoints", "keypoints-rotation", "keypoints-rotation", "keypoints-rotation",
               "network", "keypoints-rotation", "keypoints-rotation"]
    pairs = [pair(a, a + 1, src) for a, src in enumerate(sources)] + [pair(1, 3, "keypoints-rotation")]
    assert _slow_stretches(pairs, 3) == {(2, 3), (3, 4), (4, 5)}
    assert _slow_stretches(pairs, 2) == {(2, 3), (3, 4), (4, 5), (6, 7), (7, 8)}
    assert _slow_stretches(pairs, 4) == set()


def test_a_slow_pan_whose_rotation_pairs_drift_starts_from_averaged_rotations():
    """A slow pan of 30 frames, each point tracked over 6 of them, whose every near-pure rotation pair is 0.35 deg
    off in the same sense (the rotation absorbs the parallax of the 1 cm step): the chain's rotations drift 10 deg.
    Started from there (``average_rotations`` "never") the solve ends 0.8 deg off, ATE 5% of the path; started from
    the rotations averaged with the tracks' frames 4 apart ("slow", the default) every frame is within 0.15 deg and
    the ATE under 2% of the path. The report says how many frames were averaged."""
    from seqplanes.eval.trajectory import compare_trajectories
    from seqplanes.types import PlaneHits

    rng = np.random.default_rng(5)
    n = 30
    gt = np.array([g.make_pose(_rot(0.4 * i) @ _rot(0.2 * np.sin(0.3 * i), (1, 0, 0)),
                               np.array([0.01 * i, 0.002 * np.sin(i), 0.004 * i])) for i in range(n)])
    X = np.column_stack([rng.uniform(-2.5, 3.5, 900), rng.uniform(-1.2, 1.2, 900), rng.uniform(2.0, 5.0, 900)])
    pixels = _pixels(gt, X, 0.2, rng)
    first = rng.integers(-5, n, len(X))  # each point tracked over 6 frames (SIFT loses it)
    for i in range(n):
        pixels[i][(i < first) | (i >= first + 6)] = np.nan
    summaries = []
    for i in range(n):  # the network's plane: one wall at z = 3.5 (the points lie 2-5 m away)
        normal, offset = g.transform_plane(g.invert(gt[i]), np.array([0, 0, 1.0]), np.array(3.5))
        summaries.append(_summary([np.asarray(normal, float).reshape(3)], [float(np.asarray(offset).reshape(()))]))
    pairs, hits = [], {}
    for a in range(n - 1):
        T = g.relative_pose(gt[a], gt[a + 1])
        guess = rng.normal(size=3)
        T = g.make_pose(_rot(0.35, (0, 1, 0.3)) @ T[:3, :3], 0.1 * guess / np.linalg.norm(guess))
        both = ~np.isnan(pixels[a][:, 0]) & ~np.isnan(pixels[a + 1][:, 0])
        m = MatchedPixels(pixels[a][both], pixels[a + 1][both])
        pairs.append(PairPrediction(a, a + 1, T, np.zeros((0, 2), np.int64), np.zeros(0),
                                    _evidence("keypoints-rotation", m, 0.1)))
        hits[(a, a + 1)] = PlaneHits(a, a + 1, m, np.zeros(len(m), int), np.zeros(len(m), int))
    chained = chain_poses(pairs, n)

    def max_rotation_error(W):
        return max(float(g.rotation_error_deg(W[i, :3, :3], g.relative_pose(gt[0], gt[i])[:3, :3]))
                   for i in range(n))

    assert max_rotation_error(chained) > 5.0
    res = bundle_adjust(chained, pairs, K, BundleOptions(), hits=hits, summaries=summaries)
    path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    assert max_rotation_error(res.world_from_cam) < 0.15
    assert compare_trajectories(res.world_from_cam, gt)["ate"] < 0.02 * path
    assert res.report.rotations_averaged == n and res.report.relative_rotations_from_tracks > 0
    assert res.report.rotation_change_deg > 5.0
    never = bundle_adjust(chained, pairs, K, BundleOptions(average_rotations="never"), hits=hits, summaries=summaries)
    assert max_rotation_error(never.world_from_cam) > 0.5
    assert compare_trajectories(never.world_from_cam, gt)["ate"] > 0.04 * path
    assert never.report.rotations_averaged == 0
