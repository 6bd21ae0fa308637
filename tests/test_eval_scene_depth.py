"""Scene depth against synthetic ground truth: the oracle reconstruction scores about 1 on used and novel views, a
known plane scale error gives its analytic AbsRel and delta1, a similarity of the whole reconstruction is undone
by the trajectory alignment, degenerate trajectories are aligned rigidly, and ground-truth depth at another
resolution is scored with K scaled to it."""

import dataclasses

import numpy as np
import pytest

from seqplanes import geometry as g
from seqplanes.eval import metrics as em
from seqplanes.eval import scene_depth as sd
from seqplanes.features.verify import VerifyOptions
from seqplanes.pipeline import ReconstructOptions, reconstruct
from seqplanes.predictors.oracle import OraclePredictor
from seqplanes.synth.render import RoomRenderer
from seqplanes.synth.writer import render_sequence, texel_for
from seqplanes.types import Frames

SIZE = (128, 96)
N = 6


@pytest.fixture(scope="module")
def seq():
    return render_sequence(0, 1, N, "video", SIZE)


def frames_of(seq, index=None, depth=None) -> Frames:
    """In-memory ``Frames`` of the rendered frames ``index`` (default all) with ground-truth poses and depth."""
    index = list(range(len(seq.frames))) if index is None else list(index)
    fs = [seq.frames[i] for i in index]
    return Frames(images=[f.image for f in fs], names=tuple(f"{i:06d}.png" for i in index), K=seq.K,
                  width=seq.width, height=seq.height, gt_world_from_cam=np.stack([f.world_from_cam for f in fs]),
                  gt_depth=[f.depth for f in fs] if depth is None else [depth[i] for i in index])


def oracle_scene(seq, index=None):
    frames = frames_of(seq, index)
    fs = [seq.frames[i] for i in (range(len(seq.frames)) if index is None else index)]
    planes = {p["id"]: (np.array(p["normal"]), p["offset"]) for p in seq.room.plane_table()}
    oracle = OraclePredictor([f.plane_ids for f in fs], planes, frames.gt_world_from_cam, seq.K)
    # the oracle's exact poses, unverified (keypoint verification has its own tests)
    return reconstruct(frames, oracle, ReconstructOptions(verify=VerifyOptions(poses="network")))


@pytest.fixture(scope="module")
def oracle(seq):
    scene = oracle_scene(seq)
    return scene, sd.scene_depth(scene, frames_of(seq))


def planar_share(seq, i) -> float:
    """Share of the valid ground-truth pixels of view ``i`` that lie on a plane (the rest is non-planar)."""
    f = seq.frames[i]
    return float(((f.plane_ids > 0) & (f.depth > 0)).sum() / (f.depth > 0).sum())


def scaled_tracks(tracks, centre, factor):
    """Tracks scaled by ``factor`` about the world point ``centre``: to a camera at ``centre`` every plane is
    ``factor`` times as far along the same rays, so its rendered depth is exactly ``factor`` times as large."""
    c = np.asarray(centre, np.float64)
    return tuple(dataclasses.replace(t, vertices=c + factor * (np.asarray(t.vertices) - c),
                                     offset=float(factor * (t.offset - t.normal @ c) + t.normal @ c))
                 for t in tracks)


# --------------------------------------------------------------------------------------------------


def test_oracle_scores_about_one_on_every_view(seq, oracle):
    _, result = oracle
    assert result.alignment.mode == "sim3" and result.alignment.scale == pytest.approx(1.0, abs=1e-9)
    assert [v.index for v in result.views] == list(range(N)) and all(v.used for v in result.views)
    assert result.novel is None and result.resolution == SIZE
    used = result.used
    assert used.views == N
    assert used.coverage > 0.97 and used.abs_rel < 0.01 and used.delta1_covered > 0.99
    for v in result.views:
        # what the oracle misses is the non-planar surfaces, plus a little at mesh outlines
        assert v.scores.delta1 > planar_share(seq, v.index) - 0.03, v


