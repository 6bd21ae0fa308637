"""Track planes and extents: mask outlines, back-projection onto planes, triangulation, robust merging."""

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from seqplanes import geometry
from seqplanes.errors import InputError
from seqplanes.fusion.confirm import confirmed_cover, drop_unconfirmed
from seqplanes.fusion.extents import (
    DepthClip,
    ExtentOptions,
    drawable,
    outline_on_plane,
    plane_basis,
    track_extents,
    triangulate_extent,
)
from seqplanes.fusion.merge import join_coplanar, merge_track_planes, reassociate_tracks, robust_plane
from seqplanes.fusion.summary import mask_outlines, plane_colors
from seqplanes.fusion.tracks import pair_partners
from seqplanes.types import FrameSummary, PairPrediction, PlaneTrack, TrackPlane

W, H = 64, 48
K = np.array([[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]])


def summary(seg, normals, offsets, colors=None, K_=K):
    P = len(offsets)
    areas = np.bincount(seg[seg >= 0].ravel(), minlength=P)[:P].astype(float)
    return FrameSummary(
        K=K_, width=seg.shape[1], height=seg.shape[0], normals=np.asarray(normals, float).reshape(P, 3),
        offsets=np.asarray(offsets, float), weights=areas, outlines=mask_outlines(seg, P),
        colors=np.full((P, 3), 100.0) if colors is None else np.asarray(colors, float),
    )


def test_rectangle_mask_outline_is_the_exact_pixel_box():
    seg = np.full((H, W), -1)
    seg[5:20, 10:40] = 0
    seg[30:44, 2:60] = 1
    seg[34:38, 20:30] = -1  # a hole
    seg[0:1, 0:1] = 2  # a 1-pixel speck: dropped (min_area_px = 4)
    out = mask_outlines(seg, 3)
    assert out[0].equals(shapely.box(10, 5, 40, 20))
    assert isinstance(out[1], Polygon) and len(out[1].interiors) == 1
    assert out[1].area == pytest.approx(14 * 58 - 4 * 10)
    assert out[2].is_empty


def test_slanted_edge_outline_stays_within_a_pixel_of_the_mask():
    yy, xx = np.mgrid[0:H, 0:W]
    seg = np.where(yy + 0.37 * xx < 40, 0, -1)
    raw = mask_outlines(seg, 1, simplify_px=0.0)[0]
    poly = mask_outlines(seg, 1, simplify_px=1.0)[0]
    assert raw.area == (seg == 0).sum()
    assert len(poly.exterior.coords) < len(raw.exterior.coords) / 3  # most of the staircase is gone
    # the ideal edge y + 0.37 x = 40 (pixel centres at +0.5) clipped to the image
    x_end = (40 - 0.5 - 0.185) / 0.37
    ideal = Polygon([(0, 0), (x_end, 0), (0, 40 - 0.5 - 0.185)]).intersection(shapely.box(0, 0, W, H))
    assert poly.hausdorff_distance(raw) <= 1.0 + 1e-9  # Douglas-Peucker's guarantee
    assert poly.hausdorff_distance(ideal) < 2.0  # plus the staircase's own pixel


def test_thin_sliver_keeps_its_pixel_outline():
    # a 1-pixel-wide slanted band: Douglas-Peucker at 1 px halves its area (runs become triangles)
    yy, xx = np.mgrid[0:H, 0:W]
    seg = np.where(np.abs(yy - 0.3 * xx - 5) < 0.5, 0, -1)
    raw = mask_outlines(seg, 1, simplify_px=0.0, min_area_px=0)[0]
    assert raw.simplify(1.0, preserve_topology=True).area < 0.6 * raw.area
    assert mask_outlines(seg, 1, simplify_px=1.0, min_area_px=0)[0].equals(raw)


