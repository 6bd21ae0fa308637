"""3D metrics of the fused planes against the fused ground-truth depth (AirPlanes' protocol): exact values on
hand-made point sets, the voxel grid, area-uniform mesh samples, the visibility rule; the oracle reconstruction of
a synthetic sequence scores about 1 (its recall short of 1 by the non-planar surfaces alone), planes shifted by
10 cm fall, and ``evaluate --scene`` reports the figures over the used views and over all views."""

import dataclasses
import json

import numpy as np
import pytest

from seqplanes import geometry as g
from seqplanes.cli import main
from seqplanes.eval import mesh_metrics as mm
from seqplanes.eval import scene_depth as sd
from seqplanes.features.verify import VerifyOptions
from seqplanes.pipeline import ReconstructOptions, reconstruct
from seqplanes.predictors.oracle import OraclePredictor
from seqplanes.synth.writer import render_sequence, write_sequence
from seqplanes.types import Frames, PlaneTrack

SIZE = (256, 192)
N = 6


def rectangle(track_id, corner, u, v) -> PlaneTrack:
    """A planar track: the rectangle ``corner + a u + b v`` (a, b in [0, 1]) as two triangles."""
    corner, u, v = (np.asarray(x, np.float64) for x in (corner, u, v))
    n = np.cross(u, v) / np.linalg.norm(np.cross(u, v))
    return PlaneTrack(track_id=track_id, normal=n, offset=float(n @ corner), observations=((0, 0),),
                      vertices=np.stack([corner, corner + u, corner + u + v, corner + v]),
                      faces=np.array([[0, 1, 2], [0, 2, 3]]), color=np.zeros(3, np.uint8),
                      area_m2=float(np.linalg.norm(np.cross(u, v))))


def shifted(track: PlaneTrack, by: float) -> PlaneTrack:
    """``track`` moved ``by`` metres along its normal."""
    return dataclasses.replace(track, vertices=np.asarray(track.vertices) + by * np.asarray(track.normal),
                               offset=track.offset + by)


# --------------------------------------------------------------------------------------------------
# The metrics on hand-made point sets
# --------------------------------------------------------------------------------------------------

GT = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
PRED = np.array([[0, 0, 0.03], [1, 0, 0.08], [3, 0, 0]], np.float64)


def test_point_cloud_scores_exact_values():
    s = mm.point_cloud_scores(PRED, GT)
    # pred -> gt: 0.03, 0.08, 2 clipped to 1; gt -> pred: 0.03, 0.08, sqrt(1 + 0.03^2) clipped to 1, 0.97
    assert s.accuracy_m == pytest.approx((0.03 + 0.08 + 1.0) / 3)
    assert s.completeness_m == pytest.approx((0.03 + 0.08 + 1.0 + 0.97) / 4)
    assert s.chamfer_m == pytest.approx((s.accuracy_m + s.completeness_m) / 2)
    assert s.precision == pytest.approx(1 / 3) and s.recall == pytest.approx(1 / 4)
    assert s.fscore == pytest.approx(2 / 7)  # 2 P R / (P + R)
    assert (s.points_gt, s.points_pred, s.points_pred_visible, s.threshold_m) == (4, 3, 3, 0.05)
    # the threshold is an option; distances up to it count (0.08 <= 0.1)
    wide = mm.point_cloud_scores(PRED, GT, threshold_m=0.1)
    assert wide.precision == pytest.approx(2 / 3) and wide.recall == pytest.approx(2 / 4)
    assert wide.accuracy_m == s.accuracy_m
    # no clipping: the far point's 2 m counts in full
    assert mm.point_cloud_scores(PRED, GT, max_dist_m=10).accuracy_m == pytest.approx((0.03 + 0.08 + 2) / 3)


