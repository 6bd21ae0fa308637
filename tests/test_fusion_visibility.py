"""The visibility rules of fusion/visibility.py on exact geometry: a plane that the frames around it see through is
dropped and the surface they see is kept; a plane only one frame has is dropped where the multi-view stage compared
that frame with its neighbours, and kept where nothing judged it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from seqplanes import geometry as g
from seqplanes.fusion.summary import mask_outlines
from seqplanes.fusion.visibility import VisibilityOptions, drop_see_through, drop_single_frame
from seqplanes.types import FrameSummary, TrackPlane

W, H = 64, 48
K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
POSES = np.stack([g.make_pose(np.eye(3), np.array([0.1 * i, 0.0, 0.0])) for i in range(5)])
WALL = (np.array([0.0, 0.0, 1.0]), 3.0)  # z = 3 in the world: n . X = d, d > 0 from every camera


def _frame(planes, zncc=None):
    """A frame summary whose planes ``[(camera normal, offset, [u0, u1) columns)]`` cover those image columns."""
    labels = np.full((H, W), -1)
    for k, (_, _, (u0, u1)) in enumerate(planes):
        labels[:, u0:u1] = k
    P = len(planes)
    areas = np.bincount(labels[labels >= 0].ravel(), minlength=P)
    return FrameSummary(K=K, width=W, height=H, normals=np.array([p[0] for p in planes], float),
                        offsets=np.array([p[1] for p in planes], float), weights=areas.astype(float),
                        outlines=mask_outlines(labels, P), colors=np.zeros((P, 3)), areas=areas,
                        plane_zncc=None if zncc is None else np.asarray(zncc, float))


def _in_camera(world_plane, world_from_cam):
    n, d = world_plane
    R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]
    return R.T @ n, d - n @ t  # n_c . X_c = d_c


def test_a_plane_the_neighbours_see_through_is_dropped_and_the_wall_behind_it_kept():
    ghost = (np.array([0.0, 0.0, 1.0]), 1.5)  # a plane at z = 1.5 that only frame 2 has, in front of the wall
    summaries = []
    for i, T in enumerate(POSES):
        wall = _in_camera(WALL, T)
        planes = [(*wall, (0, W))] if i != 2 else [(*wall, (0, W // 2)), (*_in_camera(ghost, T), (W // 2, W))]
        summaries.append(_frame(planes, zncc=[0.5] * len(planes)))  # the multi-view stage scored every frame
    wall_track = TrackPlane(tuple((i, 0) for i in range(5)), WALL[0], WALL[1])
    ghost_track = TrackPlane(((2, 1),), ghost[0], ghost[1])
    kept, dropped = drop_see_through([wall_track, ghost_track], summaries, POSES, VisibilityOptions())
    assert dropped == 1 and kept == [wall_track]
    # a frame the multi-view stage found no source views for is not judged: its pose is too uncertain to condemn it
    unscored = list(summaries)
    unscored[2] = dataclasses.replace(summaries[2], plane_zncc=np.full(2, np.nan))
    assert drop_see_through([wall_track, ghost_track], unscored, POSES, VisibilityOptions())[1] == 0
    off = VisibilityOptions(scored_only=False)
    assert drop_see_through([wall_track, ghost_track], unscored, POSES, off) == ([wall_track], 1)
    # the same plane where it really is (on the wall) is seen, not seen through
    on_wall = TrackPlane(((2, 1),), WALL[0], WALL[1])
    summaries[2] = _frame([(*_in_camera(WALL, POSES[2]), (0, W // 2)), (*_in_camera(WALL, POSES[2]), (W // 2, W))],
                          zncc=[0.5, 0.5])
    kept, dropped = drop_see_through([wall_track, on_wall], summaries, POSES, VisibilityOptions())
    assert dropped == 0 and len(kept) == 2


def test_a_wall_most_frames_agree_on_is_kept_where_fewer_frames_put_it_too_far():
    # frames 0-3 see the wall where it is (their track); frame 4 has it twice as far, so it sees through every
    # sample of the track, and with the samples alone the wall is dropped
    summaries = [_frame([(*_in_camera(WALL, POSES[i]), (0, W))], zncc=[0.9]) for i in range(4)]
    far = (WALL[0], 2.0 * WALL[1])
    summaries.append(_frame([(*_in_camera(far, POSES[4]), (0, W))], zncc=[0.9]))
    wall_track = TrackPlane(tuple((i, 0) for i in range(4)), WALL[0], WALL[1])
    far_track = TrackPlane(((4, 0),), far[0], far[1])
    by_samples = VisibilityOptions(through_frames=0.0)
    assert drop_see_through([wall_track, far_track], summaries, POSES, by_samples) == ([far_track], 1)
    by_frames = VisibilityOptions()  # the default: one frame's votes against four
    assert drop_see_through([wall_track, far_track], summaries, POSES, by_frames) == ([wall_track, far_track], 0)
    # a ghost that one frame has and the four others see through is still dropped when frames are counted
    ghost = TrackPlane(((4, 0),), WALL[0], 0.5 * WALL[1])
    ghost_frames = summaries[:4] + [_frame([(*_in_camera((ghost.normal, ghost.offset), POSES[4]), (0, W))],
                                           zncc=[0.9])]
    assert drop_see_through([ghost], ghost_frames, POSES, by_frames) == ([], 1)

def test_a_single_frame_plane_is_dropped_only_where_the_neighbours_judged_its_frame():
    wall = [_in_camera(WALL, T) for T in POSES]
    scored = [_frame([(*wall[i], (0, W))], zncc=[0.8]) for i in range(5)]
    unscored = [_frame([(*wall[i], (0, W))], zncc=[np.nan]) for i in range(5)]
    never = [_frame([(*wall[i], (0, W))]) for i in range(5)]  # no multi-view stage at all
    long_track = TrackPlane(((0, 0), (1, 0)), WALL[0], WALL[1])
    single = TrackPlane(((3, 0),), WALL[0], WALL[1])
    assert drop_single_frame([long_track, single], scored) == ([long_track], 1)
    assert drop_single_frame([long_track, single], unscored) == ([long_track, single], 0)
    assert drop_single_frame([long_track, single], never) == ([long_track, single], 0)
    # a frame of which one plane was scored counts as judged
    partly = list(unscored)
    partly[3] = dataclasses.replace(unscored[3], plane_zncc=np.array([0.1]))
    assert drop_single_frame([single], partly) == ([], 1)


def _columns(x0, x1, z, T):
    """Image columns ``[u0, u1)`` where the world strip ``x0 <= x < x1`` at depth ``z`` lies in camera ``T``
    (cameras translated along x only)."""
    u = lambda x: int(round(K[0, 0] * (x - T[0, 3]) / z + K[0, 2]))  # noqa: E731
    return max(0, u(x0)), min(W, u(x1))


def test_carving_cuts_the_part_of_an_extent_the_other_frames_see_through():
    """A box front (z = 1.5) really spans x in [0, 0.3]; frame 2's segment of it strays to x = 0.8, over the wall
    behind (z = 3), so the union extent reaches there. The other frames see the wall through the stray part: it is
    cut, the box front is kept (``Carver``); without carving the extent keeps the stray part."""
    import shapely

    from seqplanes.fusion.extents import plane_basis
    from seqplanes.fusion.visibility import Carver

    box = (np.array([0.0, 0.0, 1.0]), 1.5)
    summaries = []
    for i, T in enumerate(POSES):
        u0, u1 = _columns(0.0, 0.8 if i == 2 else 0.3, box[1], T)
        planes = [(*_in_camera(box, T), (u0, u1)), (*_in_camera(WALL, T), (u1, W))]
        if u0 > 0:
            planes.append((*_in_camera(WALL, T), (0, u0)))
        summaries.append(_frame(planes, zncc=[0.5] * len(planes)))
    basis = plane_basis(*box)
    origin, e1, e2 = basis

    def region(x0, x1):
        corners = np.array([[x0, -0.3, 1.5], [x1, -0.3, 1.5], [x1, 0.3, 1.5], [x0, 0.3, 1.5]]) - origin
        return shapely.Polygon(np.column_stack([corners @ e1, corners @ e2]))

    extent, true_part, stray = region(0.0, 0.8), region(0.0, 0.3), region(0.3, 0.8)
    carver = Carver(summaries, POSES, VisibilityOptions(carve=True))
    carved = carver(((2, 0),), extent, basis)
    assert carved.intersection(true_part).area >= 0.9 * true_part.area
    assert carved.intersection(stray).area <= 0.1 * stray.area
    assert carver.cut == 1 and not carver.emptied  # cut, not cut whole: the track stays
    assert carver.report()["carved_area_share"] == pytest.approx(stray.area / extent.area, abs=0.08)
    # a track with more than carve_drop_share of its extent cut is dropped whole (5/8 of this one)
    strict = Carver(summaries, POSES, VisibilityOptions(carve_drop_share=0.5))
    strict(((2, 0),), extent, basis)
    assert strict.emptied == {((2, 0),)}
    # frames the multi-view stage did not score do not judge: nothing is cut
    unscored = [dataclasses.replace(s, plane_zncc=np.full(s.num_planes, np.nan)) for s in summaries]
    assert Carver(unscored, POSES, VisibilityOptions(carve=True))(((2, 0),), extent, basis).equals(extent)
    # and the track on the wall where the wall is, is seen everywhere: kept whole
    wall_basis = plane_basis(*WALL)
    o, a, b = wall_basis
    wall_corners = np.array([[0.0, -0.3, 3.0], [0.8, -0.3, 3.0], [0.8, 0.3, 3.0], [0.0, 0.3, 3.0]]) - o
    wall_extent = shapely.Polygon(np.column_stack([wall_corners @ a, wall_corners @ b]))
    kept = Carver(summaries, POSES, VisibilityOptions(carve=True))(((0, 1),), wall_extent, wall_basis)
    assert kept.area >= 0.99 * wall_extent.area


def test_carving_judges_are_the_frames_in_the_window_joined_by_trusted_links(monkeypatch):
    """``Carver.judges``: every frame within ``carve_window`` of a scored observation, where no link between the two
    rests on the network's pose alone; the votes are the same however many judges are batched together."""
    import shapely

    from seqplanes.fusion import visibility
    from seqplanes.fusion.extents import plane_basis
    from seqplanes.fusion.visibility import Carver

    summaries = [_frame([(*_in_camera(WALL, T), (0, W))], zncc=[0.5]) for T in POSES]
    assert Carver(summaries, POSES, VisibilityOptions(carve_window=1)).judges(((2, 0),)) == [1, 2, 3]
    assert Carver(summaries, POSES, VisibilityOptions(carve_window=2)).judges(((2, 0),)) == [0, 1, 2, 3, 4]
    assert Carver(summaries, POSES, VisibilityOptions()).judges(((0, 0),)) == [0, 1, 2, 3, 4]  # every frame
    with pytest.raises(ValueError, match="carve_window"):
        VisibilityOptions(carve_window=0)
    trusted = np.array([True, False, True, True])  # the link (1, 2) rests on the network's pose
    assert Carver(summaries, POSES, VisibilityOptions(), trusted).judges(((2, 0),)) == [2, 3, 4]
    assert Carver(summaries, POSES, VisibilityOptions(), trusted).judges(((0, 0), (4, 0))) == [0, 1, 2, 3, 4]
    # a ghost in front of the wall that every frame sees through: cut whole, in batches of one judge or of all
    ghost = (np.array([0.0, 0.0, 1.0]), 1.5)
    basis = plane_basis(*ghost)
    origin, e1, e2 = basis
    corners = np.array([[0.1, -0.2, 1.5], [0.4, -0.2, 1.5], [0.4, 0.2, 1.5], [0.1, 0.2, 1.5]]) - origin
    extent = shapely.Polygon(np.column_stack([corners @ e1, corners @ e2]))
    whole = Carver(summaries, POSES, VisibilityOptions())
    assert whole(((2, 0),), extent, basis).area <= 0.05 * extent.area and whole.emptied == {((2, 0),)}
    monkeypatch.setattr(visibility, "_JUDGES_PER_BATCH", 1)
    monkeypatch.setattr(visibility, "_NEAR_FRAMES", 0)  # the other frames are far: looked at by probes first
    one_by_one = Carver(summaries, POSES, VisibilityOptions())
    assert one_by_one(((2, 0),), extent, basis).equals(whole(((2, 0),), extent, basis))
    # a ghost beside every view is judged by none of them
    aside = np.array([[5.1, -0.2, 1.5], [5.4, -0.2, 1.5], [5.4, 0.2, 1.5], [5.1, 0.2, 1.5]]) - origin
    aside = shapely.Polygon(np.column_stack([aside @ e1, aside @ e2]))
    assert one_by_one(((2, 0),), aside, basis).equals(aside)


