"""Scene depth, the end-to-end figure: a reconstruction's fused plane meshes ray-cast into ground-truth views and
compared with their ground-truth depth (coverage, delta1 with misses failing, AbsRel; ``eval.metrics``).

The protocol:

* The estimated trajectory (the reconstruction's ``world_from_cam``, one per used frame) is aligned onto the ground
  truth of the same frames by a similarity, so the figure judges poses and planes together as a user sees them: a
  trajectory whose poses are wrong places the scene wrongly. ``alignment="views"`` (the default,
  ``geometry.align_sim3_views``) fits the cameras as a whole: scale from the ratio of the centres' RMS spreads,
  rotation minimising the centres' squared distances plus each orientation's error weighed by the scene's median
  ground-truth depth in the used views (``typical_depth``: a turn of ``a`` radians costs as much as a centre
  ``depth * a`` away, what either error does to the surface in front of the camera), translation matching the
  centroids. ``alignment="centres"`` is the ATE's Umeyama on the centres alone (``geometry.align_sim3_poses``):
  its rotation about a nearly straight path is set by the centres' noise, and on short clips it turned good
  reconstructions upside down (v6 on 8 held-out catalogue clips of 5-10 frames at 320x240: delta1 0.24 against
  0.64 with ``views``, four clips at 0.00, one with every camera turned 178 deg about the path; on 30-frame
  sequences at 640x480 the two agree, docs/architecture.md "Scene depth, the protocol"). Its least-squares scale
  also shrinks a trajectory of the wrong shape, and the scene with it. ``alignment="orientations"``
  (``geometry.align_sim3_orientations``: rotation from the camera orientations alone, the same scale and
  translation) is the diagnostic that judges the planes with the translations' error mostly taken out: with the
  network's poses on ``examples/room`` (the procedural room before issue 15; translation directions 85-92 deg
  off) Umeyama turns every camera by 77-140 deg (delta1 0.12 at stride 1, coverage 0 at stride 2), the
  orientations alignment does not (0.78).
* A single frame, or a near-static trajectory (the centres of the estimate or of the ground truth within
  ``min_spread_m`` RMS of their centroid, 5 cm by default), does not determine a scale: the alignment is then rigid
  (scale 1, the predictor's own metric units, which the network regresses in metres); ``TrajectoryAlignment.mode``
  says which one was used.
* The aligned meshes (vertices, normals and offsets moved by the similarity) are ray-cast two-sided (a plane is a
  surface from either side; the first hit along each ray counts) from every ground-truth view at its
  ground-truth pose, at the resolution of its depth map (``K`` scaled to it). Views of the reconstruction are
  *used* views; the others (e.g. the frames ``--stride 2`` left out) are *novel* views, placed by the alignment
  computed from the used ones only.
* With a point layer (``Scene.points``, ``reconstruct --points``) the figure is reported twice: for the planes
  alone, and with the points (:func:`render_points`: each point splatted as a square of ``POINT_SPLAT_PX`` pixels
  at its depth, the nearer of plane and point kept per pixel), so what the points add is visible beside what the
  planes do.
* Every valid ground-truth pixel counts, non-planar surfaces too: a planar reconstruction cannot score 1 where the
  scene is not planar (the ground-truth oracle on ``examples/room``, the procedural room before issue 15, scored
  delta1 0.99, its curved object and the simplified mesh outlines being the rest).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from seqplanes import geometry as g
from seqplanes.eval.metrics import DepthScores, DepthSummary, depth_scores, summarize_depth
from seqplanes.eval.options import ALIGNMENTS, DEFAULT_ALIGNMENT
from seqplanes.io.preview import TrackCaster
from seqplanes.progress import Progress
from seqplanes.types import Frames, Scene

POINT_SPLAT_PX = 3  # side of the square each point of the point layer covers in a ground-truth depth map
MIN_SPREAD_M = 0.05  # RMS distance of the camera centres from their mean below which a trajectory is near-static


@dataclass(frozen=True)
class TrajectoryAlignment:
    """The similarity ``X_gt = scale R X_est + t`` from a reconstruction's world into the ground-truth world."""

    scale: float
    R: np.ndarray  # [3, 3]
    t: np.ndarray  # [3], ground-truth world units (metres)
    method: str  # one of ALIGNMENTS (module docstring)
    mode: str  # "sim3", or "rigid: single frame" / "rigid: near-static trajectory" (scale fixed to 1)
    frames: int  # frames the alignment was fitted on
    spread_est: float  # RMS distance of the estimated centres from their mean (reconstruction units)
    spread_gt: float  # the same of the ground-truth centres (metres)
    depth_m: float | None = None  # "views": the depth that weighs an orientation against a centre

    def as_dict(self) -> dict:
        return {"method": self.method, "mode": self.mode, "scale": self.scale, "frames": self.frames,
                "spread_est": self.spread_est, "spread_gt_m": self.spread_gt, "depth_m": self.depth_m}