def test_culled_points_leave_accuracy_and_precision_only():
    s = mm.point_cloud_scores(PRED, GT, np.array([True, True, False]))
    assert s.accuracy_m == pytest.approx(0.055) and s.precision == pytest.approx(0.5)
    # completeness and recall still see every predicted point (AirPlanes)
    assert s.completeness_m == pytest.approx(2.08 / 4) and s.recall == pytest.approx(0.25)
    assert s.fscore == pytest.approx(1 / 3) and s.points_pred_visible == 2
    # nothing visible, or nothing predicted: the distances at the clip, the shares 0
    none = mm.point_cloud_scores(PRED, GT, np.zeros(3, bool))
    assert (none.accuracy_m, none.precision, none.fscore) == (1.0, 0.0, 0.0) and none.recall == pytest.approx(0.25)
    empty = mm.point_cloud_scores(np.zeros((0, 3)), GT)
    assert (empty.accuracy_m, empty.completeness_m, empty.precision, empty.recall, empty.fscore) == (1, 1, 0, 0, 0)
    assert mm.point_cloud_scores(GT, GT).fscore == 1.0 and mm.point_cloud_scores(GT, GT).chamfer_m == 0.0
    with pytest.raises(ValueError, match="ground-truth points"):
        mm.point_cloud_scores(PRED, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="visible"):
        mm.point_cloud_scores(PRED, GT, np.ones(2, bool))


def test_voxel_grid_averages_each_occupied_voxel():
    points = np.array([[0.001, 0.001, 0.001], [0.019, 0.011, 0.005], [-0.001, 0.0, 0.0], [0.5, -0.3, 2.0]])
    down = mm.voxel_downsample(points, 0.02)
    expected = {(0.01, 0.006, 0.003), (-0.001, 0.0, 0.0), (0.5, -0.3, 2.0)}
    assert {tuple(np.round(p, 9)) for p in down} == expected
    merged = mm.merge_voxel_sums([mm.voxel_sums(points[:2], 0.02), mm.voxel_sums(points[1:], 0.02)])
    # the merge counts the shared point twice, as one cloud of all four parts' points would
    both = mm.voxel_sums(np.concatenate([points[:2], points[1:]]), 0.02)
    np.testing.assert_array_equal(merged.keys, both.keys)
    np.testing.assert_allclose(merged.points, both.points)
    np.testing.assert_array_equal(merged.counts, both.counts)
    assert mm.merge_voxel_sums([]).points.shape == (0, 3)


def test_mesh_samples_are_uniform_by_area_and_on_the_meshes():
    tracks = [rectangle(0, [0, 0, 0], [1, 0, 0], [0, 1, 0]), rectangle(1, [5, 0, 0], [0, 2, 0], [0, 0, 1])]
    points, owner = mm.sample_tracks(tracks, density=3000, seed=1)
    assert abs(len(points) - 9000) < 4 * np.sqrt(9000)
    assert (owner == 1).mean() == pytest.approx(2 / 3, abs=0.02)
    a, b = points[owner == 0], points[owner == 1]
    assert np.abs(a[:, 2]).max() < 1e-12 and a[:, :2].min() >= 0 and a[:, :2].max() <= 1
    assert np.abs(b[:, 0] - 5).max() < 1e-12 and b[:, 1].max() <= 2 and b[:, 2].max() <= 1
    np.testing.assert_allclose(a.mean(0), [0.5, 0.5, 0.0], atol=0.02)  # no corner of the square favoured
    np.testing.assert_allclose(b.mean(0), [5.0, 1.0, 0.5], atol=0.02)
    again, _ = mm.sample_tracks(tracks, density=3000, seed=1)
    np.testing.assert_array_equal(points, again)  # seeded
    assert len(mm.sample_tracks(tracks, density=3000, max_samples=100)[0]) == 100
    assert mm.sample_tracks([], density=10)[0].shape == (0, 3)