def test_plane_colors_nearest_sampling_of_a_larger_image():
    seg = np.full((H, W), -1)
    seg[:, : W // 2] = 0
    seg[:, W // 2:] = 1
    image = np.zeros((2 * H, 2 * W, 3), np.uint8)
    image[:, :W] = (200, 10, 30)
    image[:, W:] = (5, 6, 7)
    np.testing.assert_allclose(plane_colors(image, seg, 3), [[200, 10, 30], [5, 6, 7], [128, 128, 128]])


def test_extent_of_a_rectangle_on_a_fronto_parallel_plane_has_the_known_area():
    # the plane z = 2 in front of camera 0; a 30 x 15 pixel mask covers (30 * 2 / fx) x (15 * 2 / fy) metres
    seg = np.full((H, W), -1)
    seg[5:20, 10:40] = 0
    s = summary(seg, [[0, 0, 1]], [2.0])
    T = geometry.make_pose(geometry.so3_exp(np.array([0.1, -0.2, 0.3])), [0.5, -1.0, 2.0])  # world_from_cam
    n_w, d_w = geometry.transform_plane_oriented(T, np.array([0, 0, 1.0]), 2.0)
    (track,) = track_extents([TrackPlane(((0, 0),), n_w, d_w)], [s], T[None])
    assert track.area_m2 == pytest.approx((30 * 2 / 50) * (15 * 2 / 50), rel=1e-9)
    # every vertex lies on the world plane and inside the camera's view of the rectangle
    assert np.abs(track.vertices @ n_w - d_w).max() < 1e-9
    uv, z = geometry.project_points(K, geometry.transform_points(geometry.invert(T), track.vertices))
    np.testing.assert_allclose(z, 2.0, atol=1e-9)
    assert uv[:, 0].min() == pytest.approx(10) and uv[:, 0].max() == pytest.approx(40)
    assert uv[:, 1].min() == pytest.approx(5) and uv[:, 1].max() == pytest.approx(20)
    # triangles tile the polygon and face the camera (their normal is -n_w)
    v, f = track.vertices, track.faces
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert 0.5 * np.linalg.norm(cross, axis=1).sum() == pytest.approx(track.area_m2, rel=1e-9)
    assert (cross @ n_w < 0).all()


def test_extent_of_a_floor_rectangle_seen_in_perspective():
    # a camera 1.5 m above a floor, tilted down 30 degrees; a 1 m x 0.8 m floor rectangle is rasterised into its
    # view (pixel centres inside the projected quad), and its extent must come back within the pixel quantisation
    Wb, Hb = 320, 240
    Kb = geometry.intrinsics_from_fov(70, Wb, Hb)
    tilt = np.radians(30)
    R = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])  # cam_from_world
    world_from_cam = geometry.invert(geometry.make_pose(R, -R @ np.array([0.0, -1.5, 0.0])))
    # world: y down, floor y = 0 ... plane n = (0, 1, 0), n . X = 0 with the camera at y = -1.5
    corners = np.array([[-0.5, 0, 2.0], [0.5, 0, 2.0], [0.5, 0, 2.8], [-0.5, 0, 2.8]])
    uv, _ = geometry.project_points(Kb, geometry.transform_points(geometry.invert(world_from_cam), corners))
    quad = Polygon(uv)
    yy, xx = np.mgrid[0:Hb, 0:Wb]
    inside = shapely.contains_xy(quad, xx.ravel() + 0.5, yy.ravel() + 0.5).reshape(Hb, Wb)
    seg = np.where(inside, 0, -1)
    n_w, d_w = np.array([0.0, 1.0, 0.0]), 0.0
    n_c, d_c = geometry.transform_plane_oriented(geometry.invert(world_from_cam), n_w, d_w)
    s = summary(seg, [n_c], [d_c], K_=Kb)
    (track,) = track_extents([TrackPlane(((0, 0),), n_w, d_w)], [s], world_from_cam[None])
    assert track.area_m2 == pytest.approx(0.8, rel=0.03)
    assert np.abs(track.vertices[:, 1]).max() < 1e-9
    assert track.vertices[:, 0].min() == pytest.approx(-0.5, abs=0.02)
    assert track.vertices[:, 2].max() == pytest.approx(2.8, abs=0.04)


