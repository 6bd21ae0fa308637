"""Multi-view planes (fusion/photometric.py, fusion/multiview.py) on rendered textured planes with exact geometry."""

from __future__ import annotations

import numpy as np
import pytest

from seqplanes import geometry as g
from seqplanes.fusion import multiview as mv
from seqplanes.fusion.photometric import dense_zncc, plane_homography, sparse_scores, warp_points
from seqplanes.fusion.summary import mask_outlines
from seqplanes.types import FrameSummary, PairPrediction

W, H = 160, 120
K = np.array([[140.0, 0, W / 2], [0, 140.0, H / 2], [0, 0, 1]])


def _basis(normal):
    e1 = np.cross(normal, [0.0, 1.0, 0.3])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


def render(world_from_cam, planes, flat=False):
    """Grey-texture image of world planes ``[(normal, offset), ...]`` (nearest hit), uint8 RGB ``[H, W, 3]``."""
    rays = g.pixel_rays(K, H, W).reshape(-1, 3)
    R, C = world_from_cam[:3, :3], world_from_cam[:3, 3]
    dirs = rays @ R.T
    best = np.full(len(rays), np.inf)
    value = np.full(len(rays), 0.5)
    for idx, (n, d) in enumerate(planes):
        n = np.asarray(n, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (d - n @ C) / (dirs @ n)
        hit = (lam > 0) & (lam < best)
        X = C + lam[:, None] * dirs
        e1, e2 = _basis(n)
        a, b = X @ e1, X @ e2
        tex = (0.5 + 0.2 * np.sin(9.1 * a + 1.3 * idx) * np.cos(7.3 * b) + 0.15 * np.sin(23.0 * a + 17.0 * b)
               + 0.1 * np.cos(31.0 * b - 5.0 * a + idx))
        value = np.where(hit, 0.5 if flat else tex, value)
        best = np.where(hit, lam, best)
    grey = (np.clip(value, 0, 1) * 255).astype(np.uint8).reshape(H, W)
    return np.repeat(grey[..., None], 3, axis=2)


def pose(tx=0.0, ty=0.0, yaw_deg=0.0):
    return g.make_pose(g.so3_exp(np.array([0.0, np.radians(yaw_deg), 0.0])), np.array([tx, ty, 0.0]))


WALL = (np.array([0.0, 0.0, 1.0]), 3.0)  # z = 3 in the world (= camera 0)
POSES = [pose(), pose(-0.25, 0.02, 2.0), pose(0.25, -0.03, -2.0)]


def views(planes, poses=POSES, flat=False):
    return [mv.to_view(render(T, planes, flat), K, T, (W, H)) for T in poses]


def centres_everywhere(step=8):
    u, v = np.meshgrid(np.arange(12, W - 12, step) + 0.5, np.arange(12, H - 12, step) + 0.5)
    return np.stack([u.ravel(), v.ravel()], -1)


def test_the_plane_homography_maps_plane_points_exactly():
    n, d = np.array([0.2, -0.3, 0.93]), 2.5
    n /= np.linalg.norm(n)
    rng = np.random.default_rng(0)
    e1, e2 = _basis(n)
    X = n * d + rng.uniform(-1, 1, (50, 1)) * e1 + rng.uniform(-1, 1, (50, 1)) * e2  # points on the plane
    src_from_ref = g.invert(POSES[1]) @ POSES[0]
    xy_ref = g.project_points(K, X)[0]
    xy_src = g.project_points(K, g.transform_points(src_from_ref, X))[0]
    Hm = plane_homography(K, K, src_from_ref, n / d)
    assert np.allclose(warp_points(Hm, xy_ref), xy_src, atol=1e-3)
    # and the rendered pixels agree through it: ZNCC ~ 1 on the true plane, lower on a wrong one
    ref, *sources = views([WALL])
    c = centres_everywhere()
    true = sparse_scores(ref, sources, c, np.array([[0, 0, 1 / 3.0]]), radius=2, step=2, min_std=0.02)
    wrong = sparse_scores(ref, sources, c, np.array([[0, 0, 1 / 3.6]]), radius=2, step=2, min_std=0.02)
    assert np.nanmean(true) > 0.97 and np.nanmean(wrong) < np.nanmean(true) - 0.2
    assert np.nanmedian(dense_zncc(ref, sources, np.array([0, 0, 1 / 3.0]), window=7)) > 0.97


@pytest.mark.parametrize("cross_below_deg", [0.0, 5.0], ids=["tilt-grid", "tilt-cross"])
def test_refinement_recovers_a_perturbed_plane(cross_below_deg):
    """Offset +20% and normal 10 deg off, recovered to 1% / 0.5 deg, with the fine tilt rounds as 3 x 3 grids (the
    default) or as the tilts about each axis alone (``cross_below_deg``)."""
    n_true = np.array([0.25, -0.15, 1.0])
    n_true /= np.linalg.norm(n_true)
    plane = (n_true, 2.8)
    ref, *sources = views([plane])
    tilt = np.radians(10.0)
    n0 = mv._tilted(n_true, np.array([tilt * 0.6]), np.array([tilt * 0.8]))[0]
    assert np.degrees(np.arccos(n0 @ n_true)) == pytest.approx(10.0, abs=0.3)
    fit = mv.refine_plane(ref, sources, centres_everywhere(6), n0, 2.8 * 1.2,
                          mv.MultiviewOptions(cross_below_deg=cross_below_deg))
    assert fit.source == "pixels" and fit.after > fit.before
    assert abs(fit.offset / 2.8 - 1) < 0.01
    assert np.degrees(np.arccos(np.clip(fit.normal @ n_true, -1, 1))) < 0.5


def test_a_normal_beyond_the_tilt_search_is_found_among_the_frames_other_normals():
    n_true = np.array([0.25, -0.15, 1.0])
    n_true /= np.linalg.norm(n_true)
    ref, *sources = views([(n_true, 2.8)])
    n0 = mv._tilted(n_true, np.array([np.radians(30.0)]), np.array([0.0]))[0]  # 30 deg off: the tilts reach 15.5
    alone = mv.refine_plane(ref, sources, centres_everywhere(6), n0, 2.8, mv.MultiviewOptions())
    assert np.degrees(np.arccos(np.clip(alone.normal @ n_true, -1, 1))) > 10.0
    others = np.array([[0.0, 1.0, 0.0], n_true])  # a floor seen edge-on is skipped; the true normal is another plane's
    fit = mv.refine_plane(ref, sources, centres_everywhere(6), n0, 2.8, mv.MultiviewOptions(), others)
    assert fit.source == "pixels" and abs(fit.offset / 2.8 - 1) < 0.01
    assert np.degrees(np.arccos(np.clip(fit.normal @ n_true, -1, 1))) < 0.5
    off = mv.refine_plane(ref, sources, centres_everywhere(6), n0, 2.8, mv.MultiviewOptions(alt_steps=0), others)
    assert off.normal @ alone.normal == pytest.approx(1.0) and off.offset == pytest.approx(alone.offset)


def test_the_search_falls_back_to_the_nearer_views_where_the_farthest_miss_the_segment():
    """The two farthest source views look away from the segment (turned 70 deg): searched against them alone every
    candidate loses its patches and the proposal is kept blind (``before`` -1); with the fallback the nearer views
    recover the plane."""
    plane = (np.array([0.0, 0.0, 1.0]), 3.0)
    poses = [pose(), pose(-0.25, 0.02, 2.0), pose(0.25, -0.03, -2.0), pose(0.4, 0.0, 70.0), pose(-0.4, 0.0, -70.0)]
    ref, *sources = views([plane], poses)
    blind = mv.refine_plane(ref, sources, centres_everywhere(6), plane[0], 3.6, mv.MultiviewOptions())
    assert blind.source == "network" and blind.before == -1.0 and blind.offset == 3.6  # the default: off
    on = mv.MultiviewOptions(search_fallback=True)
    fit = mv.refine_plane(ref, sources, centres_everywhere(6), plane[0], 3.6, on)
    assert fit.source == "pixels" and abs(fit.offset / 3.0 - 1) < 0.01
    # two source views are the search views themselves: nothing to fall back to, the same as before
    two = mv.refine_plane(ref, sources[2:], centres_everywhere(6), plane[0], 3.6, on)
    assert two.source == "network" and two.before == -1.0


def test_a_texture_less_segment_keeps_its_prior():
    ref, *sources = views([WALL], flat=True)
    textured = mv.texture(ref.grey, 7) > mv.MultiviewOptions().min_std
    labels = np.zeros((H, W), dtype=np.int64)
    centres = mv._patch_centres(labels, 0, textured, 100, 4)
    fit = mv.refine_plane(ref, sources, centres, np.array([0.0, 0.0, 1.0]), 3.6, mv.MultiviewOptions())
    assert len(centres) == 0 and fit.source == "network" and fit.reason == "texture" and fit.offset == 3.6


def _two_walls():
    """A near wall (z = 2) on the left of x = -0.2 and a far one (z = 4) behind it: the edge in camera 0 lies at
    column u = W/2 + f * (-0.2 / 2)."""
    near_n = np.array([0.0, 0.0, 1.0])
    return [(near_n, 2.0), (near_n, 4.0)], int(round(W / 2 - 140.0 * 0.1))


def test_a_boundary_moves_to_the_image_edge_between_two_planes():
    planes, edge = _two_walls()
    # the near wall is only the half x < -0.2: a third plane cutting it would complicate rendering, so render the
    # far wall everywhere and the near one through a mask of the columns left of the edge
    poses = POSES + [pose(-0.45, 0.0, 3.0), pose(0.45, 0.01, -3.0)]  # two views either side: one sees past the edge
    imgs = []
    for T in poses:
        far, near = render(T, [planes[1]]), render(T, [planes[0]])
        rays = g.pixel_rays(K, H, W).reshape(-1, 3) @ T[:3, :3].T
        lam = (2.0 - T[2, 3]) / rays[:, 2]
        x = T[0, 3] + lam * rays[:, 0]
        imgs.append(np.where((x < -0.2).reshape(H, W, 1), near, far))
    vs = [mv.to_view(im, K, T, (W, H)) for im, T in zip(imgs, poses, strict=True)]
    ref, sources = vs[0], vs[1:]
    opts = mv.MultiviewOptions()
    textured = mv.texture(ref.grey, opts.window) > opts.min_std
    for shift in (12, -12):  # the network's mask puts the boundary 12 px too far right, then left
        labels = np.where(np.arange(W)[None, :] < edge + shift, 0, 1).repeat(H, 0)
        walls = np.array([[0.0, 0, 1], [0.0, 0, 1]])
        new, confidence = mv.relabel(ref, sources, labels, walls, np.array([2.0, 4.0]), textured, opts)
        boundary = np.array([np.flatnonzero(r == 1)[0] for r in new[20:H - 20]])  # first far-wall column per row
        assert abs(np.median(boundary) - edge) <= 1, (shift, np.median(boundary), edge)
        assert np.nanmedian(confidence) > 0.9  # the chosen planes explain their pixels


def test_a_plane_grows_back_as_far_as_its_reach_into_pixels_the_network_left_without_a_plane():
    """The network's mask of the near wall stops 20 px (an eighth of the width) short of the edge, the pixels between
    left without a plane: with ``MultiviewOptions.reach`` 0.15 of the width the near wall grows back to the edge and
    the far wall keeps the rest; with the default 0.08 (13 px) it stops 7 px short."""
    planes, edge = _two_walls()
    poses = POSES + [pose(-0.45, 0.0, 3.0), pose(0.45, 0.01, -3.0)]
    imgs = []
    for T in poses:
        far, near = render(T, [planes[1]]), render(T, [planes[0]])
        rays = g.pixel_rays(K, H, W).reshape(-1, 3) @ T[:3, :3].T
        x = T[0, 3] + (2.0 - T[2, 3]) / rays[:, 2] * rays[:, 0]
        imgs.append(np.where((x < -0.2).reshape(H, W, 1), near, far))
    vs = [mv.to_view(im, K, T, (W, H)) for im, T in zip(imgs, poses, strict=True)]
    cols = np.arange(W)[None, :].repeat(H, 0)
    labels = np.where(cols < edge - 20, 0, np.where(cols < edge, -1, 1))
    walls = np.array([[0.0, 0, 1], [0.0, 0, 1]])
    last_near = {}
    for reach in (0.15, mv.MultiviewOptions().reach):
        opts = mv.MultiviewOptions(reach=reach)
        textured = mv.texture(vs[0].grey, opts.window) > opts.min_std
        new, _ = mv.relabel(vs[0], vs[1:], labels, walls, np.array([2.0, 4.0]), textured, opts)
        last_near[reach] = np.median([np.flatnonzero(r == 0)[-1] for r in new[20:H - 20]]) + 1  # near wall's end
    assert abs(last_near[0.15] - edge) <= 1, (last_near, edge)
    assert edge - 9 <= last_near[0.08] <= edge - 5, (last_near, edge)  # 13 px of growth from edge - 20


def _summary(labels, normals, offsets):
    P = len(offsets)
    areas = np.bincount(labels[labels >= 0].ravel(), minlength=P)
    return FrameSummary(K=K, width=W, height=H, normals=np.asarray(normals, float), offsets=np.asarray(offsets, float),
                        weights=areas.astype(float), outlines=mask_outlines(labels, P), colors=np.zeros((P, 3)),
                        areas=areas)


def test_multiview_planes_refines_every_frame_and_keeps_plane_indices():
    plane = WALL
    images = [render(T, [plane]) for T in POSES]
    labels = np.zeros((H, W), dtype=np.int64)
    # each frame's proposal: the true plane in its camera, offset +25%
    summaries = []
    for T in POSES:
        n_c, d_c = g.transform_plane(g.invert(T), plane[0], np.array(plane[1]))
        summaries.append(_summary(labels, [n_c], [float(d_c) * 1.25]))
    world = np.stack(POSES)
    pairs = [PairPrediction(a=0, b=1, cam_a_from_cam_b=np.eye(4), matches=np.zeros((0, 2), np.int64),
                            match_scores=np.zeros(0))]
    result = mv.multiview_planes(summaries, world, lambda i: images[i], K, W, H, mv.MultiviewOptions(rematch=True),
                                 pairs=pairs)
    out, report = result.summaries, result.report
    # the pair's plane match comes from the pixels: the network had none
    assert result.rematched == {0} and result.pairs[0].matches.tolist() == [[0, 0]]
    assert result.pairs[0].match_scores[0] > 0.9
    assert report.frames == 3 and report.refined == 3 and report.sources == {"pixels": 3, "network": 0}
    for T, s in zip(POSES, out, strict=True):
        n_c, d_c = g.transform_plane(g.invert(T), plane[0], np.array(plane[1]))
        assert s.num_planes == 1 and abs(s.offsets[0] / float(d_c) - 1) < 0.01
        assert s.outlines[0].area > 0.9 * W * H  # the whole frame stays the wall


def test_sources_need_a_baseline():
    world = np.stack([pose(tx=0.02 * i) for i in range(10)])
    opts = mv.MultiviewOptions(min_baseline=0.03)
    assert mv.choose_sources(5, world, depth=2.0, options=opts) == [2, 8, 1, 9]  # >= 6 cm at 2 m: 3 frames away
    assert mv.choose_sources(5, world, depth=0.2, options=opts) == [4, 6]  # 6 mm - 3 cm at 0.2 m: the neighbours


def test_fast_motion_takes_its_sources_within_the_wider_baseline():
    # 35 cm between frames at 2 m: 17.5% of the depth, beyond max_baseline (15%) from the first neighbour on
    world = np.stack([pose(tx=0.35 * i) for i in range(10)])
    assert mv.choose_sources(5, world, 2.0, mv.MultiviewOptions(wide_baseline=0.0)) == []
    assert mv.choose_sources(5, world, 2.0, mv.MultiviewOptions()) == [4, 6]  # within 20%: the neighbours
    # one side within 15% is not enough (min_views 2): both come from the wider tier, nearest first
    world[6:, 0, 3] -= 0.1  # frame 6 is 25 cm away (12.5%), frame 4 still 35 cm
    assert mv.choose_sources(5, world, 2.0, mv.MultiviewOptions(wide_baseline=0.0)) == [6]
    assert mv.choose_sources(5, world, 2.0, mv.MultiviewOptions()) == [4, 6]
    # in the wider tier a neighbour turned by more than wide_max_turn_deg is not taken
    world = np.stack([pose(tx=0.35 * i, yaw_deg=25.0 * i) for i in range(10)])
    assert mv.choose_sources(5, world, 2.0, mv.MultiviewOptions()) == []
    assert mv.choose_sources(5, world, 2.0, mv.MultiviewOptions(wide_max_turn_deg=30.0)) == [4, 6]
    # two within 15% are enough: the frames two away (25%), within a wider tier of 30%, are not taken
    world = np.stack([pose(tx=0.25 * i) for i in range(10)])
    assert mv.choose_sources(5, world, 2.0, mv.MultiviewOptions(wide_baseline=0.3)) == [4, 6]
    assert mv.choose_sources(5, world, 2.0, mv.MultiviewOptions(max_baseline=0.3)) == [4, 6, 3, 7]


def _pixels(labels, normals, offsets, T):
    return mv.FramePixels(labels=labels, normals=np.asarray(normals, float), offsets=np.asarray(offsets, float), K=K,
                          world_from_cam=T)


def test_plane_matches_follow_the_pixels_and_the_geometry():
    """Two walls side by side (z = 2 left of the image centre, z = 4 right); camera 1 is 0.2 m to the right."""
    left = (np.arange(W)[None, :] < W // 2).repeat(H, 0)
    labels0 = np.where(left, 0, 1)
    T1 = pose(0.2)
    # camera 1's labels: the near wall's edge moves by f * 0.2 / 2 = 14 px to the left, the far one's by 7; give
    # frame 1 its planes in the other order, so the matching must find the permutation
    labels1 = np.where(np.arange(W)[None, :] < W // 2 - 14, 1, 0).repeat(H, 0)
    n = [[0.0, 0, 1], [0.0, 0, 1]]
    a = _pixels(labels0, n, [2.0, 4.0], np.eye(4))
    b = _pixels(labels1, n, [4.0, 2.0], T1)
    m, score = mv.match_planes(a, b, mv.MultiviewOptions())
    assert sorted(m.tolist()) == [[0, 1], [1, 0]] and np.all(score > 0.8)
    # the same pixels with a wrong plane (offset 30% off) match nothing there
    c = _pixels(labels1, n, [4.0, 2.6], T1)
    m2, _ = mv.match_planes(a, c, mv.MultiviewOptions())
    assert [0, 1] not in m2.tolist()


def test_duplicate_planes_of_one_frame_merge_into_the_larger():
    labels = np.zeros((H, W), dtype=np.int64)
    labels[:, 100:] = 1
    labels[:, 140:] = 2
    normals = np.array([[0.0, 0, 1], [0.0, 0.02, 1], [1.0, 0, 0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    new, merged = mv.merge_duplicates(labels, normals, np.array([3.0, 3.05, 3.0]), 4.0, 0.04)
    assert merged == 1 and set(np.unique(new[:, :140]).tolist()) == {0} and np.all(new[:, 140:] == 2)


def test_sources_only_through_links_keypoints_posed():
    from seqplanes.types import PoseEvidence

    def pair(a, b, source):
        ev = PoseEvidence(source=source, reason="", num_matches=0, inliers_keypoints=0, inliers_network=0,
                          parallax_px=0.0, scale_m=1.0, scale_source="depth", scale_points=0)
        return PairPrediction(a=a, b=b, cam_a_from_cam_b=np.eye(4), matches=np.zeros((0, 2), np.int64),
                              match_scores=np.zeros(0), evidence=ev)

    pairs = [pair(a, a + 1, "network" if a == 5 else "keypoints") for a in range(9)] + [pair(4, 6, "keypoints")]
    links = mv.trusted_links(pairs, 10, verified=True)
    assert links.tolist() == [True] * 9  # the bridge (4, 6) carries the network-posed link (5, 6)
    links = mv.trusted_links(pairs[:9], 10, verified=True)
    assert links.tolist() == [True] * 5 + [False] + [True] * 3
    world = np.stack([pose(tx=0.1 * i) for i in range(10)])
    assert mv.choose_sources(5, world, 2.0, mv.MultiviewOptions(), links) == [4, 3, 2]  # never across (5, 6)
    assert mv.trusted_links(pairs[:9], 10, verified=False).all()


def test_points_come_from_the_surface_no_plane_explains():
    """A textured sphere before a textured wall: the network's one plane (the wall) leaves the sphere's pixels without
    a plane; the points of the sweep lie on the sphere, none on the wall."""
    centre, radius = np.array([0.1, 0.0, 2.2]), 0.45

    def image(T):
        wall = render(T, [WALL]).astype(np.float64)
        rays = g.pixel_rays(K, H, W).reshape(-1, 3) @ T[:3, :3].T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        oc = T[:3, 3] - centre
        b = rays @ oc
        disc = b * b - (oc @ oc - radius ** 2)
        lam = -b - np.sqrt(np.maximum(disc, 0))
        X = T[:3, 3] + lam[:, None] * rays
        tex = 0.5 + 0.25 * np.sin(25 * X[:, 0]) * np.cos(21 * X[:, 1]) + 0.2 * np.sin(31 * X[:, 2] + 17 * X[:, 1])
        hit = (disc > 0).reshape(H, W)
        return np.where(hit[..., None], (np.clip(tex, 0, 1) * 255).reshape(H, W, 1), wall).astype(np.uint8), hit

    poses = POSES + [pose(-0.45, 0.0, 3.0), pose(0.45, 0.01, -3.0)]
    imgs = [image(T) for T in poses]
    vs = [mv.to_view(im, K, T, (W, H)) for (im, _), T in zip(imgs, poses, strict=True)]
    sphere = imgs[0][1]
    labels = np.where(sphere, -1, 0)
    opts = mv.MultiviewOptions(points=True, point_step=2)
    textured = mv.texture(vs[0].grey, opts.window) > opts.min_std
    confidence = np.where(sphere, np.nan, 1.0)
    X, xy = mv.unexplained_points(vs[0], vs[1:], labels, confidence, textured, 2.5, opts)
    assert len(X) >= 30
    on_sphere = np.abs(np.linalg.norm(X - centre, axis=1) - radius) < 0.05
    assert on_sphere.mean() >= 0.9, on_sphere.mean()
    assert sphere[xy[:, 1].astype(int), xy[:, 0].astype(int)].all()  # none from the wall's pixels


def test_links_the_bundle_adjustment_solved_are_trusted():
    """A link is trusted where a keypoint pair (rotation and translation) spans it, or where the bundle adjustment
    solved both frames together (a slow pan's near-pure rotations get their translations there); a near-pure
    rotation pair alone, or a network pair, is not."""
    from seqplanes.fusion.multiview import trusted_links
    from seqplanes.types import PairPrediction, PoseEvidence

    def pair(a, b, source):
        ev = PoseEvidence(source, "", 0, 0, 0, 0.0, 0.0, "network", 0, None)
        return PairPrediction(a, b, np.eye(4), np.zeros((0, 2), np.int64), np.zeros(0), ev)

    pairs = [pair(0, 1, "keypoints"), pair(1, 2, "keypoints-rotation"), pair(2, 3, "keypoints-rotation"),
             pair(3, 4, "network")]
    assert trusted_links(pairs, 5, verified=True).tolist() == [True, False, False, False]
    solved = np.array([True, True, False, False])
    assert trusted_links(pairs, 5, verified=True, solved=solved).tolist() == [True, True, False, False]
    assert trusted_links(pairs, 5, verified=False).all()


def test_frames_in_worker_threads_and_processes_give_the_same_planes_as_one_at_a_time():
    planes, edge = _two_walls()
    poses = POSES + [pose(-0.45, 0.0, 3.0), pose(0.45, 0.01, -3.0)]
    images = []
    for T in poses:  # the near wall only left of x = -0.2, as in the boundary test
        far, near = render(T, [planes[1]]), render(T, [planes[0]])
        rays = g.pixel_rays(K, H, W).reshape(-1, 3) @ T[:3, :3].T
        x = T[0, 3] + (2.0 - T[2, 3]) / rays[:, 2] * rays[:, 0]
        images.append(np.where((x < -0.2).reshape(H, W, 1), near, far))
    labels = np.where(np.arange(W)[None, :] < edge + 12, 0, 1).repeat(H, 0)  # the boundary 12 px off
    summaries = []
    for T in poses:  # each frame's proposals 20% off
        fr = [g.transform_plane(g.invert(T), n, np.array(d)) for n, d in planes]
        summaries.append(_summary(labels, [n for n, _ in fr], [float(d) * 1.2 for _, d in fr]))
    one, threads, processes = (mv.multiview_planes(summaries, np.stack(poses), lambda i: images[i], K, W, H,
                                                   mv.MultiviewOptions(workers=w, processes=p))
                               for w, p in ((1, True), (3, False), (2, True)))
    for many in (threads, processes):
        assert one.report.refined == many.report.refined > 0
        assert one.report.relabelled == many.report.relabelled > 0
        assert one.report.zncc_after == many.report.zncc_after
        for a, b in zip(one.summaries, many.summaries, strict=True):
            assert np.array_equal(a.normals, b.normals) and np.array_equal(a.offsets, b.offsets)
            assert np.array_equal(a.confidence, b.confidence)
            assert all(x.equals(y) for x, y in zip(a.outlines, b.outlines, strict=True))


def test_bilinear_samples_match_scipy_inside_and_are_nan_outside():
    from scipy import ndimage

    from seqplanes.fusion.photometric import sample

    rng = np.random.default_rng(3)
    image = rng.random((20, 30)).astype(np.float32)
    xy = np.concatenate([rng.uniform(-3, 33, (500, 2)), [[0.5, 0.5], [29.5, 19.5], [29.49, 10.0], [0.49, 5.0],
                                                         [np.nan, 4.0], [1e9, 5.0], [-1e9, 5.0]]])
    got = sample(image, xy)
    x, y = xy[:, 0] - 0.5, xy[:, 1] - 0.5
    inside = (x >= 0) & (y >= 0) & (x < 29) & (y < 19)
    ref = ndimage.map_coordinates(image.astype(np.float64), [np.nan_to_num(y), np.nan_to_num(x)], order=1)
    assert np.array_equal(np.isnan(got), ~inside)
    assert np.allclose(got[inside], ref[inside], atol=1e-6)
    assert got[-7] == image[0, 0] and np.isnan(got[-6])  # the last pixel centre has no cell to its right
    # float32 positions in any shape give the same float64 samples (the search's [candidates, samples] grids)
    grid = sample(image, xy[:500].astype(np.float32).reshape(20, 25, 2))
    assert grid.shape == (20, 25) and grid.dtype == np.float64
    assert np.array_equal(grid.ravel(), sample(image, xy[:500].astype(np.float32)), equal_nan=True)


_PEAK_A = (np.array([0.0, 0.0, 1.0]), 3.0)  # the true plane: a sharp peak of 0.9
_PEAK_B = (mv._tilted(_PEAK_A[0], np.radians([40.0]), np.radians([0.0]))[0], 2.5)  # another normal: a broad 0.8


def _two_peaks(calls: list | None = None):
    """A stand-in for ``PatchScorer``: every patch scores the larger of a sharp peak (0.9) at ``_PEAK_A`` and a broad
    one (0.8) at ``_PEAK_B``; the size of each batch of candidates is appended to ``calls``."""
    (n_a, d_a), (n_b, d_b) = _PEAK_A, _PEAK_B

    class Peaks:
        def __init__(self, ref, sources, centres, **_):
            self.m = len(centres)

        def __call__(self, p):
            p = np.asarray(p, float).reshape(-1, 3)
            if calls is not None:
                calls.append(len(p))
            d = 1.0 / np.linalg.norm(p, axis=1)
            n = p * d[:, None]
            deg = lambda u: np.degrees(np.arccos(np.clip(n @ u, -1, 1)))  # noqa: E731
            s = np.maximum(0.9 * np.exp(-(deg(n_a) / 6.0) ** 2 - (np.log(d / d_a) / 0.1) ** 2),
                           0.8 * np.exp(-(deg(n_b) / 20.0) ** 2 - (np.log(d / d_b) / 0.3) ** 2))
            return np.repeat(s[:, None], self.m, 1)

    return Peaks


def test_an_alternative_normal_that_wins_the_coarse_sweep_must_also_win_after_refinement(monkeypatch):
    """The search's scores from a stand-in: a sharp peak at the true plane (0.9) and a broad one at another plane's
    normal (0.8). The proposal's normal is 12 deg off the true one, so its offset sweep scores little and the other
    normal wins the coarse sweep; refined to the end, the proposal's own normal finds the true plane and scores more.
    The default keeps that (``alt_choice`` "max"); the search before session 19 ("greedy") followed the other
    normal and stopped at its 0.8."""
    n_a, d_a, n_b = _PEAK_A[0], _PEAK_A[1], _PEAK_B[0]
    monkeypatch.setattr(mv, "PatchScorer", _two_peaks())
    n0 = mv._tilted(n_a, np.radians([12.0]), np.radians([0.0]))[0]
    ref = mv.View(np.zeros((H, W), np.float32), K, np.eye(4))
    fits = {c: mv.refine_plane(ref, [ref], centres_everywhere(), n0, d_a, mv.MultiviewOptions(alt_choice=c), n_b[None])
            for c in ("max", "greedy", "margin")}
    angle = {c: np.degrees(np.arccos(np.clip(f.normal @ n_a, -1, 1))) for c, f in fits.items()}
    assert fits["max"].after > 0.85 and angle["max"] < 1.0 and abs(fits["max"].offset / d_a - 1) < 0.01
    assert fits["margin"].after == fits["max"].after  # the alternative never came within its margin
    assert fits["greedy"].after < 0.81 and np.degrees(np.arccos(np.clip(fits["greedy"].normal @ n_b, -1, 1))) < 3.0


def _flat_landscape(peak: float):
    """A stand-in for ``PatchScorer`` on a glossy segment: every plane scores 0.97, the true one (a fronto-parallel
    wall at 1.5) ``peak`` at most, falling off over 10% of the offset and 5 deg."""

    class Flat:
        def __init__(self, ref, sources, centres, **_):
            self.m = len(centres)

        def __call__(self, p):
            p = np.asarray(p, float).reshape(-1, 3)
            d = 1.0 / np.linalg.norm(p, axis=1)
            deg = np.degrees(np.arccos(np.clip(p[:, 2] * d, -1, 1)))
            s = 0.97 + (peak - 0.97) * np.exp(-(np.log(d / 1.5) / 0.1) ** 2 - (deg / 5.0) ** 2)
            return np.repeat(s[:, None], self.m, 1)

    return Flat


def test_a_flat_score_landscape_takes_the_winner_however_small_its_gain(monkeypatch):
    """A glossy segment: the network's plane twice too far already scores 0.97 and the true one 0.99. Any gain takes
    the winner (the default since session 29), which lands on the true plane; the margin of 0.03 before kept the
    proposal. Where nothing scores above the proposal, it is kept and recorded as such."""
    ref = mv.View(np.zeros((H, W), np.float32), K, np.eye(4))
    wall = np.array([0.0, 0.0, 1.0])
    monkeypatch.setattr(mv, "PatchScorer", _flat_landscape(0.99))
    fit = mv.refine_plane(ref, [ref, ref], centres_everywhere(), wall, 3.0, mv.MultiviewOptions())
    assert mv.MultiviewOptions().min_gain == 0.0
    assert fit.source == "pixels" and fit.reason == "refined" and fit.before == pytest.approx(0.97)
    assert abs(fit.offset / 1.5 - 1) < 0.01 and fit.after > 0.985
    margin = mv.refine_plane(ref, [ref, ref], centres_everywhere(), wall, 3.0, mv.MultiviewOptions(min_gain=0.03))
    assert margin.source == "network" and margin.reason == "score" and margin.offset == 3.0
    monkeypatch.setattr(mv, "PatchScorer", _flat_landscape(0.97))  # no plane better than the proposal
    flat = mv.refine_plane(ref, [ref, ref], centres_everywhere(), wall, 3.0, mv.MultiviewOptions())
    assert flat.source == "network" and flat.reason == "score" and flat.offset == 3.0 and flat.after == flat.before


def test_other_normals_within_the_unique_angle_are_one_hypothesis():
    """``alt_unique_deg``: the frame's other normals are taken in order and one within the angle of a normal already
    taken adds nothing (two segments of one wall sweep the same candidates); 0 keeps them all."""
    up = np.array([0.0, 0.0, 1.0])
    near = mv._tilted(up, np.radians([3.0]), np.radians([0.0]))[0]
    side = mv._tilted(up, np.radians([40.0]), np.radians([0.0]))[0]
    side_near = mv._tilted(side, np.radians([0.0]), np.radians([4.0]))[0]
    normals = [up, near, side, side_near, up]
    assert [list(n) for n in mv.distinct_normals(normals, 5.0)] == [list(up), list(side)]
    assert len(mv.distinct_normals(normals, 2.0)) == 4  # 3 and 4 deg apart are kept; the repeat of up is not
    assert len(mv.distinct_normals(normals, 0.0)) == 5


def test_the_search_finds_the_same_plane_with_near_duplicate_other_normals_left_out(monkeypatch):
    """A stand-in score peaked at the true plane (0.9) and at another normal (0.8): refined with that other normal
    given three times, 2-3 deg apart, or once, the search ends at the same plane and scores the deduplicated
    alternatives on a third of the candidates."""
    n_a, d_a, n_b = _PEAK_A[0], _PEAK_A[1], _PEAK_B[0]
    others = np.array([n_b, mv._tilted(n_b, np.radians([2.0]), np.radians([0.0]))[0],
                       mv._tilted(n_b, np.radians([0.0]), np.radians([-3.0]))[0]])
    calls = []
    monkeypatch.setattr(mv, "PatchScorer", _two_peaks(calls))
    n0 = mv._tilted(n_a, np.radians([12.0]), np.radians([0.0]))[0]
    ref = mv.View(np.zeros((H, W), np.float32), K, np.eye(4))
    options = mv.MultiviewOptions()
    fits, sweeps = [], []
    for alternatives in (others, np.array(mv.distinct_normals(list(others), 5.0))):
        calls.clear()
        fits.append(mv.refine_plane(ref, [ref], centres_everywhere(), n0, d_a, options, alternatives))
        sweeps.append(calls[6])  # the proposal, its offset sweep, four tilt rounds, then the alternatives'
    assert len(mv.distinct_normals(list(others), 5.0)) == 1
    assert sweeps == [3 * options.alt_steps, options.alt_steps]
    assert fits[0].after == fits[1].after and np.allclose(fits[0].normal, fits[1].normal)
    assert fits[1].after > 0.85 and abs(fits[1].offset / d_a - 1) < 0.01


def test_dilation_and_erosion_inside_the_bounding_box_equal_scipys_on_the_whole_image():
    from scipy import ndimage

    rng = np.random.default_rng(3)
    for t in range(120):
        h, w = (int(v) for v in rng.integers(4, 60, 2))
        mask = ndimage.uniform_filter(rng.random((h, w)), 5) > rng.uniform(0.4, 0.75)
        if t < 2:
            mask[:] = bool(t)  # empty and full
        steps = int(rng.integers(1, 30))
        assert np.array_equal(mv._grow(mask, steps), ndimage.binary_dilation(mask, iterations=steps))
        assert np.array_equal(mv._shrink(mask, steps), ndimage.binary_erosion(mask, iterations=steps))


def test_the_dense_score_with_shared_reference_moments_is_the_one_made_per_view():
    from seqplanes.fusion.photometric import box_moments, window_moments

    rng = np.random.default_rng(4)
    a = rng.random((40, 50)).astype(np.float32)
    b = (0.7 * a + 0.3 * rng.random((40, 50))).astype(np.float32)
    b[5:9, 10:30] = np.nan
    shared = box_moments(a, b, 7, window_moments(a, 7))
    assert np.array_equal(shared, box_moments(a, b, 7), equal_nan=True)
    assert np.isnan(shared[7, 20]) and np.nanmin(shared) > 0.3  # the missing samples say nothing; the rest agree