def test_sampled_voxels_hold_one_point_per_voxel_the_meshes_cross():
    # planes through the middle of a voxel layer (one on a layer boundary would fill two with rounding)
    tracks = [rectangle(0, [0, 0, 0.01], [1, 0, 0], [0, 1, 0]), rectangle(1, [5.01, 0, 0], [0, 2, 0], [0, 0, 1])]
    # 1 + 2 m2 on 2 cm voxels: 7500 voxels, each empty with probability exp(-4) at 4 samples per voxel face
    for chunk in (1000, mm.SAMPLE_CHUNK):  # drawn in chunks or at once: the same density
        points = mm.sampled_voxels(tracks, 0.02, chunk=chunk)
        assert 7500 * (1 - np.exp(-4)) - 60 < len(points) <= 7500
        on_plane = np.minimum(np.abs(points[:, 2] - 0.01), np.abs(points[:, 0] - 5.01))
        assert on_plane.max() < 1e-9
    assert mm.sampled_voxels([], 0.02).shape == (0, 3)
    # a plane kilometres away (a degenerate scene) is beyond the grid: left out, the rest kept
    far = rectangle(2, [30_000, 0, 0], [0, 1, 0], [0, 0, 1])
    assert len(mm.sampled_voxels(tracks + [far], 0.02)) == pytest.approx(len(points), rel=0.02)
    with pytest.raises(ValueError, match="beyond"):
        mm.voxel_sums(far.vertices, 0.02)


def test_a_view_sees_what_lies_in_its_frustum_up_to_the_margin_behind_the_depth():
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    depth = np.full((100, 100), 2.0)
    depth[:, :20] = 0  # invalid pixels on the left
    pose = g.make_pose(np.eye(3), [1.0, 0.0, 0.0])  # camera at x = 1 looking along +z
    cam_points = np.array([[0, 0, 1], [0, 0, 2.25], [0, 0, 2.35], [0, 0, -1], [3, 0, 1], [-0.4, 0, 1]], float)
    seen = mm.seen_in_view(g.transform_points(pose, cam_points).T, depth, K, pose, margin_m=0.3)
    # in front of the depth, 0.25 behind it, 0.35 behind it, behind the camera, outside the image, on a hole
    assert seen.tolist() == [True, True, False, False, False, False]
    world = mm.depth_points_world(depth, K, pose)
    assert len(world) == 80 * 100 and np.allclose(world[:, 2], 2.0) and world[:, 0].min() > 1 - 0.6
    # at any pose, the points of geometry.depth_to_points moved into the world
    turned = g.make_pose(g.so3_exp(np.array([0.3, -0.5, 0.2])), [0.5, -1.0, 2.0])
    depth[40:, 50:] = 3.5
    np.testing.assert_allclose(mm.depth_points_world(depth, K, turned),
                               g.transform_points(turned, g.depth_to_points(depth, K)[depth > 0]), atol=1e-12)


def test_point_blocks_pass_over_only_what_the_frustum_cannot_see():
    K = np.array([[100.0, 0, 40], [0, 100, 30], [0, 0, 1]])
    pose = g.make_pose(g.so3_exp(np.array([0.2, 0.4, -0.1])), [1.0, 2.0, -1.0])
    points = np.random.default_rng(3).uniform(-4, 4, (40000, 3)) + pose[:3, 3]
    depth = np.full((60, 80), 3.0)
    seen = mm.seen_in_view(points.T, depth, K, pose, margin_m=0.3)
    blocks = mm.PointBlocks.of(points, 0.5)
    keep = blocks.in_frustum(K, pose, 80, 60, far_m=3.3)
    assert seen.sum() > 100 and not np.any(seen & ~keep)  # conservative: nothing a view sees is passed over
    assert keep.mean() < 0.2  # and most of what it cannot see is
    np.testing.assert_allclose(blocks.centres[blocks.of_point], np.floor(points / 0.5) * 0.5 + 0.25)


# --------------------------------------------------------------------------------------------------
# The oracle of a synthetic sequence, and planes moved off the truth
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def seq():
    return render_sequence(0, 0, N, "video", SIZE)  # 97.5% of its pixels on planes


def frames_of(seq, planar_only=False) -> Frames:
    depth = [f.depth * (f.plane_ids > 0) if planar_only else f.depth for f in seq.frames]
    return Frames(images=[f.image for f in seq.frames], names=tuple(f"{i:06d}.png" for i in range(N)), K=seq.K,
                  width=seq.width, height=seq.height,
                  gt_world_from_cam=np.stack([f.world_from_cam for f in seq.frames]), gt_depth=depth)


