"""Keypoint bundle adjustment: every camera pose refined against the keypoint tracks of the whole sequence.

The chained trajectory (``fusion/poses.py``) strings pair poses together, each from its own two views: an error of
one pair's rotation, translation direction or scale is never corrected by its neighbours. Here the inlier matches of
every keypoint-posed pair (source ``keypoints``) and of the track pairs (frame ``i`` matched with
``i - 2 .. i - SiftOptions.track_window`` for this stage alone, as COLMAP's sequential matcher does) are joined
into tracks across frames, triangulated with the chained poses, and COLMAP's bundle adjustment (Ceres, soft-L1 loss:
``fusion.ceres.ceres_bundle_adjust``) moves all cameras and points to minimise the reprojection errors, once, then
again without the observations further than ``max_error_px``.

Keypoints see no metric scale: each group of frames the tracks join (one for a video) is solved in its own gauge,
then brought to metres by the geometric mean of its keypoint-posed pairs' baselines ``|t|`` (their depth scale, made
consistent along the chain by ``fusion/scale.py``) and placed where the chain puts its first frame. Groups that the
tracks do not join, groups too weakly tied to be solved (fewer than ``min_group_frames`` frames or
``min_multi_view_tracks`` points seen in three frames or more), and frames without tracks keep their chained poses and
are placed by the pairs between them (the network's where keypoints failed), as the chain places them: the network's
poses remain the fallback on sparse or texture-less input. Afterwards each frame's
planes are brought to the solved points (:func:`frame_depth_scales`): with one scale along the sequence, the
network's frame-by-frame depth errors would otherwise put one wall at several depths.

Slow hand-held motion (about 1 cm between frames at 2 m) makes most adjacent pairs near-pure rotations (source
``keypoints-rotation``: the keypoint rotation, the network's translation, which is then several times the true
baseline in a random direction). In a slow stretch (``rotation_run`` or more such pairs in a row) their matches join
the tracks too (those the rotation alone moves within ``rotation_max_px``), a track the chained poses cannot
triangulate may start at the network planes' depth, and the solve runs from three starts, the chain with those
pairs moved by their rotation alone (without and with those prior points) and the chain as it is, keeping the one
with the fewest assumptions unless another explains the tracks clearly better (:func:`_better`); a group made
mostly of slow stretches takes its metres from the network planes' depth at its
points, as the baselines are too short for the pairs' own scale. An isolated near-pure rotation (a pause between
pairs that carry the translation) is left out as before. On a slow capture (most adjacent pairs in slow
stretches) the chain's rotations drift (each near-pure rotation absorbs the parallax of its step), so every start
takes its rotations from rotation averaging with the poses of frames several apart on the tracks
(``fusion/rotations.py``, ``average_rotations``).

Where the focal length was estimated from the frames (``calibration``: a video, images without EXIF),
``refine_focal`` lets the largest group's solve refine it (one focal for both axes, the principal point held): the
whole sequence's tracks determine it better than the estimate's sample of frames, and the rest of fusion uses the
refined K. A K the user or the data gave is held (refining a right K made the HoloLens trajectory worse).

Why tracks beyond adjacent pairs (docs/architecture.md, "Bundle adjustment"): a track made of adjacent matches only
breaks wherever one match is missed, so the reprojections barely tie the length of one baseline to the next; the
earlier solver needed a prior on every pair's network scale, and that prior bent the path (HoloLens, 60 frames: ATE
0.177 m against COLMAP's 0.024 m; with the track pairs 0.03 m). Not in the paper.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from seqplanes import geometry, parallel, validate
from seqplanes.errors import InputError
from seqplanes.features.verify import (
    KEYPOINT_ROTATION_SOURCES,
    KEYPOINT_TRANSLATION_SOURCES,
    keypoint_posed,
    rotation_residual_px,
    triangulate,
)
from seqplanes.fusion.rotations import AveragedRotations, average_rotations, pair_rotations, span_rotations
from seqplanes.types import FrameSummary, MatchedPixels, PairPrediction, PlaneHits


@dataclass(frozen=True)
class BundleOptions:
    """Keypoint bundle adjustment (:func:`bundle_adjust`)."""

    enabled: bool = True  # on by default (``reconstruct --no-bundle`` turns it off); only with keypoint verification
    sigma_px: float = 1.0  # scale of the robust (soft-L1) reprojection loss (the verification's Sampson threshold)
    max_error_px: float = 4.0  # observations further than this after the first solve are dropped, then solved again
    min_angle_deg: float = 0.5  # a track's first and last rays must meet under at least this angle to be used
    min_frame_observations: int = 10  # a frame with fewer track observations is not adjusted (the chain places it)
    min_multi_view_tracks: int = 20  # a group with fewer points seen in 3+ frames keeps its chained poses (too weak)
    min_group_frames: int = 3  # a group of fewer frames the tracks join keeps its chained poses (two views: the
    # verified pair pose is their two-view solution already, and the network's translation of a near-pure rotation)
    rescale_planes: bool = True  # each frame's plane offsets scaled to its solved points (frame_depth_scales)
    min_scale_points: int = 10  # points on a frame's planes needed to rescale them
    min_plane_points: int = 3  # a plane with this many points takes their factor, the others the frame's (0: the
    # frame's for all)
    max_chain_disagreement_deg: float = 5.0  # a keypoint pair this far from the chained trajectory is left out
    # a track pair (SequencePredictions.track_pairs) whose frames the chain turns by more than this is left out (180:
    # none). With SiftOptions.track_window 4 and 15 deg the HoloLens stride-1 ATE fell by 12-22%, but the scenes of
    # stride 2 and of the synthetic videos lost 0.01-0.03 (docs/architecture.md, "The track pairs"): opt-in
    max_track_rotation_deg: float = 180.0
    max_iterations: int = 100  # Ceres iterations per solve (two solves: before and after the cut)
    # a solve also ends when an iteration lowers the cost by less than this share of it (0, as COLMAP sets it: only
    # max_iterations or the gradient ends it; Ceres' own default is 1e-6)
    function_tolerance: float = 0.0
    # the two cameras that hold the gauge (fusion/ceres.py): "next" (the group's first frame and the next one, COLMAP's
    # own choice) or "farthest" (the first and the frame farthest from it). "farthest" with function_tolerance 1e-6
    # halves the solves' time (HoloLens 150 frames: 22 -> 11 s), but its scenes lose ~0.01 (docs/architecture.md,
    # "The gauge of the solves", session 27): both opt-in
    gauge: str = "next"
    # the starts of a slow capture's solve in forked processes at once (seqplanes/parallel.py), else one by one
    processes: bool = True
    # refine the focal length: "estimated" where calibration estimated K from the frames, "always", "never"
    refine_focal: str = "estimated"
    max_focal_change: float = 0.1  # a refined focal further than this (relative) from the given one is not used
    # near-pure rotations (slow hand-held motion): their matches join the tracks, they start the solve with no
    # translation instead of the network's, and a track too narrow to triangulate with the chained poses starts
    # at the network planes' depth (seen in at least prior_min_views frames); False: as before
    rotation_tracks: bool = True
    rotation_run: int = 3  # ... in runs of at least this many consecutive adjacent ones (a slow stretch)
    rotation_max_px: float = 3.0  # ... their matches that the rotation alone moves within this of each other
    prior_min_views: int = 3
    # with a slow stretch the solve runs from three starts: a later one (with prior points, then the chain's) is kept
    # only when its poses explain the tracks with a median error below this times the one before (a tie keeps the
    # start with no translation there and no prior points). 0.95 before session 24: 1.0 (the better fit wins) took
    # the HoloLens first 60 frames' ATE from 0.0345 to 0.0318 m and changed nothing else by more than its noise
    # (docs/architecture.md, "Which start")
    restart_margin: float = 1.0
    # a group's metres: "pairs" (the geometric mean of its keypoint pairs' |t|; the planes' depth at its points for
    # a group without such pairs or one mostly of slow stretches, whose short baselines keypoints cannot measure), or
    # "depth" (the planes' depth at its points for every group)
    scale_from: str = "pairs"
    # the solve's start takes its rotations from rotation averaging (fusion/rotations.py) of the keypoint pairs and
    # of the tracks' frames rotations.SPANS apart: "slow" on a slow capture (most adjacent pairs in slow stretches,
    # whose near-pure rotations drift), "always", or "never" (the chain's rotations). Always: HoloLens first 60
    # frames ATE 0.0345 -> 0.082 m (docs/architecture.md, "Rotation averaging")
    average_rotations: str = "slow"

    def __post_init__(self):
        validate.flag(self.enabled, "bundle option enabled")
        validate.flag(self.rescale_planes, "bundle option rescale_planes")
        validate.flag(self.rotation_tracks, "bundle option rotation_tracks")
        validate.integer(self.prior_min_views, "bundle option prior_min_views", low=2)
        validate.integer(self.rotation_run, "bundle option rotation_run", low=1)
        validate.number(self.restart_margin, "bundle option restart_margin", low=0, low_open=True)
        if self.average_rotations not in AVERAGE_ROTATIONS:
            raise InputError(f"bundle option average_rotations must be one of {', '.join(AVERAGE_ROTATIONS)}, got "
                             f"{self.average_rotations!r}")
        if self.scale_from not in SCALE_FROM:
            raise InputError(f"bundle option scale_from must be one of {', '.join(SCALE_FROM)}, got "
                             f"{self.scale_from!r}")
        validate.integer(self.min_scale_points, "bundle option min_scale_points", low=1)
        validate.integer(self.min_plane_points, "bundle option min_plane_points", low=0)
        validate.integer(self.min_frame_observations, "bundle option min_frame_observations", low=1)
        validate.integer(self.min_group_frames, "bundle option min_group_frames", low=2)
        validate.integer(self.min_multi_view_tracks, "bundle option min_multi_view_tracks", low=0)
        for name in ("sigma_px", "max_error_px", "min_angle_deg", "max_chain_disagreement_deg", "rotation_max_px",
                     "max_track_rotation_deg"):
            validate.number(getattr(self, name), f"bundle option {name}", low=0, low_open=True)
        validate.integer(self.max_iterations, "bundle option max_iterations", low=1)
        validate.number(self.function_tolerance, "bundle option function_tolerance", low=0, high=1)
        validate.flag(self.processes, "bundle option processes")
        if self.gauge not in GAUGES:
            raise InputError(f"bundle option gauge must be one of {', '.join(GAUGES)}, got {self.gauge!r}")
        if self.refine_focal not in REFINE_FOCAL:
            raise InputError(f"bundle option refine_focal must be one of {', '.join(REFINE_FOCAL)}, got "
                             f"{self.refine_focal!r}")
        validate.number(self.max_focal_change, "bundle option max_focal_change", low=0, low_open=True)

    def refines_focal(self, intrinsics_source: str) -> bool:
        """Whether the focal length of frames whose K came from ``intrinsics_source`` (``Frames.intrinsics_source``)
        is refined."""
        return self.refine_focal == "always" or (self.refine_focal == "estimated"
                                                 and intrinsics_source.startswith("estimated"))


REFINE_FOCAL = ("estimated", "always", "never")
SCALE_FROM = ("pairs", "depth")
AVERAGE_ROTATIONS = ("slow", "always", "never")
GAUGES = ("farthest", "next")


@dataclass(frozen=True)
class BundleReport:
    """What :func:`bundle_adjust` did (scene.json ``info.bundle``)."""

    tracks: int  # 3D points solved
    observations: int  # their observations kept after the outlier cut
    dropped_observations: int  # observations cut as outliers (> max_error_px after the first solve)
    multi_view_tracks: int  # points seen in three frames or more (what ties pairs together)
    rms_px_before: float  # reprojection RMS of the kept observations with the chained poses
    rms_px_after: float
    median_px_after: float
    scale_change: float  # mean camera-centre distance from camera 0 after / before
    reason: str = ""  # why nothing was done, when nothing was
    pairs_left_out: int = 0  # keypoint-posed pairs whose rotation disagreed with the chained trajectory
    frames_rescaled: int = 0  # frames whose plane offsets were rescaled to the points (frame_depth_scales)
    frame_scale_quartiles: tuple[float, float, float] = (1.0, 1.0, 1.0)  # of those frames' scale factors
    groups: int = 0  # groups of frames the tracks join, each solved in its own gauge and scaled to metres
    track_pairs: int = 0  # track pairs (SequencePredictions.track_pairs) whose matches joined the tracks
    track_pairs_wide: int = 0  # ... left out: their frames more than max_track_rotation_deg apart
    focal_px_before: float | None = None  # with refine_focal: the focal length given (mean of fx, fy) ...
    focal_px_after: float | None = None  # ... and the one used after (the given one where the refinement was refused)
    slow_pairs: int = 0  # near-pure rotation pairs in slow stretches whose matches joined the tracks
    # where the kept solve started: "chain", "still" (slow stretches moved by rotation alone) or "still+depth" (the
    # same, the tracks it cannot triangulate at the planes' depth)
    start: str = "chain"
    # with BundleOptions.average_rotations: frames whose start rotation was averaged (fusion/rotations.py), the
    # relative rotations averaged (of them from the tracks' frames rotations.SPANS apart), the largest change
    rotations_averaged: int = 0
    relative_rotations: int = 0
    relative_rotations_from_tracks: int = 0
    rotation_change_deg: float = 0.0


@dataclass(frozen=True)
class KeypointTracks:
    """Keypoint tracks: observation ``o`` is point ``point[o]`` seen in frame ``frame[o]`` at pixel ``xy[o]``."""

    frame: np.ndarray  # [O] int
    point: np.ndarray  # [O] int, 0 .. P-1
    xy: np.ndarray  # [O, 2]
    num_points: int


@dataclass(frozen=True)
class BundleResult:
    """The adjusted trajectory, the solved points and their observations (:func:`bundle_adjust`)."""

    world_from_cam: np.ndarray  # [n, 4, 4], camera 0 unchanged
    points: np.ndarray  # [P, 3] world positions of the tracks
    tracks: KeypointTracks  # their observations kept after the outlier cut
    report: BundleReport
    K: np.ndarray  # [3, 3] the intrinsics of the solution (the input's unless the focal length was refined)
    # [n - 1] bool: frames a and a + 1 were solved together, in one group, so their relative pose rests on the
    # keypoint tracks whatever posed their pair (multiview.trusted_links adds these links)
    solved_links: np.ndarray | None = None


def _components(num_nodes: int, edges: Sequence[tuple[int, int]]) -> np.ndarray:
    """``[num_nodes]`` component label of each node of the undirected graph ``edges``."""
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    graph = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(num_nodes, num_nodes))
    return connected_components(graph, directed=False)[1]


def keypoint_tracks(pairs: Sequence[PairPrediction], sources=KEYPOINT_TRANSLATION_SOURCES) -> KeypointTracks:
    """Join the inlier matches of the keypoint-posed pairs into tracks (connected matched keypoints); a track that
    reaches one frame at two different keypoints is ambiguous and dropped."""
    index: dict[tuple[int, float, float], int] = {}
    edges: list[tuple[int, int]] = []

    def node(frame: int, xy) -> int:
        return index.setdefault((frame, float(xy[0]), float(xy[1])), len(index))

    for p in pairs:
        ev = p.evidence
        if ev is None or ev.source not in sources or ev.inliers is None:
            continue
        edges += [(node(p.a, xa), node(p.b, xb)) for xa, xb in zip(ev.inliers.xy_a, ev.inliers.xy_b)]
    if not index:
        return KeypointTracks(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), 0)
    roots = _components(len(index), edges)
    frame = np.array([f for f, _, _ in index])
    xy = np.array([(x, y) for _, x, y in index], np.float64)
    # a track must see each frame once and at least two frames
    order = np.lexsort((frame, roots))
    r, f = roots[order], frame[order]
    dup = np.zeros(len(order), bool)
    dup[1:] = (r[1:] == r[:-1]) & (f[1:] == f[:-1])
    bad_roots = set(r[dup].tolist())
    counts = np.bincount(roots, minlength=len(index))
    keep = (counts[roots] >= 2) & ~np.isin(roots, list(bad_roots))
    _, point = np.unique(roots[keep], return_inverse=True)
    return KeypointTracks(frame[keep], point.astype(int), xy[keep], int(point.max() + 1) if keep.any() else 0)


def _project(K: np.ndarray, Xc: np.ndarray) -> np.ndarray:
    z = np.maximum(Xc[:, 2], 1e-6)
    return np.stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]], axis=1)


def _triangulate_tracks(tracks: KeypointTracks, K: np.ndarray, world_from_cam: np.ndarray,
                        cam_from_world: np.ndarray, min_angle_deg: float):
    """``(X [P, 3] world, ok [P])``: each track triangulated from its first and last frames
    (:func:`~seqplanes.features.verify.triangulate`, one call per frame pair); ``ok`` where the rays meet under at
    least ``min_angle_deg`` in front of every camera of the track."""
    P = tracks.num_points
    order = np.lexsort((tracks.frame, tracks.point))
    pts = tracks.point[order]
    starts = np.r_[0, np.flatnonzero(np.diff(pts)) + 1]
    ends = np.r_[starts[1:], len(pts)] - 1
    first, last = np.empty(P, int), np.empty(P, int)
    first[pts[starts]], last[pts[ends]] = order[starts], order[ends]
    fa, fb = tracks.frame[first], tracks.frame[last]
    X = np.full((P, 3), np.nan)
    angle = np.zeros(P)
    for a, b in set(zip(fa.tolist(), fb.tolist())):
        sel = np.flatnonzero((fa == a) & (fb == b))
        m = MatchedPixels(tracks.xy[first[sel]], tracks.xy[last[sel]])
        X_a, angle[sel] = triangulate(m, K, K, geometry.relative_pose(world_from_cam[a], world_from_cam[b]))
        X[sel] = geometry.transform_points(world_from_cam[a], X_a)
    ok = (angle >= min_angle_deg) & np.isfinite(X).all(1)
    Xc = np.einsum("nij,nj->ni", cam_from_world[tracks.frame, :3, :3], np.nan_to_num(X[tracks.point])) \
        + cam_from_world[tracks.frame, :3, 3]
    behind = np.zeros(P, bool)
    np.logical_or.at(behind, tracks.point, Xc[:, 2] <= 1e-3)
    return X, ok & ~behind


def _slow_stretches(pairs: Sequence[PairPrediction], min_run: int) -> set[tuple[int, int]]:
    """``(a, a + 1)`` of the adjacent near-pure rotation pairs (source ``keypoints-rotation``) that lie in a run of at
    least ``min_run`` consecutive ones: a stretch of slow motion, where no pair gives a translation and the tracks
    through the rotation pairs are all there is. An isolated one (a pause, a turn on the spot) lies between pairs
    that carry the translation already, and its essential-matrix inliers are the least reliable matches."""
    rotation = sorted(p.a for p in pairs if p.b == p.a + 1 and p.evidence is not None
                      and p.evidence.source == "keypoints-rotation")
    out: set[tuple[int, int]] = set()
    run: list[int] = []
    for a in [*rotation, None]:
        if a is not None and run and a == run[-1] + 1:
            run.append(a)
            continue
        if len(run) >= min_run:
            out |= {(b, b + 1) for b in run}
        run = [] if a is None else [a]
    return out


def _rotation_matches(pair: PairPrediction, K: np.ndarray, max_px: float) -> PairPrediction:
    """A near-pure rotation pair with only the inlier matches its rotation moves within ``max_px`` of each other:
    with almost no translation the essential matrix's epipolar lines let a wrong match slide along them and still
    count as an inlier; the rotation alone does not."""
    m = pair.evidence.inliers
    if m is None or not len(m):
        return pair
    near = rotation_residual_px(m, K, K, np.asarray(pair.cam_a_from_cam_b, np.float64)[:3, :3]) <= max_px
    return replace(pair, evidence=replace(pair.evidence, inliers=m.subset(near)))


def _without_rotation_translations(pairs: Sequence[PairPrediction], n: int, which: set[tuple[int, int]]
                                   ) -> np.ndarray:
    """The chain with the near-pure rotation pairs ``which`` moved by their rotation alone: the solve's start. Such a
    pair's translation is the network's guess, and on slow hand-held motion (about 1 cm between frames) that guess is
    ten times the true baseline in a random direction; no translation is much nearer."""
    from seqplanes.fusion.poses import chain_poses

    def still(p: PairPrediction) -> PairPrediction:
        if (p.a, p.b) not in which:
            return p
        T = np.array(p.cam_a_from_cam_b, np.float64)
        T[:3, 3] = 0.0
        return replace(p, cam_a_from_cam_b=T)

    return chain_poses([still(p) for p in pairs], n)


class PlaneDepths:
    """The depth of the frame plane each keypoint falls in (its pairs' plane hits; the network's planes, or the
    frames' planes as given in ``summaries``). The keypoint-to-plane table is made once, on the first call."""

    def __init__(self, hits: Mapping[tuple[int, int], PlaneHits], summaries: Sequence[FrameSummary],
                 K: np.ndarray):
        self.hits, self.summaries, self.K = hits, summaries, np.asarray(K, np.float64)
        self._plane_of: dict[tuple[int, float, float], int] | None = None

    def __call__(self, frame: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(z [O], k [O])`` of the observations ``(frame[o], xy[o])``: the depth of the plane each falls in and
        that plane's index; NaN and -1 where the keypoint is on no plane."""
        if self._plane_of is None:
            self._plane_of = {}
            for h in self.hits.values():
                for f, pix, k in ((h.a, h.matches.xy_a, h.k_a), (h.b, h.matches.xy_b, h.k_b)):
                    for (x, y), kk in zip(pix.tolist(), np.asarray(k).tolist()):
                        if kk >= 0:
                            self._plane_of[(f, x, y)] = kk
        k = np.array([self._plane_of.get((f, x, y), -1) for f, (x, y) in zip(np.asarray(frame).tolist(),
                                                                              np.asarray(xy).tolist())], int)
        z = np.full(len(k), np.nan)
        on = np.flatnonzero(k >= 0)
        if len(on):
            f = np.asarray(frame)[on]
            normals = np.array([self.summaries[i].normals[j] for i, j in zip(f.tolist(), k[on].tolist())])
            offsets = np.array([self.summaries[i].offsets[j] for i, j in zip(f.tolist(), k[on].tolist())])
            zp = geometry.plane_depth_along_rays(geometry.rays_through(self.K, np.asarray(xy)[on]), normals, offsets)
            z[on] = np.where(np.isfinite(zp), zp, np.nan)
        return z, k


def _prior_points(tracks: KeypointTracks, X: np.ndarray, ok: np.ndarray, world_from_cam: np.ndarray, K: np.ndarray,
                  depths: PlaneDepths, min_views: int, where: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tracks of ``where [P]`` (those seen in a slow stretch) that the chained poses cannot triangulate (rays under
    the minimum angle: slow motion, a start with no translation) but seen in ``min_views`` frames or more start at
    the network planes' depth: the median over their observations of each keypoint's ray taken to its plane.
    Returns ``(X, ok)`` with those added."""
    views = np.bincount(tracks.point, minlength=tracks.num_points)
    want = ~ok & (views >= min_views) & where
    obs = want[tracks.point]
    if not obs.any():
        return X, ok
    z, _ = depths(tracks.frame[obs], tracks.xy[obs])
    Xc = geometry.rays_through(K, tracks.xy[obs]) * z[:, None]
    f = tracks.frame[obs]
    Xw = np.einsum("oij,oj->oi", world_from_cam[f, :3, :3], Xc) + world_from_cam[f, :3, 3]
    X, ok = X.copy(), ok.copy()
    pts = tracks.point[obs]
    good = np.isfinite(Xw).all(1)
    for p in np.unique(pts[good]):
        X[p] = np.median(Xw[good & (pts == p)], axis=0)
        ok[p] = True
    return X, ok


def _agrees_with_chain(pair: PairPrediction, world_from_cam: np.ndarray, max_deg: float) -> bool:
    """Whether a keypoint-posed pair's rotation is within ``max_deg`` of the chained trajectory's between its frames
    (always for the pairs the chain went through, and for the network's). A pair the chain did not take that
    disagrees by more is a wrong essential matrix (a bridge on 18 inliers, 75 deg off, on TUM every 4th frame): its
    matches would join the tracks of right ones and bend every camera they see."""
    if not keypoint_posed(pair):
        return True
    chained = geometry.relative_pose(world_from_cam[pair.a], world_from_cam[pair.b])
    return float(geometry.rotation_error_deg(np.asarray(pair.cam_a_from_cam_b)[:3, :3], chained[:3, :3])) <= max_deg


def _chain_rotation_deg(pair: PairPrediction, world_from_cam: np.ndarray) -> float:
    """The chained trajectory's rotation between a pair's frames, degrees."""
    chained = geometry.relative_pose(world_from_cam[pair.a], world_from_cam[pair.b])
    return float(geometry.rotation_error_deg(chained[:3, :3], np.eye(3)))


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r**2))) if len(r) else float("nan")


def bundle_adjust(world_from_cam: np.ndarray, pairs: Sequence[PairPrediction], K: np.ndarray,
                  options: BundleOptions | None = None, track_pairs: Sequence[PairPrediction] = (),
                  refine_focal: bool = False, hits: Mapping[tuple[int, int], PlaneHits] | None = None,
                  summaries: Sequence[FrameSummary] | None = None) -> BundleResult:
    """The chained poses ``world_from_cam [n, 4, 4]`` refined against the keypoint tracks of ``pairs`` and
    ``track_pairs`` (module docstring); camera 0 stays where it is. With ``refine_focal`` the largest group's solve
    also refines the focal length (``BundleResult.K``; the other groups are solved with it). Returns the input
    unchanged (with ``report.reason``) when the keypoints give no track of two frames seen under
    ``min_angle_deg``."""
    options = options or BundleOptions()
    W = np.asarray(world_from_cam, np.float64)
    K = np.asarray(K, np.float64)
    n = len(W)

    nothing = lambda why: _nothing(W, K, why)  # noqa: E731

    if n < 2:
        return nothing("fewer than two frames")
    near = [_chain_rotation_deg(p, W) <= options.max_track_rotation_deg for p in track_pairs]
    track_pairs = [p for p, ok in zip(track_pairs, near) if ok]
    agree = [_agrees_with_chain(p, W, options.max_chain_disagreement_deg) for p in [*pairs, *track_pairs]]
    kept_pairs = [p for p, ok in zip(pairs, agree) if ok]
    kept_tracks = [p for p, ok in zip(track_pairs, agree[len(pairs):]) if ok]
    left_out = len(agree) - sum(agree)
    wide = len(near) - sum(near)
    slow = _slow_stretches(pairs, options.rotation_run) if options.rotation_tracks else set()
    tracks = keypoint_tracks(_track_sources([*kept_pairs, *kept_tracks], slow, K, options.rotation_max_px),
                             KEYPOINT_ROTATION_SOURCES)
    if tracks.num_points == 0:
        return nothing("no keypoint track (no keypoint-posed pair, or only ambiguous tracks)")
    problem = _Problem(W, K, options, tracks, tuple(pairs), tuple(kept_pairs), tuple(kept_tracks), refine_focal,
                       PlaneDepths(hits, summaries, K) if hits and summaries is not None else None, slow, left_out,
                       wide)
    averaged = None
    if options.average_rotations == "always" or (options.average_rotations == "slow" and len(slow) > 0.5 * (n - 1)):
        averaged = _averaged_rotations(W, [*kept_pairs, *kept_tracks], tracks, K)
    def rotations(M: np.ndarray) -> np.ndarray:  # a start with the averaged rotations, its own camera centres
        return M if averaged is None else _with_rotations(M, averaged.world_from_cam)

    if not slow:
        best, name = _adjust_from(problem, rotations(W)), "chain"
    else:
        # a slow stretch: the solve starts from no translation there (the network's guess is ten times the baseline
        # on slow motion), once with the tracks that start cannot triangulate at the planes' depth, and from the
        # chain as it is; the fewest assumptions are kept unless another start explains the tracks clearly better
        W_still = rotations(_without_rotation_translations(pairs, n, slow))
        jobs = {"still": (W_still, False), "still+depth": (W_still, True), "chain": (rotations(W), False)}
        # the three starts are independent solves: at once, in forked processes (pycolmap's solve holds the GIL)
        workers = min(len(jobs), parallel.cpu_cores())
        with parallel.executor(workers, options.processes and workers > 1) as pool:
            futures = {name: pool.submit(_adjust_from, problem, W0, prior) for name, (W0, prior) in jobs.items()}
            starts = {name: future.result() for name, future in futures.items()}
        fits = {name: _fit(problem, result) for name, result in starts.items()}
        name = "still"  # in this order, each later start must explain the tracks clearly better to be kept
        for other in ("still+depth", "chain"):
            if _better(problem, fits[name], fits[other]):
                name = other
        best = starts[name]
    report = replace(best.report, slow_pairs=len(slow), start=name)
    if averaged is not None:
        report = replace(report, rotations_averaged=averaged.frames, relative_rotations=averaged.relative,
                         relative_rotations_from_tracks=averaged.from_tracks,
                         rotation_change_deg=averaged.change_deg)
    return replace(best, report=report)


def _averaged_rotations(W: np.ndarray, pairs: Sequence[PairPrediction], tracks: KeypointTracks, K: np.ndarray
                        ) -> AveragedRotations:
    """The chain ``W`` with its rotations averaged from the keypoint rotations of ``pairs`` and from the tracks'
    frames ``rotations.SPANS`` apart (``fusion/rotations.py``)."""
    from_tracks = span_rotations(tracks.frame, tracks.point, tracks.xy, K, len(W))
    return average_rotations(W, [*pair_rotations(pairs), *from_tracks], from_tracks=len(from_tracks))


def _with_rotations(W: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """``W [n, 4, 4]`` with the rotations of ``rotations [n, 4, 4]`` and its own camera centres."""
    out = np.array(W, np.float64)
    out[:, :3, :3] = rotations[:, :3, :3]
    return out


def _track_sources(pairs: Sequence[PairPrediction], slow: set[tuple[int, int]], K: np.ndarray, max_px: float
                   ) -> list[PairPrediction]:
    """The pairs whose matches make the tracks: the keypoint-posed and track pairs, and the near-pure rotation pairs
    of the slow stretches ``slow`` with their matches the rotation explains (:func:`_rotation_matches`)."""
    out = []
    for p in pairs:
        if p.evidence is None or p.evidence.source != "keypoints-rotation":
            out.append(p)
        elif (p.a, p.b) in slow:
            out.append(_rotation_matches(p, K, max_px))
    return out


@dataclass(frozen=True)
class _Problem:
    """What every start of one bundle adjustment shares (:func:`bundle_adjust`)."""

    W: np.ndarray  # [n, 4, 4] the chained poses (where groups are placed, and the chain's start)
    K: np.ndarray
    options: BundleOptions
    tracks: KeypointTracks  # all tracks, before a start's triangulation keeps its own
    pairs: tuple[PairPrediction, ...]
    kept_pairs: tuple[PairPrediction, ...]  # the pairs that agree with the chain
    kept_tracks: tuple[PairPrediction, ...]  # the track pairs that do
    refine_focal: bool
    depths: PlaneDepths | None  # the network planes' depth at keypoints (None: no plane hits given)
    slow: set[tuple[int, int]]  # the pairs of the slow stretches
    left_out: int  # pairs left out for disagreeing with the chain
    wide: int  # track pairs left out for a turn wider than max_track_rotation_deg


def _fit(problem: _Problem, result: BundleResult) -> tuple[np.ndarray, np.ndarray] | None:
    """How a solution's poses explain all tracks of ``problem``: ``(ok [P], error [O] px)``, each track triangulated
    from its first and last frames with those poses (as a start does); None for a solution that solved nothing."""
    if not result.report.tracks:
        return None
    cam_from_world = np.linalg.inv(result.world_from_cam)
    tracks, K = problem.tracks, problem.K
    X, ok = _triangulate_tracks(tracks, K, result.world_from_cam, cam_from_world, problem.options.min_angle_deg)
    return ok, np.linalg.norm(_reprojection(K, cam_from_world, np.nan_to_num(X), tracks), axis=1)


def _better(problem: _Problem, a, b) -> bool:
    """Whether the solution of fit ``b`` (:func:`_fit`; the start with more assumptions: prior points, or the
    network's translations) explains the same tracks better than that of ``a``: the median reprojection error over
    the observations of the tracks both triangulate must be lower than ``restart_margin`` times ``a``'s, so a tie
    keeps ``a``: where the pixels cannot tell (a camera standing still), no motion and no invented depth are the
    better guess. With fewer than ``min_multi_view_tracks`` tracks in common, the one that triangulates more wins
    (``a`` on a tie); a solution that solved nothing loses."""
    if b is None:
        return False
    if a is None:
        return True
    (ok_a, err_a), (ok_b, err_b) = a, b
    both = ok_a & ok_b
    if both.sum() < problem.options.min_multi_view_tracks:
        return ok_b.sum() > ok_a.sum()
    common = both[problem.tracks.point]
    return bool(np.median(err_b[common]) < problem.options.restart_margin * np.median(err_a[common]))


def _adjust_from(problem: _Problem, W0: np.ndarray, prior_points: bool = True) -> BundleResult:
    """:func:`bundle_adjust` of ``problem`` from the start ``W0`` (the chain, or the chain with the slow stretches'
    rotation pairs moved by their rotation alone); ``prior_points``: the slow stretches' tracks that ``W0`` cannot
    triangulate start at the planes' depth (else they are left out)."""
    W, K, options, tracks, slow = problem.W, problem.K, problem.options, problem.tracks, problem.slow
    kept_pairs, kept_tracks, pairs, refine_focal = problem.kept_pairs, problem.kept_tracks, problem.pairs, \
        problem.refine_focal
    left_out, depths = problem.left_out, problem.depths
    n = len(W)
    cam_from_world = np.linalg.inv(W0)
    X0, ok = _triangulate_tracks(tracks, K, W0, cam_from_world, options.min_angle_deg)
    if slow and prior_points and depths is not None:
        in_slow = np.zeros(n, bool)
        in_slow[[f for pair in slow for f in pair]] = True
        X0, ok = _prior_points(tracks, X0, ok, W0, K, depths, options.prior_min_views,
                               _points_of(tracks, in_slow[tracks.frame]))
    tracks, X0 = _subset(tracks, ok), X0[ok]
    tracks, X0 = _enough_per_frame(tracks, X0, n, options.min_frame_observations)
    if tracks.num_points == 0:
        return _nothing(W, K, "no keypoint track seen under the minimum angle")
    group = _track_groups(tracks, n)
    views = np.bincount(tracks.point, minlength=tracks.num_points)
    point_group = np.zeros(tracks.num_points, int)
    point_group[tracks.point] = group[tracks.frame]
    multi = np.bincount(point_group[views >= 3], minlength=n)  # per group label: its points seen in 3+ frames
    small = (np.bincount(group, minlength=n)[group] < options.min_group_frames) \
        | (multi[group] < options.min_multi_view_tracks)  # [n] frames of groups too small or too weakly tied
    if small[tracks.frame].any():
        big = ~_points_of(tracks, small[tracks.frame])
        tracks, X0 = _subset(tracks, big), X0[big]
        group = _track_groups(tracks, n)
    if tracks.num_points == 0:
        return _nothing(W, K, f"no group of {options.min_group_frames} frames or more joined by "
                       f"{options.min_multi_view_tracks} tracks of 3+ frames")
    before = _rms(_reprojection(K, cam_from_world, X0, tracks).ravel())
    solved = W.copy()
    X = np.zeros_like(X0)
    keep = np.zeros(len(tracks.frame), bool)
    labels, sizes = np.unique(group[tracks.frame], return_counts=True)
    focal = {}
    for i, label in enumerate(labels[np.argsort(-sizes, kind="stable")]):  # the largest group first
        obs = group[tracks.frame] == label
        inside = np.flatnonzero((group[:-1] == label) & (group[1:] == label))
        depth_first = options.scale_from == "depth" or (
            len(inside) > 0 and sum((a, a + 1) in slow for a in inside.tolist()) > 0.5 * len(inside))
        solution = _solve_group(W, cam_from_world, X0, tracks, obs, kept_pairs, K, options,
                                refine_focal=refine_focal and i == 0, depths=depths, depth_first=depth_first)
        if refine_focal and i == 0:
            f0, f1 = 0.5 * (K[0, 0] + K[1, 1]), float(solution[3][0, 0])
            if abs(f1 / f0 - 1) <= options.max_focal_change:
                K = solution[3]
            else:  # refused: solved again with the focal given
                solution = _solve_group(W, cam_from_world, X0, tracks, obs, kept_pairs, K, options, depths=depths,
                                        depth_first=depth_first)
            focal = {"focal_px_before": float(f0), "focal_px_after": float(K[0, 0])}
        frames_w, X[_points_of(tracks, obs)], keep[obs], _ = solution
        solved[group == label] = frames_w[group == label]
    final = _placed(solved, group, [*kept_pairs, *kept_tracks], pairs, n)
    # each group moved rigidly by the placement: its points with it
    move = final @ np.linalg.inv(solved)
    any_frame = np.zeros(tracks.num_points, int)
    any_frame[tracks.point] = tracks.frame
    X = np.einsum("pij,pj->pi", move[any_frame, :3, :3], X) + move[any_frame, :3, 3]
    kept = KeypointTracks(tracks.frame[keep], tracks.point[keep], tracks.xy[keep], tracks.num_points)
    views = np.bincount(kept.point, minlength=kept.num_points)
    kept, X = _subset(kept, views >= 2), X[views >= 2]
    if not kept.num_points:
        return _nothing(W, K, "every observation was an outlier")
    solved_frame = np.bincount(kept.frame, minlength=n) > 0
    links = solved_frame[:-1] & solved_frame[1:] & (group[:-1] == group[1:])
    r_px = _reprojection(K, np.linalg.inv(final), X, kept)
    spread = lambda M: float(np.mean(np.linalg.norm(M[:, :3, 3] - M[0, :3, 3], axis=1)))  # noqa: E731
    change = spread(final) / spread(W) if spread(W) > 0 else 1.0
    return BundleResult(final, X, kept, BundleReport(
        tracks=int(kept.num_points), observations=int(len(kept.frame)),
        dropped_observations=int(len(tracks.frame) - len(kept.frame)),
        multi_view_tracks=int((np.bincount(kept.point, minlength=kept.num_points) >= 3).sum()),
        rms_px_before=before, rms_px_after=_rms(r_px.ravel()),
        median_px_after=float(np.median(np.linalg.norm(r_px, axis=1))),
        scale_change=float(change), pairs_left_out=int(left_out),
        groups=int(len(np.unique(group[kept.frame]))), track_pairs=len(kept_tracks),
        track_pairs_wide=int(problem.wide), **focal), K, links)


def _nothing(W: np.ndarray, K: np.ndarray, why: str) -> BundleResult:
    """The input unchanged, with why nothing was adjusted."""
    return BundleResult(W.copy(), np.zeros((0, 3)), KeypointTracks(np.zeros(0, int), np.zeros(0, int),
                                                                   np.zeros((0, 2)), 0),
                        BundleReport(0, 0, 0, 0, float("nan"), float("nan"), float("nan"), 1.0, why), K.copy())


def _reprojection(K: np.ndarray, cam_from_world: np.ndarray, X: np.ndarray, tracks: KeypointTracks) -> np.ndarray:
    """``[O, 2]`` reprojection residuals (pixels) of the observations of ``tracks``."""
    Xc = np.einsum("nij,nj->ni", cam_from_world[tracks.frame, :3, :3], X[tracks.point]) \
        + cam_from_world[tracks.frame, :3, 3]
    return _project(K, Xc) - tracks.xy


def _enough_per_frame(tracks: KeypointTracks, X: np.ndarray, n: int, min_obs: int):
    """The tracks without the observations of frames that have fewer than ``min_obs`` (too few to pose a camera),
    and without the points then seen once: ``(tracks, X)``."""
    for _ in range(3):  # dropping points can leave another frame short
        per_frame = np.bincount(tracks.frame, minlength=n)
        obs = per_frame[tracks.frame] >= min_obs
        if obs.all():
            break
        thin = KeypointTracks(tracks.frame[obs], tracks.point[obs], tracks.xy[obs], tracks.num_points)
        views = np.bincount(thin.point, minlength=thin.num_points) >= 2
        tracks, X = _subset(thin, views), X[views]
    return tracks, X


def _track_groups(tracks: KeypointTracks, n: int) -> np.ndarray:
    """``[n]`` label per frame: frames that share a track have one label (a frame without tracks its own)."""
    order = np.lexsort((tracks.frame, tracks.point))
    f, p = tracks.frame[order], tracks.point[order]
    same = p[1:] == p[:-1]
    return _components(n, list(zip(f[:-1][same].tolist(), f[1:][same].tolist())))


def _points_of(tracks: KeypointTracks, obs: np.ndarray) -> np.ndarray:
    """``[P] bool``: the points observed by the observations ``obs``."""
    out = np.zeros(tracks.num_points, bool)
    out[tracks.point[obs]] = True
    return out


def _solve_group(W, cam_from_world, X0, tracks: KeypointTracks, obs: np.ndarray, pairs, K, options: BundleOptions,
                 refine_focal: bool = False, depths: PlaneDepths | None = None, depth_first: bool = False):
    """One group of frames (the observations ``obs``): Ceres, the outlier cut, Ceres again, then the similarity
    that puts its first frame where the chain has it and gives it the metres of its keypoint pairs (with
    ``depth_first``, or without such a pair, of the network planes' ``depths`` at its points, where given; else the
    chain's). Returns
    ``(world_from_cam [n, 4, 4] (the group's frames solved), X [P_group, 3], keep [O_group] bool, K)``, ``K``
    refined by both solves with ``refine_focal``."""
    from seqplanes.fusion.ceres import ceres_bundle_adjust

    sel = _points_of(tracks, obs)
    sub = _subset(tracks, sel)
    solve = lambda K, cfw, X, t: ceres_bundle_adjust(  # noqa: E731
        K, cfw, X, t.frame, t.point, t.xy, loss_scale_px=options.sigma_px, max_iterations=options.max_iterations,
        function_tolerance=options.function_tolerance, gauge=options.gauge, refine_focal=refine_focal)
    first = solve(K, cam_from_world, X0[sel], sub)
    K = first.K
    err = np.linalg.norm(_reprojection(K, first.cam_from_world, first.points, sub), axis=1)
    keep = err <= options.max_error_px
    views = np.bincount(sub.point[keep], minlength=sub.num_points)
    keep &= views[sub.point] >= 2
    cut = KeypointTracks(sub.frame[keep], sub.point[keep], sub.xy[keep], sub.num_points)
    second = solve(K, first.cam_from_world, first.points, cut) if keep.any() else first
    K = second.K
    # what the second solve left far off (or behind a camera) is not a point of the solution either
    Xc_z = np.einsum("oj,oj->o", second.cam_from_world[sub.frame, 2, :3], second.points[sub.point]) \
        + second.cam_from_world[sub.frame, 2, 3]
    keep &= (np.linalg.norm(_reprojection(K, second.cam_from_world, second.points, sub), axis=1)
             <= options.max_error_px) & (Xc_z > 0)
    Wb = np.linalg.inv(second.cam_from_world)
    frames = np.unique(sub.frame)
    in_group = np.zeros(len(W), bool)
    in_group[frames] = True
    ratio = lambda: _depth_ratio(depths, sub, keep, Xc_z, options.min_scale_points)  # noqa: E731
    s = ratio() if depth_first else None
    if s is None:
        s = _pair_scale(Wb, pairs, in_group)
    if s is None and not depth_first:
        s = ratio()
    if s is None:
        s = _chain_scale(Wb, W, in_group)
    f0 = int(frames[0])
    R = W[f0, :3, :3] @ Wb[f0, :3, :3].T
    t = W[f0, :3, 3] - s * R @ Wb[f0, :3, 3]
    out = W.copy()
    out[frames, :3, :3] = R @ Wb[frames, :3, :3]
    out[frames, :3, 3] = s * Wb[frames, :3, 3] @ R.T + t
    return out, s * second.points @ R.T + t, keep, K


def _depth_ratio(depths: PlaneDepths | None, sub: KeypointTracks, keep: np.ndarray, z_solved: np.ndarray,
                 min_points: int) -> float | None:
    """Factor taking a group's solved points (gauge of the solver) to metres by the network planes' depth at their
    kept observations ``keep`` (their solved depths ``z_solved``): the median ratio, or None without ``depths`` or
    with fewer than ``min_points`` observations on a plane."""
    if depths is None:
        return None
    z = depths(sub.frame, sub.xy)[0]
    ok = keep & np.isfinite(z) & (z_solved > 0)
    if ok.sum() < min_points:
        return None
    ratio = float(np.median(z[ok] / z_solved[ok]))
    return ratio if np.isfinite(ratio) and ratio > 0 else None


def _pair_scale(solved: np.ndarray, pairs, in_group: np.ndarray) -> float | None:
    """Factor taking the group's solved trajectory to metres: the geometric mean over its keypoint-posed pairs of
    their baseline ``|t|`` over the solved one; None without such a pair."""
    logs = []
    for p in pairs:
        t = float(np.linalg.norm(np.asarray(p.cam_a_from_cam_b)[:3, 3]))
        solved_t = float(np.linalg.norm(solved[p.b, :3, 3] - solved[p.a, :3, 3]))
        if (p.evidence is not None and p.evidence.source in KEYPOINT_TRANSLATION_SOURCES and in_group[p.a]
                and in_group[p.b] and t > 0 and solved_t > 0):
            logs.append(np.log(t / solved_t))
    return float(np.exp(np.mean(logs))) if logs else None


def _chain_scale(solved: np.ndarray, chained: np.ndarray, in_group: np.ndarray) -> float:
    """The last resort: the length of the group's path in the chain (the network's translations) over the solved."""
    idx = np.flatnonzero(in_group)
    chain = np.linalg.norm(chained[idx, :3, 3] - chained[idx[0], :3, 3], axis=1).sum()
    mine = np.linalg.norm(solved[idx, :3, 3] - solved[idx[0], :3, 3], axis=1).sum()
    return float(chain / mine) if mine > 0 else 1.0


def _placed(solved: np.ndarray, group: np.ndarray, keypoint_pairs, pairs, n: int) -> np.ndarray:
    """The trajectory chained again with every pair inside a group posed as the solution has it: frame 0 and its
    group stay, the other groups and the frames without tracks are placed by the pairs that join them (the
    network's), as :func:`~seqplanes.fusion.poses.chain_poses` places them."""
    from seqplanes.fusion.poses import chain_poses

    inside = lambda p: group[p.a] == group[p.b]  # noqa: E731
    posed = [replace(p, cam_a_from_cam_b=geometry.relative_pose(solved[p.a], solved[p.b])) if inside(p) else p
             for p in pairs]
    seen = {(p.a, p.b) for p in pairs}
    posed += [replace(p, cam_a_from_cam_b=geometry.relative_pose(solved[p.a], solved[p.b]))
              for p in keypoint_pairs if inside(p) and (p.a, p.b) not in seen]
    return chain_poses(posed, n)


def _subset(tracks: KeypointTracks, keep_points: np.ndarray) -> KeypointTracks:
    """The tracks of the points where ``keep_points [P]`` is set, renumbered."""
    keep_points = np.asarray(keep_points, bool)
    new_index = np.cumsum(keep_points) - 1
    obs = keep_points[tracks.point]
    return KeypointTracks(tracks.frame[obs], new_index[tracks.point[obs]], tracks.xy[obs], int(keep_points.sum()))


def frame_depth_scales(result: BundleResult, hits: Mapping[tuple[int, int], PlaneHits],
                       summaries: Sequence[FrameSummary], K: np.ndarray, min_points: int = 10,
                       min_plane_points: int = 0) -> list[np.ndarray]:
    """Per frame ``[P_i]`` factors for its plane offsets: the median ratio of the solved points' depth to the depth
    of the frame plane (the network's) that each point's keypoint falls in, over the frame's points (1 where fewer
    than ``min_points`` lie on its planes); with ``min_plane_points`` > 0, a plane with that many points of its own
    takes their median instead.

    The network's depth errs frame by frame by a factor (the single-view figure of the HoloLens frames: per-view
    factors 1.0-1.3 between the quartiles), which the per-pair metric scale absorbed where poses were chained pair by
    pair; once the bundle adjustment gives the sequence one scale, each frame's planes must be brought to it, or the
    same wall seen from two frames lands at two depths."""
    scales = [np.ones(s.num_planes) for s in summaries]
    tr = result.tracks
    if not len(tr.frame):
        return scales
    z_plane, k = PlaneDepths(hits, summaries, K)(tr.frame, tr.xy)
    on = k >= 0
    if not on.any():
        return scales
    f, k, z_plane = tr.frame[on], k[on], z_plane[on]
    cam_from_world = np.linalg.inv(result.world_from_cam)
    X = result.points[tr.point[on]]
    z_point = np.einsum("nj,nj->n", cam_from_world[f, 2, :3], X) + cam_from_world[f, 2, 3]
    ok = np.isfinite(z_plane) & (z_point > 0)
    ratio = z_point / z_plane
    for i in np.unique(f[ok]):
        sel = ok & (f == i)
        if sel.sum() >= min_points:
            scales[i][:] = float(np.median(ratio[sel]))
        if min_plane_points > 0:
            for j in np.unique(k[sel]):
                own = sel & (k == j)
                if own.sum() >= min_plane_points:
                    scales[i][j] = float(np.median(ratio[own]))
    return scales


def rescale_offsets(summaries: Sequence[FrameSummary], scales: Sequence[np.ndarray]) -> list[FrameSummary]:
    """The summaries with frame ``i``'s plane offsets times ``scales[i]`` (normals and outlines unchanged)."""
    return [s if np.all(scales[i] == 1.0) else replace(s, offsets=np.asarray(s.offsets, np.float64) * scales[i])
            for i, s in enumerate(summaries)]