def test_novel_views_are_scored_at_their_ground_truth_poses(seq, oracle):
    used_index = list(range(0, N, 2))
    scene = oracle_scene(seq, used_index)
    views = frames_of(seq)
    result = sd.scene_depth(scene, views, used_index)
    assert [v.used for v in result.views] == [i % 2 == 0 for i in range(N)]
    assert result.novel.views == N // 2 and result.used.views == N // 2
    assert result.novel.delta1 > 0.95 and result.novel.abs_rel < 0.01
    # the alignment comes from the used frames alone: a wrong pose on a novel view ruins that view only
    poses = views.gt_world_from_cam.copy()
    poses[1] = poses[1] @ g.make_pose(g.so3_exp(np.array([0.0, np.pi / 2, 0.0])), [0.0, 0.0, 0.0])
    bad = sd.scene_depth(scene, dataclasses.replace(views, gt_world_from_cam=poses), used_index)
    assert bad.alignment.scale == pytest.approx(result.alignment.scale)
    np.testing.assert_allclose(bad.alignment.R, result.alignment.R, atol=1e-12)
    assert bad.views[1].scores.delta1 < 0.5 < result.views[1].scores.delta1
    for i in (0, 2, 3, 4, 5):
        assert bad.views[i].scores == result.views[i].scores


@pytest.mark.parametrize("factor", [1.1, 0.9, 1.3, 0.75])
def test_known_plane_scale_error_about_each_camera(seq, oracle, factor):
    """Every plane ``factor`` times as far from camera i (poses exact): view i renders ``factor`` times the oracle's
    depth, so AbsRel = |factor - 1| and delta1 is the oracle's when factor is within 1.25, else 0."""
    scene, exact = oracle
    views = frames_of(seq)
    for i in range(0, N, 2):
        wrong = dataclasses.replace(scene, tracks=scaled_tracks(scene.tracks, scene.world_from_cam[i, :3, 3], factor))
        s = sd.scene_depth(wrong, views).views[i].scores
        e = exact.views[i].scores
        assert s.covered == pytest.approx(e.covered, abs=3)  # the same rays hit the same planes (float32 edges)
        assert s.abs_rel == pytest.approx(abs(factor - 1), abs=0.01)
        if max(factor, 1 / factor) < 1.25:
            assert s.delta1 == pytest.approx(e.delta1, abs=0.01)
        else:
            assert s.delta1 < 0.01


def test_a_similarity_of_the_whole_reconstruction_is_aligned_away(seq, oracle):
    """Poses and planes moved together by a similarity (a consistent 10% scale error, rotated and shifted): the
    alignment undoes it; planes alone scaled by 10% about the world origin are not undone."""
    scene, exact = oracle
    views = frames_of(seq)
    s, R, t = 1.1, g.so3_exp(np.array([0.3, -0.5, 0.2])), np.array([1.0, -2.0, 0.5])
    similarity = sd.TrajectoryAlignment(scale=s, R=R, t=t, method="orientations", mode="sim3", frames=N,
                                        spread_est=0.0, spread_gt=0.0)
    moved = sd.align_scene(scene, similarity)
    result = sd.scene_depth(moved, views)
    assert result.alignment.scale == pytest.approx(1 / s)
    for a, b in zip(result.views, exact.views):
        assert a.scores.covered == pytest.approx(b.scores.covered, abs=3)
        assert a.scores.delta1 == pytest.approx(b.scores.delta1, abs=1e-3)
        assert a.scores.abs_rel == pytest.approx(b.scores.abs_rel, abs=1e-4)
    planes_only = dataclasses.replace(scene, tracks=scaled_tracks(scene.tracks, np.zeros(3), 1.1))
    assert sd.scene_depth(planes_only, views).used.abs_rel > 0.03


@pytest.mark.parametrize("method", ["centres", "orientations"])
def test_every_alignment_agrees_on_an_exact_trajectory(seq, oracle, method):
    scene, exact = oracle  # exact: the default, views, with the median ground-truth depth of the views
    assert exact.alignment.method == "views"
    assert exact.alignment.depth_m == pytest.approx(sd.typical_depth(f.depth for f in seq.frames))
    result = sd.scene_depth(scene, frames_of(seq), alignment=method)
    assert result.alignment.method == method
    assert result.used.delta1 == pytest.approx(exact.used.delta1, abs=1e-6)
    with pytest.raises(ValueError, match="alignment method"):
        sd.scene_depth(scene, frames_of(seq), alignment="icp")