@pytest.fixture(scope="module")
def oracle(seq):
    frames = frames_of(seq)
    planes = {p["id"]: (np.array(p["normal"]), p["offset"]) for p in seq.room.plane_table()}
    predictor = OraclePredictor([f.plane_ids for f in seq.frames], planes, frames.gt_world_from_cam, seq.K)
    scene = reconstruct(frames, predictor, ReconstructOptions(verify=VerifyOptions(poses="network")))
    aligned = sd.align_scene(scene, sd.scene_depth(scene, frames).alignment)
    return aligned, mm.mesh_metrics(aligned.tracks, frames)


def test_oracle_scores_about_one(seq, oracle):
    _, result = oracle
    s = result.used
    assert result.all is None  # every view used
    assert s.precision > 0.99 and s.accuracy_m < 0.01 and s.points_pred_visible > 0.99 * s.points_pred
    assert s.fscore > 0.95 and s.recall > 0.93 and s.completeness_m < 0.03
    # recall is short of 1 by the non-planar surfaces: against the planar pixels alone it is about 1
    planar_share = np.mean([((f.plane_ids > 0) & (f.depth > 0)).sum() / (f.depth > 0).sum() for f in seq.frames])
    assert 1 - s.recall < 1 - planar_share + 0.02
    aligned, _ = oracle
    planar = mm.mesh_metrics(aligned.tracks, frames_of(seq, planar_only=True)).used
    assert planar.recall > 0.99 and planar.fscore > 0.99 and planar.points_gt < s.points_gt


def test_planes_shifted_by_10_cm_fall(seq, oracle):
    aligned, exact = oracle
    frames = frames_of(seq)
    moved = mm.mesh_metrics([shifted(t, 0.10) for t in aligned.tracks], frames).used
    # every predicted point 10 cm off its plane: only those near another surface stay within 5 cm
    assert 0.07 < moved.accuracy_m <= 0.10 + 0.01 and moved.precision < 0.25
    assert moved.recall < 0.35 and moved.fscore < 0.3 < exact.used.fscore
    # one plane, the one with the most samples, moved: precision falls by about its share of the points
    samples, owner = mm.sample_tracks(aligned.tracks, 1000)
    big = int(np.bincount(owner).argmax())
    share = float((owner == big).mean())
    tracks = [shifted(t, 0.10) if i == big else t for i, t in enumerate(aligned.tracks)]
    one = mm.mesh_metrics(tracks, frames).used
    assert share > 0.1
    assert exact.used.precision - one.precision > 0.8 * share
    assert one.fscore < exact.used.fscore - 0.4 * share
    assert one.accuracy_m > exact.used.accuracy_m + 0.06 * share  # its points about 10 cm off


def test_evaluate_scene_reports_mesh_3d_over_used_and_all_views(seq, tmp_path, capsys):
    folder = tmp_path / "room"
    folder.mkdir()
    write_sequence(seq, folder)
    out = tmp_path / "scene.json"
    assert main(["evaluate", "--data", str(folder), "--scene", "--oracle", "--stride", "2", "--json", str(out),
                 "-q"]) == 0
    text = capsys.readouterr().out
    assert "3D metrics" in text and "F-score" in text and "all views" in text
    m = json.loads(out.read_text())["mesh_3d"]
    assert (m["threshold_m"], m["voxel_m"], m["max_dist_m"], m["cull_margin_m"]) == (0.05, 0.02, 1.0, 0.3)
    used, every = m["used_views"], m["all_views"]
    assert used["fscore"] > 0.95 and every["fscore"] > 0.9 and used["precision"] > 0.99
    # the novel views add ground truth (and with it what the used frames never saw)
    assert every["points_gt"] > used["points_gt"] and every["recall"] <= used["recall"] + 0.01
    assert json.loads(out.read_text())["timing"]["mesh_3d_s"] > 0