def test_union_of_two_views_and_holes_filled_by_the_other_view():
    # two cameras side by side (x = 0 and x = 0.4) look at the plane z = 2; each sees a square with a hole
    seg = np.full((H, W), -1)
    seg[10:40, 10:40] = 0
    seg[20:30, 20:30] = -1
    s = summary(seg, [[0, 0, 1]], [2.0])
    poses = np.stack([np.eye(4), geometry.make_pose(np.eye(3), [0.4, 0, 0])])
    (track,) = track_extents([TrackPlane(((0, 0), (1, 0)), np.array([0, 0, 1.0]), 2.0)], [s, s], poses)
    px = 2.0 / 50  # metres per pixel on the plane
    one, shift = 30 * px, 0.4
    # each hole (10 px = 0.4 m wide, 0.4 m apart) lies on the other view's solid part: the union has no hole
    assert track.area_m2 == pytest.approx((one + shift) * one, rel=1e-9)
    (single,) = track_extents([TrackPlane(((0, 0),), np.array([0, 0, 1.0]), 2.0)], [s], poses[:1])
    assert single.area_m2 == pytest.approx(one * one - (10 * px) ** 2, rel=1e-9)


def test_outline_reaching_the_horizon_is_clipped_at_max_depth():
    # a floor 1.5 m below a level camera: the lower half of the image up to the horizon row
    seg = np.full((H, W), -1)
    seg[24:, :] = 0
    n_c, d_c = np.array([0, 1.0, 0]), 1.5
    s = summary(seg, [n_c], [d_c])
    (t5,) = track_extents([TrackPlane(((0, 0),), n_c, d_c)], [s], np.eye(4)[None], clip=DepthClip(max_m=5.0))
    (t10,) = track_extents([TrackPlane(((0, 0),), n_c, d_c)], [s], np.eye(4)[None], clip=DepthClip(max_m=10.0))
    assert np.isfinite(t5.area_m2) and t5.area_m2 < t10.area_m2
    assert t5.vertices[:, 2].max() == pytest.approx(5.0, rel=1e-6)
    # a camera behind the plane sees nothing of it
    assert outline_on_plane(s.outlines[0], K, np.eye(4), -n_c, -d_c, basis=plane_basis(-n_c, -d_c)).is_empty


def test_a_grazing_outline_is_clipped_at_a_multiple_of_the_cameras_distance_to_the_plane():
    """``DepthClip.max_ratio`` (``ExtentOptions.max_depth_ratio``): a desk top 0.5 m below a level camera reaches its
    horizon in the image; at ratio 4 its extent ends 2 m deep, while a wall 2 m in front, whose every ray meets it
    steeply, keeps all of its extent."""
    seg = np.full((H, W), -1)
    seg[24:, :] = 0
    n_c, d_c = np.array([0, 1.0, 0]), 0.5
    s = summary(seg, [n_c], [d_c])
    clip = DepthClip(max_ratio=4.0)
    assert ExtentOptions().clip == clip  # the default of the options, where the multi-view stage ran
    (clipped,) = track_extents([TrackPlane(((0, 0),), n_c, d_c)], [s], np.eye(4)[None], clip=clip)
    (whole,) = track_extents([TrackPlane(((0, 0),), n_c, d_c)], [s], np.eye(4)[None])
    assert clipped.vertices[:, 2].max() == pytest.approx(4.0 * d_c, rel=1e-6)
    assert whole.vertices[:, 2].max() == pytest.approx(10.0, rel=1e-6) and clipped.area_m2 < whole.area_m2 / 3
    wall = summary(np.zeros((H, W), np.int64), [[0, 0, 1.0]], [2.0])
    (w4,) = track_extents([TrackPlane(((0, 0),), np.array([0, 0, 1.0]), 2.0)], [wall], np.eye(4)[None],
                          clip=DepthClip(max_ratio=4.0))
    (w0,) = track_extents([TrackPlane(((0, 0),), np.array([0, 0, 1.0]), 2.0)], [wall], np.eye(4)[None])
    assert w4.area_m2 == pytest.approx(w0.area_m2, rel=1e-9)
    with pytest.raises(InputError, match="max_depth_ratio"):
        ExtentOptions(max_depth_ratio=-1.0)