def test_small_tracks_are_dropped_only_where_the_pixels_judged_them():
    """A track whose extent is under ``min_area_m2`` goes when one of its frames was scored by the multi-view stage;
    a large one stays, and so does a small one seen only in frames nothing judged (the kept are renumbered)."""
    from seqplanes.fusion.visibility import drop_small
    from seqplanes.types import PlaneTrack

    wall = [_in_camera(WALL, POSES[i]) for i in range(5)]
    frames = [_frame([(*wall[i], (0, W))], zncc=[0.8] if i < 3 else None) for i in range(5)]

    def track(i, obs, area):
        return PlaneTrack(i, WALL[0], WALL[1], obs, np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros(3, np.uint8),
                          area)

    big, small, unjudged = track(0, ((0, 0), (1, 0)), 2.0), track(1, ((1, 0), (4, 0)), 0.05), \
        track(2, ((3, 0), (4, 0)), 0.05)
    kept, dropped = drop_small([big, small, unjudged], frames, 0.1)
    assert dropped == 1 and [t.observations for t in kept] == [big.observations, unjudged.observations]
    assert [t.track_id for t in kept] == [0, 1]
    assert drop_small([big, small, unjudged], frames, 0.01) == ([big, small, unjudged], 0)
    # min_area_unscored_m2: a smaller track goes even where nothing judged it; one above it stays
    kept, dropped = drop_small([big, small, unjudged], frames, 0.1, min_area_unscored_m2=0.06)
    assert dropped == 2 and [t.observations for t in kept] == [big.observations]
    kept, dropped = drop_small([big, small, unjudged], frames, 0.1, min_area_unscored_m2=0.04)
    assert dropped == 1 and [t.observations for t in kept] == [big.observations, unjudged.observations]