def align_trajectory(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray,
                     min_spread_m: float = MIN_SPREAD_M, method: str = DEFAULT_ALIGNMENT,
                     depth_m: float | None = None) -> TrajectoryAlignment:
    """Align ``est [n, 4, 4]`` onto ``gt [n, 4, 4]`` (same frames; module docstring): a similarity, or a rigid
    transform when the trajectory cannot give a scale (one frame, or either spread below ``min_spread_m``).
    ``method`` is one of :data:`ALIGNMENTS`; ``"views"`` needs ``depth_m``, the typical depth of the scene in the
    ground-truth views (metres)."""
    if method not in ALIGNMENTS:
        raise ValueError(f"alignment method must be one of {ALIGNMENTS}, got {method!r}")
    if method == "views" and (depth_m is None or not np.isfinite(depth_m) or depth_m <= 0):
        raise ValueError(f"the views alignment needs the scene's typical depth in metres > 0, got {depth_m}")
    est = np.asarray(est_world_from_cam, dtype=np.float64)
    gt = np.asarray(gt_world_from_cam, dtype=np.float64)
    if est.shape != gt.shape or est.ndim != 3 or est.shape[1:] != (4, 4) or len(est) == 0:
        raise ValueError(f"align_trajectory needs two [n, 4, 4] arrays of equal shape, got {est.shape}, {gt.shape}")
    if not (np.all(np.isfinite(est)) and np.all(np.isfinite(gt))):
        raise ValueError("align_trajectory needs finite poses")
    spread_est, spread_gt = g.centre_spread(est), g.centre_spread(gt)
    if len(est) == 1:
        mode = "rigid: single frame"
    elif min(spread_est, spread_gt) < min_spread_m:
        mode = "rigid: near-static trajectory"
    else:
        mode = "sim3"
    if method == "centres" and mode == "sim3":
        s, R, t = g.align_sim3_poses(est, gt)
    elif method == "views" and mode == "sim3":
        s, R, t = g.align_sim3_views(est, gt, depth_m)
    else:  # a rigid fit takes its rotation from the orientations either way (one or static centres fix none)
        s, R, t = g.align_sim3_orientations(est, gt, with_scale=mode == "sim3")
    return TrajectoryAlignment(scale=float(s), R=R, t=np.asarray(t, np.float64), method=method, mode=mode,
                               frames=len(est), spread_est=spread_est, spread_gt=spread_gt,
                               depth_m=None if method != "views" else float(depth_m))


def typical_depth(depth_maps) -> float:
    """Median of the valid (> 0) pixels of the ground-truth ``depth_maps`` (metres); 1 when none is valid."""
    values = np.concatenate([np.asarray(d, np.float64)[np.asarray(d) > 0] for d in depth_maps] or [np.zeros(0)])
    return float(np.median(values)) if len(values) else 1.0