def test_tracks_without_an_extent_or_cut_whole_are_left_out_and_renumbered():
    # frame 0 looks at the plane z = 2; a track on it has an extent, one whose plane lies behind the camera
    # (z = -2) has none, and one that the carving cut whole is left out whatever its extent
    seg = np.full((H, W), -1)
    seg[10:40, 10:40] = 0
    seg[10:20, 45:60] = 1
    s = summary(seg, [[0, 0, 1], [0, 0, 1]], [2.0, 2.0])
    z = np.array([0, 0, 1.0])
    tracks = track_extents([TrackPlane(((0, 1),), z, 2.0), TrackPlane(((0, 0),), -z, 2.0),
                            TrackPlane(((0, 0),), z, 2.0)], [s], np.eye(4)[None])
    assert [len(t.faces) > 0 for t in tracks] == [True, False, True]
    kept, no_extent = drawable(tracks, emptied={((0, 1),)})
    assert no_extent == 1
    assert [t.track_id for t in kept] == [0]
    assert kept[0].observations == ((0, 0),) and kept[0].offset == 2.0 and kept[0].area_m2 > 0
    kept, no_extent = drawable(tracks)
    assert no_extent == 1 and [t.observations for t in kept] == [((0, 1),), ((0, 0),)]
    assert [t.track_id for t in kept] == [0, 1]


def test_triangulate_extent_square_with_hole():
    basis = plane_basis(np.array([0, 0, 1.0]), 1.0)
    poly = Polygon([(0, 0), (4, 0), (4, 3), (0, 3)], holes=[[(1, 1), (2, 1), (2, 2), (1, 2)]])
    v, f = triangulate_extent(poly, basis)
    assert len(v) == 8  # earcut's duplicated ring-closing vertices are merged
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert 0.5 * np.linalg.norm(cross, axis=1).sum() == pytest.approx(11.0)
    np.testing.assert_allclose(v[:, 2], 1.0)
    assert triangulate_extent(Polygon(), basis)[1].shape == (0, 3)