def turned_deg(a: sd.TrajectoryAlignment, est, gt) -> np.ndarray:
    """Per-camera rotation error of ``est`` aligned by ``a`` against ``gt`` (degrees)."""
    return g.rotation_error_deg(g.apply_sim3_to_poses(a.scale, a.R, a.t, est)[:, :3, :3], gt[:, :3, :3])


def inverse_similarity(gt, s=0.6, rotvec=(0.5, 1.0, -0.4), t=(0.2, 0.3, -1.0)):
    """``gt`` moved by the inverse of the similarity ``(s, R, t)``: aligning it back must find ``(s, R, t)``."""
    R, t = g.so3_exp(np.array(rotvec)), np.array(t)
    return g.apply_sim3_to_poses(1 / s, R.T, -R.T @ t / s, gt)


@pytest.mark.parametrize("method", sd.ALIGNMENTS)
def test_every_alignment_recovers_an_exact_similarity(method):
    rng = np.random.default_rng(3)
    gt = np.stack([g.make_pose(g.so3_exp(rng.normal(0, 0.2, 3)), rng.normal(0, 1.0, 3)) for _ in range(7)])
    a = sd.align_trajectory(inverse_similarity(gt), gt, method=method, depth_m=2.0)
    assert a.mode == "sim3" and a.method == method and a.scale == pytest.approx(0.6)
    np.testing.assert_allclose(g.apply_sim3_to_poses(a.scale, a.R, a.t, inverse_similarity(gt)), gt, atol=1e-9)
    assert a.as_dict()["depth_m"] == (2.0 if method == "views" else None)


def test_centres_can_turn_the_views_and_orientations_do_not():
    """Right rotations, translations along a wrong direction: Umeyama on the centres turns every camera, the
    orientation alignment keeps them looking where the ground truth looks; the views alignment weighs the two (the
    centres spread over about a metre, the depth is 2 m: the cameras turn by a third of the centres' answer)."""
    rng = np.random.default_rng(3)
    gt = np.stack([g.make_pose(g.so3_exp(rng.normal(0, 0.2, 3)), rng.normal(0, 1.0, 3)) for _ in range(7)])
    wrong = gt.copy()
    wrong[:, :3, 3] = gt[:, :3, 3] @ g.so3_exp(np.array([0.0, 0.0, np.pi / 2])).T
    err = {m: np.median(turned_deg(sd.align_trajectory(wrong, gt, method=m, depth_m=2.0), wrong, gt))
           for m in sd.ALIGNMENTS}
    assert err["centres"] > 45 and err["orientations"] < 1e-6 and 15 < err["views"] < 45, err


@pytest.mark.parametrize("seed", range(3))
def test_the_views_alignment_keeps_the_roll_of_a_nearly_straight_walk(seed):
    """Eight frames along a line with a 3 cm wobble (the centres span a plane, barely: Umeyama applies) and 1 cm
    of noise on the estimated centres: the centres alone turn the cameras about the line by degrees, the views
    alignment keeps them within a hundredth of a degree and finds the same scale."""
    rng = np.random.default_rng(seed)
    gt = np.stack([g.make_pose(g.so3_exp(np.array([0.0, 0.05 * k, 0.0]) + rng.normal(0, 0.02, 3)),
                               [0.1 * k, 0.03 * np.sin(k), 0.0]) for k in range(8)])
    est = inverse_similarity(gt)
    est[:, :3, 3] += rng.normal(0, 0.01, (8, 3))
    centres = sd.align_trajectory(est, gt, method="centres")
    views = sd.align_trajectory(est, gt, method="views", depth_m=2.0)
    assert np.median(turned_deg(centres, est, gt)) > 3
    assert turned_deg(views, est, gt).max() < 0.05
    assert views.scale == pytest.approx(centres.scale, rel=0.01) and views.scale == pytest.approx(0.6, rel=0.05)