def align_scene(scene: Scene, alignment: TrajectoryAlignment) -> Scene:
    """``scene`` moved into the ground-truth world: poses, track meshes, track planes (``n' = R n``,
    ``d' = s d + n' . t``) and the point layer."""
    s, R, t = alignment.scale, alignment.R, alignment.t
    tracks = []
    for track in scene.tracks:
        normal = R @ np.asarray(track.normal, np.float64)
        vertices = np.asarray(track.vertices, np.float64).reshape(-1, 3)
        tracks.append(dataclasses.replace(
            track, normal=normal, offset=float(s * track.offset + normal @ t), vertices=s * vertices @ R.T + t,
            area_m2=float(track.area_m2) * s * s))
    points = scene.points
    if points is not None:
        points = s * np.asarray(points, np.float64).reshape(-1, 3) @ R.T + t
    return dataclasses.replace(scene, tracks=tuple(tracks), points=points,
                               world_from_cam=g.apply_sim3_to_poses(s, R, t, scene.world_from_cam))


def render_depth(caster: TrackCaster, world_from_cam: np.ndarray, K: np.ndarray, width: int,
                 height: int) -> np.ndarray:
    """``[H, W]`` z-depth of the caster's track meshes seen two-sided from ``world_from_cam`` (0 = no plane hit)."""
    return caster.cast(world_from_cam, K, width, height, cull_back=False).depth


def render_points(points: np.ndarray, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                  splat_px: int = POINT_SPLAT_PX) -> np.ndarray:
    """``[H, W]`` z-depth of world ``points [N, 3]`` seen from ``world_from_cam``, each covering a ``splat_px``
    square around its pixel, the nearest kept (0 = no point)."""
    from scipy.ndimage import minimum_filter

    z_buffer = np.full((height, width), np.inf)
    P = np.asarray(points, np.float64).reshape(-1, 3)
    if len(P):
        Xc = g.transform_points(np.linalg.inv(np.asarray(world_from_cam, np.float64)), P)
        front = Xc[:, 2] > 1e-6
        Xc = Xc[front]
        u = np.floor(K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2]).astype(np.int64)
        v = np.floor(K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]).astype(np.int64)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        np.minimum.at(z_buffer, (v[inside], u[inside]), Xc[inside, 2])
        if splat_px > 1:
            z_buffer = minimum_filter(z_buffer, size=int(splat_px), mode="constant", cval=np.inf)
    return np.where(np.isfinite(z_buffer), z_buffer, 0.0)