def test_robust_plane_rejects_outliers_and_weights_by_area():
    rng = np.random.default_rng(0)
    n = np.array([0.0, 0.6, 0.8])
    normals = np.stack([n] * 5 + [np.array([1.0, 0, 0])])
    normals[:5] += rng.normal(0, 0.01, (5, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.array([2.0, 2.01, 1.99, 2.0, 2.02, 2.0])
    w = np.array([1, 1, 1, 1, 1, 100.0])  # the outlier is large, but alone
    nm, d, inl = robust_plane(normals, offsets, w)
    np.testing.assert_array_equal(inl, [True] * 5 + [False])
    assert np.degrees(np.arccos(nm @ n)) < 1.0 and d == pytest.approx(2.004, abs=1e-6)
    # among inliers the mean is area-weighted
    _, d2, _ = robust_plane(normals[:2], offsets[:2], np.array([3.0, 1.0]))
    assert d2 == pytest.approx((3 * 2.0 + 2.01) / 4)
    with pytest.raises(ValueError):
        robust_plane(np.zeros((0, 3)), np.zeros(0), np.zeros(0))


def test_wrong_observation_is_split_off_into_its_own_track():
    seg = np.full((H, W), -1)
    seg[:, :32] = 0
    seg[:, 32:] = 1
    s = summary(seg, [[0, 0, 1], [1, 0, 0]], [2.0, 1.0])
    poses = np.tile(np.eye(4), (3, 1, 1))
    track = ((0, 0), (1, 0), (2, 1))  # frame 2's plane 1 is another plane
    merged = merge_track_planes([track], [s, s, s], poses)
    assert [m.observations for m in merged] == [((0, 0), (1, 0)), ((2, 1),)]
    kept = merge_track_planes([track], [s, s, s], poses, split_outliers=False)
    assert len(kept) == 1 and kept[0].observations == track and kept[0].normal @ [0, 0, 1] > 0.999


def test_reassociation_joins_a_plane_seen_again_but_not_coplanar_neighbours():
    # frames 0-1 and 3-4 see the wall z = 2 (track broken at frame 2); frames 3-4 also see a coplanar panel
    # far to the side (x > 3 m), which must stay separate: its extent does not overlap.
    wall = np.full((H, W), -1)
    wall[10:40, 10:50] = 0
    both = wall.copy()
    both[10:40, 55:64] = 1
    n = np.array([0, 0, 1.0])
    s_wall = summary(wall, [n], [2.0])
    s_both = summary(both, [n, n], [2.0, 2.0])
    poses = np.stack([geometry.make_pose(np.eye(3), [0.1 * i, 0, 0]) for i in range(5)])
    summaries = [s_wall, s_wall, s_wall, s_both, s_both]
    # the panel starts at x = (55 - 32) * 2 / 50 + 0.3 = 1.22 m; frames 0-1 see the wall up to x = 0.82 m, so the
    # panel, though coplanar and seen in other frames than the first wall track, does not overlap it
    merged = [TrackPlane(((0, 0), (1, 0)), n, 2.0), TrackPlane(((3, 0), (4, 0)), n, 2.0),
              TrackPlane(((3, 1), (4, 1)), n, 2.0), TrackPlane(((2, 0),), np.array([1.0, 0, 0]), 2.0)]
    out, stats = reassociate_tracks(merged, summaries, poses)
    obs = sorted(m.observations for m in out)
    assert ((0, 0), (1, 0), (3, 0), (4, 0)) in obs and ((3, 1), (4, 1)) in obs and ((2, 0),) in obs
    assert stats["joined"] == 1


def test_reassociation_keeps_split_outliers_off_when_asked():
    """Regression (issue 11): reassociate_tracks re-merged joined tracks with outlier splitting hard-wired on, so
    ``MergeOptions(split_outliers=False)`` was ignored as soon as re-association ran."""
    wall = np.full((H, W), -1)
    wall[10:40, 10:50] = 0
    n = np.array([0, 0, 1.0])
    s_wall = summary(wall, [n], [2.0])
    s_off = summary(wall, [n], [2.25])  # within the re-association limit of the first track, an outlier of the merge
    poses = np.stack([geometry.make_pose(np.eye(3), [0.1 * i, 0, 0]) for i in range(4)])
    summaries = [s_wall, s_wall, s_off, s_off]
    merged = [TrackPlane(((0, 0), (1, 0)), n, 2.0), TrackPlane(((2, 0), (3, 0)), n, 2.14)]
    kw = dict(max_offset=0.15, merge_max_offset=0.1)
    split, _ = reassociate_tracks(merged, summaries, poses, **kw)
    kept, stats = reassociate_tracks(merged, summaries, poses, split_outliers=False, **kw)
    assert stats["joined"] == 1
    assert len(split) == 2  # joined, then the merge split frames 2-3 off again
    assert len(kept) == 1 and len(kept[0].observations) == 4  # joined and kept together


def test_a_plane_one_frame_has_is_dropped_where_a_partner_sees_confirmed_surfaces():
    """The wall z = 2 m, seen by frames 0 and 1 (1 m to the right of 0) and confirmed by both. Frame 0 also has
    planes of its own: A, a panel at z = 1 m where frame 1 sees the wall beyond it (dropped); D, a second copy of
    the wall 5 cm off that no match joined (dropped); B, a panel outside frame 1's view (kept); C, a plane at
    z = 3 m that frame 1's wall, much nearer, hides from it (kept). A single-frame plane of a frame without
    partners is kept."""
    n = np.array([0, 0, 1.0])
    seg0 = np.zeros((H, W), int)  # the wall, under everything else
    seg0[10:30, 52:62] = 1  # A at z = 1: x in [0.4, 0.6] m, inside frame 1's view
    seg0[10:30, 2:12] = 2  # B at z = 1: x in [-0.6, -0.4] m, left of frame 1's view
    seg0[32:44, 36:48] = 3  # C at z = 3
    seg0[0:8, 40:60] = 4  # D at z = 2.05
    s0 = summary(seg0, [n] * 5, [2.0, 1.0, 1.0, 3.0, 2.05])
    s1 = summary(np.zeros((H, W), int), [n], [2.0])
    summaries = [s0, s1, s1]
    poses = np.stack([np.eye(4), geometry.make_pose(np.eye(3), [1.0, 0, 0]),
                      geometry.make_pose(np.eye(3), [5.0, 0, 0])])
    pair = PairPrediction(a=0, b=1, cam_a_from_cam_b=poses[1], matches=np.zeros((0, 2), int), match_scores=np.zeros(0))
    partners = pair_partners([pair])
    assert partners == {0: {1}, 1: {0}}
    wall = TrackPlane(((0, 0), (1, 0)), n, 2.0)
    A, B, C, D = (TrackPlane(((0, k),), n, d) for k, d in ((1, 1.0), (2, 1.0), (3, 3.0), (4, 2.05)))
    alone = TrackPlane(((2, 0),), n, 2.0)
    merged = [wall, A, B, C, D, alone]
    cover = [confirmed_cover(0, k, summaries, poses, 1, [0]) for k in (1, 2, 3, 4)]
    assert cover == [1.0, 0.0, 0.0, 1.0]  # B: nothing of it lands in frame 1's view
    kept, dropped = drop_unconfirmed(merged, summaries, poses, partners)
    assert dropped == 2 and kept == [wall, B, C, alone]
    # the partner's wall unconfirmed (a plane of frame 1 alone): nothing confirmed there, A and D are kept
    lonely = [TrackPlane(((0, 0),), n, 2.0), A, D, TrackPlane(((1, 0),), n, 2.0)]
    assert drop_unconfirmed(lonely, summaries, poses, partners)[1] == 0
    # a larger depth ratio lets the wall 2 m away count for C at 3 m too
    assert drop_unconfirmed(merged, summaries, poses, partners, depth_ratio=1.6)[1] == 3


def _plane_track(normal, offset, box, observations, color=(100, 100, 100)):
    """A finished track: the rectangle ``box = (x0, y0, x1, y1)`` (metres, the plane's own 2D basis) on a plane."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    basis = plane_basis(normal, offset)
    geom = shapely.box(*box)
    vertices, faces = triangulate_extent(geom, basis)
    return PlaneTrack(track_id=0, normal=normal, offset=float(offset), observations=tuple(observations),
                      vertices=vertices, faces=faces, color=np.array(color, np.uint8), area_m2=float(geom.area))


def _tilted(deg):
    return [0.0, np.sin(np.radians(deg)), np.cos(np.radians(deg))]


def _frames(n=4):
    # frame f has two planes: plane 0 of 300 pixels, plane 1 of 100 (the weights the joined track chooses by)
    seg = np.full((H, W), -1)
    seg[0:10, 0:30] = 0
    seg[20:30, 0:10] = 1
    return [summary(seg, [[0, 0, 1], [0, 0, 1]], [1.0, 1.0]) for _ in range(n)]


def test_one_floor_split_in_two_tracks_side_by_side_is_joined():
    # the floor z = 1 as two tracks 3 deg apart, touching along x = 0, both seen in frame 1 (its planes 0 and 1)
    a = _plane_track([0, 0, 1], 1.0, (-2, -1, 0, 1), [(0, 1), (1, 0)], color=(100, 0, 0))
    b = _plane_track(_tilted(3), 1.0, (0, -1, 2, 1), [(1, 1), (2, 0)], color=(0, 0, 200))
    table = _plane_track([0, 0, 1], 1.4, (-2, -1, 0, 1), [(3, 0)])  # parallel, 40 cm away: another surface
    far = _plane_track([0, 0, 1], 1.0, (5, -1, 6, 1), [(3, 1)])  # the same plane, 5 m away: not touching
    out, joined = join_coplanar([a, b, table, far], _frames(), max_angle_deg=8, max_offset=0.08, max_gap=0.1)
    assert joined == 1 and len(out) == 3 and [t.track_id for t in out] == [0, 1, 2]
    floor = out[0]
    assert floor.observations == ((0, 1), (1, 0), (2, 0))  # frame 1 keeps its larger plane (300 px against 100)
    assert floor.area_m2 == pytest.approx(8.0, rel=0.01)  # the two 2 x 2 m halves
    tilt = np.degrees(np.arccos(floor.normal @ np.array([0, 0, 1.0])))
    assert 1.0 < tilt < 2.0  # between the two, equal areas
    assert np.allclose(floor.vertices @ floor.normal, floor.offset)  # on its plane
    assert floor.color.tolist() == [50, 0, 100]
    assert out[1].offset == 1.4 and out[2].observations == ((3, 1),)


def _strip(y0, y1, z0, tilt_deg, observations):
    """A finished track: the rectangle x in [-1, 1], y in [y0, y1] on the plane through (., y0, z0) rising by
    ``tilt_deg`` along y."""
    t = np.radians(tilt_deg)
    z1 = z0 + (y1 - y0) * np.tan(t)
    vertices = np.array([[-1, y0, z0], [1, y0, z0], [1, y1, z1], [-1, y1, z1]], float)
    normal = np.array([0.0, -np.sin(t), np.cos(t)])
    return PlaneTrack(track_id=0, normal=normal, offset=float(vertices[0] @ normal), observations=tuple(observations),
                      vertices=vertices, faces=np.array([[0, 2, 1], [0, 3, 2]]), color=np.array([9, 9, 9], np.uint8),
                      area_m2=float(2 * (y1 - y0) / np.cos(t)))


def test_joining_stops_where_a_chain_drifts_from_the_group_plane():
    # a bent surface of four strips hinged edge to edge, each 6 deg steeper than the last (the last twice as
    # long): neighbours agree within 8 deg, but the group's plane is ~11 deg from the first strip, which leaves,
    # and the other three stay within 8 deg of theirs
    strips, z = [], 0.0
    for i, length in enumerate((1.0, 1.0, 1.0, 2.0)):
        strips.append(_strip(float(i), i + length, z, 6.0 * i, [(i, 0)]))
        z += length * np.tan(np.radians(6.0 * i))
    out, joined = join_coplanar(strips, _frames(), max_angle_deg=8, max_offset=0.5, max_gap=0.05)
    assert joined == 2 and len(out) == 2
    assert out[0].observations == ((0, 0),) and out[0].normal.tolist() == strips[0].normal.tolist()
    assert out[1].observations == ((1, 0), (2, 0), (3, 0))
    tilt = np.degrees(np.arccos(out[1].normal @ np.array([0, 0, 1.0])))
    assert 12 < tilt < 16  # areas 2, 2, 4 m^2 at 6, 12, 18 deg
    out, joined = join_coplanar(strips, _frames(), max_angle_deg=5, max_offset=0.5, max_gap=0.05)
    assert joined == 0 and len(out) == 4  # no two within 5 deg
    assert join_coplanar(strips, _frames(), max_angle_deg=0)[1] == 0  # 0 deg: off


def test_union_of_a_real_meshs_degenerate_triangles_does_not_fail():
    """A joined track's mesh on a real HoloLens run (stride 1, v2's planes) projected onto its neighbour's plane:
    2643 triangles, 2339 of them slivers of ~0 area, on which GEOS's plain union raises a TopologyException. The
    union is the mesh's area: its triangles do not overlap."""
    from pathlib import Path

    from seqplanes.fusion.extents import union_polygons

    triangles = np.load(Path(__file__).parent / "data" / "degenerate_triangles.npz")["triangles"]
    area = shapely.area(shapely.polygons(triangles)).sum()
    union = union_polygons(shapely.polygons(triangles))
    assert union.is_valid and union.area == pytest.approx(area, rel=1e-9) and area > 1.0


def test_union_of_polygons_retries_where_the_overlay_fails(monkeypatch):
    """Where GEOS fails, the retry leaves the zero-area triangles out and still gives the union; where the plain
    union works its result is returned as it is (two unit squares, each as two triangles, side by side, and a sliver
    along their shared edge)."""
    from seqplanes.fusion import extents

    squares = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]],
                        [[1, 0], [2, 0], [2, 1]], [[1, 0], [2, 1], [1, 1]],
                        [[1, 0], [1, 0.5], [1, 1]]], float)
    plain = extents.union_polygons(shapely.polygons(squares))
    assert plain.area == pytest.approx(2.0) and plain.equals(shapely.box(0, 0, 2, 1))
    real_union = shapely.union_all
    calls = []

    def failing_once(geoms, **kwargs):
        calls.append(len(geoms))
        if len(calls) == 1:
            raise shapely.errors.GEOSException("TopologyException: found non-noded intersection")
        return real_union(geoms, **kwargs)

    monkeypatch.setattr(extents.shapely, "union_all", failing_once)
    retried = extents.union_polygons(shapely.polygons(squares))
    assert calls == [5, 4]  # the sliver is left out of the retry
    assert retried.area == pytest.approx(2.0) and retried.equals(shapely.box(0, 0, 2, 1))