def test_the_views_alignment_needs_a_depth():
    gt = np.stack([g.make_pose(np.eye(3), [0.5 * k, 0.0, 0.0]) for k in range(3)])
    for depth in (None, 0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="typical depth"):
            sd.align_trajectory(gt, gt, method="views", depth_m=depth)
    assert sd.typical_depth([np.array([[0.0, 1.0], [2.0, 4.0]]), np.array([[3.0]])]) == 2.5
    assert sd.typical_depth([np.zeros((2, 2))]) == 1.0


def test_a_single_frame_or_a_static_trajectory_is_aligned_rigidly(seq):
    gt = np.stack([f.world_from_cam for f in seq.frames])
    est = g.invert(gt[0]) @ gt  # world = camera 0
    one = sd.align_trajectory(est[:1], gt[:1], depth_m=2.0)
    assert one.mode == "rigid: single frame" and one.scale == 1.0
    np.testing.assert_allclose(g.apply_sim3_to_poses(one.scale, one.R, one.t, est[:1]), gt[:1], atol=1e-12)
    # a camera turning on the spot (1 mm jitter): the centres give no scale, even when the estimate's jitter is
    # ten times the ground truth's
    rot = np.stack([g.make_pose(g.so3_exp(np.array([0.0, 0.1 * k, 0.0])), [1e-3 * k, 0.0, 0.0]) for k in range(4)])
    est_rot = rot.copy()
    est_rot[:, :3, 3] *= 10
    a = sd.align_trajectory(est_rot, rot, depth_m=2.0)
    assert a.mode == "rigid: near-static trajectory" and a.scale == 1.0
    assert a.spread_gt < sd.MIN_SPREAD_M
    assert sd.align_trajectory(est_rot, rot, min_spread_m=1e-4, depth_m=2.0).mode == "sim3"
    # a one-frame reconstruction: rigid alignment, the oracle's metric planes score as on the sequence, and a 10%
    # plane scale error is not absorbed by any scale
    scene = oracle_scene(seq, [3])
    views = frames_of(seq, [3])
    exact = sd.scene_depth(scene, views)
    assert exact.alignment.mode == "rigid: single frame"
    assert exact.used.delta1 > planar_share(seq, 3) - 0.03
    wrong = dataclasses.replace(scene, tracks=scaled_tracks(scene.tracks, scene.world_from_cam[0, :3, 3], 1.1))
    assert sd.scene_depth(wrong, views).used.abs_rel == pytest.approx(0.1, abs=0.01)


def test_ground_truth_depth_at_another_resolution_scales_K(seq, oracle):
    """The same views rendered at twice the resolution: K is scaled to the depth maps and the scores hold."""
    _, exact = oracle
    renderer = RoomRenderer(seq.room, texel=texel_for(seq.K))
    K2 = g.scale_intrinsics(seq.K, 2.0, 2.0)
    fine = [renderer.render(f.world_from_cam, K2, 2 * SIZE[0], 2 * SIZE[1]).depth for f in seq.frames]
    scene, _ = oracle
    result = sd.scene_depth(scene, frames_of(seq, depth=fine))
    assert result.resolution == (2 * SIZE[0], 2 * SIZE[1])
    assert result.used.delta1 == pytest.approx(exact.used.delta1, abs=0.01)
    assert result.used.abs_rel < 0.01
    assert result.views[0].scores.valid == pytest.approx(4 * exact.views[0].scores.valid, rel=0.01)


def test_bad_views_are_refused(seq, oracle):
    scene, _ = oracle
    with pytest.raises(ValueError, match="ground-truth depth"):
        sd.scene_depth(scene, dataclasses.replace(frames_of(seq), gt_depth=None))
    with pytest.raises(ValueError, match="distinct views"):
        sd.scene_depth(scene, frames_of(seq), used=[0, 1, 2])
    with pytest.raises(ValueError, match="but view"):
        sd.scene_depth(scene, frames_of(seq), used=[1, 0, 2, 3, 4, 5])