def nearer_depth(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per pixel the nearer of two depth maps (0 = nothing), what a viewer of both layers sees."""
    both = (a > 0) & (b > 0)
    return np.where(both, np.minimum(a, b), np.maximum(a, b))


@dataclass(frozen=True)
class ViewDepth:
    """One ground-truth view's scene-depth scores."""

    index: int  # index into the ground-truth views
    name: str
    used: bool  # a frame of the reconstruction (else a novel view)
    scores: DepthScores  # the planes alone
    with_points: DepthScores | None = None  # planes and the point layer (None: the scene has no points)

    def as_dict(self) -> dict:
        out = {"index": self.index, "name": self.name, "used": self.used, **self.scores.as_dict()}
        if self.with_points is not None:
            out["with_points"] = self.with_points.as_dict()
        return out


@dataclass(frozen=True)
class SceneDepth:
    """Scene depth of a reconstruction over ground-truth views (module docstring)."""

    alignment: TrajectoryAlignment
    views: tuple[ViewDepth, ...]
    tracks: int  # tracks with a mesh that were ray-cast
    resolution: tuple[int, int]  # (W, H) of the ground-truth depth maps
    points: int = 0  # points of the point layer splatted beside the planes (0: planes alone)

    @property
    def used(self) -> DepthSummary:
        return summarize_depth(v.scores for v in self.views if v.used)

    @property
    def novel(self) -> DepthSummary | None:
        """Means over the novel views, ``None`` when every view was used."""
        novel = [v.scores for v in self.views if not v.used]
        return summarize_depth(novel) if novel else None

    @property
    def with_points(self) -> dict | None:
        """``{"used": DepthSummary, "novel": DepthSummary | None}`` of planes and points, ``None`` without points."""
        if not self.views or self.views[0].with_points is None:
            return None
        novel = [v.with_points for v in self.views if not v.used]
        return {"used": summarize_depth(v.with_points for v in self.views if v.used),
                "novel": summarize_depth(novel) if novel else None}

    def as_dict(self, per_view: bool = True) -> dict:
        out = {"used": self.used.as_dict(), "novel": None if self.novel is None else self.novel.as_dict(),
               "alignment": self.alignment.as_dict(), "tracks": self.tracks, "resolution": list(self.resolution)}
        both = self.with_points
        if both is not None:
            out["with_points"] = {"used": both["used"].as_dict(),
                                  "novel": None if both["novel"] is None else both["novel"].as_dict(),
                                  "points": self.points}
        if per_view:
            out["per_view"] = [v.as_dict() for v in self.views]
        return out


def scene_depth(scene: Scene, views: Frames, used: Sequence[int] | None = None, *,
                alignment: str = DEFAULT_ALIGNMENT, min_spread_m: float = MIN_SPREAD_M,
                progress: Progress | None = None) -> SceneDepth:
    """Score ``scene`` in the ground-truth ``views`` (``Frames`` with ``gt_world_from_cam`` and ``gt_depth``).

    ``used[j]`` is the index in ``views`` of the scene's frame ``j`` (default: the scene's frames are ``views``
    themselves); the trajectory alignment is fitted on those frames and every view is scored, the others as
    novel views; ``alignment`` names the method of :func:`align_trajectory`. Raises ``ValueError`` when the views
    lack ground truth or ``used`` does not fit.
    """
    if views.gt_depth is None or views.gt_world_from_cam is None:
        raise ValueError("scene_depth needs views with ground-truth depth and poses (Frames.gt_depth, "
                         "Frames.gt_world_from_cam)")
    used = tuple(range(len(views))) if used is None else tuple(int(i) for i in used)
    if len(used) != scene.num_frames or len(set(used)) != len(used) or not all(0 <= i < len(views) for i in used):
        raise ValueError(f"used must name {scene.num_frames} distinct views of {len(views)}, got {used}")
    mismatched = [(j, i) for j, i in enumerate(used) if views.names[i] != scene.names[j]]
    if mismatched:
        j, i = mismatched[0]
        raise ValueError(f"scene frame {j} is {scene.names[j]} but view {i} is {views.names[i]}")
    gt_poses = np.asarray(views.gt_world_from_cam, dtype=np.float64)
    fit = align_trajectory(scene.world_from_cam, gt_poses[list(used)], min_spread_m, alignment,
                           depth_m=typical_depth(views.gt_depth[i] for i in used))
    aligned = align_scene(scene, fit)
    caster = TrackCaster(aligned)
    points = None if aligned.points is None or not len(aligned.points) else np.asarray(aligned.points, np.float64)
    used_set = set(used)
    results = []
    resolution = None
    views_to_score = range(len(views))
    if progress is not None:
        views_to_score = progress(views_to_score, desc="scene depth", total=len(views))
    for i in views_to_score:
        gt = np.asarray(views.gt_depth[i], dtype=np.float64)
        h, w = gt.shape
        resolution = resolution or (w, h)
        K = g.scale_intrinsics(views.K, w / views.width, h / views.height)
        pred = render_depth(caster, gt_poses[i], K, w, h)
        both = None if points is None else depth_scores(nearer_depth(pred, render_points(points, gt_poses[i], K, w, h)),
                                                        gt)
        results.append(ViewDepth(index=i, name=views.names[i], used=i in used_set, scores=depth_scores(pred, gt),
                                 with_points=both))
    return SceneDepth(alignment=fit, views=tuple(results), tracks=sum(1 for t in scene.tracks if len(t.faces)),
                      resolution=resolution or (0, 0), points=0 if points is None else len(points))