def test_a_single_frame_plane_of_an_unjudged_frame_between_judged_ones_is_dropped():
    """A blurred frame in a fast turn found too few source views, but the frames either side of it were scored: its
    plane that no neighbour matched is unconfirmed. An unjudged frame at the end of a judged stretch, or beside
    another unjudged one, keeps its single-frame planes."""
    wall = [_in_camera(WALL, T) for T in POSES]
    zncc = [0.8, 0.8, np.nan, 0.8, np.nan]  # frame 2 between judged frames; frame 4 the last, after a judged one
    frames = [_frame([(*wall[i], (0, W))], zncc=[z]) for i, z in enumerate(zncc)]
    middle, last = TrackPlane(((2, 0),), WALL[0], WALL[1]), TrackPlane(((4, 0),), WALL[0], WALL[1])
    assert drop_single_frame([middle, last], frames, between_scored=True) == ([last], 1)
    assert drop_single_frame([middle, last], frames) == ([middle, last], 0)  # the rule before session 30
    beside = list(frames)
    beside[3] = _frame([(*wall[3], (0, W))], zncc=[np.nan])  # frames 2, 3 and 4 unjudged
    assert drop_single_frame([middle, last], beside, between_scored=True) == ([middle, last], 0)
    assert VisibilityOptions().single_frame_between_scored