def test_depth_scores_count_misses_as_failures():
    gt = np.array([[1.0, 2.0, 4.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    pred = np.array([[1.2, 3.0, 0.0, 5.0], [1.0, 0.0, 0.7, 1.24]])
    s = em.depth_scores(pred, gt)
    # valid: 7 (one gt 0); covered: 5 (two predictions 0); within 1.25: 1.2/1, 1/1, 1.24/1 (not 3/2, not 1/0.7)
    assert (s.valid, s.covered, s.within) == (7, 5, 3)
    assert s.coverage == pytest.approx(5 / 7) and s.delta1 == pytest.approx(3 / 7)
    assert s.delta1_covered == pytest.approx(3 / 5)
    assert s.abs_rel == pytest.approx((0.2 + 0.5 + 0.0 + 0.3 + 0.24) / 5)
    none = em.depth_scores(np.zeros((2, 2)), np.zeros((2, 2)))
    assert none.coverage is None and none.delta1 is None and none.abs_rel is None
    summary = em.summarize_depth([s, none, em.depth_scores(gt, gt)])
    assert summary.views == 3 and summary.delta1 == pytest.approx((3 / 7 + 1.0) / 2)
    with pytest.raises(ValueError, match="one size"):
        em.depth_scores(np.zeros((2, 3)), np.zeros((3, 2)))



def _gt_points(seq, factor: float = 1.0) -> np.ndarray:
    """World points (ground-truth world) of every view's valid depth pixels, ``factor`` times as far along the rays."""
    out = []
    for f in seq.frames:
        X = g.depth_to_points(f.depth * factor, seq.K).reshape(-1, 3)[(f.depth > 0).reshape(-1)]
        out.append(g.transform_points(f.world_from_cam, X))
    return np.concatenate(out)


@pytest.mark.parametrize("similarity", [False, True])
def test_the_point_layer_fills_what_the_planes_leave_and_moves_with_the_alignment(seq, oracle, similarity):
    scene, _ = oracle
    biggest = int(np.argmax([t.area_m2 for t in scene.tracks]))  # a missing wall: what the planes leave
    scene = dataclasses.replace(scene, tracks=scene.tracks[:biggest] + scene.tracks[biggest + 1:])
    planes_only = sd.scene_depth(scene, frames_of(seq))
    assert planes_only.with_points is None and "with_points" not in planes_only.as_dict()
    assert planes_only.used.delta1 < 0.9
    fit = planes_only.alignment  # scene world -> ground-truth world
    to_scene = lambda X: (X - fit.t) @ fit.R / fit.scale  # noqa: E731
    if similarity:  # the whole reconstruction, points too, in another gauge: the alignment undoes it
        s, R, t = 2.0, g.so3_exp(np.array([0.3, -0.2, 0.5])), np.array([1.0, -2.0, 0.5])
        scene = dataclasses.replace(scene, world_from_cam=g.apply_sim3_to_poses(s, R, t, scene.world_from_cam),
                                    tracks=tuple(dataclasses.replace(
                                        tr, normal=R @ tr.normal, offset=float(s * tr.offset + (R @ tr.normal) @ t),
                                        vertices=s * np.asarray(tr.vertices) @ R.T + t) for tr in scene.tracks))
        to_scene = (lambda f: lambda X: s * f(X) @ R.T + t)(to_scene)
    points = to_scene(_gt_points(seq))
    result = sd.scene_depth(dataclasses.replace(scene, points=points), frames_of(seq))
    both = result.with_points["used"]
    assert result.points == len(points)
    assert both.coverage > 0.99 and both.delta1 > 0.98, both
    assert result.used.delta1 == pytest.approx(planes_only.used.delta1, abs=1e-9)  # the planes alone unchanged
    # points in the wrong place do not help: 1.5 times as far is outside delta1's factor 1.25 (and behind planes)
    far = sd.scene_depth(dataclasses.replace(scene, points=to_scene(_gt_points(seq, 1.5))), frames_of(seq))
    assert far.with_points["used"].delta1 == pytest.approx(planes_only.used.delta1, abs=0.01)
    assert "with_points" in result.as_dict() and "with_points" in result.as_dict()["per_view"][0]


def test_points_behind_the_camera_or_outside_the_view_are_not_drawn():
    K = np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [100.0, 0.0, 1.0], [0.0, 0.0, 3.0]])
    depth = sd.render_points(pts, np.eye(4), K, 40, 30, splat_px=3)
    assert depth[15, 20] == 2.0  # the nearer of the two on the axis
    assert (depth > 0).sum() == 9 and set(np.unique(depth[depth > 0])) == {2.0}
